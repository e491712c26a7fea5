"""Ground truth and detections as files: the project's ``annotations.json`` and the COCO
results format, read with validation and written by `write_coco_results`.

COCO results format: a JSON list with one object per detection::

    {"image_id": 12, "category_id": 1, "bbox": [x, y, w, h], "score": 0.93,
     "gate_weights": {"rgb": 0.8, "depth": 0.2}}      # gate_weights: optional, adafuse's

``bbox`` is [x, y, w, h] pixels, (x, y) the top-left corner, as in the ground truth; in memory
boxes are (x1, y1, x2, y2) = (x, y, x + w, y + h). Every problem is an `AdafuseError` naming the
file and, for one detection or annotation, its index in the file's list.
"""

from __future__ import annotations

import glob
import json
import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from adafuse.core.errors import AdafuseError
from adafuse.core.files import atomic_write_text, read_json
from adafuse.engine.caltech import CaltechProtocol, describe_protocol, protocol_record
from adafuse.engine.matching import ImageResult
from adafuse.engine.metrics import average_precision, evaluate_by_condition

__all__ = [
    "Detections",
    "ResultsFrame",
    "GroundTruth",
    "GroundTruthImage",
    "evaluate_results_file",
    "format_results_report",
    "frames_from_records",
    "image_results",
    "image_scales",
    "load_detections",
    "load_ground_truth",
    "mean_gate_weights",
    "results_file_glob",
    "results_file_name",
    "write_coco_results",
]

_NUMBER = (int, float)


def _is_number(v: Any) -> bool:
    return isinstance(v, _NUMBER) and not isinstance(v, bool)


def _is_id(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _check_bbox(bbox: Any, where: str) -> None:
    """A COCO [x, y, w, h] box of finite numbers with w, h >= 0."""
    if not (isinstance(bbox, list) and len(bbox) == 4 and all(_is_number(v) for v in bbox)):
        raise AdafuseError(f"{where}: bbox must be a list [x, y, w, h] of 4 numbers, got "
                           f"{bbox!r}")
    x, y, w, h = bbox
    for name, v in (("width", w), ("height", h)):
        if math.isnan(v) or v < 0:
            raise AdafuseError(f"{where}: bbox {name} {v} is negative or NaN")
    if not all(math.isfinite(v) for v in bbox):
        raise AdafuseError(f"{where}: bbox {bbox} has a non-finite value")


def _xyxy(boxes: Sequence[Sequence[float]]) -> np.ndarray:
    """(K, 4) COCO [x, y, w, h] -> (K, 4) float64 (x1, y1, x2, y2)."""
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    return np.concatenate([b[:, :2], b[:, :2] + b[:, 2:]], axis=1)


# ---------------------------------------------------------------------------------------------
# Ground truth


@dataclass
class GroundTruthImage:
    """One evaluated image: people as (M, 4) (x1, y1, x2, y2), (M,) ignore flags (COCO
    ``iscrowd`` counts as ignored), (M,) distances in metres (0 where unknown)."""

    image_id: int
    condition: str
    boxes: np.ndarray
    ignore: np.ndarray
    distances: np.ndarray


@dataclass
class GroundTruth:
    """The people of the evaluated images of an annotations file.

    Attributes:
        path: the file.
        images: image id -> image, in file order; only the images of ``split`` if one is set.
        all_image_ids: every image id of the file (a detection naming another is an error).
        condition_labels: the file's ``condition_labels`` (else those of ``images``, in order).
        category_id: the person category detections must name.
        split: the split evaluated (None: every image).
    """

    path: Path
    images: dict[int, GroundTruthImage]
    all_image_ids: frozenset[int]
    condition_labels: list[str]
    category_id: int
    split: str | None = None


def _person_category(data: dict, path: Path) -> int:
    """The id of the category named ``person``; the only category if it is named otherwise;
    1 (the project's) if the file lists none."""
    cats = data.get("categories") or []
    if not isinstance(cats, list) or not all(isinstance(c, dict) and "id" in c for c in cats):
        raise AdafuseError(f"{path}: 'categories' must be a list of objects with an 'id'")
    named = [c["id"] for c in cats if c.get("name") == "person"]
    if named:
        return int(named[0])
    if len(cats) == 1:
        return int(cats[0]["id"])
    if not cats:
        return 1
    raise AdafuseError(f"{path}: no category named 'person' among {len(cats)} categories")


def load_ground_truth(path: str | Path, split: str | None = None) -> GroundTruth:
    """Read an ``annotations.json`` (docs/dataset.md) and keep the images of ``split`` (all if
    None): their person boxes, ignore flags, distances and condition labels. Annotations of
    other categories are left out."""
    path = Path(path)
    data = read_json(path, "annotations")
    if not isinstance(data, dict):
        raise AdafuseError(f"{path}: expected a COCO annotations object, got "
                           f"{type(data).__name__}")
    for key in ("images", "annotations"):
        if not isinstance(data.get(key), list):
            raise AdafuseError(f"{path}: missing the COCO list {key!r}")
    category = _person_category(data, path)
    all_ids: set[int] = set()
    kept: dict[int, dict] = {}
    for i, img in enumerate(data["images"]):
        if not (isinstance(img, dict) and _is_id(img.get("id"))):
            raise AdafuseError(f"{path}: images[{i}]: needs an integer 'id'")
        if img["id"] in all_ids:
            raise AdafuseError(f"{path}: images[{i}]: image id {img['id']} appears twice")
        all_ids.add(img["id"])
        if split is None or img.get("split") == split:
            kept[img["id"]] = img
    if split is not None and not kept:
        splits = sorted({str(img.get("split")) for img in data["images"]})
        raise AdafuseError(f"{path}: no image of split {split!r} (splits: {', '.join(splits)})")
    people: dict[int, list[dict]] = {i: [] for i in kept}
    for i, ann in enumerate(data["annotations"]):
        where = f"{path}: annotations[{i}]"
        if not isinstance(ann, dict):
            raise AdafuseError(f"{where}: not an object")
        for key in ("image_id", "bbox"):
            if key not in ann:
                raise AdafuseError(f"{where}: missing key {key!r}")
        if not _is_id(ann["image_id"]) or ann["image_id"] not in all_ids:
            raise AdafuseError(f"{where}: unknown image_id {ann['image_id']!r}")
        if ann.get("category_id", category) != category or ann["image_id"] not in people:
            continue
        _check_bbox(ann["bbox"], where)
        people[ann["image_id"]].append(ann)
    images = {}
    for image_id, img in kept.items():
        anns = people[image_id]
        conditions = img.get("conditions")
        # "unknown" where unlabelled, as adafuse.data.loader reads it.
        label = conditions.get("label", "unknown") if isinstance(conditions, dict) else "unknown"
        images[image_id] = GroundTruthImage(
            image_id=image_id, condition=str(label),
            boxes=_xyxy([a["bbox"] for a in anns]),
            ignore=np.array([bool(a.get("ignore", False)) or bool(a.get("iscrowd", 0))
                             for a in anns], bool),
            distances=np.array([float(a.get("distance_m") or 0.0) for a in anns], np.float64))
    labels = data.get("condition_labels")
    if not (isinstance(labels, list) and all(isinstance(c, str) for c in labels)):
        labels = list(dict.fromkeys(im.condition for im in images.values()))
    return GroundTruth(path=path, images=images, all_image_ids=frozenset(all_ids),
                       condition_labels=list(labels), category_id=category, split=split)


# ---------------------------------------------------------------------------------------------
# Detections


@dataclass
class Detections:
    """Detections per image id of the evaluated images.

    Attributes:
        path: the results file.
        boxes: image id -> (K, 4) float64 (x1, y1, x2, y2).
        scores: image id -> (K,) float64.
        gate_weights: image id -> per detection {modality: weight} or None.
        outside_split: detections of images of the file but not of the evaluated split (left
            out).
    """

    path: Path
    boxes: dict[int, np.ndarray] = field(default_factory=dict)
    scores: dict[int, np.ndarray] = field(default_factory=dict)
    gate_weights: dict[int, list[dict[str, float] | None]] = field(default_factory=dict)
    outside_split: int = 0


_REQUIRED = ("image_id", "category_id", "bbox", "score")


def _check_detection(entry: Any, where: str, gt: GroundTruth) -> None:
    if not isinstance(entry, dict):
        raise AdafuseError(f"{where}: not an object but {type(entry).__name__}")
    for key in _REQUIRED:
        if key not in entry:
            raise AdafuseError(f"{where}: missing key {key!r}")
    if not _is_id(entry["image_id"]) or entry["image_id"] not in gt.all_image_ids:
        raise AdafuseError(f"{where}: unknown image_id {entry['image_id']!r} (not in "
                           f"{gt.path})")
    if entry["category_id"] != gt.category_id:
        raise AdafuseError(f"{where}: category_id {entry['category_id']!r} is not the person "
                           f"category {gt.category_id}")
    _check_bbox(entry["bbox"], where)
    score = entry["score"]
    if not _is_number(score) or not math.isfinite(score):
        raise AdafuseError(f"{where}: score must be a finite number, got {score!r}")
    weights = entry.get("gate_weights")
    if weights is not None and not (
            isinstance(weights, dict)
            and all(isinstance(k, str) and _is_number(v) and math.isfinite(v)
                    for k, v in weights.items())):
        raise AdafuseError(f"{where}: gate_weights must map modality names to finite numbers, "
                           f"got {weights!r}")


@dataclass
class _Columns:
    """A results file's entries as columns (N,): ids, categories, (N, 4) COCO boxes, scores,
    gate weights (None where absent)."""

    image_ids: list
    categories: list
    boxes: np.ndarray
    scores: np.ndarray
    weights: list


def _columns(entries: list) -> _Columns | None:
    """The entries as columns if every entry is an object with the four keys, every box four
    numbers and every score a number (JSON's int or float, not bool or string); else None."""
    try:
        ids = [e["image_id"] for e in entries]
        cats = [e["category_id"] for e in entries]
        bbs = [e["bbox"] for e in entries]
        scores = [e["score"] for e in entries]
        weights = [e.get("gate_weights") for e in entries]
        if not {type(v) for b in bbs for v in b} | {type(v) for v in scores} <= {int, float}:
            return None
        boxes = np.array(bbs, np.float64).reshape(len(entries), 4)
    except (KeyError, TypeError, AttributeError, ValueError):
        return None
    if any(len(b) != 4 for b in bbs):  # (2, 6) boxes reshape to (3, 4) too
        return None
    return _Columns(ids, cats, boxes, np.array(scores, np.float64), weights)


def _all_valid(cols: _Columns, gt: GroundTruth) -> bool:
    """Whether no entry breaks `_check_detection`'s rules, checked column by column (an order
    of magnitude faster than entry by entry)."""
    return (
        {type(i) for i in cols.image_ids} <= {int}
        and set(cols.image_ids) <= gt.all_image_ids
        and all(c == gt.category_id for c in cols.categories)
        and bool(np.isfinite(cols.boxes).all()) and bool((cols.boxes[:, 2:] >= 0).all())
        and bool(np.isfinite(cols.scores).all())
        and all(w is None or (isinstance(w, dict) and all(
            isinstance(k, str) and _is_number(v) and math.isfinite(v) for k, v in w.items()))
            for w in cols.weights))


def load_detections(path: str | Path, gt: GroundTruth) -> Detections:
    """Read a COCO results file scored against ``gt``; every entry is validated (module
    docstring). Detections of images outside ``gt``'s split are counted and left out."""
    path = Path(path)
    entries = read_json(path, "detections")
    if not isinstance(entries, list):
        raise AdafuseError(f"{path}: expected a JSON list of detections (the COCO results "
                           f"format), got {type(entries).__name__}")
    cols = _columns(entries)
    if cols is None or not _all_valid(cols, gt):
        # Entry by entry, to name the first bad one.
        for i, entry in enumerate(entries):
            _check_detection(entry, f"{path}: entry {i}", gt)
        cols = _columns(entries)
        assert cols is not None, "entries that pass _check_detection always form columns"
    ids = np.array(cols.image_ids, np.int64)
    inside = np.isin(ids, np.fromiter(gt.images, np.int64, len(gt.images)))
    dets = Detections(path=path, outside_split=int((~inside).sum()))
    keep = np.flatnonzero(inside)
    keep = keep[np.argsort(ids[keep], kind="stable")]  # grouped by image, file order within
    xyxy = np.concatenate([cols.boxes[:, :2], cols.boxes[:, :2] + cols.boxes[:, 2:]], axis=1)
    groups, starts = np.unique(ids[keep], return_index=True)
    for image_id, idx in zip(groups.tolist(), np.split(keep, starts[1:]), strict=True):
        dets.boxes[image_id] = xyxy[idx]
        dets.scores[image_id] = cols.scores[idx]
        dets.gate_weights[image_id] = [cols.weights[i] for i in idx.tolist()]
    return dets


def image_results(gt: GroundTruth, dets: Detections | None = None) -> list[ImageResult]:
    """One `ImageResult` per evaluated image (file order); images without detections have
    none."""
    out = []
    for image_id, im in gt.images.items():
        boxes = dets.boxes.get(image_id) if dets is not None else None
        out.append(ImageResult(
            det_boxes=boxes if boxes is not None else np.zeros((0, 4)),
            det_scores=dets.scores[image_id] if boxes is not None else np.zeros(0),
            gt_boxes=im.boxes, gt_ignore=im.ignore, condition=im.condition,
            gt_distances=im.distances))
    return out


# ---------------------------------------------------------------------------------------------
# Writing


@dataclass
class ResultsFrame:
    """One frame's detections to write.

    Attributes:
        image_id: the frame's id in the annotations file.
        boxes: (K, 4) (x1, y1, x2, y2) in the annotations' pixels.
        scores: (K,).
        gate_weights: per detection {modality: weight}, or None (no weights).
    """

    image_id: int
    boxes: np.ndarray
    scores: np.ndarray
    gate_weights: Sequence[Mapping[str, float]] | None = None


def _lines(frames: Iterable[ResultsFrame], category_id: int) -> Iterable[str]:
    """One JSON object per detection, formatted directly (5x faster than json.dumps per
    entry): ``repr`` of a finite float is valid JSON and round-trips exactly."""
    names: dict[str, str] = {}  # modality -> its JSON string
    for f in frames:
        boxes = np.asarray(f.boxes, np.float64).reshape(-1, 4)
        scores = np.asarray(f.scores, np.float64).reshape(-1)
        if len(boxes) != len(scores) or (f.gate_weights is not None
                                         and len(f.gate_weights) != len(scores)):
            raise ValueError(f"image {f.image_id}: boxes, scores and gate_weights differ in "
                             "length")
        if not (np.isfinite(boxes).all() and np.isfinite(scores).all()):
            raise ValueError(f"image {f.image_id}: non-finite box or score")
        xywh = np.concatenate([boxes[:, :2], boxes[:, 2:] - boxes[:, :2]], axis=1)
        head = f'{{"image_id": {int(f.image_id)}, "category_id": {int(category_id)}, "bbox": ['
        for k, ((x, y, w, h), s) in enumerate(zip(xywh.tolist(), scores.tolist(), strict=True)):
            line = f'{head}{x!r}, {y!r}, {w!r}, {h!r}], "score": {s!r}'
            if f.gate_weights is not None:
                weights = ", ".join(
                    f"{names.setdefault(m, json.dumps(m))}: {float(v)!r}"
                    for m, v in f.gate_weights[k].items())
                line += f', "gate_weights": {{{weights}}}'
            yield line + "}"


def write_coco_results(path: str | Path, frames: Iterable[ResultsFrame], *,
                       category_id: int = 1) -> int:
    """Write ``frames``' detections in the COCO results format (module docstring), one
    detection per line, atomically (a temporary file renamed); returns the detection count.
    Values are written unrounded so that reading the file back gives the same ranking.
    Raises ValueError for mismatched lengths or a non-finite value."""
    path = Path(path)
    lines = list(_lines(frames, category_id))
    atomic_write_text(path, "[\n" + ",\n".join(lines) + ("\n" if lines else "") + "]\n")
    return len(lines)


def image_scales(annotations: Mapping[str, Any], scale: float) -> dict[int, tuple[float, float]]:
    """Image id -> (sx, sy): how `adafuse.data.loader.DetectionDataset` resizes each image at
    ``scale`` (its rounding), to bring detections back to the annotations' pixels."""
    out = {}
    for img in annotations["images"]:
        w0, h0 = int(img["width"]), int(img["height"])
        w1, h1 = (max(1, round(w0 * scale)), max(1, round(h0 * scale))) if scale != 1 else (
            w0, h0)
        out[int(img["id"])] = (w1 / w0, h1 / h0)
    return out


def frames_from_records(records: Iterable[Mapping[str, Any]], modalities: Sequence[str] = (),
                        scales: Mapping[int, tuple[float, float]] | None = None,
                        ) -> list[ResultsFrame]:
    """`ResultsFrame` from ``evaluate``'s per-frame records (``FILE.frames.json``:
    ``detections`` [[x1, y1, x2, y2, score], ...] and ``detection_weights`` (D, M) over
    ``modalities``), with boxes divided by the image's ``scales`` (sx, sy) if given. A method
    with fewer than two modalities has no gate weights."""
    out = []
    for rec in records:
        det = np.asarray(rec["detections"], np.float64).reshape(-1, 5)
        boxes = det[:, :4]
        if scales is not None:
            sx, sy = scales[int(rec["image_id"])]
            boxes = boxes / np.array([sx, sy, sx, sy])
        weights = None
        rows = rec.get("detection_weights") or []
        if len(modalities) > 1 and len(rows) == len(det):
            weights = [dict(zip(modalities, row, strict=True)) for row in rows]
        out.append(ResultsFrame(image_id=int(rec["image_id"]), boxes=boxes,
                                   scores=det[:, 4], gate_weights=weights))
    return out


def results_file_name(report: Path, method: str, taken: set[str] | None = None) -> Path:
    """``FILE.json`` and a method name -> ``FILE.<method>.results.json``, the method's
    characters other than letters, digits and ``._=+-`` replaced by ``-`` (``expert:rgb`` ->
    ``expert-rgb``, ``mode/switching`` -> ``mode-switching``); a name already in ``taken`` gets
    ``-2``, ``-3``, ... (``taken`` is updated)."""
    safe = re.sub(r"[^A-Za-z0-9._=+-]+", "-", method).strip("-.") or "method"
    name, n = safe, 2
    while taken is not None and name in taken:
        name, n = f"{safe}-{n}", n + 1
    if taken is not None:
        taken.add(name)
    return report.with_name(f"{_stem(report)}.{name}.results.json")


def results_file_glob(report: Path) -> str:
    """The glob pattern of `results_file_name`'s files next to ``report``."""
    return f"{glob.escape(_stem(report))}.*.results.json"


def _stem(report: Path) -> str:
    return report.name[: -len(report.suffix)] if report.suffix else report.name


# ---------------------------------------------------------------------------------------------
# Evaluating a results file (``adafuse evaluate --gt FILE --detections FILE``)


def mean_gate_weights(dets: Detections, image_ids: Iterable[int],
                      score_threshold: float) -> dict[str, float]:
    """Mean gate weight per modality over the detections of ``image_ids`` that score >=
    ``score_threshold`` and carry weights (the gate on what the detector keeps); {} if none."""
    sums: dict[str, float] = {}
    counts: dict[str, int] = {}
    for image_id in image_ids:
        for s, w in zip(dets.scores.get(image_id, ()), dets.gate_weights.get(image_id, ()),
                        strict=True):
            if w is None or s < score_threshold:
                continue
            for m, v in w.items():
                sums[m] = sums.get(m, 0.0) + float(v)
                counts[m] = counts.get(m, 0) + 1
    return {m: sums[m] / counts[m] for m in sums}


def _conditions_present(gt: GroundTruth) -> list[str]:
    """The file's condition labels present in the evaluated images, in the file's order, then
    any others in order of appearance."""
    present = list(dict.fromkeys(im.condition for im in gt.images.values()))
    return [c for c in gt.condition_labels if c in present] + [
        c for c in present if c not in gt.condition_labels]


def evaluate_results_file(
    gt_path: str | Path,
    detections_path: str | Path,
    *,
    split: str | None = None,
    iou_threshold: float = 0.6,
    score_threshold: float = 0.5,
    interpolation: str = "all-point",
    by_condition: bool = False,
    coco: bool = True,
    far_condition: str = "outdoor",
    protocol: CaltechProtocol | None = None,
) -> dict[str, Any]:
    """Score a COCO results file against an annotations file (matched by adafuse's rules, or
    with ``protocol`` the Caltech toolbox's, `adafuse.engine.caltech`).

    Returns one JSON-ready dict (NaN as None): the inputs, every `APResult` field of all
    images, ``mean_gate_weights`` when detections carry them, and with ``by_condition`` a
    nested ``by_condition`` object: condition label (and ``<far_condition>_far``, far people
    outdoors) -> the same fields.
    """
    gt = load_ground_truth(gt_path, split)
    dets = load_detections(detections_path, gt)
    images = image_results(gt, dets)
    options = dict(interpolation=interpolation, score_threshold=score_threshold, coco=coco,
                   protocol=protocol)
    if by_condition:
        table = dict(evaluate_by_condition(images, iou_threshold,
                                           conditions=_conditions_present(gt),
                                           far_condition=far_condition, **options))
    else:
        table = {"all": average_precision(images, iou_threshold, **options)}

    def members(key: str) -> list[int]:
        label = far_condition if key == f"{far_condition}_far" else key
        return [i for i, im in gt.images.items() if key == "all" or im.condition == label]

    def entry(key: str) -> dict[str, Any]:
        out = table[key].as_json()
        weights = mean_gate_weights(dets, members(key), score_threshold)
        if weights:
            out["mean_gate_weights"] = weights
        return out

    report: dict[str, Any] = {
        "gt": str(gt.path), "detections": str(dets.path), "split": split,
        "detections_outside_split": dets.outside_split, "protocol": protocol_record(protocol),
        **entry("all")}
    if by_condition:
        report["by_condition"] = {k: entry(k) for k in table if k != "all"}
    return report


def format_results_report(report: Mapping[str, Any]) -> str:
    """A readable table of `evaluate_results_file`'s report: one row for all images and one
    per condition; AP, recall, EER, P/R/F1 at the score threshold in percent."""
    def pct(x: float | None) -> str:
        return "n/a" if x is None else f"{100 * x:.1f}"

    t = report["score_threshold"]
    head = (f"{'subset':16s}{'frames':>7s}{'people':>7s}{'ignored':>8s}{'AP':>7s}{'AP07':>7s}"
            f"{'AP101':>7s}{'recall':>7s}{'EER':>7s}{f'P@{t:g}':>7s}{f'R@{t:g}':>7s}"
            f"{f'F1@{t:g}':>7s}{'COCO':>7s}{'AP50':>7s}{'LAMR':>7s}")

    def row(name: str, r: Mapping[str, Any]) -> str:
        return (f"{name[:15]:16s}{r['num_images']:7d}{r['num_gt']:7d}{r['num_ignored']:8d}"
                + "".join(f"{pct(r[k]):>7s}" for k in (
                    "ap", "ap_voc07", "ap_101", "recall", "eer", "precision_at", "recall_at",
                    "f1_at", "coco_ap", "coco_ap50", "lamr")))

    split = f"{report['split']} split" if report["split"] else "all images"
    lines = [f"{report['detections']} against {report['gt']} ({split})",
             f"IoU {report['iou_threshold']:g}, AP = {report['interpolation']}, "
             f"{report['num_detections']} detections counted, "
             f"{report['num_ignored_detections']} on ignored people"
             + ("" if report.get("protocol", {}).get("protocol", "adafuse") == "adafuse"
                else " or dropped by height")
             + (f", {report['detections_outside_split']} outside the split left out"
                if report["detections_outside_split"] else ""),
             "percent; COCO = AP at IoU 0.50:0.95 by pycocotools, AP50 at 0.5; LAMR = "
             "log-average miss rate over FPPI 1e-2..1e0 at this IoU (lower is better); "
             + describe_protocol(report.get("protocol")), head,
             row("all", report)]
    for name, r in report.get("by_condition", {}).items():
        lines.append(row(name, r))
    weights = [(n, r["mean_gate_weights"]) for n, r in
               [("all", report), *report.get("by_condition", {}).items()]
               if r.get("mean_gate_weights")]
    for name, w in weights:
        lines.append(f"mean gate weight (score >= {t:g}) {name:15s} "
                     + "  ".join(f"{m} {v:.2f}" for m, v in w.items()))
    return "\n".join(lines)
