"""A Fast R-CNN expert: one backbone CNN for one input modality plus the region head.

Conventions: images are (B, C, H, W) float tensors (already mean-subtracted, and resized; all
images of a batch share H and W, smaller ones zero padded at the bottom/right); region boxes
are one (R_i, 4) float tensor per image in ``(x1, y1, x2, y2)`` pixels of that input. Class 0
is background, 1 is person.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ..core.errors import AdafuseError
from ..ops.boxes import BoxCoder, Detections, postprocess_detections
from .cifarnet import CifarNetBackbone, CifarNetBNBackbone
from .fast_rcnn import FastRCNNHead
from .googlenet_xxs import GoogLeNetXXSBackbone, GoogLeNetXXSBNBackbone
from .resnet import ResNet18Backbone

__all__ = [
    "ARCHITECTURES",
    "ExpertOutput",
    "FastRCNNExpert",
    "UnknownArchitectureError",
    "build_cifarnet_bn_align_expert",
    "build_cifarnet_bn_expert",
    "build_cifarnet_expert",
    "build_expert",
    "build_googlenet_xxs_bn_align_expert",
    "build_googlenet_xxs_expert",
    "build_resnet18_align_expert",
]

PERSON = 1


@dataclass
class ExpertOutput:
    """Per-region outputs of an expert; rows follow the proposals, image after image.

    Attributes:
        distinct_features: the gating network's input maps (CifarNet: RoI-pooled conv3 maps,
            C = 64; GoogLeNet-xxs: 1x1/128 conv maps after RoI pooling, C = 128; its BN
            variant and ResNet-18: RoI Align maps of the backbone's final 1x1/128 conv, C =
            128): (R, C, 6, 6) one per region, or with ``feature_rows`` (U, C, 6, 6) one per
            distinct RoI (RoI max pooling) or one per region in another order (RoI Align).
        class_logits: (R, 2).
        class_probs: (R, 2) softmax of the logits; column 1 is the person probability.
        box_deltas: (R, 8) class-specific `BoxCoder` deltas, columns 4:8 for person.
        regions_per_image: number of regions of each image (sums to R), to split the rows.
        feature_rows: (R,) the row of ``distinct_features`` of each region, or None (row r
            is region r).
        frame_features: (B, C) the mean of each image's whole backbone feature map (the
            frame context a gate may read), or None where it was not computed.
    """

    distinct_features: Tensor
    class_logits: Tensor
    class_probs: Tensor
    box_deltas: Tensor
    regions_per_image: tuple[int, ...]
    feature_rows: Tensor | None = None
    frame_features: Tensor | None = None

    @property
    def features(self) -> Tensor:
        """(R, C, 6, 6): each region's maps."""
        if self.feature_rows is None:
            return self.distinct_features
        return self.distinct_features[self.feature_rows]

    def region_image(self) -> Tensor:
        """(R,) int64: the image (batch index) of each region."""
        counts = torch.tensor(self.regions_per_image, device=self.class_logits.device)
        return torch.repeat_interleave(torch.arange(len(counts), device=counts.device), counts)

    def split(self, tensor: Tensor) -> tuple[Tensor, ...]:
        """Split a per-region tensor (R, ...) into one tensor per image."""
        return torch.split(tensor, list(self.regions_per_image))

    def select(self, keep: Tensor) -> ExpertOutput:
        """The rows ``keep`` (a (R,) bool mask) of a single image's outputs."""
        if len(self.regions_per_image) != 1:
            raise ValueError("select works on the outputs of one image")
        rows = None if self.feature_rows is None else self.feature_rows[keep]
        return ExpertOutput(
            distinct_features=self.distinct_features if rows is not None
            else self.distinct_features[keep],
            class_logits=self.class_logits[keep], class_probs=self.class_probs[keep],
            box_deltas=self.box_deltas[keep], regions_per_image=(int(keep.sum()),),
            feature_rows=rows, frame_features=self.frame_features)


class FastRCNNExpert(nn.Module):
    """Backbone + `FastRCNNHead`: scores and regresses region proposals of one modality.

    Args:
        backbone: module mapping (B, C_in, H, W) to a (B, C, H/s, W/s) feature map; it must
            have ``out_channels`` and ``stride`` attributes.
        head: region head whose ``spatial_scale`` is 1 / backbone stride.
        box_coder: decodes the head's box deltas (default weights (10, 10, 5, 5)).
    """

    def __init__(
        self, backbone: nn.Module, head: FastRCNNHead, box_coder: BoxCoder | None = None
    ) -> None:
        super().__init__()
        stride = getattr(backbone, "stride", None)
        if stride is not None and abs(head.spatial_scale * stride - 1.0) > 1e-6:
            raise ValueError(
                f"head spatial_scale {head.spatial_scale} does not match backbone stride {stride}"
            )
        self.backbone = backbone
        self.head = head
        self.box_coder = box_coder if box_coder is not None else BoxCoder()

    @property
    def in_channels(self) -> int:
        return int(self.backbone.in_channels)

    @property
    def feature_shape(self) -> tuple[int, int, int]:
        """(C, P, P) of `ExpertOutput.features` per region."""
        return self.head.feature_shape

    def forward(
        self,
        images: Tensor,
        proposals: Sequence[Tensor] | None = None,
        *,
        select_regions: Callable[[Tensor], Sequence[Tensor]] | None = None,
    ) -> ExpertOutput:
        """Score regions.

        Args:
            images: (B, C_in, H, W) float.
            proposals: B tensors (R_i, 4) of region boxes in input pixels.
            select_regions: instead of ``proposals``, a function called with the detached
                (B, C, H/s, W/s) feature map that returns them (training picks hard negatives
                by scoring windows on the same features, inside one forward so that a
                DistributedDataParallel wrapper sees a single call).
        """
        if (proposals is None) == (select_regions is None):
            raise ValueError("pass exactly one of proposals and select_regions")
        if images.ndim != 4 or images.shape[1] != self.in_channels:
            raise ValueError(
                f"expected images (B, {self.in_channels}, H, W), got {tuple(images.shape)}"
            )
        feature_map = self.backbone(images)
        if select_regions is not None:
            proposals = select_regions(feature_map.detach())
        return self.score_feature_map(feature_map, proposals)

    def score_feature_map(self, feature_map: Tensor, proposals: Sequence[Tensor]
                          ) -> ExpertOutput:
        """The head part of `forward`: regions of a (B, C, H/s, W/s) backbone feature map."""
        out = self.head(feature_map, proposals)
        return ExpertOutput(
            distinct_features=out.features,
            feature_rows=out.feature_rows,
            class_logits=out.class_logits,
            class_probs=torch.softmax(out.class_logits, dim=1),
            box_deltas=out.box_deltas,
            regions_per_image=tuple(int(p.shape[0]) for p in proposals),
            # Zero padding of smaller images in a batch counts in the mean; every frame of a
            # dataset has one size, so within one dataset it is the same for all.
            frame_features=feature_map.mean(dim=(2, 3)),
        )

    @torch.no_grad()
    def score_regions(self, feature_map: Tensor, boxes: Tensor) -> Tensor:
        """Person probabilities (R,) of boxes (R, 4) on one image's (1, C, H', W') feature map,
        with the head in eval mode (no dropout); the head's mode is restored afterwards."""
        was_training = self.head.training
        self.head.eval()
        try:
            logits = self.head(feature_map, [boxes]).class_logits
        finally:
            self.head.train(was_training)
        return torch.softmax(logits, dim=1)[:, PERSON]

    def person_boxes(self, box_deltas: Tensor, proposals: Sequence[Tensor]) -> Tensor:
        """Regressed person boxes (R, 4) from (R, 8) deltas and the concatenated proposals."""
        ref = torch.cat([p.to(box_deltas) for p in proposals]).reshape(-1, 4)
        return self.box_coder.decode(box_deltas[:, 4 * PERSON : 4 * PERSON + 4], ref)

    @torch.no_grad()
    def detect(
        self,
        images: Tensor,
        proposals: Sequence[Tensor],
        score_threshold: float = 0.05,
        nms_threshold: float = 0.3,
        max_detections: int = 100,
        image_sizes: Sequence[tuple[int, int]] | None = None,
    ) -> list[Detections]:
        """Detections per image: person-class box regression, clipping, score threshold,
        NMS at ``nms_threshold`` and at most ``max_detections`` boxes.

        Runs in eval mode (no dropout) and restores the previous mode afterwards.
        ``image_sizes`` gives each image's (height, width) before padding (default: the batch's
        H, W) for clipping.
        """
        was_training = self.training
        self.eval()
        try:
            out = self(images, proposals)
        finally:
            self.train(was_training)
        if image_sizes is None:
            image_sizes = [(int(images.shape[-2]), int(images.shape[-1]))] * images.shape[0]
        boxes = self.person_boxes(out.box_deltas, proposals)
        scores = out.class_probs[:, PERSON]
        return [
            postprocess_detections(b, s, size, score_threshold, nms_threshold, max_detections)
            for b, s, size in zip(out.split(boxes), out.split(scores), image_sizes, strict=True)
        ]

    def set_dropout(self, relu_p: float | None = None, fc_p: float | None = None) -> None:
        """Set dropout after every ReLU of the backbone and the head's conv (``relu_p``) and in
        the head's FC layers (``fc_p``); None leaves a kind unchanged. Training stage 2 uses
        (0.1, 0.5) on the frozen experts as augmentation for the gate."""
        if relu_p is not None:
            for m in self.backbone.modules():
                if isinstance(m, nn.Dropout):
                    m.p = float(relu_p)
        self.head.set_dropout(relu_p=relu_p, fc_p=fc_p)


class UnknownArchitectureError(AdafuseError, ValueError):
    """An architecture name that is not in `ARCHITECTURES`."""


def _with_linear_head(backbone: nn.Module, fc_dropout: float, relu_dropout: float,
                      num_classes: int, pooling: str = "max") -> FastRCNNExpert:
    """CifarNet's head on ``backbone``: RoI pool (``pooling``) 6x6 at 1 / its stride, dropout,
    then the class and box layers straight on the pooled maps (no hidden FC layer)."""
    head = FastRCNNHead(
        backbone.out_channels,
        spatial_scale=1.0 / backbone.stride,
        pool_size=6,
        conv_channels=None,
        fc_dims=(),
        fc_dropout=fc_dropout,
        relu_dropout=relu_dropout,
        num_classes=num_classes,
        pooling=pooling,
    )
    return FastRCNNExpert(backbone, head)


def build_cifarnet_expert(
    in_channels: int = 3,
    fc_dropout: float = 0.5,
    relu_dropout: float = 0.0,
    num_classes: int = 2,
    input_std: float = 64.0,
) -> FastRCNNExpert:
    """CifarNet expert: RoI pool 6x6 of conv3 (64 ch) at 1/16 -> class (2) and box (8) FC.

    ``input_std``: see `CifarNetBackbone` (64 for mean-subtracted 0-255 inputs)."""
    backbone = CifarNetBackbone(
        in_channels=in_channels, relu_dropout=relu_dropout, input_std=input_std
    )
    return _with_linear_head(backbone, fc_dropout, relu_dropout, num_classes)


def build_cifarnet_bn_expert(
    in_channels: int = 3,
    fc_dropout: float = 0.5,
    relu_dropout: float = 0.0,
    num_classes: int = 2,
) -> FastRCNNExpert:
    """CifarNet-BN expert (`CifarNetBNBackbone`, stride 8): RoI max pool 6x6 of its 64-channel
    map at 1/8 -> class (2) and box (8) FC, the CifarNet head, so the gate reads the same
    (64, 6, 6) maps per region."""
    backbone = CifarNetBNBackbone(in_channels=in_channels, relu_dropout=relu_dropout)
    return _with_linear_head(backbone, fc_dropout, relu_dropout, num_classes)


def build_cifarnet_bn_align_expert(
    in_channels: int = 3,
    fc_dropout: float = 0.5,
    relu_dropout: float = 0.0,
    num_classes: int = 2,
) -> FastRCNNExpert:
    """The CifarNet-BN expert with RoI Align 6x6 instead of RoI max pooling (same weights'
    shapes, same (64, 6, 6) gate input per region)."""
    backbone = CifarNetBNBackbone(in_channels=in_channels, relu_dropout=relu_dropout)
    return _with_linear_head(backbone, fc_dropout, relu_dropout, num_classes, pooling="align")


def _googlenet_head(backbone: nn.Module, fc_dropout: float, relu_dropout: float,
                    num_classes: int, pooling: str, conv_channels: int | None) -> FastRCNNHead:
    """GoogLeNet-xxs's head: RoI pool 6x6 at 1 / the backbone's stride -> [conv
    1x1/``conv_channels`` + ReLU] -> FC 1024 + ReLU -> dropout -> class and box FC."""
    return FastRCNNHead(
        backbone.out_channels,
        spatial_scale=1.0 / backbone.stride,
        pool_size=6,
        conv_channels=conv_channels,
        fc_dims=(1024,),
        fc_dropout=fc_dropout,
        relu_dropout=relu_dropout,
        num_classes=num_classes,
        pooling=pooling,
    )


def build_googlenet_xxs_expert(
    in_channels: int = 3,
    fc_dropout: float = 0.7,
    relu_dropout: float = 0.0,
    num_classes: int = 2,
) -> FastRCNNExpert:
    """GoogLeNet-xxs expert as in the paper: RoI max pool 6x6 of inception 4a (512 ch) at 1/16
    -> conv 1x1/128 + ReLU -> FC 1024 + ReLU -> dropout 0.7 -> class (2) and box (8) FC."""
    backbone = GoogLeNetXXSBackbone(in_channels=in_channels, relu_dropout=relu_dropout)
    return FastRCNNExpert(backbone, _googlenet_head(backbone, fc_dropout, relu_dropout,
                                                    num_classes, "max", conv_channels=128))


def build_googlenet_xxs_bn_align_expert(
    in_channels: int = 3,
    fc_dropout: float = 0.7,
    relu_dropout: float = 0.0,
    num_classes: int = 2,
    stride: int = 16,
) -> FastRCNNExpert:
    """GoogLeNet-xxs with batch normalisation (`GoogLeNetXXSBNBackbone`, which applies the 1x1/128
    conv to the map before pooling) and RoI Align 6x6 at 1/``stride`` instead of RoI max
    pooling -> FC 1024 + ReLU -> dropout 0.7 -> class and box FC; the gate reads the same
    (128, 6, 6) maps per region as the paper's."""
    backbone = GoogLeNetXXSBNBackbone(in_channels=in_channels, relu_dropout=relu_dropout,
                                      stride=stride)
    return FastRCNNExpert(backbone, _googlenet_head(backbone, fc_dropout, relu_dropout,
                                                    num_classes, "align", conv_channels=None))


def build_googlenet_xxs_bn_align_s8_expert(
    in_channels: int = 3,
    fc_dropout: float = 0.7,
    relu_dropout: float = 0.0,
    num_classes: int = 2,
) -> FastRCNNExpert:
    """`build_googlenet_xxs_bn_align_expert` at stride 8 (no max pool before inception 4a; the
    same weights' names and shapes): RoI Align 6x6 at 1/8."""
    return build_googlenet_xxs_bn_align_expert(in_channels=in_channels, fc_dropout=fc_dropout,
                                               relu_dropout=relu_dropout,
                                               num_classes=num_classes, stride=8)


def build_resnet18_align_expert(
    in_channels: int = 3,
    fc_dropout: float = 0.7,
    relu_dropout: float = 0.0,
    num_classes: int = 2,
) -> FastRCNNExpert:
    """ResNet-18 up to layer3 and a 1x1/128 conv (`ResNet18Backbone`, 128 ch at 1/16) with
    `build_googlenet_xxs_bn_align_expert`'s head: RoI Align 6x6 -> FC 1024 + ReLU -> dropout
    0.7 -> class and box FC.

    The two experts differ only in the backbone (both end in the 1x1/128 conv + BN + ReLU),
    and the GoogLeNet gate reads the same (128, 6, 6) maps per region. (A ResNet
    "C4" detector runs layer4 on every region instead: 75 M multiply-adds per 6x6 region, 19 G
    for a step's 256 regions, over four times the backbone's 4.3 G for the step's two
    240 x 320 images.)"""
    backbone = ResNet18Backbone(in_channels=in_channels, relu_dropout=relu_dropout)
    return FastRCNNExpert(backbone, _googlenet_head(backbone, fc_dropout, relu_dropout,
                                                    num_classes, "align", conv_channels=None))


ARCHITECTURES: dict[str, Callable[..., FastRCNNExpert]] = {
    "cifarnet": build_cifarnet_expert,
    "cifarnet-bn": build_cifarnet_bn_expert,
    "cifarnet-bn-align": build_cifarnet_bn_align_expert,
    "googlenet-xxs": build_googlenet_xxs_expert,
    "googlenet-xxs-bn-align": build_googlenet_xxs_bn_align_expert,
    "googlenet-xxs-bn-align-s8": build_googlenet_xxs_bn_align_s8_expert,
    "resnet18-align": build_resnet18_align_expert,
}


def build_expert(
    arch: str,
    in_channels: int = 3,
    *,
    fc_dropout: float | None = None,
    relu_dropout: float = 0.0,
    num_classes: int = 2,
) -> FastRCNNExpert:
    """Build an untrained expert by architecture name (a key of `ARCHITECTURES`).

    ``fc_dropout=None`` keeps the architecture's default (CifarNet 0.5, GoogLeNet-xxs and
    ResNet-18 0.7).
    Raises `UnknownArchitectureError` (a ValueError) naming the valid choices.
    """
    try:
        builder = ARCHITECTURES[arch]
    except KeyError:
        choices = ", ".join(repr(k) for k in ARCHITECTURES)
        raise UnknownArchitectureError(
            f"unknown expert architecture {arch!r}; choose one of {choices}"
        ) from None
    kwargs: dict[str, float | int] = {
        "in_channels": in_channels,
        "relu_dropout": relu_dropout,
        "num_classes": num_classes,
    }
    if fc_dropout is not None:
        kwargs["fc_dropout"] = fc_dropout
    return builder(**kwargs)
