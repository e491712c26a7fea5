"""Real photographs and video frames: the shipped RGB models and OpenCV's HOG people detector
on people they never saw, and on people-free photographs.

A measurement, not a benchmark to tune on: the images are those that packages of the
registry ship under licences that allow copying them here (benchmarks/data/real_images/
README.md lists them, their packages, licences and how each was stored), boxed by hand; no
setting below was chosen by looking at results on them.

    .venv/bin/python benchmarks/real_images.py                      # every shipped model
    .venv/bin/python benchmarks/real_images.py --models cifarnet-rgb --no-hog
    .venv/bin/python benchmarks/real_images.py --hog-python /tmp/hogenv/bin/python \\
        --json runs/real-images.json

What it does:

* Every image is resized to 480 rows (``--height``; area averaging when shrinking, linear
  when enlarging), the height of the InOutDoor-Sim frames the shipped models were trained on
  (they then apply their own scale, 0.5) and of the frames `benchmarks/peer_hog.py`'s
  settings were made for. Boxes are mapped back to the image's own pixels.
* Models: every shipped model (`adafuse.deploy.zoo.zoo_names`) that can run on an RGB frame
  alone, or those named by ``--models`` (a name, a model folder or a run folder). MoDE
  (``mode-rgbd-cifarnet``) runs with its depth sensor missing: it renormalises over the RGB
  expert, its own (not ``cifarnet-rgb``'s weights). Models that need depth
  (``cifarnet-depth``, ``channel-rgbd-cifarnet``) are skipped with a note: a photograph has
  no depth. Detection as ``adafuse detect``: score threshold 0.05, NMS 0.3, at most 100.
* HOG: `benchmarks/peer_hog.py` itself, run by an OpenCV 4 Python (``--hog-python``; see
  that script's docstring for making one; default ``/tmp/hogenv/bin/python`` where it exists)
  on a temporary dataset folder of the resized images, with its default settings. Its scores
  are SVM margins, not probabilities.
* Scoring: the project's matching and metrics (`adafuse.engine.matching.match_detections`,
  `adafuse.engine.metrics.summarize`) at IoU 0.5, all-point AP, over the images with people,
  under two counting rules: ``reasonable`` (the project's: a person counts from 65% visible
  and 10% of the image height, others are ignored: neither a hit nor a miss) and
  ``any-visibility`` (the height condition only, so that close-up portraits and people cut
  by the frame count too). Then the top false positives (``--top``) and, for each
  people-free photograph, its ``--top`` highest detection scores (all are false positives).

Prints a table per rule, the false positives and the people-free scores; ``--json`` writes
them all.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from adafuse.engine.coco_io import load_ground_truth
from adafuse.engine.matching import FALSE_POSITIVE, ImageResult, iou_matrix, match_detections
from adafuse.engine.metrics import json_ready, summarize

HERE = Path(__file__).resolve().parent
DATA = HERE / "data" / "real_images"
PEER_HOG = HERE / "peer_hog.py"
DEFAULT_HOG_PYTHON = Path("/tmp/hogenv/bin/python")
PEOPLE, PEOPLE_FREE = "people", "people_free"
IOU = 0.5
MODEL_HEIGHT = 480  # rows of the frames the shipped models were trained on (before scale)
# The project's "reasonable" rule (docs/dataset.md, GroundTruthPolicy's defaults).
MIN_VISIBLE_FRACTION = 0.65
MIN_HEIGHT_FRACTION = 0.1
RULES = ("reasonable", "any-visibility")

# detect(bgr (H, W, 3) uint8) -> ((K, 4) float x1, y1, x2, y2 in that image's pixels, (K,))
DetectFn = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclass
class RealImage:
    """One image of the check: people as (M, 4) (x1, y1, x2, y2) in its own pixels, each
    one's hand-estimated visible fraction."""

    id: int
    name: str
    path: Path
    width: int
    height: int
    split: str
    boxes: np.ndarray
    visible: np.ndarray


def counts(box_height: float, visible_fraction: float, image_height: int, rule: str) -> bool:
    """Whether a person counts (else ignored) under a rule (module docstring)."""
    if rule not in RULES:
        raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
    tall = box_height >= MIN_HEIGHT_FRACTION * image_height
    return tall and (rule == "any-visibility" or visible_fraction >= MIN_VISIBLE_FRACTION)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def load_images(data: Path = DATA) -> list[RealImage]:
    """The images of ``data``/annotations.json with their people, checked against
    ``data``/sources.json (each file present, its sha256 and size as recorded). Raises
    SystemExit naming the missing or wrong file."""
    ann_path, src_path = data / "annotations.json", data / "sources.json"
    for p in (ann_path, src_path):
        if not p.is_file():
            raise SystemExit(f"{p}: missing (the real-image check reads annotations.json and "
                             f"sources.json of {data})")
    gt = load_ground_truth(ann_path)  # the project's COCO reader: boxes, ids, categories
    raw = json.loads(ann_path.read_text())
    sources = {s["file"]: s for s in json.loads(src_path.read_text())}
    visible: dict[int, list[float]] = {im["id"]: [] for im in raw["images"]}
    for a in raw["annotations"]:
        if a.get("category_id", 1) == gt.category_id:
            visible[a["image_id"]].append(float(a["visible_fraction"]))
    images = []
    for im in raw["images"]:
        path = data / im["file_name"]
        if not path.is_file():
            raise SystemExit(f"{path}: missing (listed in {ann_path})")
        src = sources.get(im["file_name"])
        if src is None:
            raise SystemExit(f"{im['file_name']}: not in {src_path}")
        if _sha256(path) != src["sha256"]:
            raise SystemExit(f"{path}: sha256 differs from the one in {src_path}")
        if im.get("split") not in (PEOPLE, PEOPLE_FREE):
            raise SystemExit(f"{ann_path}: image {im['id']}: split must be {PEOPLE!r} or "
                             f"{PEOPLE_FREE!r}, got {im.get('split')!r}")
        g = gt.images[im["id"]]
        images.append(RealImage(id=im["id"], name=Path(im["file_name"]).stem, path=path,
                                width=int(im["width"]), height=int(im["height"]),
                                split=im["split"], boxes=g.boxes,
                                visible=np.asarray(visible[im["id"]], np.float64)))
    return images


def read_image(image: RealImage) -> np.ndarray:
    """(H, W, 3) uint8 BGR (grey images as three equal channels); checks the size."""
    bgr = cv2.imread(str(image.path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise SystemExit(f"{image.path}: cannot read")
    if bgr.shape[:2] != (image.height, image.width):
        raise SystemExit(f"{image.path}: {bgr.shape[1]}x{bgr.shape[0]}, annotations.json says "
                         f"{image.width}x{image.height}")
    return bgr


def resized(bgr: np.ndarray, height: int) -> tuple[np.ndarray, float, float]:
    """The image at ``height`` rows (aspect kept) and the (x, y) factors applied."""
    h, w = bgr.shape[:2]
    new_w = max(1, round(w * height / h))
    interp = cv2.INTER_AREA if height < h else cv2.INTER_LINEAR
    return cv2.resize(bgr, (new_w, height), interpolation=interp), new_w / w, height / h


def detect_images(detect: DetectFn, images: Sequence[RealImage], height: int = MODEL_HEIGHT,
                  progress: bool = False) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Image id -> (boxes in the image's own pixels, scores): ``detect`` on each image resized
    to ``height`` rows."""
    from tqdm import tqdm

    out = {}
    for im in tqdm(images, disable=not progress, leave=False, unit="image"):
        small, fx, fy = resized(read_image(im), height)
        boxes, scores = detect(small)
        boxes = np.asarray(boxes, np.float64).reshape(-1, 4) / np.array([fx, fy, fx, fy])
        out[im.id] = (boxes, np.asarray(scores, np.float64).reshape(-1))
    return out


@dataclass
class FalsePositive:
    image: str
    bbox: list[float]  # [x, y, w, h] in the image's pixels
    score: float
    iou: float  # with the person it overlaps most (0: none), counted or ignored


@dataclass
class Measurement:
    """One detector under one counting rule over the images with people."""

    rule: str
    images: int
    people: int  # that count
    ignored: int
    ap: float  # AP at IoU 0.5, all-point
    recall: float  # at the lowest score kept
    true_positives: int
    false_positives: int
    top_false_positives: list[FalsePositive] = field(default_factory=list)


def evaluate(images: Sequence[RealImage], detections: dict[int, tuple[np.ndarray, np.ndarray]],
             rule: str, top: int = 10) -> Measurement:
    """AP at IoU 0.5 and the ``top`` highest-scoring false positives over the images with
    people, by the project's matching (`match_detections`) and metrics (`summarize`)."""
    with_people = [im for im in images if im.split == PEOPLE]
    results, boxes = [], []
    for im in with_people:
        b, s = detections.get(im.id, (np.zeros((0, 4)), np.zeros(0)))
        ignore = np.array([not counts(float(y2 - y1), float(v), im.height, rule)
                           for (_, y1, _, y2), v in zip(im.boxes, im.visible, strict=True)],
                          bool)
        results.append(ImageResult(det_boxes=b, det_scores=s, gt_boxes=im.boxes,
                                   gt_ignore=ignore))
        boxes.append(b)
    matching = match_detections(results, IOU)
    r = summarize(matching)
    flat = np.concatenate(boxes) if boxes else np.zeros((0, 4))
    fps = [int(i) for i in matching.order if matching.outcome[i] == FALSE_POSITIVE][:top]

    def nearest(i: int) -> float:
        gt = with_people[int(matching.image[i])].boxes
        return float(iou_matrix(flat[i:i + 1], gt).max()) if len(gt) else 0.0

    return Measurement(
        rule=rule, images=len(with_people), people=r.num_gt, ignored=r.num_ignored, ap=r.ap,
        recall=r.recall, true_positives=r.true_positives, false_positives=r.false_positives,
        top_false_positives=[FalsePositive(
            image=with_people[int(matching.image[i])].name,
            bbox=[round(float(flat[i, 0]), 1), round(float(flat[i, 1]), 1),
                  round(float(flat[i, 2] - flat[i, 0]), 1),
                  round(float(flat[i, 3] - flat[i, 1]), 1)],
            score=float(matching.scores[i]), iou=round(nearest(i), 3)) for i in fps])


def people_free_scores(images: Sequence[RealImage],
                       detections: dict[int, tuple[np.ndarray, np.ndarray]],
                       top: int = 10) -> dict[str, list[float]]:
    """People-free image name -> its ``top`` highest detection scores (all false
    positives), decreasing."""
    return {im.name: sorted((float(s) for s in detections[im.id][1]), reverse=True)[:top]
            for im in images if im.split == PEOPLE_FREE}


# ---------------------------------------------------------------------------------------------
# Detectors


def rgb_models(names: Sequence[str] | None) -> tuple[list[str], list[str]]:
    """The models to run (every shipped one that runs on RGB alone when ``names`` is None)
    and notes on those skipped."""
    from adafuse.deploy.detector import Detector
    from adafuse.deploy.zoo import zoo_names

    chosen, notes, seen = [], [], {}
    for name in names or zoo_names():
        det = Detector.load(name)
        present = [m == "rgb" for m in det.modalities]
        why = det.cannot_run_because(present)
        if why is not None:
            if names:
                raise SystemExit(f"{name}: cannot run on RGB alone: {why}")
            notes.append(f"{name} skipped: needs depth, which a photograph does not have")
            continue
        # On RGB alone a model runs its RGB expert alone (MoDE, switching and average
        # renormalise to it): a second model with the same expert gives the same detections.
        key = _rgb_expert_key(det)
        if key in seen and names is None:
            notes.append(f"{name} skipped: on RGB alone it is its RGB expert, the same weights "
                         f"and windows as {seen[key]}'s (the same detections)")
            continue
        seen.setdefault(key, name)
        chosen.append(name)
    return chosen, notes


def _rgb_expert_key(det) -> tuple:
    """What an RGB-only model's detections depend on: its RGB expert's tensors, architecture,
    scale and windows."""
    model = det.model
    expert = model.experts[list(model.modalities).index("rgb")]
    digest = hashlib.sha256()
    for k, v in sorted(expert.state_dict().items()):
        digest.update(k.encode())
        digest.update(v.detach().cpu().contiguous().numpy().tobytes())
    return (model.arch, model.scale, repr(model.proposals), digest.hexdigest())


def adafuse_detector(name: str) -> DetectFn:
    from adafuse.deploy.detector import Detector

    det = Detector.load(name, color_order="bgr")

    def detect(bgr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = det(rgb=bgr, depth=None)
        return d.boxes, d.scores

    return detect


def hog_detections(images: Sequence[RealImage], python: Path, height: int = MODEL_HEIGHT,
                   threads: int = 1) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """`benchmarks/peer_hog.py`, run by ``python`` (OpenCV 4, ``threads`` threads), on the
    images resized to ``height`` rows; boxes mapped back to the images' own pixels."""
    with tempfile.TemporaryDirectory(prefix="real-images-hog-") as tmp:
        root = Path(tmp)
        (root / "rgb").mkdir()
        entries, factors = [], {}
        for im in images:
            small, fx, fy = resized(read_image(im), height)
            name = f"rgb/{im.name}.png"
            cv2.imwrite(str(root / name), small)
            factors[im.id] = np.array([fx, fy, fx, fy])
            entries.append({"id": im.id, "file_name": name, "width": small.shape[1],
                            "height": small.shape[0], "split": "all",
                            "modalities": {"rgb": name}})
        (root / "annotations.json").write_text(json.dumps(
            {"images": entries, "annotations": [],
             "categories": [{"id": 1, "name": "person"}]}))
        out = root / "hog.json"
        cmd = [str(python), str(PEER_HOG), "--data", str(root), "--out", str(out),
               "--split", "all", "--threads", str(threads)]
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0:
            raise SystemExit(f"{' '.join(cmd)} failed:\n{done.stdout}{done.stderr}")
        results = json.loads(out.read_text())
    boxes: dict[int, list] = {im.id: [] for im in images}
    scores: dict[int, list] = {im.id: [] for im in images}
    for r in results:
        x, y, w, h = r["bbox"]
        boxes[r["image_id"]].append(np.array([x, y, x + w, y + h]) / factors[r["image_id"]])
        scores[r["image_id"]].append(r["score"])
    return {i: (np.asarray(boxes[i], np.float64).reshape(-1, 4),
                np.asarray(scores[i], np.float64)) for i in boxes}


# ---------------------------------------------------------------------------------------------
# Report


def _num(v: float, digits: int = 3) -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def format_report(report: dict) -> str:
    lines = [report["summary"]]
    lines += [f"note: {n}" for n in report["notes"]]
    lines.append("detection time over all images: " + ", ".join(
        f"{name} {v:.1f} s" for name, v in report.get("seconds", {}).items()))
    for rule in RULES:
        lines += ["", f"counting rule: {rule}",
                  f"{'detector':<24} {'images':>6} {'people':>6} {'ignored':>7} {'AP@0.5':>7} "
                  f"{'recall':>7} {'TP':>4} {'FP':>5}"]
        for name, m in report["measurements"].items():
            r = m[rule]
            lines.append(f"{name:<24} {r['images']:>6} {r['people']:>6} {r['ignored']:>7} "
                         f"{_num(r['ap']):>7} {_num(r['recall']):>7} "
                         f"{r['true_positives']:>4} {r['false_positives']:>5}")
    for name, m in report["measurements"].items():
        for rule in RULES:
            fps = m[rule]["top_false_positives"]
            if rule != RULES[0] and fps == m[RULES[0]]["top_false_positives"]:
                lines.append(f"{name}, {rule}: the same top {len(fps)} false positives")
                continue
            lines += ["", f"{name}, {rule}: top {len(fps)} false positives (score, image, "
                      "[x, y, w, h] in its pixels, IoU with the nearest person)"]
            lines += [f"  {f['score']:8.3f}  {f['image']:<26} "
                      f"{'[' + ', '.join(f'{v:.0f}' for v in f['bbox']) + ']':<22} "
                      f"{f['iou']:.2f}" for f in fps]
    lines += ["", f"people-free photographs: top {report['top']} detection scores"]
    for name, per_image in report["people_free"].items():
        lines.append(f"  {name}:")
        for image, scores in per_image.items():
            shown = " ".join(f"{s:.2f}" for s in scores) or "(no detection)"
            lines.append(f"    {image:<26} {shown}")
    for name, per_image in report["people_free"].items():
        if name == "hog":
            continue
        above = [i for i, s in per_image.items() if s and s[0] > 0.9]
        lines.append(f"{name}: people-free photographs with a top-{report['top']} false "
                     f"positive above 0.9: {len(above)} of {len(per_image)}"
                     + (f" ({', '.join(above)})" if above else ""))
    return "\n".join(lines)


def contact_sheet(images: Sequence[RealImage], report: dict, detector: str, path: Path,
                  row_height: int = 240, width: int = 1320) -> None:
    """The images with people in rows of ``row_height`` pixels: people that count by the
    reasonable rule green, ignored ones orange, ``detector``'s top false positives red and
    numbered by rank."""
    fps = report["measurements"][detector]["reasonable"]["top_false_positives"]
    tiles = []
    for im in images:
        if im.split != PEOPLE:
            continue
        bgr = read_image(im)
        k = row_height / im.height
        tile = cv2.resize(bgr, (max(1, round(im.width * k)), row_height),
                          interpolation=cv2.INTER_AREA)
        for (x1, y1, x2, y2), v in zip(im.boxes, im.visible, strict=True):
            ok = counts(float(y2 - y1), float(v), im.height, "reasonable")
            cv2.rectangle(tile, (round(x1 * k), round(y1 * k)), (round(x2 * k) - 1,
                          round(y2 * k) - 1), (0, 200, 0) if ok else (0, 140, 255), 2)
        for rank, f in enumerate(fps, 1):
            if f["image"] == im.name:
                x, y, w, h = (v * k for v in f["bbox"])
                cv2.rectangle(tile, (round(x), round(y)), (round(x + w) - 1, round(y + h) - 1),
                              (0, 0, 255), 1)
                cv2.putText(tile, str(rank), (round(x) + 2, round(y) + 12),
                            cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 255), 1)
        tiles.append(tile)
    rows, row = [], []
    for t in tiles:
        if row and sum(r.shape[1] for r in row) + t.shape[1] > width:
            rows.append(row)
            row = []
        row.append(t)
    rows.append(row)
    full = max(sum(t.shape[1] for t in r) for r in rows)
    sheet = np.vstack([np.pad(np.hstack(r), ((0, 0), (0, full - sum(t.shape[1] for t in r)),
                                             (0, 0))) for r in rows])
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), sheet, [cv2.IMWRITE_JPEG_QUALITY, 85])


def run(images: Sequence[RealImage], detectors: dict[str, DetectFn],
        extra: dict[str, dict[int, tuple[np.ndarray, np.ndarray]]] | None = None,
        top: int = 10, height: int = MODEL_HEIGHT, progress: bool = False,
        notes: Sequence[str] = (), extra_seconds: dict[str, float] | None = None) -> dict:
    """Detect with each of ``detectors`` (and take ``extra``'s ready detections, e.g. HOG's),
    then measure; returns the report `format_report` prints."""
    dets, seconds = {}, dict(extra_seconds or {})
    for name, fn in detectors.items():
        t0 = time.perf_counter()
        dets[name] = detect_images(fn, images, height, progress)
        seconds[name] = time.perf_counter() - t0
    dets.update(extra or {})
    n_people = sum(im.split == PEOPLE for im in images)
    boxed = sum(len(im.boxes) for im in images if im.split == PEOPLE)
    counted = sum(counts(float(b[3] - b[1]), float(v), im.height, "reasonable")
                  for im in images if im.split == PEOPLE
                  for b, v in zip(im.boxes, im.visible, strict=True))
    report = {
        "summary": f"{n_people} images with people ({boxed} people boxed, {counted} count by "
                   f"the reasonable rule), {len(images) - n_people} people-free; every image "
                   f"resized to {height} rows; IoU {IOU}",
        "notes": list(notes), "top": top, "height": height,
        "seconds": {name: round(v, 1) for name, v in seconds.items()},
        "measurements": {name: {rule: asdict(evaluate(images, d, rule, top)) for rule in RULES}
                         for name, d in dets.items()},
        "people_free": {name: people_free_scores(images, d, top) for name, d in dets.items()},
    }
    return report


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=DATA,
                   help="folder with annotations.json, sources.json and the images")
    p.add_argument("--models", default=None,
                   help="comma-separated models (default: every shipped model that runs on RGB "
                   "alone)")
    p.add_argument("--hog-python", type=Path, default=None,
                   help="a Python with OpenCV 4 for benchmarks/peer_hog.py (default: "
                   f"{DEFAULT_HOG_PYTHON} where it exists)")
    p.add_argument("--no-hog", action="store_true", help="leave HOG out")
    p.add_argument("--height", type=int, default=MODEL_HEIGHT,
                   help="rows every image is resized to before detection")
    p.add_argument("--top", type=int, default=10, help="false positives and scores listed")
    p.add_argument("--threads", type=int, default=1,
                   help="torch and OpenCV threads (HOG's too)")
    p.add_argument("--json", type=Path, default=None, help="also write the report here")
    p.add_argument("--sheet", type=Path, default=None,
                   help="also draw the images with people, their people and the first "
                   "model's top false positives (by the reasonable rule) into this JPEG")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    args = p.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    images = load_images(args.data)
    names, notes = rgb_models(args.models.split(",") if args.models else None)
    extra, seconds = {}, {}
    if not args.no_hog:
        python = args.hog_python or (DEFAULT_HOG_PYTHON if DEFAULT_HOG_PYTHON.exists() else None)
        if python is None:
            notes.append("HOG left out: no --hog-python (an OpenCV 4 Python, see "
                         "benchmarks/peer_hog.py)")
        else:
            if not args.quiet:
                print(f"HOG: {python} {PEER_HOG.name} on {len(images)} images ...",
                      file=sys.stderr, flush=True)
            t0 = time.perf_counter()
            extra["hog"] = hog_detections(images, python, args.height, args.threads)
            seconds["hog"] = time.perf_counter() - t0
    report = run(images, {n: adafuse_detector(n) for n in names}, extra, args.top, args.height,
                 progress=not args.quiet, notes=notes, extra_seconds=seconds)
    text = format_report(report)
    print(text)
    if args.sheet and names:
        contact_sheet(images, report, names[0], args.sheet)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(json_ready(report), indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
