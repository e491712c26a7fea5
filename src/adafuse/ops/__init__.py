"""Box, proposal and region-sampling operations for Fast R-CNN experts (tensors only).

Boxes everywhere are float (N, 4) ``(x1, y1, x2, y2)`` absolute pixels, no "+1" convention;
image sizes are ``(height, width)``. Never imports from ``adafuse.data``.
"""

from .boxes import BoxCoder, Detections, box_iou, clip_boxes, postprocess_detections
from .proposals import (
    DEFAULT_ASPECT_RATIOS,
    DEFAULT_HEIGHTS,
    SlidingWindowProposals,
    geometric_heights,
    proposal_recall,
)
from .sampling import (
    BACKGROUND,
    IGNORE,
    PERSON,
    RegionSampler,
    SampledRegions,
    label_regions,
    sample_regions,
)

__all__ = [
    "BACKGROUND",
    "DEFAULT_ASPECT_RATIOS",
    "DEFAULT_HEIGHTS",
    "IGNORE",
    "PERSON",
    "BoxCoder",
    "Detections",
    "RegionSampler",
    "SampledRegions",
    "SlidingWindowProposals",
    "box_iou",
    "clip_boxes",
    "geometric_heights",
    "label_regions",
    "sample_regions",
    "postprocess_detections",
    "proposal_recall",
]
