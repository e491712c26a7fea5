"""The fused detector: frozen experts plus a fusion rule (MoDE, switching, average, late)."""

from .fused import (
    FUSION_METHODS,
    FusedDetections,
    FusedDetector,
    FusedOutput,
    MissingSensorError,
    build_fusion_head,
    detections_from_output,
)

__all__ = [
    "FUSION_METHODS",
    "FusedDetections",
    "FusedDetector",
    "FusedOutput",
    "MissingSensorError",
    "build_fusion_head",
    "detections_from_output",
]
