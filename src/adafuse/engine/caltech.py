"""The Caltech pedestrian toolbox's matching (Dollár's ``bbGt('evalRes')`` with the loading
rules of ``dbEval``, which the KAIST and LLVIP evaluation scripts follow), so that a
log-average miss rate from adafuse is the figure published tables give
(``adafuse evaluate --protocol caltech``; docs/evaluation.md has a worked example).

It differs from adafuse's own matching (`adafuse.engine.matching`, the paper's protocol and
the default) in four rules, per image:

1. Squarified boxes: every detection and every regular (not ignored) person is replaced by a
   box of the same height and centre, ``aspect_ratio`` (0.41) times as wide as it is high;
   ignored regions keep their shape (they are often crowds, wider than a person).
2. Overlap with an ignored region is the intersection over the *detection's* area (a detection
   may cover any part of a crowd region); with a regular person it is the IoU.
3. Detections are taken in decreasing score order. Regular people are tried first: a
   detection takes the not yet matched one of the highest overlap at or above the threshold
   (of equal overlaps, the later one in input order: the toolbox's ``>=``), a true positive.
   Only when no regular person qualifies does it fall on the first ignored region with an
   overlap at or above the threshold: it leaves the curve (neither true nor false positive).
   An ignored region absorbs any number of detections. Otherwise it is a false positive.
4. With a ``height_range`` (lo, hi) in pixels: people whose box height is outside it are
   ignored, and detections whose height is outside [lo / 1.25, hi * 1.25) are dropped before
   matching (they leave the curve), so that a detection a little smaller than the smallest
   evaluated person can still match one (the KAIST "reasonable" setting: 55 px and up).

The result is a `Matching`, so that `adafuse.engine.metrics.summarize` draws every figure
(AP, recall, the log-average miss rate with the toolbox's reference points) from it as from
adafuse's matching.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numba import njit

from adafuse.engine.matching import IGNORED, ImageResult, Matching

__all__ = ["CALTECH_ASPECT_RATIO", "HEIGHT_MARGIN", "PROTOCOLS", "CaltechProtocol",
           "caltech_matching", "describe_protocol", "protocol_record", "squarify"]

# The matching protocols a report can name: adafuse's own (the paper's, the default) and the
# Caltech toolbox's.
PROTOCOLS = ("adafuse", "caltech")

# The toolbox's standard pedestrian aspect ratio (width / height) of squarified boxes.
CALTECH_ASPECT_RATIO = 0.41
# Detections are kept within the evaluated height range widened by this factor both ways.
HEIGHT_MARGIN = 1.25


@dataclass(frozen=True)
class CaltechProtocol:
    """The Caltech toolbox's evaluation settings (module docstring).

    Attributes:
        aspect_ratio: width / height of the squarified boxes.
        height_range: (lo, hi) evaluated person heights in pixels, or None (every height;
            no detection dropped).
        height_margin: detections are kept with heights in [lo / margin, hi * margin).
    """

    aspect_ratio: float = CALTECH_ASPECT_RATIO
    height_range: tuple[float, float] | None = None
    height_margin: float = HEIGHT_MARGIN

    def __post_init__(self) -> None:
        if not self.aspect_ratio > 0:
            raise ValueError(f"aspect_ratio must be positive, got {self.aspect_ratio}")
        if self.height_range is not None:
            lo, hi = self.height_range
            if not (0 <= lo < hi):
                raise ValueError(f"height_range must be (lo, hi) with 0 <= lo < hi, got "
                                 f"{self.height_range}")
        if not self.height_margin >= 1:
            raise ValueError(f"height_margin must be >= 1, got {self.height_margin}")

    def scaled(self, factor: float) -> CaltechProtocol:
        """The same protocol for images resized by ``factor``: the height range follows."""
        if self.height_range is None:
            return self
        lo, hi = self.height_range
        return replace(self, height_range=(lo * factor, hi * factor))

    @classmethod
    def from_record(cls, record: dict[str, object] | None) -> CaltechProtocol | None:
        """The protocol of a `protocol_record` (None: adafuse's matching)."""
        if not record or record.get("protocol") == "adafuse":
            return None
        heights = record.get("height_range")
        return cls(aspect_ratio=float(record["aspect_ratio"]),
                   height_range=None if heights is None else (
                       float(heights[0]), math.inf if heights[1] is None else float(heights[1])),
                   height_margin=float(record["height_margin"]))

    def as_dict(self) -> dict[str, object]:
        """JSON-ready: an unbounded height range's upper end as None."""
        heights = None
        if self.height_range is not None:
            lo, hi = self.height_range
            heights = [float(lo), None if math.isinf(hi) else float(hi)]
        return {"protocol": "caltech", "aspect_ratio": self.aspect_ratio,
                "height_range": heights, "height_margin": self.height_margin}


def protocol_record(protocol: CaltechProtocol | None) -> dict[str, object]:
    """What a report records of the matching it used."""
    return {"protocol": "adafuse"} if protocol is None else protocol.as_dict()


def describe_protocol(record: dict[str, object] | None) -> str:
    """One phrase for a report's ``protocol`` record (None: a report written before the
    protocol was recorded, which used adafuse's matching)."""
    if not record or record.get("protocol") == "adafuse":
        return "adafuse's matching"
    heights = record.get("height_range")
    span = ("" if not heights else f", people {heights[0]:g} px tall and up" if heights[1] is None
            else f", people {heights[0]:g}-{heights[1]:g} px tall")
    return f"Caltech toolbox matching, boxes {record['aspect_ratio']:g} x height{span}"


def squarify(boxes: np.ndarray, aspect_ratio: float = CALTECH_ASPECT_RATIO) -> np.ndarray:
    """(N, 4) (x1, y1, x2, y2) -> the boxes of the same centre and height whose width is
    ``aspect_ratio`` x their height."""
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    cx = (b[:, 0] + b[:, 2]) / 2
    half = aspect_ratio * (b[:, 3] - b[:, 1]) / 2
    return np.stack([cx - half, b[:, 1], cx + half, b[:, 3]], axis=1)


@njit(cache=True)
def _caltech_kernel(det_image, det_boxes, gt_boxes, gt_ignore, gt_start, threshold, outcome,
                    matched):  # pragma: no cover - compiled
    """The toolbox's greedy matching of detections given in rank order (decreasing score,
    ties in input order); each image's people in ``gt_*`` are ordered regular first, then
    ignored (``gt_start`` (I + 1,) offsets them). Writes each detection's outcome and, for a
    true positive, its IoU."""
    taken = np.zeros(gt_ignore.size, np.bool_)
    for d in range(det_image.size):
        i = det_image[d]
        dx1, dy1, dx2, dy2 = det_boxes[d, 0], det_boxes[d, 1], det_boxes[d, 2], det_boxes[d, 3]
        d_area = (dx2 - dx1) * (dy2 - dy1)
        best, best_k, kind = threshold, -1, 0  # kind: 1 a regular person, -1 an ignored one
        for k in range(gt_start[i], gt_start[i + 1]):
            if taken[k]:
                continue
            if kind != 0 and gt_ignore[k]:
                break
            iw = min(dx2, gt_boxes[k, 2]) - max(dx1, gt_boxes[k, 0])
            ih = min(dy2, gt_boxes[k, 3]) - max(dy1, gt_boxes[k, 1])
            overlap = 0.0  # disjoint boxes (the toolbox's 0, which only a threshold 0 takes)
            if iw > 0 and ih > 0:
                inter = iw * ih
                if gt_ignore[k]:
                    overlap = inter / d_area
                else:
                    g_area = ((gt_boxes[k, 2] - gt_boxes[k, 0])
                              * (gt_boxes[k, 3] - gt_boxes[k, 1]))
                    overlap = inter / (d_area + g_area - inter)
            if overlap < best:
                continue
            best, best_k, kind = overlap, k, (-1 if gt_ignore[k] else 1)
        if kind == 1:
            taken[best_k] = True
            outcome[d] = 1
            matched[d] = best
        elif kind == -1:
            outcome[d] = -1
        else:
            outcome[d] = 0


def _prepare(im: ImageResult, protocol: CaltechProtocol
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One image's squarified detections (all, input order) with the mask of those kept, and
    its people (regular first, then ignored, each in input order) with their ignore flags."""
    det = np.asarray(im.det_boxes, np.float64).reshape(-1, 4)
    gt = np.asarray(im.gt_boxes, np.float64).reshape(-1, 4)
    ignore = np.asarray(im.gt_ignore, bool).reshape(-1)
    keep = np.ones(len(det), bool)
    if protocol.height_range is not None:
        lo, hi = protocol.height_range
        h = gt[:, 3] - gt[:, 1]
        ignore = ignore | (h < lo) | (h > hi)
        dh = det[:, 3] - det[:, 1]
        keep = (dh >= lo / protocol.height_margin) & (dh < hi * protocol.height_margin)
    gt = np.where(ignore[:, None], gt, squarify(gt, protocol.aspect_ratio))
    order = np.argsort(ignore, kind="stable")
    return squarify(det, protocol.aspect_ratio), keep, gt[order], ignore[order], ignore


def caltech_matching(images: Sequence[ImageResult], iou_threshold: float = 0.5,
                     protocol: CaltechProtocol | None = None) -> Matching:
    """Match every image's detections by the toolbox's rules (module docstring). Detections
    dropped by the height range count as ``IGNORED`` (they leave every curve, as in the
    toolbox); ``num_gt`` counts the regular people after the height rule."""
    protocol = protocol or CaltechProtocol()
    prepared = [_prepare(im, protocol) for im in images]
    det_counts = np.array([len(p[0]) for p in prepared], np.int64)
    scores = (np.concatenate([np.asarray(im.det_scores, np.float64).reshape(-1)
                              for im in images]) if images else np.zeros(0))
    if len(scores) != int(det_counts.sum()):
        raise ValueError("every image needs as many boxes as scores")
    image = np.repeat(np.arange(len(images), dtype=np.int64), det_counts)
    det_boxes = (np.concatenate([p[0] for p in prepared]) if images else np.zeros((0, 4)))
    kept = (np.concatenate([p[1] for p in prepared]) if images else np.zeros(0, bool))
    gt_boxes = (np.ascontiguousarray(np.concatenate([p[2] for p in prepared]))
                if images else np.zeros((0, 4)))
    gt_ignore = (np.concatenate([p[3] for p in prepared]) if images else np.zeros(0, bool))
    gt_counts = np.array([len(p[3]) for p in prepared], np.int64)
    order = np.argsort(-scores, kind="stable").astype(np.int64)
    outcome = np.full(len(scores), IGNORED, np.int8)
    matched_iou = np.full(len(scores), math.nan)
    ranked = order[kept[order]]
    if len(ranked):
        ranked_outcome = np.zeros(len(ranked), np.int8)
        ranked_iou = np.full(len(ranked), math.nan)
        _caltech_kernel(image[ranked], np.ascontiguousarray(det_boxes[ranked]), gt_boxes,
                        gt_ignore, np.concatenate(([0], np.cumsum(gt_counts))).astype(np.int64),
                        float(iou_threshold), ranked_outcome, ranked_iou)
        outcome[ranked] = ranked_outcome
        matched_iou[ranked] = ranked_iou
    ignored = [p[4] for p in prepared]
    return Matching(scores=scores, outcome=outcome, iou=matched_iou, image=image, order=order,
                    num_gt=np.array([int((~ig).sum()) for ig in ignored], np.int64),
                    num_ignored=np.array([int(ig.sum()) for ig in ignored], np.int64),
                    iou_threshold=float(iou_threshold))
