"""Linear functions of RoI Align maps for every window at once: the experts' logits and late
fusion's first layer.

RoI Align is linear in the feature map, and its bilinear weights are separable
(`adafuse.ops.align_table.AlignWindowTable`). So any linear function of a window's pooled
(C, P, P) maps, ``sum_{c,i,j} W[c, i, j] A[c, i, j]``, is the RoI Align of P*P per-bin maps
``S_ij = sum_c W[c, i, j] F[c]`` (a 1x1 convolution of the feature map F) summed over bins,
which the table computes for every window with two matrix products instead of pooling each
window's C*P*P values:

* `AlignPrefilter`: a linear head's person-minus-background logit (CifarNet's class layer
  reads the pooled maps directly), one output;
* `LateFusionTable`: late fusion's first layer (FC 64 on the concatenated maps of M experts),
  64 outputs per expert, summed over the experts before the table (it is linear too).

Both agree with the modules on pooled maps to float32 rounding (the sums are in another
order, ~1e-5 in logits); callers that drop windows by them keep `PREFILTER_MARGIN`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from adafuse.models.fast_rcnn import ALIGN_SAMPLING_RATIO, FastRCNNHead
from adafuse.ops.align_table import AlignWindowTable

__all__ = ["PREFILTER_MARGIN", "AlignPrefilter", "LateFusionTable", "build_align_table",
           "head_is_linear", "probability_logit"]

# Margin in logit units below the threshold's logit. The tables' logits differ from the
# modules' by float32 rounding (measured max 4e-6 on 640x480 frames for the experts, ~2e-5
# for late fusion); 0.02 is a thousand times that, so no window the exact computation scores
# above the threshold is ever dropped.
PREFILTER_MARGIN = 0.02


def probability_logit(probability: float) -> float:
    """The logit difference at which a two-class softmax gives ``probability`` (floored at
    1e-6, so that a threshold of 0 keeps every finite logit)."""
    p = max(float(probability), 1e-6)
    return math.log(p / (1.0 - p))


def head_is_linear(head: FastRCNNHead) -> bool:
    """Whether the head's class layer is one linear layer on the pooled maps (CifarNet: no 1x1
    conv, no hidden FC layer; dropout is the identity in eval mode)."""
    if not isinstance(head.conv, nn.Identity) or not isinstance(head.cls_score, nn.Linear):
        return False
    return all(isinstance(m, nn.Flatten | nn.Dropout) for m in head.fc)


def build_align_table(boxes: Tensor, feature_size: tuple[int, int], head: FastRCNNHead
                      ) -> AlignWindowTable:
    """The separable RoI Align weights of ``boxes`` (R, 4) on (H', W') maps of ``head``'s
    pooling: build once per camera and feature-map size."""
    return AlignWindowTable.build(boxes=boxes, feature_size=tuple(feature_size),
                                  pool_size=head.pool_size, spatial_scale=head.spatial_scale,
                                  sampling_ratio=ALIGN_SAMPLING_RATIO)


def _bin_filters(weight: Tensor, channels: int, pool: int) -> Tensor:
    """A linear layer's (K, C*P*P) weight on flattened (C, P, P) maps as (K*P*P, C, 1, 1) 1x1
    filters, output k * P*P + bin."""
    k = weight.shape[0]
    return (weight.detach().reshape(k, channels, pool * pool).permute(0, 2, 1)
            .reshape(k * pool * pool, channels, 1, 1).contiguous())


@dataclass
class AlignPrefilter:
    """The person-minus-background logit of every window of a linear head on RoI Align maps.

    Position-sensitive RoI Align (R-FCN's pooling, `torchvision.ops.ps_roi_align`) with one
    channel per bin: P*P channels instead of C per window.

    Args:
        weight: (P*P, C, 1, 1) the class layer's person row minus its background row, one
            1x1 filter per bin.
        bias: the bias difference.
        pool_size: P. spatial_scale: 1 / the backbone's stride.
    """

    weight: Tensor
    bias: float
    pool_size: int
    spatial_scale: float

    @classmethod
    def from_head(cls, head: FastRCNNHead, person: int = 1) -> AlignPrefilter:
        if not head_is_linear(head) or head.pooling != "align":
            raise ValueError("the RoI Align pre-filter needs a linear head on RoI Align maps")
        w = head.cls_score.weight.detach().float()
        b = head.cls_score.bias.detach().float()
        c, p, _ = head.feature_shape
        return cls(weight=_bin_filters((w[person] - w[1 - person])[None], c, p),
                   bias=float(b[person] - b[1 - person]), pool_size=p,
                   spatial_scale=head.spatial_scale)

    def to(self, device: torch.device) -> AlignPrefilter:
        self.weight = self.weight.to(device)
        return self

    def table(self, boxes: Tensor, feature_size: tuple[int, int]) -> AlignWindowTable:
        """The window table `logits` reads, for ``boxes`` (R, 4) on an (H', W') map."""
        return AlignWindowTable.build(boxes=boxes.to(self.weight.device),
                                      feature_size=feature_size, pool_size=self.pool_size,
                                      spatial_scale=self.spatial_scale,
                                      sampling_ratio=ALIGN_SAMPLING_RATIO)

    def logits(self, feature_map: Tensor, table: AlignWindowTable) -> Tensor:
        """(R,) float32 logit differences of the table's windows on a (1, C, H', W') map."""
        scores = F.conv2d(feature_map.float(), self.weight)[0]  # (P*P, H', W')
        return table.sum_over_bins(scores) + self.bias


class LateFusionTable:
    """Late fusion's logits for every window from the experts' feature maps, without pooling.

    `LateFusionHead` is flatten -> FC ``hidden`` + ReLU -> FC 2 on the M experts' concatenated
    (C, P, P) maps. Its first layer is linear in each expert's maps, so its pre-activation is
    ``b + sum_k (RoI Align of expert k's hidden*P*P per-bin maps, summed over bins)``; the
    per-bin maps of all experts are summed first and the table reads them once.

    Args:
        head: a `LateFusionHead` (or any module whose ``layers`` are flatten, linear, ReLU,
            linear on the M experts' maps).
        feature_shape: (C, P, P) of each expert's maps.
    """

    def __init__(self, *, head: nn.Module, feature_shape: tuple[int, int, int]) -> None:
        if not self.applies(head):
            raise ValueError("the late-fusion table needs flatten -> linear -> ReLU -> linear")
        c, p, _ = feature_shape
        first = head.layers[1]
        block = c * p * p
        m = first.in_features // block
        if m * block != first.in_features:
            raise ValueError(f"the head's {first.in_features} inputs are not M blocks of "
                             f"{block}")
        self.hidden = int(first.out_features)
        self.pool_size = p
        self.filters = [_bin_filters(first.weight[:, k * block:(k + 1) * block], c, p)
                        for k in range(m)]
        self.bias = first.bias.detach()
        self.rest = nn.Sequential(*list(head.layers)[2:])

    @staticmethod
    def applies(head: nn.Module | None) -> bool:
        layers = getattr(head, "layers", None)
        return (isinstance(layers, nn.Sequential) and len(layers) == 4
                and isinstance(layers[0], nn.Flatten) and isinstance(layers[1], nn.Linear)
                and isinstance(layers[2], nn.ReLU) and isinstance(layers[3], nn.Linear)
                and not getattr(head, "frame_context", False)
                and not getattr(head, "expert_scores", False))

    def logits(self, feature_maps: Sequence[Tensor], table: AlignWindowTable) -> Tensor:
        """(R, 2) logits of the table's windows from the M experts' (1, C, H', W') maps, in
        the maps' dtype (the table's must match: float32, or float64 for checks)."""
        p2 = self.pool_size * self.pool_size
        bins = None
        for f, w in zip(feature_maps, self.filters, strict=True):
            s = F.conv2d(f, w.to(f))[0]  # (hidden*P*P, H', W')
            bins = s if bins is None else bins + s
        hidden = table.sum_over_bins_channels(bins.reshape(self.hidden, p2, *bins.shape[-2:]))
        hidden = hidden + self.bias.to(hidden)
        # The head's own later layers, in the maps' dtype.
        for layer in self.rest:
            hidden = (nn.functional.linear(hidden, layer.weight.to(hidden), layer.bias.to(hidden))
                      if isinstance(layer, nn.Linear) else layer(hidden))
        return hidden
