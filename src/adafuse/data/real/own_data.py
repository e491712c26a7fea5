"""Your own recordings -> the project's dataset format (docs/datasets.md, "Your own data").

Source layout:

    SRC/annotations.json           COCO: ``images`` (``id``, ``file_name`` relative to SRC/rgb/,
                                   optional ``width``, ``height``, ``split``, ``frame_index``,
                                   ``timestamp``), ``annotations`` (``image_id``,
                                   ``category_id``, ``bbox`` [x, y, w, h] pixels, optional
                                   ``iscrowd`` 1 or ``ignore`` true: no-reward-no-penalty),
                                   ``categories`` (one named ``person``)
    SRC/rgb/<seq>/<frame>.<ext>    8-bit colour (PNG, JPEG, anything OpenCV reads)
    SRC/depth/<seq>/<frame>.png    16-bit depth in millimetres (x depth_scale), 0 = no reading
    SRC/<name>/<seq>/<frame>.png   any further modality (thermal, ...), same size, stored as is
    SRC/splits.json                {"train": [seq, ...], "val": [...], "test": [...]}; an
                                   image's own ``split`` field wins

``<seq>`` is the folder part of ``file_name`` (a recording); images directly in rgb/ belong to
sequence ``default``. A modality folder holds ``<seq>/<frame>.png`` for ``file_name``
``<seq>/<frame>.<ext>``. Boxes are edges (``x + w`` is the right edge, no "+1"), clipped to
the image. Frames are ordered within their sequence by ``frame_index`` where given, else by
file name (optical flow uses the previous frame).
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from adafuse.core.errors import AdafuseError
from adafuse.data.real.geometry import box_distance_m, clip_box, xywh_to_xyxy
from adafuse.data.real.problems import (
    ProblemLog,
    bad,
    read_any,
    read_color,
    read_depth16,
)
from adafuse.data.real.writer import (
    ConversionSummary,
    DatasetWriter,
    Frame,
    Person,
    check_output,
    write_frames,
)

__all__ = ["OwnDataOptions", "OwnFrame", "convert_own", "load_own_frame", "scan_own"]

CONVERTER = "adafuse.convert.own"
_NOT_MODALITIES = {"rgb", "cache"}


@dataclass(frozen=True)
class OwnDataOptions:
    """Conversion settings.

    Attributes:
        category: the category name of people in ``categories`` (case-insensitive).
        depth_scale: millimetres per stored depth unit (e.g. 0.1 for 1/10 mm PNGs).
        modalities: modality folders to read besides rgb (None: every folder of SRC that
            holds the first image's ``<seq>/<frame>.png``).
    """

    category: str = "person"
    depth_scale: float = 1.0
    modalities: tuple[str, ...] | None = None


@dataclass
class OwnFrame:
    """One image record of the source annotations with its files and boxes."""

    file_name: str
    sequence: str
    frame_index: int
    split: str
    timestamp: float | None
    files: dict[str, Path]
    boxes: list[tuple[tuple[float, float, float, float], bool, int]] = field(
        default_factory=list)  # ([x, y, w, h], ignore, annotation id)
    size: tuple[int, int] | None = None  # (width, height) from annotations.json


def _load_json(path: Path) -> Any:
    if not path.is_file():
        raise AdafuseError(f"{path}: no such file")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise AdafuseError(f"{path}:{exc.lineno}: not valid JSON ({exc.msg})") from None
    except UnicodeDecodeError as exc:
        raise AdafuseError(f"{path}: not UTF-8 text (byte {exc.start})") from None


def _stem_png(file_name: str) -> str:
    return str(PurePosixPath(file_name).with_suffix(".png"))


def _finite_box(value: Any) -> tuple[float, float, float, float] | None:
    if not isinstance(value, (list, tuple)) or len(value) != 4:
        return None
    if any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value):
        return None
    if not all(math.isfinite(v) for v in value):
        return None
    return tuple(float(v) for v in value)


def scan_own(src: str | Path, *, options: OwnDataOptions, problems: ProblemLog
             ) -> tuple[list[OwnFrame], list[str]]:
    """The frames of ``src`` and the modality folders read besides rgb. Bad records (an image
    without file_name or files, an annotation of an unknown image, a malformed or negative or
    zero-size box, an image without split) go to ``problems``; their frames are left out."""
    src = Path(src)
    if not src.is_dir():
        raise AdafuseError(f"{src}: no such dataset folder")
    ann_path = src / "annotations.json"
    data = _load_json(ann_path)
    if not isinstance(data, dict):
        raise AdafuseError(f"{ann_path}: not a COCO object (a JSON object with images, "
                           "annotations, categories)")
    for key in ("images", "annotations", "categories"):
        if not isinstance(data.get(key), list):
            raise AdafuseError(f"{ann_path}: missing the COCO list {key!r}")
    people_ids = {c.get("id") for c in data["categories"] if isinstance(c, dict)
                  and str(c.get("name", "")).lower() == options.category.lower()}
    if not people_ids:
        names = ", ".join(str(c.get("name")) for c in data["categories"] if isinstance(c, dict))
        raise AdafuseError(f"{ann_path}: no category named {options.category!r} (it has "
                           f"{names or 'none'}); pass --category")
    splits_path = src / "splits.json"
    split_of_seq: dict[str, str] = {}
    if splits_path.is_file():
        splits = _load_json(splits_path)
        if not isinstance(splits, dict) or not all(
                isinstance(v, list) and all(isinstance(s, str) for s in v)
                for v in splits.values()):
            raise AdafuseError(f"{splits_path}: must map each split to a list of sequence names")
        for split, seqs in splits.items():
            for seq in seqs:
                if seq in split_of_seq:
                    raise AdafuseError(f"{splits_path}: sequence {seq!r} is in both "
                                       f"{split_of_seq[seq]!r} and {split!r}")
                split_of_seq[seq] = split
    rgb_dir = src / "rgb"
    if not rgb_dir.is_dir():
        raise AdafuseError(f"{rgb_dir}: no such folder (the colour images)")

    records = [im for im in data["images"] if isinstance(im, dict)
               and isinstance(im.get("file_name"), str)]
    if options.modalities is not None:
        modalities = list(options.modalities)
        for name in modalities:
            if not (src / name).is_dir():
                raise AdafuseError(f"{src / name}: no such modality folder")
    elif records:
        probe = _stem_png(records[0]["file_name"])
        modalities = sorted(p.name for p in src.iterdir() if p.is_dir()
                            and p.name not in _NOT_MODALITIES and not p.name.startswith(".")
                            and (p / probe).is_file())
    else:
        modalities = []

    frames: dict[Any, OwnFrame] = {}
    bad_ids: set[Any] = set()
    for k, im in enumerate(data["images"]):
        where = f"image {k + 1} of {len(data['images'])}"
        if not isinstance(im, dict) or "id" not in im:
            problems.report(bad(ann_path, f"{where} has no 'id'"))
            continue
        name = im.get("file_name")
        if not isinstance(name, str) or not name:
            problems.report(bad(ann_path, f"image id {im['id']} has no 'file_name'"))
            bad_ids.add(im["id"])
            continue
        if im["id"] in frames:
            problems.report(bad(ann_path, f"image id {im['id']} ({name}) is listed twice"))
            bad_ids.add(im["id"])
            continue
        parent = str(PurePosixPath(name).parent)
        seq = "default" if parent in (".", "") else parent
        split = im.get("split", split_of_seq.get(seq))
        if not isinstance(split, str) or not split:
            problems.report(bad(ann_path, f"image {name}: no split (no 'split' field, and "
                                f"sequence {seq!r} is not in {splits_path.name})"))
            bad_ids.add(im["id"])
            continue
        files = {"rgb": rgb_dir / name, **{m: src / m / _stem_png(name) for m in modalities}}
        missing = [str(p.relative_to(src)) for p in files.values() if not p.is_file()]
        if missing:
            problems.report(bad(ann_path, f"image {name}: no file {', '.join(missing)}"))
            bad_ids.add(im["id"])
            continue
        size = None
        if isinstance(im.get("width"), int) and isinstance(im.get("height"), int):
            size = (im["width"], im["height"])
        ts = im.get("timestamp")
        frames[im["id"]] = OwnFrame(
            file_name=name, sequence=seq,
            frame_index=im["frame_index"] if isinstance(im.get("frame_index"), int) else -1,
            split=split, timestamp=float(ts) if isinstance(ts, (int, float)) else None,
            files=files, size=size)

    for a in data["annotations"]:
        if not isinstance(a, dict):
            problems.report(bad(ann_path, f"an annotation is not an object: {a!r:.40}"))
            continue
        aid = a.get("id", "?")
        image_id = a.get("image_id")
        if image_id in bad_ids:
            continue
        if image_id not in frames:
            problems.report(bad(ann_path, f"annotation {aid}: image_id {image_id!r} is not "
                                "an image of annotations.json"))
            continue
        if a.get("category_id") not in people_ids:
            problems.note(f"boxes of other categories than {options.category!r} left out")
            continue
        frame = frames[image_id]
        box = _finite_box(a.get("bbox"))
        if box is None:
            problems.report(bad(ann_path, f"annotation {aid} (image {frame.file_name}): bbox "
                                f"must be 4 finite numbers [x, y, w, h], got {a.get('bbox')!r}"))
            bad_ids.add(image_id)
            continue
        if box[2] < 0 or box[3] < 0:
            problems.report(bad(ann_path, f"annotation {aid} (image {frame.file_name}): box "
                                f"has negative size (w {box[2]:g}, h {box[3]:g})"))
            bad_ids.add(image_id)
            continue
        if box[2] == 0 or box[3] == 0:
            problems.report(bad(ann_path, f"annotation {aid} (image {frame.file_name}): box "
                                f"has zero size (w {box[2]:g}, h {box[3]:g})"))
            bad_ids.add(image_id)
            continue
        ignore = bool(a.get("ignore", False)) or a.get("iscrowd", 0) == 1
        frame.boxes.append((box, ignore, aid))

    out = [f for i, f in frames.items() if i not in bad_ids]
    by_seq: dict[str, list[OwnFrame]] = defaultdict(list)
    for f in out:
        by_seq[f.sequence].append(f)
    for seq, seq_frames in by_seq.items():
        if all(f.frame_index >= 0 for f in seq_frames):
            indices = [f.frame_index for f in seq_frames]
            if len(set(indices)) != len(indices):
                raise AdafuseError(f"{ann_path}: sequence {seq!r} has repeated frame_index "
                                   "values")
        else:
            for i, f in enumerate(sorted(seq_frames, key=lambda f: f.file_name)):
                f.frame_index = i
    out.sort(key=lambda f: (f.sequence, f.frame_index))
    return out, modalities


def load_own_frame(frame: OwnFrame, *, modalities: list[str], options: OwnDataOptions,
                   problems: ProblemLog, root: Path) -> Frame:
    """Read, check and convert one frame. Raises BadInputError for an unreadable or
    truncated image, a depth image that is not 16-bit single-channel, a modality image whose
    size differs from the colour image's, and a size that differs from annotations.json's."""
    rgb = read_color(frame.files["rgb"])
    h, w = rgb.shape[:2]
    if frame.size is not None and frame.size != (w, h):
        raise bad(frame.files["rgb"], f"image is {w}x{h} but {root / 'annotations.json'} says "
                  f"{frame.size[0]}x{frame.size[1]}")
    images = {"rgb": rgb}
    for name in modalities:
        path = frame.files[name]
        img = read_depth16(path) if name == "depth" else read_any(path)
        if img.shape[:2] != (h, w):
            raise bad(path, f"{name} image is {img.shape[1]}x{img.shape[0]} but the colour "
                      f"image {frame.file_name} is {w}x{h}")
        if name == "depth" and options.depth_scale != 1.0:
            img = np.clip(np.rint(img.astype(np.float64) * options.depth_scale), 0,
                          65535).astype(np.uint16)
        images[name] = img
    people = []
    for box, ignore, aid in frame.boxes:
        full = xywh_to_xyxy(box)
        clipped = clip_box(full, w, h)
        if clipped is None:
            problems.note("boxes outside the image dropped")
            continue
        distance = box_distance_m(images["depth"], clipped) if "depth" in images else 0.0
        people.append(Person(box=clipped, ignore=ignore, truncated=clipped != full,
                             distance_m=distance, extra={"source_annotation_id": aid}))
    return Frame(source_id=frame.file_name, sequence=frame.sequence,
                 frame_index=frame.frame_index, split=frame.split, timestamp=frame.timestamp,
                 images=images, people=people)


def convert_own(src: str | Path, dst: str | Path, *, options: OwnDataOptions, overwrite: bool,
                problems: ProblemLog, progress: bool = True) -> ConversionSummary:
    """Convert your own dataset folder ``src`` (module docstring) into ``dst``."""
    src, dst = Path(src), Path(dst)
    if options.depth_scale <= 0:
        raise AdafuseError(f"--depth-scale must be positive, got {options.depth_scale}")
    if not src.is_dir():
        raise AdafuseError(f"{src}: no such dataset folder")
    check_output(dst, overwrite=overwrite, sources=(src,))
    frames, modalities = scan_own(src, options=options, problems=problems)
    encodings = {"rgb": "png, 8-bit RGB"}
    for name in modalities:
        encodings[name] = ("png, 16-bit millimetres, 0 = no reading" if name == "depth"
                           else "png, as recorded")
    config = {"converter": CONVERTER, "source": str(src.resolve()),
              "options": {"category": options.category, "depth_scale": options.depth_scale,
                          "modalities": modalities}}
    with DatasetWriter(out=dst, overwrite=overwrite, modalities=encodings, config=config,
                       sources=(src,)) as writer:
        write_frames(items=frames, writer=writer, problems=problems, progress=progress,
                     desc="own data",
                     load=lambda f: load_own_frame(f, modalities=modalities, options=options,
                                                   problems=problems, root=src))
        summary = writer.finish(
            description=f"own recordings from {src.name}, converted by adafuse",
            info={"source": str(src.resolve())},
            ignore_policy="boxes with iscrowd 1 or ignore true are ignored",
            split_protocol="as given (image 'split' fields or splits.json, by sequence)")
    summary.skipped = problems.count
    summary.notes.update(problems.notes)
    return summary
