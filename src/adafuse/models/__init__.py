"""Expert CNNs (CifarNet, GoogLeNet-xxs) with a Fast R-CNN region head, and their loss.

Never imports from ``adafuse.data``: models see tensors only.
"""

from .cifarnet import CIFARNET_STRIDE, CifarNetBackbone, CifarNetBNBackbone, WithinChannelLRN
from .expert import (
    ARCHITECTURES,
    ExpertOutput,
    FastRCNNExpert,
    UnknownArchitectureError,
    build_cifarnet_bn_align_expert,
    build_cifarnet_bn_expert,
    build_cifarnet_expert,
    build_expert,
    build_googlenet_xxs_bn_align_expert,
    build_googlenet_xxs_expert,
)
from .fast_rcnn import POOLINGS, FastRCNNHead, HeadOutput
from .googlenet_xxs import (
    GOOGLENET_XXS_STRIDE,
    GoogLeNetXXSBackbone,
    GoogLeNetXXSBNBackbone,
    Inception,
)
from .losses import FastRCNNLoss, fast_rcnn_loss

__all__ = [
    "ARCHITECTURES",
    "CIFARNET_STRIDE",
    "GOOGLENET_XXS_STRIDE",
    "POOLINGS",
    "CifarNetBNBackbone",
    "CifarNetBackbone",
    "ExpertOutput",
    "FastRCNNExpert",
    "FastRCNNHead",
    "FastRCNNLoss",
    "GoogLeNetXXSBNBackbone",
    "GoogLeNetXXSBackbone",
    "HeadOutput",
    "Inception",
    "UnknownArchitectureError",
    "WithinChannelLRN",
    "build_cifarnet_bn_align_expert",
    "build_cifarnet_bn_expert",
    "build_cifarnet_expert",
    "build_expert",
    "build_googlenet_xxs_bn_align_expert",
    "build_googlenet_xxs_expert",
    "fast_rcnn_loss",
]
