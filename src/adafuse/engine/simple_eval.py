"""A simple average precision for person detections (the full protocol is a later issue).

Matching, as in the release's evaluator but with the standard best-IoU rule: detections of all
images are taken in decreasing score order; each is matched to the *unmatched, not ignored*
ground-truth box of its image with the highest IoU, if that IoU is >= the threshold (0.6) -> true
positive. Otherwise, if it overlaps an ignored person (no-reward-no-penalty: partially visible
or too small) at IoU >= the threshold, it counts as neither true nor false positive; otherwise it
is a false positive (this includes a second detection of an already matched person). Ignored
people are not in the number of positives.

AP is the all-point interpolated area under the precision-recall curve (VOC 2010+: precision
made monotonically decreasing, summed over recall steps). Boxes are (x1, y1, x2, y2) pixels, no
"+1" convention. An empty ground truth gives AP = NaN (undefined), recall NaN.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass

import numpy as np

__all__ = [
    "APResult",
    "ImageResult",
    "average_precision",
    "equal_error_rate",
    "evaluate_by_condition",
    "iou_matrix",
]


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
    """AP at one IoU threshold over a set of images."""

    ap: float
    recall: float  # largest recall reached (at the lowest score kept)
    num_gt: int  # people that count (not ignored)
    num_detections: int  # detections that are TP or FP (ignored matches excluded)
    true_positives: int
    false_positives: int
    num_images: int
    # Where precision equals recall along the curve (NaN if they never cross).
    eer: float = math.nan

    def as_dict(self) -> dict[str, float | int]:
        return asdict(self)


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


def average_precision(images: Sequence[ImageResult], iou_threshold: float = 0.6) -> APResult:
    """AP with greedy matching by score across ``images`` (module docstring)."""
    num_gt = int(sum(int((~np.asarray(im.gt_ignore, bool)).sum()) for im in images))
    order_img, order_det, scores = [], [], []
    for i, im in enumerate(images):
        k = len(im.det_scores)
        order_img.extend([i] * k)
        order_det.extend(range(k))
        scores.extend(np.asarray(im.det_scores, np.float64).tolist())
    # Stable sort: equal scores keep image order, so results do not depend on the platform.
    order = np.argsort(-np.asarray(scores, np.float64), kind="stable")
    ious = [iou_matrix(im.det_boxes, im.gt_boxes) for im in images]
    matched = [np.zeros(len(im.gt_ignore), bool) for im in images]
    flags: list[int] = []  # 1 TP, 0 FP
    for o in order:
        i, d = order_img[o], order_det[o]
        iou = ious[i][d] if ious[i].shape[1] else np.zeros(0)
        ignore = np.asarray(images[i].gt_ignore, bool)
        candidates = np.where(~ignore & ~matched[i], iou, -1.0)
        if candidates.size and candidates.max() >= iou_threshold:
            matched[i][int(candidates.argmax())] = True
            flags.append(1)
        elif ignore.any() and (iou[ignore] >= iou_threshold).any():
            continue
        else:
            flags.append(0)
    tp = np.cumsum(np.asarray(flags, np.float64) == 1)
    fp = np.cumsum(np.asarray(flags, np.float64) == 0)
    eer = math.nan
    if num_gt == 0:
        ap = recall = math.nan
    elif not flags:
        ap = recall = 0.0
    else:
        rec = tp / num_gt
        prec = tp / np.maximum(tp + fp, 1e-12)
        mrec = np.concatenate(([0.0], rec, [rec[-1]]))
        mpre = np.concatenate(([1.0], prec, [0.0]))
        mpre = np.maximum.accumulate(mpre[::-1])[::-1]
        steps = np.where(mrec[1:] != mrec[:-1])[0]
        ap = float(np.sum((mrec[steps + 1] - mrec[steps]) * mpre[steps + 1]))
        recall = float(rec[-1])
        eer = equal_error_rate(prec, rec)
    return APResult(
        ap=float(ap),
        recall=float(recall),
        num_gt=num_gt,
        num_detections=len(flags),
        true_positives=int(tp[-1]) if flags else 0,
        false_positives=int(fp[-1]) if flags else 0,
        num_images=len(images),
        eer=eer,
    )


def equal_error_rate(precision: np.ndarray, recall: np.ndarray) -> float:
    """The value where precision equals recall, walking the curve in decreasing score order:
    linear interpolation between the two consecutive points where precision - recall changes
    sign (the paper's EER). NaN if the curve never reaches precision <= recall."""
    diff = np.asarray(precision, np.float64) - np.asarray(recall, np.float64)
    if diff.size == 0:
        return math.nan
    if diff[0] <= 0:
        return float(precision[0] if diff[0] == 0 else math.nan)
    cross = np.where((diff[:-1] > 0) & (diff[1:] <= 0))[0]
    if cross.size == 0:
        return math.nan
    k = int(cross[0])
    t = diff[k] / (diff[k] - diff[k + 1])
    return float(precision[k] + t * (precision[k + 1] - precision[k]))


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
) -> Mapping[str, APResult]:
    """AP overall (key ``all``), per condition label, and for far people in ``far_condition``
    frames (key ``<far_condition>_far``: people nearer than ``far_distance_m`` ignored).

    ``conditions`` fixes the labels reported (default: those present, in order of appearance).
    """
    out: dict[str, APResult] = {"all": average_precision(images, iou_threshold)}
    labels = list(conditions) if conditions is not None else list(
        dict.fromkeys(im.condition for im in images)
    )
    for label in labels:
        subset = [im for im in images if im.condition == label]
        out[label] = average_precision(subset, iou_threshold)
    far = [_far_only(im, far_distance_m) for im in images if im.condition == far_condition]
    out[f"{far_condition}_far"] = average_precision(far, iou_threshold)
    return out
