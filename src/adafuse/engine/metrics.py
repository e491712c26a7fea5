"""Detection metrics for people: the one implementation every command uses.

Detections are matched to people and ranked into one precision-recall curve by
`adafuse.engine.matching` (the box convention and the matching rule are there), the miss rate
is `adafuse.engine.miss_rate`'s; here every metric of a set of images (`summarize`,
`average_precision`: an `APResult`), overall, per condition label (`evaluate_by_condition`) and
per person size and distance (`evaluate_by_size`). From the curve (docs/evaluation.md has the
formulas and a worked example):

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

from adafuse.engine.caltech import HEIGHT_MARGIN, CaltechProtocol, caltech_matching
from adafuse.engine.matching import (
    FALSE_POSITIVE,
    IGNORED,
    INTERPOLATIONS,
    TRUE_POSITIVE,
    ImageResult,
    Matching,
    equal_error_rate,
    interpolated_ap,
    match_detections,
    precision_recall_curve,
)
from adafuse.engine.miss_rate import log_average_miss_rate

# ImageResult lives in adafuse.engine.matching; it is named here too because docs/evaluation.md
# documents importing it from this module.
__all__ = ["COCO_IOU_THRESHOLDS", "DISTANCE_BINS", "HEIGHT_BINS", "APResult", "ImageResult",
           "average_precision", "coco_ap_per_threshold", "coco_average_precision",
           "coco_objects", "evaluate_by_condition", "evaluate_by_size", "json_ready",
           "match_images", "summarize"]

# pycocotools' Params.iouThrs: 0.50, 0.55, ..., 0.95.
COCO_IOU_THRESHOLDS = tuple(np.linspace(0.5, 0.95, int(np.round((0.95 - 0.5) / 0.05)) + 1))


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


# ---------------------------------------------------------------------------------------------
# Every metric of a matching


def match_images(images: Sequence[ImageResult], iou_threshold: float,
                 protocol: CaltechProtocol | None = None) -> Matching:
    """adafuse's matching (`adafuse.engine.matching`, the paper's protocol), or with a
    ``protocol`` the Caltech toolbox's (`adafuse.engine.caltech`)."""
    if protocol is None:
        return match_detections(images, iou_threshold)
    return caltech_matching(images, iou_threshold, protocol)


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
    protocol: CaltechProtocol | None = None,
) -> APResult:
    """All metrics of ``images`` at ``iou_threshold`` (module docstring); with ``coco`` also
    pycocotools' ``coco_ap`` and ``coco_ap50`` (seconds per 100k detections); matched by the
    Caltech toolbox's rules with a ``protocol`` (`adafuse.engine.caltech`)."""
    result = summarize(match_images(images, iou_threshold, protocol),
                       interpolation=interpolation, score_threshold=score_threshold)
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
    # Here, not at the top: only the COCO figures need pycocotools, and they are asked for.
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
    # Here, not at the top: only the COCO figures need pycocotools, and they are asked for.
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
    protocol: CaltechProtocol | None = None,
) -> Mapping[str, APResult]:
    """The metrics overall (key ``all``), per condition label, and for far people in
    ``far_condition`` frames (key ``<far_condition>_far``: people nearer than
    ``far_distance_m`` ignored).

    ``conditions`` fixes the labels reported (default: those present, in order of appearance).
    One matching serves the overall figure and every condition (``protocol``: as in
    `average_precision`).
    """
    matching = match_images(images, iou_threshold, protocol)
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
        coco=coco, protocol=protocol)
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
HEIGHT_BIN_DETECTION_MARGIN = HEIGHT_MARGIN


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
    protocol: CaltechProtocol | None = None,
) -> dict[str, APResult]:
    """The metrics per person box height (`HEIGHT_BINS`, fractions of ``image_height``) and
    per distance (`DISTANCE_BINS`, metres; needs ``gt_distances``). In each bin, people outside
    it are ignored (neither rewarded nor penalised); ``protocol`` as in `average_precision`."""
    out: dict[str, APResult] = {}
    for key, (lo, hi) in HEIGHT_BINS.items():
        binned = [_in_height_bin(im, lo * image_height, hi * image_height) for im in images]
        out[key] = average_precision(binned, iou_threshold, interpolation=interpolation,
                                     score_threshold=score_threshold, protocol=protocol)
    for key, (lo, hi) in DISTANCE_BINS.items():
        binned = [_in_distance_bin(im, lo, hi) for im in images]
        out[key] = average_precision(binned, iou_threshold, interpolation=interpolation,
                                     score_threshold=score_threshold, protocol=protocol)
    return out
