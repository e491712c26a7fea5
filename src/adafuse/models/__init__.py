"""Expert CNNs (CifarNet, GoogLeNet-xxs, ResNet-18) with a Fast R-CNN region head, their loss,
and the mapping of torchvision's ImageNet weights onto them (`imagenet`).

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
    build_googlenet_xxs_bn_align_s8_expert,
    build_googlenet_xxs_expert,
    build_resnet18_align_expert,
)
from .fast_rcnn import POOLINGS, FastRCNNHead, HeadOutput
from .googlenet_xxs import (
    GOOGLENET_XXS_BN_STRIDES,
    GOOGLENET_XXS_STRIDE,
    GoogLeNetXXSBackbone,
    GoogLeNetXXSBNBackbone,
    Inception,
)
from .imagenet import (
    IMAGENET_SOURCES,
    ImageNetWeightsUnavailable,
    format_imagenet_report,
    imagenet_backbone_state,
    load_imagenet_weights,
)
from .losses import FastRCNNLoss, fast_rcnn_loss
from .resnet import RESNET18_STRIDE, ResNet18Backbone

__all__ = [
    "ARCHITECTURES",
    "CIFARNET_STRIDE",
    "GOOGLENET_XXS_BN_STRIDES",
    "GOOGLENET_XXS_STRIDE",
    "IMAGENET_SOURCES",
    "POOLINGS",
    "RESNET18_STRIDE",
    "CifarNetBNBackbone",
    "CifarNetBackbone",
    "ExpertOutput",
    "FastRCNNExpert",
    "FastRCNNHead",
    "FastRCNNLoss",
    "GoogLeNetXXSBNBackbone",
    "GoogLeNetXXSBackbone",
    "HeadOutput",
    "ImageNetWeightsUnavailable",
    "Inception",
    "ResNet18Backbone",
    "UnknownArchitectureError",
    "WithinChannelLRN",
    "build_cifarnet_bn_align_expert",
    "build_cifarnet_bn_expert",
    "build_cifarnet_expert",
    "build_expert",
    "build_googlenet_xxs_bn_align_expert",
    "build_googlenet_xxs_bn_align_s8_expert",
    "build_googlenet_xxs_expert",
    "build_resnet18_align_expert",
    "fast_rcnn_loss",
    "format_imagenet_report",
    "imagenet_backbone_state",
    "load_imagenet_weights",
]
