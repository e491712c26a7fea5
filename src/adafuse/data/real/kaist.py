"""KAIST Multispectral Pedestrian (Hwang et al., CVPR 2015) -> the project's dataset format.

Source layout (the release, docs/datasets.md "KAIST"):

    SRC/images/setXX/VYYY/visible/IZZZZZ.jpg   colour, 640x512
    SRC/images/setXX/VYYY/lwir/IZZZZZ.jpg      thermal (LWIR), the same size, registered
    SRC/annotations/setXX/VYYY/IZZZZZ.txt      bbGt version 3 text (below)

An annotation file (Piotr Dollar's toolbox format, version 3) has the header line
``% bbGt version=3`` and then one object per line, 12 whitespace-separated fields:
``label x y w h occ vx vy vw vh ign ang``: the label (``person``, ``people``, ``person?``,
``cyclist``), the box's left, top, width and height in pixels (edges: it covers x .. x + w),
the occlusion level (KAIST: 0 none, 1 partial, 2 heavy), the visible part's box, an ignore flag
and an angle (unused).

Conversion:

* sets 00-05 are the training sets, 06-11 the test sets (the release's split); day sets are
  00-02 and 06-08, night sets 03-05 and 09-11: each frame's condition label is ``day`` or
  ``night``.
* ``test_every`` (``train_every``) keeps the frames whose number n has (n + 1) divisible by it,
  frames 19, 39, 59, ... for 20: the sampling rule of the Caltech toolbox, which gives the
  standard 2,252-frame test subset ("test-all-20") for 20.
* the validation split (training stage 2) is carved from the training sets by whole video:
  ``val_videos``, by default the last video of the last day training set and the last video of
  the last night training set, each only where its condition keeps another training video.
* the "reasonable" protocol, as the field's evaluation toolbox applies it: a ``person`` counts
  when its box is at least ``min_height`` (55) pixels tall, its occlusion is none or partial,
  its ignore flag is 0 and its box lies at least ``border`` (5) pixels inside the image; every
  other object (``people``, ``person?``, ``cyclist``, smaller, heavily occluded, at the
  border) is kept as an ignored box (no reward, no penalty). The rule is applied to the box as
  annotated; the stored box is then clipped to the image.
* ``annotations``: a replacement annotation folder of the same format (the sanitized training
  and improved test annotations), as ``setXX/VYYY/IZZZZZ.txt`` or flat
  ``setXX_VYYY_IZZZZZ.txt``; frames it has no file for are left out (those sets annotate a
  subset of the frames) and counted in the summary.
* images are kept at their size; the thermal image is stored as 8-bit grey
  (``thermal/<seq>/<frame>.png``).
"""

from __future__ import annotations

import re
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path

from adafuse.core.errors import AdafuseError
from adafuse.data.real.geometry import Box, clip_box
from adafuse.data.real.problems import ProblemLog, bad, finite_number, read_color, read_grey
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
    "BBGT_HEADER",
    "DAY_SETS",
    "IMAGE_SIZE",
    "KaistFrame",
    "KaistObject",
    "KaistOptions",
    "convert_kaist",
    "default_val_videos",
    "is_reasonable",
    "kaist_condition",
    "kaist_split",
    "load_kaist_frame",
    "parse_bbgt",
    "resolve_val_videos",
    "scan_kaist",
]

CONVERTER = "adafuse.convert.kaist"
BBGT_HEADER = "% bbGt version=3"
LABELS = ("person", "people", "person?", "cyclist")
IMAGE_SIZE = (640, 512)  # (width, height) of the release's images
TRAIN_SETS = tuple(range(0, 6))
TEST_SETS = tuple(range(6, 12))
DAY_SETS = (0, 1, 2, 6, 7, 8)
OCCLUSION_NAMES = ("none", "partial", "heavy")
_SET = re.compile(r"^set(\d\d)$")
_VIDEO = re.compile(r"^V(\d\d\d)$")
_FRAME = re.compile(r"^I(\d{5})$")
_VERSION = re.compile(r"^%\s*bbGt\s+version\s*=\s*(\S+)\s*$")


@dataclass(frozen=True)
class KaistOptions:
    """Conversion settings.

    Attributes:
        annotations: replacement annotation folder (None: SRC/annotations).
        test_every: keep test frames n with (n + 1) % test_every == 0 (1: every frame; 20:
            the standard test subset).
        train_every: the same for the training sets (val included).
        val_videos: ``setXX/VYYY`` videos of the training sets forming the validation split;
            None: `default_val_videos`.
        min_height: reasonable protocol: smallest counted box height in pixels.
        border: reasonable protocol: counted boxes lie at least this many pixels inside the
            image (the toolbox's x range [5, W - 5], y range [5, H - 5]).
    """

    annotations: Path | None = None
    test_every: int = 1
    train_every: int = 1
    val_videos: tuple[str, ...] | None = None
    min_height: float = 55.0
    border: float = 5.0


@dataclass(frozen=True)
class KaistObject:
    """One object line of a bbGt file. ``box`` is (x1, y1, x2, y2) pixel edges from
    ``x y w h``; ``occlusion`` 0 none, 1 partial, 2 heavy."""

    label: str
    box: Box
    occlusion: int
    ignore_flag: bool
    line: int


@dataclass(frozen=True)
class KaistFrame:
    """One visible frame with its thermal partner and annotation file."""

    set_id: int
    video: str  # "V000"
    number: int  # the frame's number n of IZZZZZ
    visible: Path
    lwir: Path
    annotation: Path

    @property
    def name(self) -> str:
        return f"set{self.set_id:02d}/{self.video}/I{self.number:05d}"

    @property
    def video_name(self) -> str:
        return f"set{self.set_id:02d}/{self.video}"

    @property
    def sequence(self) -> str:
        return f"set{self.set_id:02d}_{self.video}"


def kaist_condition(set_id: int) -> str:
    """``day`` for sets 00-02 and 06-08, ``night`` for the others."""
    return "day" if set_id in DAY_SETS else "night"


def parse_bbgt(path: str | Path) -> list[KaistObject]:
    """Read one bbGt version 3 annotation file (module docstring).

    Raises BadInputError naming the file and line for a file that is not UTF-8 text, a missing
    header, another bbGt version, a line without 12 fields, an unknown label, a field that is
    not a number, a box of zero or negative size, an occlusion other than 0, 1, 2 or an ignore
    flag other than 0, 1. A file with the header only is a frame without people.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise bad(path, f"not UTF-8 text (byte {exc.start})") from None
    except OSError as exc:
        raise bad(path, f"cannot read ({exc.strerror})") from None
    lines = text.splitlines()
    if not lines:
        raise bad(path, f"empty file; expected the header {BBGT_HEADER!r}", 1)
    version = _VERSION.match(lines[0].strip())
    if version is None:
        raise bad(path, f"expected the header {BBGT_HEADER!r}, got {lines[0].strip()[:40]!r}",
                  1)
    if version.group(1) != "3":
        raise bad(path, f"bbGt version={version.group(1)}; only version 3 (12 fields per "
                  "object) is read", 1)
    objects = []
    for lineno, raw in enumerate(lines[1:], start=2):
        tokens = raw.split()
        if not tokens:
            continue
        if len(tokens) != 12:
            raise bad(path, f"expected 12 fields (label x y w h occ vx vy vw vh ign ang), got "
                      f"{len(tokens)}", lineno)
        label = tokens[0]
        if label not in LABELS:
            raise bad(path, f"unknown label {label!r}; expected one of {', '.join(LABELS)}",
                      lineno)
        x, y, w, h = (finite_number(t, name, path, lineno)
                      for t, name in zip(tokens[1:5], ("x", "y", "w", "h"), strict=True))
        if w <= 0 or h <= 0:
            kind = "negative" if min(w, h) < 0 else "zero"
            raise bad(path, f"box has {kind} size (w {w:g}, h {h:g})", lineno)
        occ = finite_number(tokens[5], "occlusion", path, lineno)
        if occ not in (0.0, 1.0, 2.0):
            raise bad(path, f"occlusion must be 0 (none), 1 (partial) or 2 (heavy), got "
                      f"{tokens[5]!r}", lineno)
        for t, name in zip(tokens[6:10], ("vx", "vy", "vw", "vh"), strict=True):
            finite_number(t, name, path, lineno)
        ign = finite_number(tokens[10], "ignore flag", path, lineno)
        if ign not in (0.0, 1.0):
            raise bad(path, f"ignore flag must be 0 or 1, got {tokens[10]!r}", lineno)
        finite_number(tokens[11], "angle", path, lineno)
        objects.append(KaistObject(label=label, box=(x, y, x + w, y + h), occlusion=int(occ),
                                   ignore_flag=ign == 1.0, line=lineno))
    return objects


def is_reasonable(obj: KaistObject, *, width: int, height: int, min_height: float,
                  border: float) -> bool:
    """Whether ``obj`` counts under the reasonable protocol (module docstring) in a
    ``width`` x ``height`` image."""
    x1, y1, x2, y2 = obj.box
    return (obj.label == "person" and not obj.ignore_flag and obj.occlusion <= 1
            and y2 - y1 >= min_height and x1 >= border and y1 >= border
            and x2 <= width - border and y2 <= height - border)


def _annotation_file(folder: Path, set_id: int, video: str, number: int,
                     flat: bool) -> Path:
    if flat:
        return folder / f"set{set_id:02d}_{video}_I{number:05d}.txt"
    return folder / f"set{set_id:02d}" / video / f"I{number:05d}.txt"


def scan_kaist(src: str | Path, *, options: KaistOptions, problems: ProblemLog
               ) -> list[KaistFrame]:
    """The frames of ``src`` kept by the sampling options, sorted by set, video and number.

    A visible frame without its lwir partner or its annotation file (in the source folder) is
    reported to ``problems`` and left out; with a replacement annotation folder, frames it has
    no file for are left out and counted (``problems.notes``). Raises AdafuseError where the
    layout is not KAIST's."""
    src = Path(src)
    images = src / "images"
    if not images.is_dir():
        raise AdafuseError(f"{images}: no such folder; is {src} the KAIST dataset folder "
                           "(images/setXX/VYYY/{visible,lwir}/, annotations/)?")
    ann_root = Path(options.annotations) if options.annotations is not None else (
        src / "annotations")
    if not ann_root.is_dir():
        raise AdafuseError(f"{ann_root}: no such annotation folder")
    replacement = options.annotations is not None
    flat = replacement and not any(_SET.match(p.name) for p in ann_root.iterdir()
                                   if p.is_dir())
    frames: list[KaistFrame] = []
    set_dirs = sorted(p for p in images.iterdir() if p.is_dir() and _SET.match(p.name))
    if not set_dirs:
        raise AdafuseError(f"{images}: no set folders set00, set01, ...")
    for set_dir in set_dirs:
        set_id = int(_SET.match(set_dir.name).group(1))
        if set_id not in TRAIN_SETS + TEST_SETS:
            problems.report(bad(set_dir, "not a set of the release (set00-set11)"))
            continue
        for video_dir in sorted(p for p in set_dir.iterdir()
                                if p.is_dir() and _VIDEO.match(p.name)):
            every = options.test_every if set_id in TEST_SETS else options.train_every
            visible_dir, lwir_dir = video_dir / "visible", video_dir / "lwir"
            if not visible_dir.is_dir():
                problems.report(bad(video_dir, "no visible/ folder"))
                continue
            for visible in sorted(visible_dir.glob("*.jpg")):
                m = _FRAME.match(visible.stem)
                if m is None:
                    problems.report(bad(visible, "name is not IZZZZZ.jpg (e.g. I00019.jpg)"))
                    continue
                number = int(m.group(1))
                if (number + 1) % every != 0:
                    continue
                lwir = lwir_dir / visible.name
                if not lwir.is_file():
                    problems.report(bad(visible, f"no lwir partner: {lwir.relative_to(src)} "
                                        "is missing"))
                    continue
                annotation = _annotation_file(ann_root, set_id, video_dir.name, number, flat)
                if not annotation.is_file():
                    if replacement:
                        problems.note("frames without a replacement annotation left out")
                    else:
                        problems.report(bad(visible, f"no annotation file "
                                            f"{annotation.relative_to(src)}"))
                    continue
                frames.append(KaistFrame(set_id=set_id, video=video_dir.name, number=number,
                                         visible=visible, lwir=lwir, annotation=annotation))
    return frames


def default_val_videos(frames: list[KaistFrame]) -> tuple[str, ...]:
    """The validation videos of the default rule: per condition (day, night), the last video
    of the last training set of that condition, where the condition has another training
    video left."""
    out = []
    for condition in ("day", "night"):
        videos = sorted({(f.set_id, f.video) for f in frames
                         if f.set_id in TRAIN_SETS and kaist_condition(f.set_id) == condition})
        if len(videos) >= 2:
            set_id, video = videos[-1]
            out.append(f"set{set_id:02d}/{video}")
    return tuple(out)


def kaist_split(frame: KaistFrame, val_videos: tuple[str, ...]) -> str:
    """``test`` for sets 06-11, ``val`` for the validation videos, else ``train``."""
    if frame.set_id in TEST_SETS:
        return "test"
    return "val" if frame.video_name in val_videos else "train"


def load_kaist_frame(frame: KaistFrame, *, split: str, options: KaistOptions,
                     problems: ProblemLog) -> Frame:
    """Read, check and convert one frame (module docstring). Raises BadInputError for a bad
    annotation file, an unreadable or truncated image and a thermal image whose size differs
    from the visible one's."""
    objects = parse_bbgt(frame.annotation)
    rgb = read_color(frame.visible)
    thermal = read_grey(frame.lwir)
    h, w = rgb.shape[:2]
    if thermal.shape[:2] != (h, w):
        raise bad(frame.lwir, f"thermal image is {thermal.shape[1]}x{thermal.shape[0]} but "
                  f"its visible partner is {w}x{h}")
    if thermal.dtype != rgb.dtype:  # 16-bit lwir: stored as is, the encoder normalises it
        problems.note("16-bit thermal images")
    people = []
    for obj in objects:
        clipped = clip_box(obj.box, w, h)
        if clipped is None:
            problems.note("boxes outside the image dropped")
            continue
        if clipped != obj.box:
            problems.note("boxes clipped at the image border")
        people.append(Person(
            box=clipped, truncated=clipped != obj.box,
            ignore=not is_reasonable(obj, width=w, height=h, min_height=options.min_height,
                                     border=options.border),
            extra={"label": obj.label, "occlusion": OCCLUSION_NAMES[obj.occlusion],
                   "ignore_flag": obj.ignore_flag,
                   "source": f"{frame.annotation.name}:{obj.line}"}))
    return Frame(source_id=frame.name, sequence=frame.sequence, frame_index=frame.number,
                 split=split, timestamp=frame.number / 20.0,
                 images={"rgb": rgb, "thermal": thermal}, people=people,
                 condition=kaist_condition(frame.set_id),
                 extra={"set": f"set{frame.set_id:02d}", "video": frame.video})


def resolve_val_videos(frames: list[KaistFrame], options: KaistOptions) -> tuple[str, ...]:
    """``options.val_videos`` checked against the training videos found, or the default."""
    if options.val_videos is None:
        return default_val_videos(frames)
    found = {f.video_name for f in frames if f.set_id in TRAIN_SETS}
    for video in options.val_videos:
        if video not in found:
            raise AdafuseError(f"--val-videos {video}: not a training video of this dataset "
                               f"(sets 00-05 have {', '.join(sorted(found)) or 'none'})")
    return tuple(options.val_videos)


def convert_kaist(src: str | Path, dst: str | Path, *, options: KaistOptions, overwrite: bool,
                  problems: ProblemLog, progress: bool = True) -> ConversionSummary:
    """Convert the KAIST folder ``src`` into the project dataset ``dst``."""
    src, dst = Path(src), Path(dst)
    for name in ("test_every", "train_every"):
        if getattr(options, name) < 1:
            raise AdafuseError(f"--{name.replace('_', '-')} must be at least 1")
    if not src.is_dir():
        raise AdafuseError(f"{src}: no such dataset folder")
    check_output(dst, overwrite=overwrite, sources=(src,))
    frames = scan_kaist(src, options=options, problems=problems)
    val_videos = resolve_val_videos(frames, options)
    split_of = {f.name: kaist_split(f, val_videos) for f in frames}
    check_splits(Counter(split_of.values()), src)
    config = {"converter": CONVERTER, "source": str(src.resolve()),
              "options": {**asdict(options), "annotations": None if options.annotations is None
                          else str(Path(options.annotations).resolve()),
                          "val_videos": list(val_videos)}}
    modalities = {"rgb": "png, 8-bit RGB (the visible camera)",
                  "thermal": "png, 8-bit grey LWIR as released (16-bit raw where given)"}
    o = options
    with DatasetWriter(out=dst, overwrite=overwrite, modalities=modalities, config=config,
                       sources=(src,)) as writer:
        return convert_frames(
            items=frames, writer=writer, problems=problems, progress=progress, desc="kaist",
            where=src, load=lambda f: load_kaist_frame(f, split=split_of[f.name], options=o,
                                                       problems=problems),
            finish=dict(
                description="KAIST Multispectral Pedestrian (Hwang et al. 2015), converted by "
                            "adafuse" + (f"; annotations from {o.annotations}"
                                         if o.annotations else ""),
                info={"source": str(src.resolve()), "capture_fps": 20,
                      "frame_steps": {s: (o.test_every if s[3:5] >= "06" else o.train_every)
                                      for s in sorted({f.sequence for f in frames})}},
                ignore_policy=f"reasonable: person, height >= {o.min_height:g} px, occlusion "
                              f"none or partial, ignore flag 0, at least {o.border:g} px inside "
                              "the image; people, person?, cyclist and every other person "
                              "ignored",
                split_protocol=f"sets 00-05 train, 06-11 test (every {o.test_every}: frames n "
                               f"with (n + 1) % {o.test_every} == 0); val videos "
                               f"{', '.join(val_videos) or 'none'}"))

