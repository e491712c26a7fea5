"""``check-data``: validate a dataset folder and summarise it.

Kinds of folder (`detect_kind`):

* ``adafuse``: the project's format (annotations.json with ``modalities`` and ``splits``),
  written by ``adafuse synth`` or ``adafuse convert``: what training reads.
* ``inoutdoor``, ``rgbd-people``, ``kaist``, ``llvip``, ``own``: a source folder before
  conversion; checked by
  running the converter's reading and checking without writing anything (with the default
  conversion settings).

Every problem is collected (none stops the check) with the file (and line) it is in. The
summary: frames, people boxes and ignored ones, modalities present, image sizes, splits, depth
statistics, problems.
"""

from __future__ import annotations

import json
import math
import sys
from collections import Counter, defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, TypeVar

import cv2
import numpy as np
from tqdm import tqdm

from adafuse.core.errors import AdafuseError
from adafuse.data.annotations import SIM_GENERATOR, load_annotations
from adafuse.data.encoders import depth_to_jet, thermal_to_8bit
from adafuse.data.real import inoutdoor, kaist, llvip, own_data, rgbd_people
from adafuse.data.real.problems import (
    BadInputError,
    ProblemLog,
    bad,
    read_any,
    read_color,
    read_depth16,
    read_grey,
)
from adafuse.data.real.writer import Frame
from adafuse.data.synth.statistics import format_statistics

__all__ = ["KINDS", "CheckReport", "check_dataset", "detect_kind", "write_preview"]

KINDS = ("auto", "adafuse", "inoutdoor", "rgbd-people", "kaist", "llvip", "own")
REQUIRED_SPLITS = ("train", "val", "test")
T = TypeVar("T")


@dataclass
class _Split:
    frames: int = 0
    people: int = 0
    ignored: int = 0
    sequences: set[str] = field(default_factory=set)


@dataclass
class CheckReport:
    """What `check_dataset` found. ``problems`` are one-line messages naming file and line."""

    path: Path
    kind: str
    description: str = ""
    frames: int = 0
    people: int = 0
    ignored: int = 0
    modalities: Counter = field(default_factory=Counter)  # modality -> frames that have it
    sizes: Counter = field(default_factory=Counter)  # "WxH" -> frames
    splits: dict[str, _Split] = field(default_factory=dict)
    sequences: Counter = field(default_factory=Counter)  # sequence -> frames
    depth_pixels: int = 0
    depth_missing: int = 0
    depth_medians_m: list[float] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    notes: Counter = field(default_factory=Counter)
    remarks: list[str] = field(default_factory=list)  # free-form lines, not problems
    decoded: bool = True

    @property
    def ok(self) -> bool:
        return not self.problems

    def add_frame(self, *, split: str, sequence: str, people: int, ignored: int,
                  modalities: Sequence[str] = (), size: tuple[int, int] | None = None) -> None:
        self.frames += 1
        self.people += people
        self.ignored += ignored
        s = self.splits.setdefault(split, _Split())
        s.frames += 1
        s.people += people
        s.ignored += ignored
        s.sequences.add(sequence)
        self.sequences[sequence] += 1
        for m in modalities:
            self.modalities[m] += 1
        if size is not None:
            self.sizes[f"{size[0]}x{size[1]}"] += 1

    def add_depth(self, depth_mm: np.ndarray) -> None:
        valid = depth_mm[depth_mm > 0]
        self.depth_pixels += depth_mm.size
        self.depth_missing += depth_mm.size - valid.size
        if valid.size:
            self.depth_medians_m.append(float(np.median(valid)) / 1000.0)

    def format(self, max_problems: int = 20) -> str:
        order = {"train": 0, "val": 1, "test": 2}
        lines = [f"{self.path}: {self.kind} dataset" + (f" ({self.description})"
                                                       if self.description else "")]
        lines.append(f"  frames: {self.frames} in {len(self.sequences)} sequence(s)")
        lines.append(f"  people: {self.people} boxes, {self.ignored} ignored")
        mods = ", ".join(f"{m} ({n})" for m, n in self.modalities.items())
        lines.append(f"  modalities: {mods or 'none'}")
        if self.decoded:
            lines.append("  sizes: " + (", ".join(f"{s} ({n})" for s, n in self.sizes.items())
                                        or "none"))
        else:
            lines.append("  sizes: not read (--quick)")
        if self.depth_pixels:
            med = (f", median of the frames' median depth {np.median(self.depth_medians_m):.2f} "
                   "m" if self.depth_medians_m else "")
            lines.append(f"  depth: {100 * self.depth_missing / self.depth_pixels:.1f}% of "
                         f"pixels without a reading{med}")
        lines.append("  splits:")
        for split in sorted(self.splits, key=lambda s: (order.get(s, 3), s)):
            s = self.splits[split]
            seqs = sorted(s.sequences)
            shown = ", ".join(seqs[:6]) + (f", ... ({len(seqs)})" if len(seqs) > 6 else "")
            lines.append(f"    {split:7s} {s.frames} frames, {s.people} people ({s.ignored} "
                         f"ignored); sequences {shown}")
        if not self.splits:
            lines.append("    none")
        for what, n in sorted(self.notes.items()):
            lines.append(f"  {what}: {n}")
        lines.extend(f"  {r}" for r in self.remarks)
        if self.problems:
            lines.append(f"  problems: {len(self.problems)}")
            for p in self.problems[:max_problems]:
                lines.append(f"    {p}")
            if len(self.problems) > max_problems:
                lines.append(f"    ... and {len(self.problems) - max_problems} more "
                             "(--max-problems)")
        else:
            lines.append("  problems: none")
        return "\n".join(lines)


def detect_kind(path: Path) -> str:
    """The kind of dataset folder ``path`` holds; AdafuseError if none is recognised."""
    if not path.is_dir():
        raise AdafuseError(f"{path}: no such folder")
    ann = path / "annotations.json"
    if ann.is_file():
        try:
            head = json.loads(ann.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError, OSError):
            return "adafuse"  # checked (and reported) as the project's format
        if isinstance(head, dict) and ("modalities" in head or "splits" in head):
            return "adafuse"
        return "own"
    if (path / "ImageSets").is_dir() and (path / "Annotations").is_dir():
        return "inoutdoor"
    if (path / "track_annotations").is_dir() and (path / "rgb").is_dir():
        return "rgbd-people"
    if (path / "images").is_dir() and (path / "annotations").is_dir():
        return "kaist"
    if all((path / d).is_dir() for d in ("visible", "infrared", "Annotations")):
        return "llvip"
    raise AdafuseError(
        f"{path}: not a dataset folder: no annotations.json (adafuse or own data), "
        "ImageSets/ and Annotations/ (InOutDoor), rgb/ and track_annotations/ (RGB-D People), "
        "images/ and annotations/ (KAIST) or visible/, infrared/ and Annotations/ (LLVIP)")


def _bar(items: Sequence[T], progress: bool, desc: str) -> Any:
    return tqdm(items, desc=desc, unit="frame", disable=not progress,
                mininterval=0.1 if sys.stderr.isatty() else 5.0)


def check_dataset(path: str | Path, *, kind: str = "auto", decode: bool = True,
                  progress: bool = False) -> CheckReport:
    """Validate the dataset folder ``path`` and summarise it.

    Args:
        kind: one of `KINDS` (``auto``: `detect_kind`).
        decode: read every image (finds truncated files, wrong types and sizes); False only
            checks that files exist and parses the annotations.
        progress: show a tqdm bar.

    Raises AdafuseError only where the folder cannot be checked at all (no such folder, no
    annotations file, unrecognised layout); everything else is in the report's problems.
    """
    path = Path(path)
    if kind not in KINDS:
        raise AdafuseError(f"--kind must be one of {', '.join(KINDS)}, got {kind!r}")
    if kind == "auto":
        kind = detect_kind(path)
    elif not path.is_dir():
        raise AdafuseError(f"{path}: no such folder")
    report = CheckReport(path=path, kind=kind, decoded=decode)
    problems = ProblemLog(skip_bad=True)
    if kind == "adafuse":
        _check_adafuse(path, report, problems, decode, progress)
    elif kind == "inoutdoor":
        _check_inoutdoor(path, report, problems, decode, progress)
    elif kind == "rgbd-people":
        _check_rgbd_people(path, report, problems, decode, progress)
    elif kind == "kaist":
        _check_kaist(path, report, problems, decode, progress)
    elif kind == "llvip":
        _check_llvip(path, report, problems, decode, progress)
    else:
        _check_own(path, report, problems, decode, progress)
    report.problems = problems.messages + report.problems
    report.notes.update(problems.notes)
    return report


def _add_loaded(report: CheckReport, frame: Frame) -> None:
    h, w = next(iter(frame.images.values())).shape[:2]
    report.add_frame(split=frame.split, sequence=frame.sequence, people=len(frame.people),
                     ignored=sum(p.ignore for p in frame.people),
                     modalities=list(frame.images), size=(w, h))
    if "depth" in frame.images:
        report.add_depth(frame.images["depth"])


def _run_loads(items: Sequence[T], load: Callable[[T], Frame], report: CheckReport,
               problems: ProblemLog, progress: bool, desc: str) -> None:
    for item in _bar(items, progress, desc):
        try:
            frame = load(item)
        except BadInputError as exc:
            problems.report(exc)
            continue
        _add_loaded(report, frame)


def _check_inoutdoor(path: Path, report: CheckReport, problems: ProblemLog, decode: bool,
                     progress: bool) -> None:
    opts = inoutdoor.InOutDoorOptions()
    report.description = (f"InOutDoor source; splits as converted with --test-seq "
                          f"{opts.test_seq} --val-seq {opts.val_seq}")
    sequences = list(inoutdoor.list_sequences(path))
    try:
        split_of = inoutdoor.sequence_splits(sequences, test_seq=opts.test_seq,
                                             val_seq=opts.val_seq)
    except AdafuseError as exc:
        report.problems.append(str(exc))
        split_of = {s: "train" for s in sequences}
    frames = inoutdoor.scan_inoutdoor(path, folders=opts.folders, depth_jet=opts.depth_jet,
                                      problems=problems)
    if decode:
        # The images as they are (no resizing): the sizes found are the source's.
        _run_loads(frames, lambda f: inoutdoor.load_inoutdoor_frame(
            f, split=split_of[f.sequence], options=_native_size(f, opts),
            problems=problems), report, problems, progress, "check inoutdoor")
        return
    for f in _bar(frames, progress, "check inoutdoor"):
        try:
            boxes, others = inoutdoor.parse_inoutdoor_annotation(f.annotation)
        except BadInputError as exc:
            problems.report(exc)
            continue
        mods = ["rgb", "depth"] + (["depth_jet"] if f.depth_jet is not None else [])
        report.add_frame(split=split_of[f.sequence], sequence=f.sequence, people=len(boxes),
                         ignored=sum(b.difficult for b in boxes), modalities=mods)


def _native_size(frame: inoutdoor.InOutDoorFrame,
                 opts: inoutdoor.InOutDoorOptions) -> inoutdoor.InOutDoorOptions:
    """Options that keep ``frame``'s own image size (boxes still scaled from the annotation
    size), so the check reports the source's sizes."""
    header = _png_size(frame.image)
    return opts if header is None else replace(opts, size=header)


def _png_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from a PNG header without decoding, None if it is not a PNG."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(24)
    except OSError:
        return None
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n":
        return None
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def _check_rgbd_people(path: Path, report: CheckReport, problems: ProblemLog, decode: bool,
                       progress: bool) -> None:
    opts = rgbd_people.RGBDPeopleOptions()
    report.description = ("RGB-D People source; splits are drawn at conversion "
                          f"(--split-seed); shown unsplit, rotation {opts.rotate}")
    frames, boxes = rgbd_people.scan_rgbd_people(path, problems=problems)
    per_camera = Counter(f.camera for f in frames)
    need = opts.train_per_camera + opts.test_per_camera
    for camera, n in sorted(per_camera.items()):
        if n < need:
            report.remarks.append(
                f"camera {camera} has {n} frames, fewer than the paper's "
                f"{opts.train_per_camera} train + {opts.test_per_camera} test: convert with "
                "smaller --train-per-camera/--test-per-camera")
    if decode:
        _run_loads(frames, lambda f: rgbd_people.load_rgbd_people_frame(
            f, boxes.get(f.name, []), split="unsplit", options=opts, problems=problems),
            report, problems, progress, "check rgbd-people")
        return
    for f in _bar(frames, progress, "check rgbd-people"):
        tbs = boxes.get(f.name, [])
        report.add_frame(split="unsplit", sequence=f.sequence, people=len(tbs),
                         ignored=sum(not b.visible for b in tbs), modalities=["rgb", "depth"])


def _check_kaist(path: Path, report: CheckReport, problems: ProblemLog, decode: bool,
                 progress: bool) -> None:
    opts = kaist.KaistOptions()
    frames = kaist.scan_kaist(path, options=opts, problems=problems)
    val_videos = kaist.default_val_videos(frames)
    report.description = ("KAIST source; sets 00-05 train, 06-11 test (every frame), val "
                          f"videos {', '.join(val_videos) or 'none'}")
    split_of = {f.name: kaist.kaist_split(f, val_videos) for f in frames}
    conditions: Counter = Counter()
    for f in _bar(frames, progress, "check kaist"):
        try:
            if decode:
                loaded = kaist.load_kaist_frame(f, split=split_of[f.name], options=opts,
                                                problems=problems)
                _add_loaded(report, loaded)
            else:
                objects = kaist.parse_bbgt(f.annotation)
                w, h = kaist.IMAGE_SIZE  # not decoded: the release's size
                ignored = sum(not kaist.is_reasonable(o, width=w, height=h,
                                                      min_height=opts.min_height,
                                                      border=opts.border) for o in objects)
                report.add_frame(split=split_of[f.name], sequence=f.sequence,
                                 people=len(objects), ignored=ignored,
                                 modalities=["rgb", "thermal"])
        except BadInputError as exc:
            problems.report(exc)
            continue
        conditions[kaist.kaist_condition(f.set_id)] += 1
    report.remarks.append("conditions: " + (", ".join(f"{c} {n} frames" for c, n in
                                                      sorted(conditions.items())) or "none"))
    _check_required_splits(report, path)


def _check_llvip(path: Path, report: CheckReport, problems: ProblemLog, decode: bool,
                 progress: bool) -> None:
    opts = llvip.LLVIPOptions()
    report.description = (f"LLVIP source; the release's train/test, val {opts.val_fraction:g} "
                          f"of the train blocks of {opts.val_block} (seed {opts.val_seed})")
    frames = llvip.scan_llvip(path, problems=problems)
    placement = llvip.llvip_splits(frames, options=opts)
    for f in _bar(frames, progress, "check llvip"):
        split, sequence, index = placement[f.name]
        try:
            if decode:
                _add_loaded(report, llvip.load_llvip_frame(
                    f, split=split, sequence=sequence, index=index, options=opts,
                    problems=problems))
            else:
                _, objects, _ = llvip.parse_voc_xml(f.annotation)
                report.add_frame(split=split, sequence=sequence, people=len(objects),
                                 ignored=sum(o.difficult for o in objects),
                                 modalities=["rgb", "thermal"])
        except BadInputError as exc:
            problems.report(exc)
    _check_required_splits(report, path)


def _check_own(path: Path, report: CheckReport, problems: ProblemLog, decode: bool,
               progress: bool) -> None:
    opts = own_data.OwnDataOptions()
    report.description = "own data before conversion"
    frames, modalities = own_data.scan_own(path, options=opts, problems=problems)
    if decode:
        _run_loads(frames, lambda f: own_data.load_own_frame(
            f, modalities=modalities, options=opts, problems=problems, root=path),
            report, problems, progress, "check own data")
    else:
        for f in frames:
            report.add_frame(split=f.split, sequence=f.sequence, people=len(f.boxes),
                             ignored=sum(ig for _, ig, _ in f.boxes),
                             modalities=["rgb", *modalities])
    _check_required_splits(report, path / "annotations.json")


def _check_required_splits(report: CheckReport, where: Path) -> None:
    for split in REQUIRED_SPLITS:
        if report.splits.get(split, _Split()).frames == 0:
            report.problems.append(f"{where}: no frames in split {split!r} (train-expert "
                                   "trains on train, validates on val, tests on test)")


def _check_adafuse(path: Path, report: CheckReport, problems: ProblemLog, decode: bool,
                   progress: bool) -> None:
    ann_path = path / "annotations.json"
    data = load_annotations(ann_path)
    info = data.get("info") if isinstance(data.get("info"), dict) else {}
    report.description = str(info.get("description", ""))
    if info.get("generator") == SIM_GENERATOR:
        report.remarks.extend(format_statistics(data).splitlines())
    listed = data.get("modalities")
    if not isinstance(listed, dict) or not listed:
        problems.report(bad(ann_path, "no 'modalities' mapping (modality -> folder and "
                            "encoding)"))
        listed = {}
    splits = data.get("splits")
    if not isinstance(splits, dict):
        problems.report(bad(ann_path, "no 'splits' mapping (split -> sequences)"))
        splits = {}
    categories = {c.get("id") for c in data["categories"] if isinstance(c, dict)}
    images: dict[Any, dict[str, Any]] = {}
    for k, img in enumerate(data["images"]):
        if not isinstance(img, dict) or "id" not in img:
            problems.report(bad(ann_path, f"image {k + 1} has no 'id'"))
            continue
        if img["id"] in images:
            problems.report(bad(ann_path, f"image id {img['id']} is listed twice"))
            continue
        images[img["id"]] = img
    anns: dict[Any, list[dict[str, Any]]] = defaultdict(list)
    for a in data["annotations"]:
        aid = a.get("id", "?") if isinstance(a, dict) else "?"
        if not isinstance(a, dict) or a.get("image_id") not in images:
            problems.report(bad(ann_path, f"annotation {aid}: image_id "
                                f"{a.get('image_id') if isinstance(a, dict) else None!r} is "
                                "not an image"))
            continue
        img = images[a["image_id"]]
        box = a.get("bbox")
        ok = (isinstance(box, list) and len(box) == 4 and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            for v in box))
        if not ok:
            problems.report(bad(ann_path, f"annotation {aid}: bbox must be 4 finite numbers, "
                                f"got {box!r}"))
            continue
        x, y, w, h = box
        if w <= 0 or h <= 0:
            problems.report(bad(ann_path, f"annotation {aid}: box has "
                                f"{'negative' if min(w, h) < 0 else 'zero'} size "
                                f"(w {w:g}, h {h:g})"))
            continue
        width, height = img.get("width"), img.get("height")
        if isinstance(width, (int, float)) and isinstance(height, (int, float)) and (
                x < -0.5 or y < -0.5 or x + w > width + 0.5 or y + h > height + 0.5):
            problems.report(bad(ann_path, f"annotation {aid}: box {box} reaches outside the "
                                f"{width}x{height} image {img['id']}"))
        if categories and a.get("category_id") not in categories:
            problems.report(bad(ann_path, f"annotation {aid}: category_id "
                                f"{a.get('category_id')!r} is not in 'categories'"))
        anns[a["image_id"]].append(a)

    for img in _bar(list(images.values()), progress, "check"):
        _check_image(path, ann_path, img, listed, splits, anns[img["id"]], report, problems,
                     decode)
    for split in splits:
        if split not in report.splits:
            problems.report(bad(ann_path, f"split {split!r} has no images"))
    _check_required_splits(report, ann_path)


def _check_image(root: Path, ann_path: Path, img: dict[str, Any], listed: dict[str, Any],
                 splits: dict[str, Any], anns: list[dict[str, Any]], report: CheckReport,
                 problems: ProblemLog, decode: bool) -> None:
    name = img.get("file_name", img["id"])
    split = img.get("split")
    if not isinstance(split, str):
        problems.report(bad(ann_path, f"image {name}: no 'split'"))
        return
    if split not in splits:
        problems.report(bad(ann_path, f"image {name}: split {split!r} is not in 'splits'"))
    files = img.get("modalities")
    if not isinstance(files, dict) or not files:
        problems.report(bad(ann_path, f"image {name}: no 'modalities' (modality -> file)"))
        return
    present, size = [], None
    expected = (img.get("width"), img.get("height"))
    for modality, rel in files.items():
        if modality not in listed:
            problems.report(bad(ann_path, f"image {name}: modality {modality!r} is not in the "
                                "top-level 'modalities'"))
        file = root / str(rel)
        if not file.is_file():
            problems.report(bad(file, f"missing {modality!r} file of image {name}"))
            continue
        if decode:
            try:
                if modality == "depth":
                    pixels = read_depth16(file)
                    report.add_depth(pixels)
                elif modality == "rgb":
                    pixels = read_color(file)
                else:
                    pixels = read_any(file)
            except BadInputError as exc:
                problems.report(exc)
                continue
            got = (pixels.shape[1], pixels.shape[0])
            if got != expected:
                problems.report(bad(file, f"image is {got[0]}x{got[1]} but annotations.json "
                                    f"says {expected[0]}x{expected[1]}"))
                continue
            size = got
        present.append(modality)
    missing_listed = set(listed) - set(files)
    for modality in sorted(missing_listed):
        problems.report(bad(ann_path, f"image {name}: no {modality!r} file, though the dataset "
                            "lists that modality"))
    report.add_frame(split=split, sequence=str(img.get("sequence", "")), people=len(anns),
                     ignored=sum(bool(a.get("ignore")) for a in anns), modalities=present,
                     size=size)


def write_preview(path: str | Path, out: str | Path, *, frames: int = 6,
                  thumb_width: int = 320) -> Path:
    """A PNG of ``frames`` frames spread over a project-format dataset: RGB beside jet depth
    (where there is depth) and thermal grey (where there is thermal), counted people green,
    ignored orange. For checking rotations and
    box alignment by eye."""
    root = Path(path)
    data = load_annotations(root / "annotations.json")
    if not data["images"]:
        raise AdafuseError(f"{root / 'annotations.json'}: no images to preview")
    by_image: dict[Any, list[dict[str, Any]]] = defaultdict(list)
    for a in data["annotations"]:
        by_image[a.get("image_id")].append(a)
    picks = [data["images"][int(i)] for i in
             np.unique(np.linspace(0, len(data["images"]) - 1, frames).round().astype(int))]
    rows = []
    for img in picks:
        tiles = []
        scale = thumb_width / img["width"]
        size = (thumb_width, max(1, int(round(img["height"] * scale))))
        rgb = cv2.resize(read_color(root / img["modalities"]["rgb"]), size,
                         interpolation=cv2.INTER_AREA)
        tiles.append(rgb)
        if "depth" in img["modalities"]:
            jet = depth_to_jet(read_depth16(root / img["modalities"]["depth"]))[..., ::-1]
            tiles.append(cv2.resize(np.ascontiguousarray(jet), size,
                                    interpolation=cv2.INTER_NEAREST))
        if "thermal" in img["modalities"]:
            # The thermal image as the expert sees it (16-bit raw stretched), beside the RGB.
            grey = thermal_to_8bit(read_grey(root / img["modalities"]["thermal"]))
            tiles.append(cv2.cvtColor(cv2.resize(grey, size, interpolation=cv2.INTER_AREA),
                                      cv2.COLOR_GRAY2BGR))
        for tile in tiles:
            for a in by_image[img["id"]]:
                x, y, w, h = (v * scale for v in a["bbox"])
                color = (0, 150, 255) if a.get("ignore") else (60, 220, 60)  # BGR
                cv2.rectangle(tile, (int(x), int(y)), (int(x + w) - 1, int(y + h) - 1), color, 1)
            label = str(img.get("conditions", {}).get("label", "unknown"))
            caption = f"{img.get('sequence')}#{img.get('frame_index')}" + (
                f" {label}" if label != "unknown" else "")
            cv2.putText(tile, caption, (4, 14),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
        rows.append(np.concatenate(tiles, axis=1))
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 4), (0, width - r.shape[1]), (0, 0)), constant_values=255)
            for r in rows]
    out = Path(out)
    if not cv2.imwrite(str(out), np.concatenate(rows, axis=0)):
        raise AdafuseError(f"{out}: cannot write the preview image")
    return out
