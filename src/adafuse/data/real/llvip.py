"""LLVIP, a visible-infrared paired dataset for low-light vision (Jia et al., ICCV
Workshops 2021) -> the project's dataset format.

Source layout (the release, docs/datasets.md "LLVIP"):

    SRC/visible/train/<name>.jpg     colour, 1280x1024
    SRC/visible/test/<name>.jpg
    SRC/infrared/train/<name>.jpg    thermal (LWIR), registered to the colour image
    SRC/infrared/test/<name>.jpg
    SRC/Annotations/<name>.xml       PASCAL VOC XML, one file per pair: <size> (width,
                                     height) and <object>s with <name>person</name> and
                                     <bndbox> xmin ymin xmax ymax

Conversion:

* boxes are edges (``xmax - xmin`` is the width, no "+1", as the other converters and the
  project's format), clipped to the image (counted in the summary); a box with nothing inside
  is dropped. Objects not named ``person`` are left out (counted); ``difficult`` 1 makes a
  person ignored, every other person counts (LLVIP's evaluations count every person).
* splits: the release's train and test folders; the validation split (training stage 2) is
  carved from train by a seeded rule: the train frames, sorted by name (consecutive names are
  consecutive moments of one scene), are cut into blocks of ``val_block`` frames; a
  ``val_fraction`` of the blocks (at least one), drawn by ``numpy.random.default_rng
  (val_seed).permutation``, forms ``val``. Whole blocks, so that no val frame has a
  near-identical neighbour in train but at the block's ends. Each block is a sequence
  (``train0003``, ``test0000``, ...).
* every frame is labelled ``night``: the release's scenes were all recorded in low light
  (evening and night streets).
* ``size``: the images may be resized (area averaging) and the boxes scaled with them; None
  keeps the release's 1280x1024.
"""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from adafuse.core.errors import AdafuseError
from adafuse.data.real.geometry import Box, clip_box, resize_image, scale_box
from adafuse.data.real.problems import ProblemLog, bad, read_color, read_grey
from adafuse.data.real.writer import (
    ConversionSummary,
    DatasetWriter,
    Frame,
    Person,
    check_output,
    check_splits,
    convert_frames,
)

__all__ = [
    "LLVIPFrame",
    "LLVIPObject",
    "LLVIPOptions",
    "convert_llvip",
    "llvip_splits",
    "load_llvip_frame",
    "parse_voc_xml",
    "scan_llvip",
]

CONVERTER = "adafuse.convert.llvip"
CONDITION = "night"
RELEASE_SPLITS = ("train", "test")
_NUMBER = re.compile(r"^[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?$")


@dataclass(frozen=True)
class LLVIPOptions:
    """Conversion settings.

    Attributes:
        val_fraction: fraction of the train blocks that form the validation split.
        val_block: frames per block (consecutive names).
        val_seed: seed of the block draw.
        size: output (width, height), None: as released.
    """

    val_fraction: float = 0.1
    val_block: int = 100
    val_seed: int = 0
    size: tuple[int, int] | None = None


@dataclass(frozen=True)
class LLVIPObject:
    """One ``<object>``: (xmin, ymin, xmax, ymax) pixels, its index in the file (1-based)."""

    box: Box
    difficult: bool
    index: int


@dataclass(frozen=True)
class LLVIPFrame:
    """One visible image with its infrared partner and annotation file."""

    name: str
    release_split: str  # "train" or "test"
    visible: Path
    infrared: Path
    annotation: Path


def _text(node: ET.Element, tag: str) -> str | None:
    child = node.find(tag)
    return None if child is None or child.text is None else child.text.strip()


def _coordinate(node: ET.Element, tag: str, path: Path, what: str) -> float:
    text = _text(node, tag)
    if text is None:
        raise bad(path, f"{what}: bndbox has no <{tag}>")
    if not _NUMBER.match(text):
        raise bad(path, f"{what}: <{tag}> is not a number: {text!r}")
    value = float(text)
    if not math.isfinite(value):
        raise bad(path, f"{what}: <{tag}> is not finite: {text!r}")
    return value


def parse_voc_xml(path: str | Path) -> tuple[tuple[int, int], list[LLVIPObject], int]:
    """Read one VOC XML file: ((width, height) of <size>, person objects, objects of other
    classes left out).

    Raises BadInputError naming the file (and the line, for XML syntax errors) for a file that
    is not XML, a root other than <annotation>, a missing or non-positive <size>, an object
    without <bndbox> or a coordinate, a coordinate that is not a number, a box of zero or
    negative size, a <difficult> other than 0 or 1.
    """
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        # str(exc) ends in ": line L, column C"; the line goes where every message has it.
        raise bad(path, f"not valid XML ({str(exc).split(':')[0]})", exc.position[0]) from None
    except OSError as exc:
        raise bad(path, f"cannot read ({exc.strerror})") from None
    if root.tag != "annotation":
        raise bad(path, f"the root element is <{root.tag}>, expected <annotation>")
    size = root.find("size")
    if size is None:
        raise bad(path, "no <size> (width and height of the image)")
    dims = []
    for tag in ("width", "height"):
        text = _text(size, tag)
        if text is None or not text.isdigit() or int(text) <= 0:
            raise bad(path, f"<size> has no positive integer <{tag}> (got {text!r})")
        dims.append(int(text))
    objects, others = [], 0
    for k, obj in enumerate(root.findall("object"), start=1):
        what = f"object {k}"
        name = (_text(obj, "name") or "").lower()
        if name != "person":
            others += 1
            continue
        bb = obj.find("bndbox")
        if bb is None:
            raise bad(path, f"{what} has no <bndbox>")
        x1, y1, x2, y2 = (_coordinate(bb, tag, path, what)
                          for tag in ("xmin", "ymin", "xmax", "ymax"))
        if x2 <= x1 or y2 <= y1:
            kind = "negative" if x2 < x1 or y2 < y1 else "zero"
            raise bad(path, f"{what}: box has {kind} size (width {x2 - x1:g}, height "
                      f"{y2 - y1:g})")
        difficult = _text(obj, "difficult") or "0"
        if difficult not in ("0", "1"):
            raise bad(path, f"{what}: <difficult> must be 0 or 1, got {difficult!r}")
        objects.append(LLVIPObject(box=(x1, y1, x2, y2), difficult=difficult == "1", index=k))
    return (dims[0], dims[1]), objects, others


def scan_llvip(src: str | Path, *, problems: ProblemLog) -> list[LLVIPFrame]:
    """The visible images of the train and test folders (sorted by split, then name) with
    their infrared partner and annotation. A visible image without either is reported to
    ``problems`` and left out. Raises AdafuseError where the layout is not LLVIP's."""
    src = Path(src)
    for folder in (src / "visible", src / "infrared", src / "Annotations"):
        if not folder.is_dir():
            raise AdafuseError(f"{folder}: no such folder; is {src} the LLVIP dataset folder "
                               "(visible/, infrared/, Annotations/)?")
    frames = []
    for split in RELEASE_SPLITS:
        folder = src / "visible" / split
        if not folder.is_dir():
            raise AdafuseError(f"{folder}: no such folder (LLVIP has visible/train and "
                               "visible/test)")
        for visible in sorted(folder.glob("*.jpg")):
            infrared = src / "infrared" / split / visible.name
            annotation = src / "Annotations" / f"{visible.stem}.xml"
            if not infrared.is_file():
                problems.report(bad(visible, f"no infrared partner: "
                                    f"{infrared.relative_to(src)} is missing"))
                continue
            if not annotation.is_file():
                problems.report(bad(visible, f"no annotation file "
                                    f"{annotation.relative_to(src)}"))
                continue
            frames.append(LLVIPFrame(name=visible.stem, release_split=split, visible=visible,
                                     infrared=infrared, annotation=annotation))
    return frames


def llvip_splits(frames: list[LLVIPFrame], *, options: LLVIPOptions
                 ) -> dict[str, tuple[str, str, int]]:
    """Frame name -> (split, sequence, index in the sequence) by the module docstring's rule.
    The draw depends only on the seed and the sorted train names."""
    if not 0.0 < options.val_fraction < 1.0:
        raise AdafuseError(f"--val-fraction must be in (0, 1), got {options.val_fraction}")
    if options.val_block < 1:
        raise AdafuseError(f"--val-block must be at least 1, got {options.val_block}")
    out: dict[str, tuple[str, str, int]] = {}
    for split in RELEASE_SPLITS:
        names = sorted(f.name for f in frames if f.release_split == split)
        blocks = [names[i:i + options.val_block] for i in range(0, len(names),
                                                                options.val_block)]
        val_blocks: set[int] = set()
        if split == "train" and len(blocks) >= 2:
            n_val = max(1, int(round(options.val_fraction * len(blocks))))
            order = np.random.default_rng(options.val_seed).permutation(len(blocks))
            val_blocks = {int(b) for b in order[:n_val]}
        for b, block in enumerate(blocks):
            target = "val" if b in val_blocks else split
            for i, name in enumerate(block):
                out[name] = (target, f"{split}{b:04d}", i)
    return out


def load_llvip_frame(frame: LLVIPFrame, *, split: str, sequence: str, index: int,
                     options: LLVIPOptions, problems: ProblemLog) -> Frame:
    """Read, check and convert one frame (module docstring). Raises BadInputError for a bad
    annotation, an unreadable or truncated image, images of different sizes or a <size> that
    is not the image's."""
    (ann_w, ann_h), objects, others = parse_voc_xml(frame.annotation)
    if others:
        problems.note("objects of other classes left out", others)
    rgb = read_color(frame.visible)
    thermal = read_grey(frame.infrared)
    h, w = rgb.shape[:2]
    if thermal.shape[:2] != (h, w):
        raise bad(frame.infrared, f"infrared image is {thermal.shape[1]}x{thermal.shape[0]} "
                  f"but its visible partner is {w}x{h}")
    if (ann_w, ann_h) != (w, h):
        raise bad(frame.annotation, f"<size> says {ann_w}x{ann_h} but the image "
                  f"{frame.visible.name} is {w}x{h}")
    size = options.size or (w, h)
    sx, sy = size[0] / w, size[1] / h
    people = []
    for obj in objects:
        clipped = clip_box(obj.box, w, h)
        if clipped is None:
            problems.note("boxes outside the image dropped")
            continue
        if clipped != obj.box:
            problems.note("boxes clipped at the image border")
        people.append(Person(box=scale_box(clipped, sx, sy), ignore=obj.difficult,
                             truncated=clipped != obj.box,
                             extra={"difficult": obj.difficult,
                                    "source": f"{frame.annotation.name}: object {obj.index}"}))
    images = {"rgb": resize_image(rgb, size, nearest=False),
              "thermal": resize_image(thermal, size, nearest=False)}
    return Frame(source_id=f"{frame.release_split}/{frame.name}", sequence=sequence,
                 frame_index=index, split=split, timestamp=None, images=images, people=people,
                 condition=CONDITION, extra={"release_split": frame.release_split})


def convert_llvip(src: str | Path, dst: str | Path, *, options: LLVIPOptions, overwrite: bool,
                  problems: ProblemLog, progress: bool = True) -> ConversionSummary:
    """Convert the LLVIP folder ``src`` into the project dataset ``dst``."""
    src, dst = Path(src), Path(dst)
    if not src.is_dir():
        raise AdafuseError(f"{src}: no such dataset folder")
    check_output(dst, overwrite=overwrite, sources=(src,))
    frames = scan_llvip(src, problems=problems)
    placement = llvip_splits(frames, options=options)
    check_splits(Counter(s for s, _, _ in placement.values()), src)
    o = options
    config = {"converter": CONVERTER, "source": str(src.resolve()),
              "options": {**asdict(o), "size": None if o.size is None else list(o.size)}}
    modalities = {"rgb": "png, 8-bit RGB (the visible camera)",
                  "thermal": "png, 8-bit grey LWIR as released"}
    def load(f: LLVIPFrame) -> Frame:
        split, sequence, index = placement[f.name]
        return load_llvip_frame(f, split=split, sequence=sequence, index=index, options=o,
                                problems=problems)

    with DatasetWriter(out=dst, overwrite=overwrite, modalities=modalities, config=config,
                       sources=(src,)) as writer:
        return convert_frames(
            items=frames, load=load, writer=writer, problems=problems, progress=progress,
            desc="llvip", where=src, finish=dict(
                description="LLVIP visible-infrared pairs (Jia et al. 2021), converted by "
                            "adafuse",
                info={"source": str(src.resolve())},
                ignore_policy="objects marked difficult are ignored; every other person "
                              "counts",
                split_protocol=f"the release's train and test; val: {o.val_fraction:g} of the "
                               f"train blocks of {o.val_block} consecutive names, drawn with "
                               f"seed {o.val_seed}"))
