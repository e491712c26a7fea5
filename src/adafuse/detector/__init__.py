"""The fused detector: frozen experts plus a fusion rule (MoDE, switching, average, late)."""

from .fused import (
    FUSION_METHODS,
    FusedDetections,
    FusedDetector,
    FusedOutput,
    MissingSensorError,
    build_fusion_head,
    detections_from_output,
    frame_context,
    gate_input_of,
)
from .pipeline import PIPELINE_STAGES, FrameOutput, RegionPipeline, uses_table

__all__ = [
    "FUSION_METHODS",
    "PIPELINE_STAGES",
    "FrameOutput",
    "RegionPipeline",
    "uses_table",
    "FusedDetections",
    "FusedDetector",
    "FusedOutput",
    "MissingSensorError",
    "build_fusion_head",
    "detections_from_output",
    "frame_context",
    "gate_input_of",
]
