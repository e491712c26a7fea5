"""The late-fusion baseline: a classifier on the experts' concatenated region features."""

from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor, nn

from .gating import concat_features, region_mlp


class LateFusionHead(nn.Module):
    """flatten(concat of M experts' (R, C, P, P) maps) -> FC ``hidden`` + ReLU -> FC classes.

    Trained in the second stage like the gate. It cannot run with a sensor missing: its input
    layer was fitted to every expert's features, so `forward` refuses a partial ``present``.
    """

    def __init__(self, *, num_experts: int, feature_channels: int, pool_size: int = 6,
                 hidden: int = 64, num_classes: int = 2) -> None:
        super().__init__()
        self.num_experts = num_experts
        self.layers = region_mlp(num_experts * feature_channels * pool_size**2, hidden,
                                 num_classes)

    def forward(self, features: Sequence[Tensor], present: Tensor | None = None) -> Tensor:
        """M tensors (R, C, P, P) -> (R, num_classes) logits."""
        if present is not None and not bool(present.all()):
            raise ValueError("late fusion needs every expert's features; a sensor is missing "
                             "(use MoDE or average, which renormalise over present experts)")
        return self.layers(concat_features(features))
