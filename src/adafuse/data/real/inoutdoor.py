"""InOutDoor RGB-D People (Mees et al. 2016) -> the project's dataset format.

Source layout (the release; METHOD.md, "Datasets"):

    SRC/Images/<id>.png          8-bit colour, 1920x1080 (``ImagesQhd/``: 960x540)
    SRC/Depth/<id>.png           16-bit depth registered to the colour image (``DepthQhd/``)
    SRC/DepthJet/<id>.png        the release's jet colouring of depth (optional; ``DepthJetQhd/``)
    SRC/Annotations/<id>.yml     OpenCV YAML (first line ``%YAML:1.0``):
                                 ``annotation: object: [{name: person, bndbox: {xmin, ymin,
                                 xmax, ymax}}]``; no ``object`` key on frames without people
    SRC/ImageSets/seq0.txt ...   the frame ids of each sequence, one per line, in time order
                                 (ids like ``seq_1454064096.78``: a timestamp in seconds)

Conversion: images are resized to ``size`` (default 960x540, the release's resolution; colour by
area averaging, depth and jet depth by nearest neighbour so no reading is blended with a missing
one); boxes, given at ``annotation_size`` (1920x1080 whatever folder the images come from), are
scaled by size / annotation_size and clipped to the image. Boxes are edges (``xmax - xmin`` is
the width, no "+1"), the release evaluator's convention. Depth is stored as millimetres:
raw x ``depth_scale`` (the release does not document its unit; Kinect v2 drivers write
millimetres, hence 1.0). An object with ``difficult: 1`` becomes ignored; all others count.
Splits are by whole sequence, as in the paper: ``test_seq`` is the test split, ``val_seq`` the
validation split of training stage 2, the others train.
"""

from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from adafuse.core.errors import AdafuseError
from adafuse.data.real.geometry import (
    Box,
    box_distance_m,
    clip_box,
    resize_image,
    scale_box,
)
from adafuse.data.real.opencv_yaml import YamlMap, YamlSeq, load_opencv_yaml
from adafuse.data.real.problems import ProblemLog, bad, read_color, read_depth16
from adafuse.data.real.writer import (
    ConversionSummary,
    DatasetWriter,
    Frame,
    Person,
    check_output,
    write_frames,
)

__all__ = [
    "InOutDoorFrame",
    "InOutDoorOptions",
    "SourceBox",
    "convert_inoutdoor",
    "find_folders",
    "load_inoutdoor_frame",
    "parse_inoutdoor_annotation",
    "scan_inoutdoor",
    "sequence_splits",
]

CONVERTER = "adafuse.convert.inoutdoor"
FOLDERS = {"full": ("Images", "Depth", "DepthJet"),
           "qhd": ("ImagesQhd", "DepthQhd", "DepthJetQhd")}
_SEQ_FILE = re.compile(r"^seq\d+\.txt$")
_ID_TIME = re.compile(r"^seq_(\d+(?:\.\d+)?)$")


@dataclass(frozen=True)
class InOutDoorOptions:
    """Conversion settings.

    Attributes:
        size: output (width, height) in pixels.
        annotation_size: (width, height) the annotation coordinates refer to.
        test_seq: sequence (ImageSets file stem) that is the test split.
        val_seq: sequence that is the validation split (training stage 2).
        folders: ``full`` (Images/, Depth/, DepthJet/), ``qhd`` (the ...Qhd folders) or
            ``auto`` (full where Images/ exists, else qhd).
        depth_jet: also convert DepthJet/ where the folder exists (modality ``depth_jet``).
        depth_scale: millimetres per raw depth unit.
    """

    size: tuple[int, int] = (960, 540)
    annotation_size: tuple[int, int] = (1920, 1080)
    test_seq: str = "seq3"
    val_seq: str = "seq2"
    folders: str = "auto"
    depth_jet: bool = True
    depth_scale: float = 1.0


@dataclass(frozen=True)
class SourceBox:
    """A person box as annotated: (xmin, ymin, xmax, ymax) at the annotation size, the YAML
    line of its object, and its VOC flags."""

    box: Box
    line: int
    difficult: bool = False
    truncated: bool = False


@dataclass(frozen=True)
class InOutDoorFrame:
    """One frame listed in an ImageSets file, with its files (depth_jet None without
    DepthJet/)."""

    frame_id: str
    sequence: str
    frame_index: int
    listed_in: Path
    line: int
    image: Path
    depth: Path
    depth_jet: Path | None
    annotation: Path
    timestamp: float | None


def _number(node: YamlMap, key: str, path: Path, what: str) -> float:
    value = node[key]
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        raise bad(path, f"{what}.{key} is not a number: {value!r}", node.line_of(key))
    try:
        out = float(value)
    except ValueError:
        raise bad(path, f"{what}.{key} is not a number: {value!r}", node.line_of(key)) from None
    if not math.isfinite(out):
        raise bad(path, f"{what}.{key} is not finite: {value!r}", node.line_of(key))
    return out


def _flag(node: YamlMap, key: str, path: Path, what: str) -> bool:
    if key not in node or node[key] is None:
        return False
    value = node[key]
    if isinstance(value, bool):
        return value
    if isinstance(value, (int, float)) and value in (0, 1):
        return bool(value)
    if isinstance(value, str) and value.strip() in ("0", "1"):
        return value.strip() == "1"
    raise bad(path, f"{what}.{key} must be 0 or 1, got {value!r}", node.line_of(key))


def parse_inoutdoor_annotation(path: str | Path) -> tuple[list[SourceBox], int]:
    """Read one ``Annotations/<id>.yml``.

    Returns (person boxes, number of objects of other classes, which are left out). A file
    without an ``object`` entry (or with an empty one) is a frame without people. Raises
    BadInputError, naming the file and line, for a file that is not OpenCV YAML, lacks the
    ``annotation`` mapping, or has an object without ``bndbox`` or one of xmin, ymin, xmax,
    ymax, a coordinate that is not a number, or a box of negative or zero size.
    """
    path = Path(path)
    root = load_opencv_yaml(path)
    if not isinstance(root, YamlMap) or "annotation" not in root:
        raise bad(path, "no 'annotation' mapping at the top level",
                  getattr(root, "line", 1))
    ann = root["annotation"]
    if not isinstance(ann, YamlMap):
        raise bad(path, "'annotation' is not a mapping", root.line_of("annotation"))
    objects: Any = ann.get("object")
    if objects is None:
        return [], 0
    if isinstance(objects, YamlMap):  # one object written as a mapping, not a list
        seq = YamlSeq([objects])
        seq.line, seq.item_lines = objects.line, [objects.line]
        objects = seq
    if not isinstance(objects, YamlSeq):
        raise bad(path, "'object' is neither a list nor a mapping", ann.line_of("object"))
    boxes, others = [], 0
    for k, (obj, line) in enumerate(zip(objects, objects.item_lines, strict=True)):
        what = f"object {k + 1}"
        if not isinstance(obj, YamlMap):
            raise bad(path, f"{what} is not a mapping", line)
        name = obj.get("name", "person")
        if str(name).strip().lower() != "person":
            others += 1
            continue
        if "bndbox" not in obj:
            raise bad(path, f"{what} has no 'bndbox'", obj.line)
        bb = obj["bndbox"]
        if not isinstance(bb, YamlMap):
            raise bad(path, f"{what}: 'bndbox' is not a mapping", obj.line_of("bndbox"))
        for key in ("xmin", "ymin", "xmax", "ymax"):
            if key not in bb:
                raise bad(path, f"{what}: bndbox has no '{key}'", bb.line)
        x1, y1, x2, y2 = (_number(bb, key, path, f"{what}.bndbox")
                          for key in ("xmin", "ymin", "xmax", "ymax"))
        w, h = x2 - x1, y2 - y1
        if w < 0 or h < 0:
            raise bad(path, f"{what}: box has negative size (width {w:g}, height {h:g})",
                      bb.line)
        if w == 0 or h == 0:
            raise bad(path, f"{what}: box has zero size (width {w:g}, height {h:g})", bb.line)
        boxes.append(SourceBox(box=(x1, y1, x2, y2), line=obj.line,
                               difficult=_flag(obj, "difficult", path, what),
                               truncated=_flag(obj, "truncated", path, what)))
    return boxes, others


def find_folders(src: Path, folders: str) -> tuple[Path, Path, Path]:
    """(images, depth, depth jet) folders of ``src`` for ``folders`` (see InOutDoorOptions).
    Raises AdafuseError when the images or depth folder is missing."""
    if folders not in ("auto", *FOLDERS):
        raise AdafuseError(f"--folders must be auto, full or qhd, got {folders!r}")
    kind = folders
    if kind == "auto":
        kind = "full" if (src / FOLDERS["full"][0]).is_dir() else "qhd"
    images, depth, jet = (src / name for name in FOLDERS[kind])
    for folder in (images, depth):
        if not folder.is_dir():
            hint = "" if folders != "auto" else f" (nor {src / FOLDERS['full'][0]})"
            raise AdafuseError(f"{folder}: no such folder{hint}; is {src} the InOutDoor "
                               "dataset folder?")
    return images, depth, jet


def list_sequences(src: Path) -> dict[str, Path]:
    """Sequence name -> its ImageSets file, in natural order (seq0, seq1, ..., seq10)."""
    sets = src / "ImageSets"
    if not sets.is_dir():
        raise AdafuseError(f"{sets}: no such folder; is {src} the InOutDoor dataset folder?")
    files = [p for p in sets.iterdir() if _SEQ_FILE.match(p.name)]
    if not files:
        raise AdafuseError(f"{sets}: no sequence files seq0.txt, seq1.txt, ...")
    files.sort(key=lambda p: int(p.stem[3:]))
    return {p.stem: p for p in files}


def scan_inoutdoor(src: str | Path, *, folders: str = "auto", depth_jet: bool = True,
                   problems: ProblemLog) -> list[InOutDoorFrame]:
    """The frames listed in ``ImageSets/seq*.txt`` whose image, depth (and jet depth, where
    that folder exists) and annotation files exist. A listed id without its files, or listed
    twice, is reported to ``problems`` (naming the split file and line) and left out."""
    src = Path(src)
    if not src.is_dir():
        raise AdafuseError(f"{src}: no such dataset folder")
    images, depth, jet = find_folders(src, folders)
    use_jet = depth_jet and jet.is_dir()
    annotations = src / "Annotations"
    if not annotations.is_dir():
        raise AdafuseError(f"{annotations}: no such folder")
    frames: list[InOutDoorFrame] = []
    seen: dict[str, tuple[Path, int]] = {}
    for seq, listing in list_sequences(src).items():
        try:
            lines = listing.read_text(encoding="utf-8").splitlines()
        except (OSError, UnicodeDecodeError) as exc:
            raise AdafuseError(f"{listing}: cannot read ({exc})") from None
        index = 0
        for lineno, raw in enumerate(lines, start=1):
            frame_id = raw.strip()
            if not frame_id or frame_id.startswith("#"):
                continue
            if any(c.isspace() for c in frame_id) or "/" in frame_id:
                problems.report(bad(listing, f"not a frame id: {frame_id!r}", lineno))
                continue
            if frame_id in seen:
                first, first_line = seen[frame_id]
                problems.report(bad(listing, f"frame {frame_id} listed twice (first in "
                                    f"{first.name} line {first_line})", lineno))
                continue
            seen[frame_id] = (listing, lineno)
            files = {"image": images / f"{frame_id}.png", "depth": depth / f"{frame_id}.png",
                     "annotation": annotations / f"{frame_id}.yml"}
            if use_jet:
                files["depth jet image"] = jet / f"{frame_id}.png"
            missing = [str(path.relative_to(src)) for path in files.values()
                       if not path.is_file()]
            if missing:
                verb = "is" if len(missing) == 1 else "are"
                problems.report(bad(listing, f"frame {frame_id} is listed but "
                                    f"{', '.join(missing)} {verb} missing", lineno))
                continue
            match = _ID_TIME.match(frame_id)
            frames.append(InOutDoorFrame(
                frame_id=frame_id, sequence=seq, frame_index=index, listed_in=listing,
                line=lineno, image=files["image"], depth=files["depth"],
                depth_jet=files.get("depth jet image"), annotation=files["annotation"],
                timestamp=float(match.group(1)) if match else None))
            index += 1
    return frames


def sequence_splits(sequences: list[str], *, test_seq: str, val_seq: str) -> dict[str, str]:
    """Sequence -> split: ``test_seq`` test, ``val_seq`` val, the others train."""
    for option, seq in (("--test-seq", test_seq), ("--val-seq", val_seq)):
        if seq not in sequences:
            raise AdafuseError(f"{option} {seq!r} is not a sequence of this dataset; it has "
                               f"{', '.join(sequences)}")
    if test_seq == val_seq:
        raise AdafuseError(f"--test-seq and --val-seq must differ, both are {test_seq!r}")
    if len(sequences) < 3:
        raise AdafuseError(f"need at least 3 sequences (train, val, test), found "
                           f"{', '.join(sequences)}")
    return {s: "test" if s == test_seq else "val" if s == val_seq else "train" for s in sequences}


def load_inoutdoor_frame(frame: InOutDoorFrame, *, split: str, options: InOutDoorOptions,
                         problems: ProblemLog) -> Frame:
    """Read, check and convert one frame (module docstring). Raises BadInputError for a bad
    annotation, an unreadable or truncated image, a depth image that is not 16-bit
    single-channel, and image files that differ in size."""
    boxes, others = parse_inoutdoor_annotation(frame.annotation)
    if others:
        problems.note("objects of other classes left out", others)
    rgb = read_color(frame.image)
    raw = read_depth16(frame.depth)
    h, w = rgb.shape[:2]
    if raw.shape != (h, w):
        raise bad(frame.depth, f"depth is {raw.shape[1]}x{raw.shape[0]} but the image "
                  f"{frame.image.name} is {w}x{h}")
    jet = None
    if frame.depth_jet is not None:
        jet = read_color(frame.depth_jet)
        if jet.shape[:2] != (h, w):
            raise bad(frame.depth_jet, f"jet depth is {jet.shape[1]}x{jet.shape[0]} but the "
                      f"image {frame.image.name} is {w}x{h}")
    size = options.size
    rgb = resize_image(rgb, size, nearest=False)
    depth = resize_image(raw, size, nearest=True)
    if options.depth_scale != 1.0:
        depth = np.clip(np.rint(depth.astype(np.float64) * options.depth_scale), 0,
                        65535).astype(np.uint16)
    images = {"rgb": rgb, "depth": depth}
    if jet is not None:
        images["depth_jet"] = resize_image(jet, size, nearest=True)
    sx = size[0] / options.annotation_size[0]
    sy = size[1] / options.annotation_size[1]
    people = []
    for sb in boxes:
        scaled = scale_box(sb.box, sx, sy)
        clipped = clip_box(scaled, size[0], size[1])
        if clipped is None:
            problems.note("boxes outside the image dropped")
            continue
        people.append(Person(
            box=clipped, ignore=sb.difficult, truncated=sb.truncated or clipped != scaled,
            distance_m=box_distance_m(depth, clipped),
            extra={"difficult": sb.difficult}))
    return Frame(source_id=frame.frame_id, sequence=frame.sequence,
                 frame_index=frame.frame_index, split=split, timestamp=frame.timestamp,
                 images=images, people=people)


def convert_inoutdoor(src: str | Path, dst: str | Path, *, options: InOutDoorOptions,
                      overwrite: bool, problems: ProblemLog,
                      progress: bool = True) -> ConversionSummary:
    """Convert the InOutDoor folder ``src`` into the project dataset ``dst``."""
    src, dst = Path(src), Path(dst)
    if options.depth_scale <= 0:
        raise AdafuseError(f"--depth-scale must be positive, got {options.depth_scale}")
    if not src.is_dir():
        raise AdafuseError(f"{src}: no such dataset folder")
    check_output(dst, overwrite=overwrite, sources=(src,))
    sequences = list(list_sequences(src))
    split_of = sequence_splits(sequences, test_seq=options.test_seq, val_seq=options.val_seq)
    frames = scan_inoutdoor(src, folders=options.folders, depth_jet=options.depth_jet,
                            problems=problems)
    modalities = {"rgb": "png, 8-bit RGB",
                  "depth": f"png, 16-bit millimetres (raw x {options.depth_scale:g}), "
                           "0 = no reading"}
    if any(f.depth_jet is not None for f in frames):
        modalities["depth_jet"] = "png, 8-bit RGB: the release's DepthJet images"
    config = {"converter": CONVERTER, "source": str(src.resolve()),
              "options": {**asdict(options), "size": list(options.size),
                          "annotation_size": list(options.annotation_size)}}
    with DatasetWriter(out=dst, overwrite=overwrite, modalities=modalities, config=config,
                       sources=(src,)) as writer:
        write_frames(items=frames, writer=writer, problems=problems, progress=progress,
                     desc="inoutdoor",
                     load=lambda f: load_inoutdoor_frame(f, split=split_of[f.sequence],
                                                         options=options, problems=problems))
        summary = writer.finish(
            description="InOutDoor RGB-D People (Mees et al. 2016), converted by adafuse",
            info={"source": str(src.resolve()), "capture_fps": 30,
                  "frame_steps": {s: 1 for s in sequences}},
            ignore_policy="objects marked difficult are ignored; all other people count",
            split_protocol=f"by sequence: test {options.test_seq}, val {options.val_seq}, "
                           "train the others")
    summary.skipped = problems.count
    summary.notes.update(problems.notes)
    return summary
