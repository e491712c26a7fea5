"""Matching detections to people, and the precision-recall curve drawn from the matches:
what every metric of `adafuse.engine.metrics` is computed from.

Boxes are (x1, y1, x2, y2) pixels, no "+1" convention (a box from x1 to x2 is x2 - x1 wide);
COCO [x, y, w, h] boxes exist only on disk (`adafuse.engine.coco_io`) and inside
`adafuse.engine.metrics.coco_average_precision`.

Matching (per image, at an IoU threshold, default 0.6 as the paper): the image's detections are
taken in decreasing score order (ties keep their input order). Each takes the *unmatched, not
ignored* person with the highest IoU >= the threshold: a true positive (TP). If there is none
but the detection overlaps an ignored person (partially visible or too small:
no-reward-no-penalty) at IoU >= the threshold, it is *ignored*: neither TP nor false positive,
and it leaves the curve. Otherwise it is a false positive (FP), which includes a second
detection of an already matched person. Ignored people are never misses; an image without
people is valid (all its detections are FPs). Matching per image in score order equals the
greedy matching of all images' detections in one global score order, since images share no
people.

The precision-recall curve has one point per counted (TP or FP) detection, over all images in
global decreasing score order (ties: image order, then input order, as pycocotools does):
`precision_recall_curve`; `interpolated_ap` (all-point, 11-point, 101-point) and
`equal_error_rate` summarise it (docs/evaluation.md has the formulas and a worked example).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numba import njit

__all__ = ["FALSE_POSITIVE", "IGNORED", "INTERPOLATIONS", "TRUE_POSITIVE", "ImageResult",
           "Matching", "equal_error_rate", "interpolated_ap", "iou_matrix", "match_detections",
           "precision_recall_curve"]

TRUE_POSITIVE, FALSE_POSITIVE, IGNORED = 1, 0, -1

# Recall thresholds of each fixed-point interpolation. 11-point: exactly k / 10 (np.arange's
# and np.linspace's 0.30000000000000004 would drop a recall of exactly 0.3). 101-point: the
# very values of pycocotools' Params.recThrs, so that the two agree to the last bit.
_RECALL_POINTS = {
    "11-point": np.arange(11) / 10.0,
    "101-point": np.linspace(0.0, 1.00, int(np.round((1.00 - 0.0) / 0.01)) + 1, endpoint=True),
}
INTERPOLATIONS = ("all-point", "11-point", "101-point")


@dataclass
class ImageResult:
    """Detections and ground truth of one image (numpy arrays).

    Attributes:
        det_boxes: (K, 4) float (x1, y1, x2, y2).
        det_scores: (K,) float.
        gt_boxes: (M, 4) float (x1, y1, x2, y2).
        gt_ignore: (M,) bool, True = neither reward nor penalty.
        condition: the frame's condition label.
        gt_distances: (M,) float metres (optional, for distance-based subsets).
    """

    det_boxes: np.ndarray
    det_scores: np.ndarray
    gt_boxes: np.ndarray
    gt_ignore: np.ndarray
    condition: str = ""
    gt_distances: np.ndarray | None = None



def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 4) x (M, 4) boxes -> (N, M) IoU."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    area_a = np.clip(a[:, 2] - a[:, 0], 0, None) * np.clip(a[:, 3] - a[:, 1], 0, None)
    area_b = np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    wh = np.clip(rb - lt, 0, None)
    inter = wh[..., 0] * wh[..., 1]
    union = area_a[:, None] + area_b[None, :] - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, inter / union, 0.0)


# ---------------------------------------------------------------------------------------------
# Matching


@dataclass(frozen=True)
class Matching:
    """The outcome of every detection of a list of images at one IoU threshold.

    Detections are in input order: image 0's, then image 1's, ...

    Attributes:
        scores: (N,) float64 detection scores.
        outcome: (N,) int8: 1 true positive, 0 false positive, -1 ignored (matched an ignored
            person).
        iou: (N,) float64 IoU with the matched person for true positives, else NaN.
        image: (N,) int64 index of each detection's image.
        order: (N,) int64 detection indices by decreasing score, ties in input order.
        num_gt: (I,) int64 people that count, per image.
        num_ignored: (I,) int64 ignored people, per image.
        iou_threshold: the threshold used.
    """

    scores: np.ndarray
    outcome: np.ndarray
    iou: np.ndarray
    image: np.ndarray
    order: np.ndarray
    num_gt: np.ndarray
    num_ignored: np.ndarray
    iou_threshold: float


@njit(cache=True)
def _match_kernel(det_image, det_boxes, gt_boxes, gt_ignore, gt_start, threshold, outcome,
                  matched_iou):  # pragma: no cover - compiled
    """Greedy matching (module docstring) of detections given in rank order (decreasing
    score, ties in input order): taking them so takes each image's in its own score order.
    ``det_image`` (N,), ``det_boxes`` (N, 4) are in that order and so are the ``outcome`` and
    ``matched_iou`` written; ``gt_start`` (I + 1,) offsets the images' people in the flat
    ``gt_*`` arrays. A loop, not numpy: a detection's choice depends on those before it."""
    taken = np.zeros(gt_ignore.size, np.bool_)
    for d in range(det_image.size):
        i = det_image[d]
        dx1, dy1, dx2, dy2 = det_boxes[d, 0], det_boxes[d, 1], det_boxes[d, 2], det_boxes[d, 3]
        d_area = max(dx2 - dx1, 0.0) * max(dy2 - dy1, 0.0)
        best, best_k, on_ignored = -1.0, -1, False
        for k in range(gt_start[i], gt_start[i + 1]):
            iw = min(dx2, gt_boxes[k, 2]) - max(dx1, gt_boxes[k, 0])
            ih = min(dy2, gt_boxes[k, 3]) - max(dy1, gt_boxes[k, 1])
            inter = max(iw, 0.0) * max(ih, 0.0)
            g_area = (max(gt_boxes[k, 2] - gt_boxes[k, 0], 0.0)
                      * max(gt_boxes[k, 3] - gt_boxes[k, 1], 0.0))
            union = d_area + g_area - inter
            iou = inter / union if union > 0 else 0.0
            if iou < threshold:
                continue
            if gt_ignore[k]:
                on_ignored = True
            elif not taken[k] and iou > best:  # IoU ties: the first person in input order
                best, best_k = iou, k
        if best_k >= 0:
            taken[best_k] = True
            outcome[d] = 1
            matched_iou[d] = best
        elif on_ignored:
            outcome[d] = -1
        else:
            outcome[d] = 0


def _flat(arrays: Sequence[np.ndarray], width: int, dtype) -> np.ndarray:
    """Concatenate per-image arrays into one (sum of lengths, width) array (or (n,) for
    width 0)."""
    shape = (-1, width) if width else (-1,)
    parts = [np.asarray(a, dtype).reshape(shape) for a in arrays]
    if not parts:
        return np.zeros((0, width) if width else (0,), dtype)
    return np.ascontiguousarray(np.concatenate(parts))


def _offsets(counts: np.ndarray) -> np.ndarray:
    """(I,) counts -> (I + 1,) start offsets into the flat arrays."""
    return np.concatenate(([0], np.cumsum(counts))).astype(np.int64)


def match_detections(images: Sequence[ImageResult], iou_threshold: float = 0.6) -> Matching:
    """Match every image's detections to its people (module docstring), in one compiled pass
    over flat arrays (a million detections in well under a second)."""
    det_counts = np.array([len(im.det_scores) for im in images], np.int64)
    gt_counts = np.array([len(im.gt_ignore) for im in images], np.int64)
    det_boxes = _flat([im.det_boxes for im in images], 4, np.float64)
    scores = _flat([im.det_scores for im in images], 0, np.float64)
    gt_boxes = _flat([im.gt_boxes for im in images], 4, np.float64)
    gt_ignore = _flat([im.gt_ignore for im in images], 0, np.bool_)
    if len(det_boxes) != len(scores) or len(gt_boxes) != len(gt_ignore):
        raise ValueError("every image needs as many boxes as scores, and as gt boxes as "
                         "gt_ignore flags")
    image = np.repeat(np.arange(len(images), dtype=np.int64), det_counts)
    # The one sort: the global ranking (stable, so ties keep image, then input, order) serves
    # the matching and every curve drawn from it.
    order = np.argsort(-scores, kind="stable").astype(np.int64)
    ranked_outcome = np.zeros(len(scores), np.int8)
    ranked_iou = np.full(len(scores), np.nan)
    if len(scores):
        # Gathered in rank order so the loop reads memory sequentially (3x faster).
        _match_kernel(image[order], np.ascontiguousarray(det_boxes[order]), gt_boxes,
                      gt_ignore, _offsets(gt_counts), float(iou_threshold), ranked_outcome,
                      ranked_iou)
    outcome = np.empty_like(ranked_outcome)
    outcome[order] = ranked_outcome
    matched_iou = np.empty_like(ranked_iou)
    matched_iou[order] = ranked_iou
    gt_image = np.repeat(np.arange(len(images), dtype=np.int64), gt_counts)
    num_ignored = np.bincount(gt_image[gt_ignore], minlength=len(images)).astype(np.int64)
    return Matching(scores=scores, outcome=outcome, iou=matched_iou, image=image, order=order,
                    num_gt=gt_counts - num_ignored, num_ignored=num_ignored,
                    iou_threshold=float(iou_threshold))



# ---------------------------------------------------------------------------------------------
# The precision-recall curve and its summaries


def precision_recall_curve(outcome: np.ndarray, scores: np.ndarray, num_gt: int,
                           order: np.ndarray | None = None,
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(precision, recall, score), each (D,), one point per counted detection in decreasing
    score order (stable: ties keep the order given; ``order`` passes that ranking when it is
    known). ``outcome`` as in `Matching`; ignored detections are dropped. Recall is NaN
    throughout when ``num_gt`` is 0."""
    if order is None:
        order = np.argsort(-np.asarray(scores, np.float64), kind="stable")
    out = np.asarray(outcome)[order]
    keep = out != IGNORED
    tp = np.cumsum(out[keep] == TRUE_POSITIVE, dtype=np.float64)
    n = np.arange(1, len(tp) + 1, dtype=np.float64)
    recall = tp / num_gt if num_gt > 0 else np.full(len(tp), np.nan)
    return tp / n, recall, np.asarray(scores, np.float64)[order][keep]


def interpolated_ap(precision: np.ndarray, recall: np.ndarray,
                    interpolation: str = "all-point") -> float:
    """AP of one curve (arrays (D,) in decreasing score order, recall non-decreasing).

    ``all-point``: the area under the precision envelope (the highest precision at any recall
    >= r), summed over the recall steps (VOC 2010+). ``11-point`` (VOC 2007) and ``101-point``
    (COCO): the mean envelope precision at recall 0, 0.1, ..., 1 or 0, 0.01, ..., 1; 0 at a
    recall the curve never reaches. NaN for a NaN recall (no people), 0 for an empty curve.
    """
    if interpolation not in INTERPOLATIONS:
        raise ValueError(f"interpolation must be one of {INTERPOLATIONS}, got {interpolation!r}")
    precision = np.asarray(precision, np.float64)
    recall = np.asarray(recall, np.float64)
    if recall.size and np.isnan(recall).any():
        return math.nan
    if recall.size == 0:
        return 0.0
    # The envelope: precision made non-increasing from the right.
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    if interpolation == "all-point":
        steps = np.diff(np.concatenate(([0.0], recall)))
        return float(np.sum(steps * envelope))
    points = _RECALL_POINTS[interpolation]
    first = np.searchsorted(recall, points, side="left")  # first point with recall >= r
    reached = first < len(recall)
    at = np.zeros(len(points))
    at[reached] = envelope[first[reached]]
    return float(at.mean())


def equal_error_rate(precision: np.ndarray, recall: np.ndarray) -> float:
    """The value where precision equals recall, walking the curve in decreasing score order
    (the paper's EER).

    The first point where the curve reaches the line precision = recall, or the linear
    interpolation between the two consecutive points where precision - recall changes sign.
    Points with precision = recall = 0 (before the first true positive) do not count as
    reaching it, except that a dead curve (all such points) gives 0. NaN where the curve never
    gets there (precision stays above recall) or starts below the line.

    On a per-detection curve, precision - recall = TP (1/k - 1/num_gt) at the k-th detection,
    so the crossing is exactly the num_gt-th detection (the break-even point, TP there /
    num_gt); interpolation matters for curves sampled at thresholds.
    """
    p = np.asarray(precision, np.float64)
    r = np.asarray(recall, np.float64)
    if p.size == 0 or np.isnan(r).any():
        return math.nan
    trivial = (p == 0) & (r == 0)
    if trivial.all():
        return 0.0
    diff = p - r
    reached = np.flatnonzero((diff < 0) | ((diff == 0) & ~trivial))
    if reached.size == 0:
        return math.nan
    k = int(reached[0])
    if diff[k] == 0:
        return float(p[k])
    if k == 0:
        return math.nan
    if diff[k - 1] == 0:  # from a trivial point straight below the line
        return float(p[k - 1])
    t = diff[k - 1] / (diff[k - 1] - diff[k])
    return float(p[k - 1] + t * (p[k] - p[k - 1]))

