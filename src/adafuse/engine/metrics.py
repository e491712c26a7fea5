"""Detection metrics for people: the one implementation every command uses.

Boxes are (x1, y1, x2, y2) pixels, no "+1" convention (a box from x1 to x2 is x2 - x1 wide);
COCO [x, y, w, h] boxes exist only on disk (`adafuse.engine.coco_io`) and inside
`coco_average_precision`.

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
global decreasing score order (ties: image order, then input order, as pycocotools does). From
it (docs/evaluation.md has the formulas and a worked example):

- ``ap``: the AP under the interpolation asked for; ``ap_all_point`` (area under the precision
  envelope, VOC 2010+), ``ap_voc07`` (mean envelope precision at recall 0, 0.1, ..., 1) and
  ``ap_101`` (at COCO's 101 recall thresholds) are always reported.
- ``recall``: the recall at the lowest score (every detection kept).
- ``eer``: where precision equals recall along the curve (`equal_error_rate`).
- ``precision_at``, ``recall_at``, ``f1_at``: keeping detections scoring >= ``score_threshold``.
- ``coco_ap`` (AP at IoU 0.50:0.95) and ``coco_ap50`` by pycocotools on the same data, ignored
  people as ``iscrowd`` regions (`coco_average_precision`; only when asked for: it is slow).
- ``lamr``: the log-average miss rate of pedestrian benchmarks (Caltech, KAIST, LLVIP): the
  miss rate at 9 false-positives-per-image values evenly spaced in log space from 1e-2 to 1e0,
  averaged in log space (`log_average_miss_rate`); lower is better.

With no people that count, AP and recall are NaN (undefined, written as null in JSON).
"""

from __future__ import annotations

import contextlib
import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
from numba import njit

__all__ = [
    "INTERPOLATIONS",
    "LAMR_FPPI",
    "APResult",
    "ImageResult",
    "Matching",
    "average_precision",
    "COCO_IOU_THRESHOLDS",
    "coco_ap_per_threshold",
    "coco_average_precision",
    "coco_objects",
    "equal_error_rate",
    "DISTANCE_BINS",
    "HEIGHT_BINS",
    "evaluate_by_condition",
    "evaluate_by_size",
    "interpolated_ap",
    "iou_matrix",
    "json_ready",
    "log_average_miss_rate",
    "match_detections",
    "miss_rate_at_fppi",
    "precision_recall_curve",
    "summarize",
]

TRUE_POSITIVE, FALSE_POSITIVE, IGNORED = 1, 0, -1

# Recall thresholds of each fixed-point interpolation. 11-point: exactly k / 10 (np.arange's
# and np.linspace's 0.30000000000000004 would drop a recall of exactly 0.3). 101-point: the
# very values of pycocotools' Params.recThrs, so that the two agree to the last bit.
_RECALL_POINTS = {
    "11-point": np.arange(11) / 10.0,
    "101-point": np.linspace(0.0, 1.00, int(np.round((1.00 - 0.0) / 0.01)) + 1, endpoint=True),
}
INTERPOLATIONS = ("all-point", "11-point", "101-point")
# The Caltech toolbox's reference FPPI points of the log-average miss rate: 10^(-2:0.25:0),
# nine values; computed as 10^(k/4) so that the ends are exactly 0.01 and 1.
LAMR_FPPI = tuple(10.0 ** (k / 4.0) for k in range(-8, 1))
# Miss rates are floored here before the logarithm (the toolbox's), so a perfect point does
# not make the average log -inf.
_LAMR_FLOOR = 1e-10
# pycocotools' Params.iouThrs: 0.50, 0.55, ..., 0.95.
COCO_IOU_THRESHOLDS = tuple(np.linspace(0.5, 0.95, int(np.round((0.95 - 0.5) / 0.05)) + 1))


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


@dataclass
class APResult:
    """The metrics of one set of images at one IoU threshold (module docstring).

    Counts: ``num_gt`` people that count, ``num_ignored`` ignored people, ``num_detections``
    detections on the curve (TP + FP), ``num_ignored_detections`` detections matched to an
    ignored person (the file's detection count is the sum of the two). Fields added after the
    first release have defaults so that older ``test_eval.json`` tables still load.
    """

    ap: float
    recall: float  # largest recall reached (at the lowest score kept)
    num_gt: int  # people that count (not ignored)
    num_detections: int  # detections that are TP or FP (ignored matches excluded)
    true_positives: int
    false_positives: int
    num_images: int
    # Where precision equals recall along the curve (NaN if they never cross).
    eer: float = math.nan
    iou_threshold: float = math.nan
    interpolation: str = "all-point"  # the one ``ap`` uses
    ap_all_point: float = math.nan
    ap_voc07: float = math.nan
    ap_101: float = math.nan
    score_threshold: float = math.nan
    precision_at: float = math.nan
    recall_at: float = math.nan
    f1_at: float = math.nan
    num_ignored: int = 0
    num_ignored_detections: int = 0
    mean_iou_tp: float = math.nan  # mean IoU of the true positives with their person
    coco_ap: float = math.nan
    coco_ap50: float = math.nan
    lamr: float = math.nan  # log-average miss rate over FPPI 1e-2..1e0 (lower is better)

    def __post_init__(self) -> None:
        # One NaN object everywhere: dicts of results then compare equal when their numbers
        # do (``{"a": nan1} == {"a": nan2}`` is False for two different NaN objects).
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float) and math.isnan(v):
                setattr(self, f.name, math.nan)

    def as_dict(self) -> dict[str, float | int | str]:
        return asdict(self)

    def as_json(self) -> dict[str, float | int | str | None]:
        """`as_dict` with NaN as None (JSON null): undefined, not a number."""
        return json_ready(self.as_dict())


def json_ready(obj: Any) -> Any:
    """``obj`` (nested dicts, lists, numbers) with NaN and infinities replaced by None, so that
    ``json.dumps(..., allow_nan=False)`` writes standard JSON."""
    if isinstance(obj, Mapping):
        return {k: json_ready(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_ready(v) for v in obj]
    if isinstance(obj, float | np.floating):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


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
# Curves and their summaries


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


def miss_rate_at_fppi(outcome: np.ndarray, num_gt: int, num_images: int,
                      fppi: Sequence[float] = LAMR_FPPI) -> np.ndarray:
    """(F,) miss rate at each false-positives-per-image value of ``fppi``.

    ``outcome``: (D,) the detections' outcomes (`Matching`: 1 TP, 0 FP, -1 ignored, which are
    dropped) in decreasing score order. After the k-th counted detection, FPPI(k) = FP(k) /
    ``num_images`` and recall R(k) = TP(k) / ``num_gt``; the miss rate at a reference f is
    1 - R at the last point with FPPI(k) <= f, and 1 where even the first false positive is
    beyond f before any true positive (the curve starts at recall 0, FPPI -inf: the Caltech
    toolbox's ``bbGt('compRoc')``). NaN throughout without people or images.
    """
    f = np.asarray(fppi, np.float64)
    if num_gt <= 0 or num_images <= 0:
        return np.full(f.shape, math.nan)
    out = np.asarray(outcome)
    out = out[out != IGNORED]
    tp = np.concatenate(([0.0], np.cumsum(out == TRUE_POSITIVE, dtype=np.float64)))
    fp = np.concatenate(([-np.inf], np.cumsum(out == FALSE_POSITIVE, dtype=np.float64)))
    # fp is non-decreasing, so the last point at or below f is found by bisection.
    last = np.searchsorted(fp / num_images, f, side="right") - 1
    return 1.0 - tp[last] / num_gt


def log_average_miss_rate(outcome: np.ndarray, num_gt: int, num_images: int,
                          fppi: Sequence[float] = LAMR_FPPI) -> float:
    """The log-average miss rate: exp(mean(log(max(1e-10, m_i)))) over the miss rates m_i of
    `miss_rate_at_fppi` at ``fppi`` (by default `LAMR_FPPI`, 1e-2 .. 1e0), the Caltech
    toolbox's definition that KAIST and LLVIP results report (docs/evaluation.md has a worked
    example). 1.0 without any detection; NaN without people or images."""
    miss = miss_rate_at_fppi(outcome, num_gt, num_images, fppi)
    if np.isnan(miss).any():
        return math.nan
    return float(np.exp(np.mean(np.log(np.maximum(_LAMR_FLOOR, miss)))))


def _ratio(num: float, den: float) -> float:
    return num / den if den > 0 else math.nan


def summarize(
    matching: Matching,
    image_mask: np.ndarray | None = None,
    *,
    interpolation: str = "all-point",
    score_threshold: float = 0.5,
) -> APResult:
    """The metrics of a matching, over all its images or the images where ``image_mask``
    ((I,) bool) is True (matching is per image, so a subset's matching is the same)."""
    if interpolation not in INTERPOLATIONS:
        raise ValueError(f"interpolation must be one of {INTERPOLATIONS}, got {interpolation!r}")
    n_img = len(matching.num_gt)
    mask = np.ones(n_img, bool) if image_mask is None else np.asarray(image_mask, bool)
    # The subset's detections, already ranked.
    ranked = matching.order if image_mask is None else matching.order[
        mask[matching.image[matching.order]]]
    outcome, scores, iou = (matching.outcome[ranked], matching.scores[ranked],
                            matching.iou[ranked])
    num_gt = int(matching.num_gt[mask].sum())
    precision, recall, curve_scores = precision_recall_curve(
        outcome, scores, num_gt, order=np.arange(len(ranked)))
    aps = {name: (interpolated_ap(precision, recall, name) if num_gt else math.nan)
           for name in INTERPOLATIONS}
    is_tp = outcome == TRUE_POSITIVE
    tp, fp = int(is_tp.sum()), int((outcome == FALSE_POSITIVE).sum())
    above = curve_scores >= score_threshold
    tp_at = int(is_tp[scores >= score_threshold].sum())
    counted_at = int(above.sum())
    fn_at = num_gt - tp_at
    return APResult(
        ap=aps[interpolation],
        recall=float(recall[-1]) if len(recall) else (0.0 if num_gt else math.nan),
        num_gt=num_gt,
        num_detections=tp + fp,
        true_positives=tp,
        false_positives=fp,
        num_images=int(mask.sum()),
        eer=equal_error_rate(precision, recall),
        iou_threshold=matching.iou_threshold,
        interpolation=interpolation,
        ap_all_point=aps["all-point"],
        ap_voc07=aps["11-point"],
        ap_101=aps["101-point"],
        score_threshold=float(score_threshold),
        precision_at=_ratio(tp_at, counted_at),
        recall_at=_ratio(tp_at, num_gt),
        # 2PR / (P + R) written with counts: defined (0) also when nothing scores above.
        f1_at=_ratio(2 * tp_at, 2 * tp_at + (counted_at - tp_at) + fn_at),
        num_ignored=int(matching.num_ignored[mask].sum()),
        num_ignored_detections=int((outcome == IGNORED).sum()),
        mean_iou_tp=float(iou[is_tp].mean()) if tp else math.nan,
        lamr=log_average_miss_rate(outcome, num_gt, int(mask.sum())),
    )


def average_precision(
    images: Sequence[ImageResult],
    iou_threshold: float = 0.6,
    *,
    interpolation: str = "all-point",
    score_threshold: float = 0.5,
    coco: bool = False,
) -> APResult:
    """All metrics of ``images`` at ``iou_threshold`` (module docstring); with ``coco`` also
    pycocotools' ``coco_ap`` and ``coco_ap50`` (seconds per 100k detections)."""
    result = summarize(match_detections(images, iou_threshold), interpolation=interpolation,
                       score_threshold=score_threshold)
    if coco:
        result.coco_ap, result.coco_ap50 = coco_average_precision(images)
    return result


# ---------------------------------------------------------------------------------------------
# pycocotools on the same data


def coco_objects(images: Sequence[ImageResult]):
    """A pycocotools (ground truth COCO, results COCO or None without detections) pair for
    ``images``: image ids 0..I-1, category 1, boxes as [x, y, w, h]. Ignored people become
    ``iscrowd`` regions: the only way pycocotools has to not count a box (for boxes it
    overwrites an ``ignore`` field with ``iscrowd``)."""
    from pycocotools.coco import COCO

    gt_anns, dets = [], []
    for i, im in enumerate(images):
        for box, ign in zip(np.asarray(im.gt_boxes, np.float64).reshape(-1, 4),
                            np.asarray(im.gt_ignore, bool), strict=True):
            w, h = box[2] - box[0], box[3] - box[1]
            gt_anns.append({"id": len(gt_anns) + 1, "image_id": i, "category_id": 1,
                            "bbox": [box[0], box[1], w, h], "area": w * h,
                            "iscrowd": int(ign)})
        boxes = np.asarray(im.det_boxes, np.float64).reshape(-1, 4)
        xywh = np.concatenate([boxes[:, :2], boxes[:, 2:] - boxes[:, :2]], axis=1)
        dets.extend({"image_id": i, "category_id": 1, "bbox": b, "score": float(s)}
                    for b, s in zip(xywh.tolist(), np.asarray(im.det_scores), strict=True))
    gt = COCO()
    gt.dataset = {"images": [{"id": i} for i in range(len(images))], "annotations": gt_anns,
                  "categories": [{"id": 1, "name": "person"}]}
    with contextlib.redirect_stdout(io.StringIO()):  # pycocotools prints its progress
        gt.createIndex()
        res = gt.loadRes(dets) if dets else None
    return gt, res


def coco_ap_per_threshold(images: Sequence[ImageResult],
                          iou_thresholds: Sequence[float] = COCO_IOU_THRESHOLDS,
                          max_dets: int = 100) -> np.ndarray:
    """(T,) AP at each IoU threshold by pycocotools' COCOeval (evaluate + accumulate).

    COCO's rules, not ours: ignored people are crowd regions, which a detection overlaps by
    the intersection over the *detection's* area (IoA) and which absorb any number of
    detections; at most ``max_dets`` detections per image (the highest-scoring); 101-point
    interpolation; area range "all". NaN without people; 0 without detections.
    """
    from pycocotools.cocoeval import COCOeval

    thresholds = np.asarray(iou_thresholds, np.float64)
    num_gt = sum(int((~np.asarray(im.gt_ignore, bool)).sum()) for im in images)
    if num_gt == 0:
        return np.full(len(thresholds), math.nan)
    gt, res = coco_objects(images)
    if res is None:  # pycocotools' loadRes cannot take an empty list
        return np.zeros(len(thresholds))
    ev = COCOeval(gt, res, "bbox")
    ev.params.iouThrs = thresholds
    ev.params.maxDets = [max_dets]
    ev.params.areaRng = [[0.0, 1e5**2]]
    ev.params.areaRngLbl = ["all"]
    with contextlib.redirect_stdout(io.StringIO()):
        ev.evaluate()
        ev.accumulate()
    precision = ev.eval["precision"][:, :, 0, 0, 0]  # (T, R): IoU thresholds x recall points
    return np.array([row.mean() if (row > -1).all() else math.nan for row in precision])


def coco_average_precision(images: Sequence[ImageResult]) -> tuple[float, float]:
    """(COCO AP: the mean AP at IoU 0.50, 0.55, ..., 0.95; AP at IoU 0.5), by pycocotools on
    ``images`` (`coco_ap_per_threshold` has the rules)."""
    aps = coco_ap_per_threshold(images)
    return float(np.mean(aps)), float(aps[0])


# ---------------------------------------------------------------------------------------------
# Per condition


def _far_only(im: ImageResult, min_distance_m: float) -> ImageResult:
    """The same image with people nearer than ``min_distance_m`` turned into ignored ones (so
    detecting them is neither rewarded nor penalised)."""
    dist = im.gt_distances if im.gt_distances is not None else np.zeros(len(im.gt_ignore))
    ignore = np.asarray(im.gt_ignore, bool) | (np.asarray(dist) < min_distance_m)
    return ImageResult(im.det_boxes, im.det_scores, im.gt_boxes, ignore, im.condition,
                       im.gt_distances)


def evaluate_by_condition(
    images: Sequence[ImageResult],
    iou_threshold: float = 0.6,
    conditions: Sequence[str] | None = None,
    far_condition: str = "outdoor",
    far_distance_m: float = 5.0,
    *,
    interpolation: str = "all-point",
    score_threshold: float = 0.5,
    coco: bool = False,
) -> Mapping[str, APResult]:
    """The metrics overall (key ``all``), per condition label, and for far people in
    ``far_condition`` frames (key ``<far_condition>_far``: people nearer than
    ``far_distance_m`` ignored).

    ``conditions`` fixes the labels reported (default: those present, in order of appearance).
    One matching serves the overall figure and every condition.
    """
    matching = match_detections(images, iou_threshold)
    labels = list(conditions) if conditions is not None else list(
        dict.fromkeys(im.condition for im in images)
    )
    image_conditions = np.array([im.condition for im in images], dtype=object)

    def subset(mask: np.ndarray | None, members: Sequence[ImageResult]) -> APResult:
        r = summarize(matching, mask, interpolation=interpolation,
                      score_threshold=score_threshold)
        if coco:
            r.coco_ap, r.coco_ap50 = coco_average_precision(members)
        return r

    out: dict[str, APResult] = {"all": subset(None, images)}
    for label in labels:
        mask = image_conditions == label
        out[label] = subset(mask, [im for im, m in zip(images, mask, strict=True) if m])
    far = [_far_only(im, far_distance_m) for im in images if im.condition == far_condition]
    out[f"{far_condition}_far"] = average_precision(
        far, iou_threshold, interpolation=interpolation, score_threshold=score_threshold,
        coco=coco)
    return out


# ---------------------------------------------------------------------------------------------
# By person size and distance

# Box-height bins as fractions of the image height: 48-96, 96-192 and >= 192 px at 480 rows.
HEIGHT_BINS: dict[str, tuple[float, float]] = {
    "height_48-96": (0.1, 0.2), "height_96-192": (0.2, 0.4), "height_192+": (0.4, math.inf)}
# Distance bins in metres: near, the rest of the depth sensor's range, beyond it.
DISTANCE_BINS: dict[str, tuple[float, float]] = {
    "distance_0-4m": (0.0, 4.0), "distance_4-8m": (4.0, 8.0), "distance_8m+": (8.0, math.inf)}
# Caltech's evaluation keeps detections within a range expanded by this factor around a height
# bin, so that a detection slightly outside the bin can still match a person inside it.
HEIGHT_BIN_DETECTION_MARGIN = 1.25


def _in_height_bin(im: ImageResult, lo: float, hi: float) -> ImageResult:
    """People outside [lo, hi) px tall become ignored; detections outside
    [lo / 1.25, hi * 1.25) are dropped (Caltech's rule)."""
    gt = np.asarray(im.gt_boxes, np.float64).reshape(-1, 4)
    h = gt[:, 3] - gt[:, 1]
    ignore = np.asarray(im.gt_ignore, bool) | (h < lo) | (h >= hi)
    det = np.asarray(im.det_boxes, np.float64).reshape(-1, 4)
    dh = det[:, 3] - det[:, 1]
    keep = (dh >= lo / HEIGHT_BIN_DETECTION_MARGIN) & (dh < hi * HEIGHT_BIN_DETECTION_MARGIN)
    return ImageResult(det[keep], np.asarray(im.det_scores)[keep], im.gt_boxes, ignore,
                       im.condition, im.gt_distances)


def _in_distance_bin(im: ImageResult, lo: float, hi: float) -> ImageResult:
    """People outside [lo, hi) metres become ignored; every detection stays (a false positive
    has no distance), so each bin's AP carries all of the frames' false positives."""
    dist = np.asarray(im.gt_distances if im.gt_distances is not None
                      else np.full(len(im.gt_ignore), np.nan), np.float64)
    ignore = np.asarray(im.gt_ignore, bool) | ~((dist >= lo) & (dist < hi))
    return ImageResult(im.det_boxes, im.det_scores, im.gt_boxes, ignore, im.condition,
                       im.gt_distances)


def evaluate_by_size(
    images: Sequence[ImageResult],
    image_height: int,
    iou_threshold: float = 0.6,
    *,
    interpolation: str = "all-point",
    score_threshold: float = 0.5,
) -> dict[str, APResult]:
    """The metrics per person box height (`HEIGHT_BINS`, fractions of ``image_height``) and
    per distance (`DISTANCE_BINS`, metres; needs ``gt_distances``). In each bin, people outside
    it are ignored (neither rewarded nor penalised)."""
    out: dict[str, APResult] = {}
    for key, (lo, hi) in HEIGHT_BINS.items():
        binned = [_in_height_bin(im, lo * image_height, hi * image_height) for im in images]
        out[key] = average_precision(binned, iou_threshold, interpolation=interpolation,
                                     score_threshold=score_threshold)
    for key, (lo, hi) in DISTANCE_BINS.items():
        binned = [_in_distance_bin(im, lo, hi) for im in images]
        out[key] = average_precision(binned, iou_threshold, interpolation=interpolation,
                                     score_threshold=score_threshold)
    return out
