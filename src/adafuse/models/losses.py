"""Fast R-CNN multi-task loss (Girshick 2015, eq. 1) for person / background experts."""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["FastRCNNLoss", "fast_rcnn_loss"]


class FastRCNNLoss(NamedTuple):
    """``total = classification + box_weight * box_regression`` (scalars with gradients)."""

    total: Tensor
    classification: Tensor
    box_regression: Tensor


def fast_rcnn_loss(
    class_logits: Tensor,
    box_deltas: Tensor,
    labels: Tensor,
    regression_targets: Tensor,
    box_weight: float = 1.0,
    beta: float = 1.0,
) -> FastRCNNLoss:
    """Cross-entropy over the sampled regions plus smooth-L1 box regression.

    Args:
        class_logits: (R, K) with K classes (2: background, person).
        box_deltas: (R, 4K) class-specific deltas; only the true class's 4 deltas of foreground
            regions (label >= 1) enter the loss.
        labels: (R,) int64 class index per region.
        regression_targets: (R, 4) encoded targets (`BoxCoder.encode`); rows of background
            regions are ignored.
        box_weight: lambda of Fast R-CNN's loss (1).
        beta: smooth-L1 transition point (1, i.e. Fast R-CNN's sigma = 1).

    The box term is the *sum* over foreground regions and coordinates divided by R, the number
    of sampled regions (Fast R-CNN's normalisation), so a batch without people has a box loss
    of exactly 0. With R == 0 both terms are 0 (with gradients connected to the inputs).
    """
    if class_logits.ndim != 2 or box_deltas.shape != (
        class_logits.shape[0],
        4 * class_logits.shape[1],
    ):
        raise ValueError(
            f"expected class_logits (R, K) and box_deltas (R, 4K), got "
            f"{tuple(class_logits.shape)} and {tuple(box_deltas.shape)}"
        )
    n = class_logits.shape[0]
    if labels.shape != (n,) or regression_targets.shape != (n, 4):
        raise ValueError(
            f"expected labels ({n},) and regression_targets ({n}, 4), got "
            f"{tuple(labels.shape)} and {tuple(regression_targets.shape)}"
        )
    if n == 0:
        zero = class_logits.sum() * 0.0 + box_deltas.sum() * 0.0
        return FastRCNNLoss(zero, zero, zero)
    labels = labels.to(device=class_logits.device, dtype=torch.int64)
    cls_loss = F.cross_entropy(class_logits, labels)
    fg = torch.nonzero(labels > 0).flatten()
    deltas = box_deltas.reshape(n, -1, 4)[fg, labels[fg]]
    box_loss = (
        F.smooth_l1_loss(deltas, regression_targets[fg].to(deltas), beta=beta, reduction="sum") / n
    )
    return FastRCNNLoss(cls_loss + box_weight * box_loss, cls_loss, box_loss)
