"""Dense multi-scale sliding-window region proposals (the paper's own proposal method).

Boxes are float32 (N, 4) ``(x1, y1, x2, y2)`` in absolute pixels of the image they are made
for; image sizes are ``(height, width)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor
from torchvision.ops import box_iou

from .boxes import clip_boxes

__all__ = [
    "DEFAULT_ASPECT_RATIOS",
    "DEFAULT_HEIGHTS",
    "DEFAULT_STRIDE_FRACTION",
    "SlidingWindowProposals",
    "geometric_heights",
    "proposal_recall",
]


def geometric_heights(min_height: float, max_height: float, step: float) -> tuple[float, ...]:
    """Heights from ``min_height`` to ``max_height`` (both included), evenly spaced in log with
    a ratio of at most ``step`` between neighbours, rounded to 0.1 px."""
    if not (0 < min_height <= max_height) or step <= 1.0:
        raise ValueError(
            f"need 0 < min_height <= max_height and step > 1, got {min_height}, {max_height}, "
            f"{step}"
        )
    if max_height == min_height:
        return (round(float(min_height), 1),)
    n = math.ceil(math.log(max_height / min_height) / math.log(step) - 1e-9)
    ratio = (max_height / min_height) ** (1.0 / n)
    return tuple(round(min_height * ratio**k, 1) for k in range(n + 1))


# Defaults for 640x480 images with people 24-480 px tall (width/height 0.25-0.55); see the
# SlidingWindowProposals docstring for why, and tests/test_proposals.py for the measurement.
DEFAULT_HEIGHTS: tuple[float, ...] = geometric_heights(24.0, 480.0, 1.5)
DEFAULT_ASPECT_RATIOS: tuple[float, ...] = (0.28, 0.45)
DEFAULT_STRIDE_FRACTION: tuple[float, float] = (0.5, 0.33)


class SlidingWindowProposals:
    """Windows of every (height, aspect ratio) slid over the image on a regular grid.

    For each height ``h`` and aspect ratio ``a`` (width / height) the window is ``a*h`` wide;
    it moves in steps of about ``sx * a*h`` horizontally and ``sy * h`` vertically, where
    ``(sx, sy) = stride_fraction``, so every scale has the same *relative* misalignment. Steps
    are spaced evenly so that the first and last windows touch (or, with ``overhang > 0``, stick
    out past) the image borders. With ``stagger`` every other row is shifted by half a
    horizontal step (a rhombic instead of a rectangular lattice): for the same number of
    windows the worst-placed box is much closer to a window (at equal count, recall at IoU 0.6
    on 640x480 rises by 2-7 points).

    ``overhang`` lets windows start up to that fraction of their size outside the image before
    they are clipped: people cut by the image border have boxes narrower than a standing
    person, and clipped windows are what matches them. Windows larger than the image on an axis
    are centred on it. After clipping, windows smaller than ``min_size`` px are dropped and
    duplicates (equal after rounding to ``dedup_precision`` px) merged.

    Why the defaults (640x480): the people InOutDoor-Sim labels are 24-480 px tall (a quarter
    under 32 px, the ignore rule drops those under 5% of the image height) and narrow (width /
    height: 5th percentile 0.25, median 0.35, 95th 0.54, incl. people cut by the border). Recall
    at IoU 0.6 is governed by the density of windows in (x/w, y/h, log w, log h) and the count
    grows as 1/h**2, so the smallest scale dominates. Two aspect ratios (0.28, 0.45), 9 heights
    from 24 to 480 px (ratio 1.45), steps of (0.5 w, 0.33 h), staggering and overhang 0.25 give
    35.8k windows and cover 94.6% of the default preset's labelled people at IoU 0.6 (100% at
    0.5); one aspect ratio (0.4) from 32 px, as in the first version, gave 10.3k windows but only
    76.8%. tests/test_proposals.py measures recall on random boxes. Pass coarser settings for
    cheaper proposals (fewer heights at the bottom, one aspect ratio).

    Args:
        heights: window heights in pixels.
        aspect_ratios: window width / height values.
        stride_fraction: grid step as a fraction of the window size, one number for both axes
            or ``(horizontal, vertical)``.
        stagger: shift every other row by half a horizontal step.
        overhang: fraction of the window size it may extend past each border.
        min_size: smallest width and height (px) of a kept window after clipping.
        dedup_precision: rounding grid (px) used to detect duplicate windows.
    """

    def __init__(
        self,
        heights: Sequence[float] = DEFAULT_HEIGHTS,
        aspect_ratios: Sequence[float] = DEFAULT_ASPECT_RATIOS,
        stride_fraction: float | tuple[float, float] = DEFAULT_STRIDE_FRACTION,
        stagger: bool = True,
        overhang: float = 0.25,
        min_size: float = 4.0,
        dedup_precision: float = 1.0,
    ) -> None:
        if not heights or any(h <= 0 for h in heights):
            raise ValueError(f"heights must be positive pixel sizes, got {heights!r}")
        if not aspect_ratios or any(a <= 0 for a in aspect_ratios):
            raise ValueError(f"aspect_ratios must be positive, got {aspect_ratios!r}")
        sx, sy = (
            (stride_fraction, stride_fraction)
            if isinstance(stride_fraction, int | float)
            else stride_fraction
        )
        if not (0 < sx <= 1 and 0 < sy <= 1):
            raise ValueError(f"stride fractions must be in (0, 1], got {stride_fraction}")
        if not 0 <= overhang < 0.5:
            raise ValueError(f"overhang must be in [0, 0.5), got {overhang}")
        if dedup_precision <= 0:
            raise ValueError(f"dedup_precision must be positive, got {dedup_precision}")
        self.heights = tuple(float(h) for h in heights)
        self.aspect_ratios = tuple(float(a) for a in aspect_ratios)
        self.stride_fraction = (float(sx), float(sy))
        self.stagger = bool(stagger)
        self.overhang = float(overhang)
        self.min_size = float(min_size)
        self.dedup_precision = float(dedup_precision)
        self._cache: dict[tuple[int, int], Tensor] = {}

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(heights={self.heights}, aspect_ratios={self.aspect_ratios}, "
            f"stride_fraction={self.stride_fraction}, stagger={self.stagger}, "
            f"overhang={self.overhang}, min_size={self.min_size}, "
            f"dedup_precision={self.dedup_precision})"
        )

    def __call__(self, image_size: tuple[int, int]) -> Tensor:
        """Proposals (N, 4) float32 for an image of ``(height, width)`` pixels (a fresh copy;
        the windows depend only on the size, so they are computed once per size)."""
        return self.generate(image_size)

    def generate(self, image_size: tuple[int, int]) -> Tensor:
        """Same as calling the object: (N, 4) float32 (x1, y1, x2, y2) boxes."""
        height, width = int(image_size[0]), int(image_size[1])
        if height <= 0 or width <= 0:
            raise ValueError(f"image size must be positive (height, width), got {image_size}")
        key = (height, width)
        if key not in self._cache:
            self._cache[key] = self._generate(height, width)
        return self._cache[key].clone()

    def _positions(self, length: int, size: float, fraction: float) -> tuple[Tensor, float]:
        """Start coordinates of windows of ``size`` along an axis of ``length`` pixels, and
        the step between them (0 for a single centred window)."""
        lo = -self.overhang * size
        hi = length - size + self.overhang * size
        if hi <= lo:
            return torch.tensor([(length - size) / 2.0], dtype=torch.float64), 0.0
        steps = max(1, math.ceil((hi - lo) / (fraction * size) - 1e-9))
        return torch.linspace(lo, hi, steps + 1, dtype=torch.float64), (hi - lo) / steps

    def _generate(self, height: int, width: int) -> Tensor:
        sx, sy = self.stride_fraction
        chunks = []
        for h in self.heights:
            for a in self.aspect_ratios:
                w = a * h
                xs, step_x = self._positions(width, w, sx)
                ys, _ = self._positions(height, h, sy)
                x1 = xs[None, :].expand(len(ys), -1)
                if self.stagger:
                    odd = (torch.arange(len(ys)) % 2 == 1).to(torch.float64)[:, None]
                    x1 = x1 + odd * (0.5 * step_x)
                y1 = ys[:, None].expand_as(x1)
                x1, y1 = x1.reshape(-1), y1.reshape(-1)
                chunks.append(torch.stack((x1, y1, x1 + w, y1 + h), dim=1))
        boxes = clip_boxes(torch.cat(chunks), (height, width))
        wh = boxes[:, 2:] - boxes[:, :2]
        boxes = boxes[(wh >= self.min_size).all(dim=1)]
        q = self.dedup_precision
        boxes = torch.unique(torch.round(boxes / q) * q, dim=0)
        # Rounding may have moved a coordinate past the border by < q/2.
        return clip_boxes(boxes, (height, width)).to(torch.float32).contiguous()


def proposal_recall(proposals: Tensor, gt_boxes: Tensor, iou: float = 0.6) -> float:
    """Fraction of ground-truth boxes (M, 4) that some proposal (N, 4) overlaps at IoU >= ``iou``.

    Both in (x1, y1, x2, y2) pixels. With no ground truth the recall is defined as 1.0 (nothing
    was missed); with ground truth but no proposals it is 0.0.
    """
    if gt_boxes.numel() == 0:
        return 1.0
    if proposals.numel() == 0:
        return 0.0
    best = box_iou(gt_boxes.to(torch.float32), proposals.to(torch.float32)).max(dim=1).values
    return float((best >= iou).to(torch.float32).mean())
