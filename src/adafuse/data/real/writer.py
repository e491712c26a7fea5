"""Writing a converted real dataset in the project's dataset format (docs/dataset.md, "On disk"),
the format InOutDoor-Sim writes and `adafuse.data.loader.DetectionDataset` reads:

    DST/annotations.json             COCO plus adafuse's fields (modalities, splits, ...)
    DST/rgb/<seq>/<frame>.png        8-bit colour
    DST/depth/<seq>/<frame>.png      16-bit millimetres, 0 = no reading
    DST/<modality>/<seq>/<frame>.png any further modality (e.g. depth_jet), as converted
    DST/convert_config.json          the converter, its source folder and options

``<frame>`` is the frame's index in its sequence, six digits; the source's own name of the frame
is kept as ``source_id`` in its image record. The dataset is written into a hidden sibling
folder and renamed into place at the end, so an interrupted conversion leaves no half dataset;
an existing non-empty DST is replaced only with ``overwrite`` and only if it holds a converted
dataset (its ``convert_config.json``).
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import cv2
import numpy as np
from tqdm import tqdm

from adafuse.core.errors import AdafuseError
from adafuse.data.annotations import FORMAT_VERSION, check_dataset_output
from adafuse.data.real.geometry import Box, xyxy_to_xywh
from adafuse.data.real.problems import BadInputError, ProblemLog

__all__ = [
    "CONFIG_NAME",
    "ConversionSummary",
    "DatasetWriter",
    "Frame",
    "Person",
    "check_output",
    "check_splits",
    "convert_frames",
    "write_frames",
]

CONFIG_NAME = "convert_config.json"
UNKNOWN_CONDITION = "unknown"
_PNG = [cv2.IMWRITE_PNG_COMPRESSION, 3]


@dataclass
class Person:
    """One annotated person of an output frame.

    Attributes:
        box: (x1, y1, x2, y2) pixels of the output image, clipped to it (edges, no "+1").
        ignore: no-reward-no-penalty (neither a positive nor a negative in training and
            evaluation).
        truncated: the source box reached past the image and was clipped.
        distance_m: estimated distance in metres (`geometry.box_distance_m`), 0.0 = unknown.
        track_id: the person's track where the source has tracks.
        extra: further fields copied into the COCO annotation (e.g. ``bbox_depth``).
    """

    box: Box
    ignore: bool = False
    truncated: bool = False
    distance_m: float = 0.0
    track_id: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class Frame:
    """One output frame.

    Attributes:
        source_id: the frame's name in the source dataset (messages, ``source_id``).
        sequence: sequence (recording) name; frames of a sequence are ordered by frame_index.
        frame_index: position in the sequence (flow uses the previous index as previous frame).
        split: ``train``, ``val``, ``test`` (or ``unused``).
        timestamp: seconds, where the source has it.
        images: modality -> image: ``rgb`` (H, W, 3) uint8 BGR (OpenCV order; written as a
            normal colour PNG), ``depth`` (H, W) uint16 millimetres with 0 = no reading, others
            as they are to be stored. All of one frame the same H, W.
        people: the annotated people.
        extra: further fields for the image record (e.g. ``camera``).
        condition: the frame's condition label (``conditions.label``; e.g. KAIST's ``day``
            or ``night``), ``unknown`` where the source has none.
    """

    source_id: str
    sequence: str
    frame_index: int
    split: str
    timestamp: float | None
    images: dict[str, np.ndarray]
    people: list[Person]
    extra: dict[str, Any] = field(default_factory=dict)
    condition: str = UNKNOWN_CONDITION


@dataclass
class ConversionSummary:
    """What a conversion wrote."""

    out: Path
    frames: Counter = field(default_factory=Counter)  # split -> frames
    people: Counter = field(default_factory=Counter)  # split -> people boxes
    ignored: Counter = field(default_factory=Counter)  # split -> ignored boxes
    sizes: Counter = field(default_factory=Counter)  # "WxH" -> frames
    skipped: int = 0  # bad items skipped (--skip-bad)
    notes: Counter = field(default_factory=Counter)

    def format(self) -> str:
        total = sum(self.frames.values())
        lines = [f"wrote {total} frames, {sum(self.people.values())} people boxes "
                 f"({sum(self.ignored.values())} ignored) to {self.out}"]
        for split in sorted(self.frames, key=_split_order):
            lines.append(f"  {split:6s}: {self.frames[split]} frames, {self.people[split]} people"
                         f" ({self.ignored[split]} ignored)")
        lines.append("  sizes: " + ", ".join(f"{s} ({n})" for s, n in self.sizes.items()))
        for what, n in sorted(self.notes.items()):
            lines.append(f"  {what}: {n}")
        if self.skipped:
            lines.append(f"skipped {self.skipped} bad input item(s) (--skip-bad; see the "
                         "warnings above)")
        return "\n".join(lines)


def _split_order(split: str) -> tuple[int, str]:
    order = {"train": 0, "val": 1, "test": 2}
    return (order.get(split, 3), split)


def check_output(out: Path, *, overwrite: bool, sources: tuple[Path, ...] = ()) -> None:
    """Refuse an output folder that must not be written (`check_dataset_output`): a non-empty
    one without ``overwrite``, one that does not hold a converted dataset even with it, one
    that contains a source folder, one whose parent cannot be written."""
    check_dataset_output(out, overwrite=overwrite, marker=CONFIG_NAME,
                         kind="a converted dataset", sources=sources)


def _round(v: float) -> float:
    return round(float(v), 3)


class DatasetWriter:
    """Streams frames into a staging folder and moves the finished dataset to ``out``.

    Use as a context manager; `finish` writes annotations.json and renames the staging folder;
    leaving the block without `finish` (an error, Ctrl-C) removes the staging folder.

    Args:
        out: the dataset folder to create.
        overwrite: replace an existing converted dataset in ``out``.
        modalities: name -> encoding description for every modality each frame carries
            (``rgb`` and ``depth`` at least for the standard encoders).
        config: what to record in convert_config.json (converter name, source, options).
        sources: folders the output must not contain (the inputs).
    """

    def __init__(self, *, out: str | Path, overwrite: bool, modalities: dict[str, str],
                 config: dict[str, Any], sources: tuple[Path, ...] = ()) -> None:
        self.out = Path(out)
        self.overwrite = overwrite
        self.modalities = dict(modalities)
        self.config = dict(config)
        self.sources = tuple(Path(s) for s in sources)
        check_output(self.out, overwrite=overwrite, sources=self.sources)
        self.staging: Path | None = None
        self.images: list[dict[str, Any]] = []
        self.annotations: list[dict[str, Any]] = []
        self.summary = ConversionSummary(out=self.out)
        self._seen: set[tuple[str, int]] = set()

    def __enter__(self) -> DatasetWriter:
        parent = self.out.resolve().parent
        self.staging = Path(tempfile.mkdtemp(prefix=f".{self.out.name}.partial-", dir=parent))
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self.staging is not None and self.staging.exists():
            shutil.rmtree(self.staging, ignore_errors=True)

    def add(self, frame: Frame) -> int:
        """Write ``frame``'s images and record it; returns its image id (1, 2, ...)."""
        if self.staging is None:
            raise RuntimeError("DatasetWriter.add outside its with-block")
        missing = set(self.modalities) - set(frame.images)
        if missing:
            raise ValueError(f"frame {frame.source_id} lacks modalities {sorted(missing)}")
        key = (frame.sequence, frame.frame_index)
        if key in self._seen:
            raise ValueError(f"frame {frame.source_id}: {key} written twice")
        self._seen.add(key)
        shapes = {name: img.shape[:2] for name, img in frame.images.items()}
        if len(set(shapes.values())) != 1:
            raise ValueError(f"frame {frame.source_id}: modalities differ in size {shapes}")
        height, width = next(iter(shapes.values()))
        rel_paths = {}
        for name in self.modalities:
            rel = f"{name}/{frame.sequence}/{frame.frame_index:06d}.png"
            path = self.staging / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            if not cv2.imwrite(str(path), frame.images[name], _PNG):
                raise AdafuseError(f"{path}: cannot write the image")
            rel_paths[name] = rel
        image_id = len(self.images) + 1
        record: dict[str, Any] = {
            "id": image_id, "file_name": rel_paths.get("rgb", next(iter(rel_paths.values()))),
            "width": int(width), "height": int(height), "sequence": frame.sequence,
            "frame_index": int(frame.frame_index), "timestamp": frame.timestamp,
            "split": frame.split, "modalities": rel_paths,
            "conditions": {"label": frame.condition}, "source_id": frame.source_id,
            **frame.extra,
        }
        self.images.append(record)
        for person in frame.people:
            x, y, w, h = (_round(v) for v in xyxy_to_xywh(person.box))
            ann: dict[str, Any] = {
                "id": len(self.annotations) + 1, "image_id": image_id, "category_id": 1,
                "bbox": [x, y, w, h], "area": _round(w * h), "iscrowd": 0,
                "ignore": bool(person.ignore), "truncated": bool(person.truncated),
                "distance_m": _round(person.distance_m),
            }
            if person.track_id is not None:
                ann["track_id"] = int(person.track_id)
            ann.update(person.extra)
            self.annotations.append(ann)
            self.summary.people[frame.split] += 1
            self.summary.ignored[frame.split] += int(person.ignore)
        self.summary.frames[frame.split] += 1
        self.summary.sizes[f"{width}x{height}"] += 1
        return image_id

    def finish(self, *, description: str, info: dict[str, Any] | None = None,
               intrinsics: dict[str, float] | None = None, ignore_policy: str = "",
               split_protocol: str = "") -> ConversionSummary:
        """Write annotations.json and convert_config.json and move the dataset to ``out``."""
        if self.staging is None:
            raise RuntimeError("DatasetWriter.finish outside its with-block")
        if not self.images:
            raise AdafuseError(f"{self.out}: no frames to write (every frame was bad or none "
                               "was found)")
        # The previous frame of the same sequence, whatever its split (for optical flow where a
        # sequence's frames are spread over splits, as in RGB-D People's random splits).
        by_seq: dict[str, list[dict[str, Any]]] = {}
        for img in self.images:
            by_seq.setdefault(img["sequence"], []).append(img)
        for frames in by_seq.values():
            frames.sort(key=lambda im: im["frame_index"])
            for prev, img in zip([None, *frames[:-1]], frames, strict=True):
                img["previous_image_id"] = None if prev is None else prev["id"]
        splits: dict[str, list[str]] = {}
        for img in self.images:
            seqs = splits.setdefault(img["split"], [])
            if img["sequence"] not in seqs:
                seqs.append(img["sequence"])
        splits = {k: sorted(splits[k]) for k in sorted(splits, key=_split_order)}
        data = {
            "info": {"description": description, "version": FORMAT_VERSION,
                     "converter": self.config.get("converter"), **(info or {})},
            "licenses": [],
            "categories": [{"id": 1, "name": "person", "supercategory": "person"}],
            "modalities": {name: {"folder": name, "encoding": enc}
                           for name, enc in self.modalities.items()},
            "intrinsics": intrinsics,
            "splits": splits,
            "split_protocol": split_protocol,
            # The labels in order of first appearance (["unknown"] where the source has none).
            "condition_labels": list(dict.fromkeys(
                img["conditions"]["label"] for img in self.images)),
            "ignore_policy": ignore_policy,
            "images": self.images,
            "annotations": self.annotations,
        }
        (self.staging / "annotations.json").write_text(json.dumps(data) + "\n")
        (self.staging / CONFIG_NAME).write_text(
            json.dumps({**self.config, "format_version": FORMAT_VERSION}, indent=2) + "\n")
        # Swap in: the old dataset (if any) is moved aside first and deleted last, so there is
        # always either the old or the new complete dataset under ``out``.
        check_output(self.out, overwrite=self.overwrite, sources=self.sources)
        old = None
        if self.out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{self.out.name}.old-",
                                        dir=self.out.resolve().parent))
            old.rmdir()
            self.out.rename(old)
        self.staging.rename(self.out)
        self.staging = None
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        return self.summary


def check_splits(split_of: Mapping[str, int], where: Path) -> None:
    """AdafuseError naming the first of train, val, test without frames (``split_of``:
    split -> frames)."""
    for split in ("train", "val", "test"):
        if not split_of.get(split):
            raise AdafuseError(f"{where}: no frames in split {split!r} (train-expert trains on "
                               "train, validates on val, tests on test); check the sets found "
                               "and the split options")


T = TypeVar("T")


def write_frames(*, items: Sequence[T], load: Callable[[T], Frame], writer: DatasetWriter,
                 problems: ProblemLog, progress: bool, desc: str) -> None:
    """Load each of ``items`` with ``load(item) -> Frame`` and write it; a `BadInputError`
    from ``load`` goes to ``problems`` (raised, or with --skip-bad recorded and the frame
    skipped). Shows a tqdm bar unless ``progress`` is False."""
    bar = tqdm(items, desc=desc, unit="frame", disable=not progress,
               mininterval=0.1 if sys.stderr.isatty() else 5.0)
    for item in bar:
        try:
            frame = load(item)
        except BadInputError as exc:
            problems.report(exc)
            continue
        writer.add(frame)
    bar.close()


def convert_frames(*, items: Sequence[T], load: Callable[[T], Frame], writer: DatasetWriter,
                   problems: ProblemLog, progress: bool, desc: str, where: Path,
                   finish: dict[str, Any]) -> ConversionSummary:
    """`write_frames`, then `check_splits` on what was written (``--skip-bad`` may have
    emptied a split; the error names ``where``), then ``writer.finish(**finish)``; the summary
    carries the skipped count and the problems' notes. Call inside ``writer``'s with-block."""
    write_frames(items=items, load=load, writer=writer, problems=problems, progress=progress,
                 desc=desc)
    check_splits(writer.summary.frames, where)
    summary = writer.finish(**finish)
    summary.skipped = problems.count
    summary.notes.update(problems.notes)
    return summary
