"""RGB-D People, Unihall (Spinello & Arras 2011) -> the project's dataset format.

Source layout (METHOD.md, "Datasets"), e.g. ``mensa_seq0_1.1/``:

    SRC/rgb/<name>.ppm                 8-bit colour, 640x480 stored landscape
    SRC/depth/<name>.pgm               16-bit raw Kinect disparity with swapped bytes
    SRC/track_annotations/<track>.txt  ``#`` comment lines, then per line: image name,
                                       timestamp, depth box x y w h, RGB box x y w h,
                                       visibility (1 fully visible, 0 not or partially)

``<name>`` is ``seq0_<4-digit frame>_<camera 0|1|2>``: three Kinects mounted vertically, each
its own sequence ``seq0_cam<camera>`` here.

Conversion:

* depth: the PGM's 16-bit values byte-swapped (``swap_bytes``) give the disparity d; metres =
  8 x 0.075 x 594.21 / (1084 - d), stored as millimetres rounded to the nearest; d = 0 or
  d >= 1084 (invalid readings) and depths beyond 65.535 m (what 16 bits hold) become 0, the
  format's "no reading".
* boxes: ``x y w h`` covering pixels x .. x + w - 1, i.e. edges (x, y, x + w, y + h), clipped
  to the image (boxes may extend past it); a box with nothing inside is left out. The RGB box
  is the annotation's ``bbox`` by default (``boxes="depth"``: the depth box); both are kept as
  ``bbox_rgb`` and ``bbox_depth``. The distance is the median depth in the depth box's torso.
* visibility 0 -> ``ignore`` (no-reward-no-penalty, the paper's protocol).
* rotation (``rotate``): images and boxes turned by 90 degrees so people stand upright.
* splits, the paper's protocol: per camera, ``train`` random frames for training and ``test``
  others for testing, drawn with ``split_seed`` (5 seeds, 5 splits); ``val`` of the training
  frames are carved out as the validation split of training stage 2; frames in neither are
  split ``unused`` (kept: they are the previous frames optical flow needs).
"""

from __future__ import annotations

import re
from collections import defaultdict
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from adafuse.core.errors import AdafuseError
from adafuse.data.real.geometry import (
    ROTATIONS,
    Box,
    box_distance_m,
    clip_box,
    rotate_box,
    rotate_image,
    rotated_size,
    xywh_to_xyxy,
    xyxy_to_xywh,
)
from adafuse.data.real.problems import (
    BadInputError,
    ProblemLog,
    bad,
    finite_number,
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

__all__ = [
    "FIELDS",
    "RGBDPeopleFrame",
    "RGBDPeopleOptions",
    "TrackBox",
    "convert_rgbd_people",
    "disparity_to_mm",
    "load_rgbd_people_frame",
    "parse_track_file",
    "parse_track_line",
    "random_splits",
    "scan_rgbd_people",
]

CONVERTER = "adafuse.convert.rgbd-people"
# Kinect disparity -> depth (METHOD.md): metres = DISPARITY_NUMERATOR / (DISPARITY_OFFSET - d).
DISPARITY_NUMERATOR = 8 * 0.075 * 594.21
DISPARITY_OFFSET = 1084
# Third-party intrinsics of the colour camera at 640x480 (landscape, as stored).
INTRINSICS_640 = {"fx": 594.21, "fy": 591.04, "cx": 339.31, "cy": 242.74}
FIELDS = ("image name", "timestamp", "depth x", "depth y", "depth w", "depth h", "rgb x",
          "rgb y", "rgb w", "rgb h", "visibility")
_NAME = re.compile(r"^(?P<seq>[A-Za-z0-9]+)_(?P<frame>\d+)_(?P<camera>\d+)$")


@dataclass(frozen=True)
class RGBDPeopleOptions:
    """Conversion settings.

    Attributes:
        rotate: ``cw``, ``ccw`` (90 degrees) or ``none``.
        boxes: which annotated box becomes ``bbox``: ``rgb`` or ``depth``.
        swap_bytes: byte-swap the PGM values before converting disparity (the release's
            files need it).
        split_seed: seed of the random split (the paper averages 5 splits).
        train_per_camera, val_per_camera, test_per_camera: frames per camera; val frames are
            taken from the train frames (so train keeps train - val).
    """

    rotate: str = "cw"
    boxes: str = "rgb"
    swap_bytes: bool = True
    split_seed: int = 0
    train_per_camera: int = 700
    val_per_camera: int = 100
    test_per_camera: int = 300


@dataclass(frozen=True)
class TrackBox:
    """One annotation line. Boxes are ``(x, y, w, h)`` as written (pixels of the stored,
    landscape image)."""

    image: str
    timestamp: float
    depth_box: tuple[float, float, float, float]
    rgb_box: tuple[float, float, float, float]
    visible: bool
    track_id: int
    path: Path
    line: int


@dataclass(frozen=True)
class RGBDPeopleFrame:
    """One frame found in ``rgb/`` with its depth file."""

    name: str
    sequence: str
    camera: int
    frame_number: int
    rgb: Path
    depth: Path


def disparity_to_mm(disparity: np.ndarray) -> np.ndarray:
    """Kinect raw disparity -> (H, W) uint16 millimetres, 0 = no reading.

    metres = 8 x 0.075 x 594.21 / (1084 - d) (e.g. d = 1000 -> 4.2444 m -> 4244 mm); invalid
    where d = 0 or d >= 1084, and where the depth exceeds 65535 mm.
    """
    d = np.asarray(disparity).astype(np.float64)
    valid = (d > 0) & (d < DISPARITY_OFFSET)
    with np.errstate(divide="ignore", invalid="ignore"):
        mm = np.where(valid, 1000.0 * DISPARITY_NUMERATOR / (DISPARITY_OFFSET - d), 0.0)
    mm = np.rint(mm)
    mm[mm > 65535] = 0
    return mm.astype(np.uint16)


def _strip_ext(name: str) -> str:
    for ext in (".ppm", ".pgm", ".png"):
        if name.lower().endswith(ext):
            return name[: -len(ext)]
    return name


def parse_track_line(text: str, *, path: str | Path = "<string>", line: int = 1,
                     track_id: int = 0) -> TrackBox | None:
    """Parse one line of a track annotation file; None for a blank or ``#`` comment line.

    Fields (whitespace or commas between them): image name, timestamp, depth box x y w h, RGB
    box x y w h, visibility 0/1. Raises BadInputError naming ``path`` and ``line`` for a wrong
    number of fields, a field that is not a number, a non-finite value, a box of negative or
    zero size, or a visibility other than 0 or 1.
    """
    stripped = text.strip()
    if not stripped or stripped.startswith("#"):
        return None
    tokens = [t for t in re.split(r"[\s,]+", stripped) if t]
    if len(tokens) != len(FIELDS):
        raise bad(path, f"expected {len(FIELDS)} fields (image name, timestamp, depth box "
                  f"x y w h, RGB box x y w h, visibility), got {len(tokens)}", line)
    values = [finite_number(token, name, path, line)
              for name, token in zip(FIELDS[1:], tokens[1:], strict=True)]
    timestamp, depth_box, rgb_box, vis = values[0], values[1:5], values[5:9], values[9]
    for which, (_, _, w, h) in (("depth", depth_box), ("RGB", rgb_box)):
        if w < 0 or h < 0:
            raise bad(path, f"{which} box has negative size (w {w:g}, h {h:g})", line)
        if w == 0 or h == 0:
            raise bad(path, f"{which} box has zero size (w {w:g}, h {h:g})", line)
    if vis not in (0.0, 1.0):
        raise bad(path, f"visibility must be 0 or 1, got {tokens[-1]!r}", line)
    return TrackBox(image=_strip_ext(tokens[0]), timestamp=timestamp,
                    depth_box=tuple(depth_box), rgb_box=tuple(rgb_box), visible=vis == 1.0,
                    track_id=track_id, path=Path(path), line=line)


def parse_track_file(path: str | Path, *, track_id: int,
                     problems: ProblemLog) -> tuple[list[TrackBox], set[str]]:
    """All boxes of one track file, and the names of frames with a bad line (reported to
    ``problems``; with --skip-bad those frames are left out, rather than kept with a person
    missing)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise AdafuseError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    except OSError as exc:
        raise AdafuseError(f"{path}: cannot read ({exc.strerror})") from None
    boxes, bad_frames = [], set()
    for lineno, raw in enumerate(text.splitlines(), start=1):
        try:
            tb = parse_track_line(raw, path=path, line=lineno, track_id=track_id)
        except BadInputError as exc:
            problems.report(exc)
            first = raw.strip().split()[0] if raw.strip() else ""
            bad_frames.add(_strip_ext(first.rstrip(",")))
            continue
        if tb is not None:
            boxes.append(tb)
    return boxes, bad_frames


def scan_rgbd_people(src: str | Path, *, problems: ProblemLog
                     ) -> tuple[list[RGBDPeopleFrame], dict[str, list[TrackBox]]]:
    """The frames of ``src`` (sorted by camera, then frame number) and their boxes by frame
    name. A badly named or depth-less rgb file, a bad annotation line and an annotation of an
    image that does not exist are reported to ``problems``; their frames are left out."""
    src = Path(src)
    if not src.is_dir():
        raise AdafuseError(f"{src}: no such dataset folder")
    rgb_dir, depth_dir, ann_dir = src / "rgb", src / "depth", src / "track_annotations"
    for folder in (rgb_dir, depth_dir, ann_dir):
        if not folder.is_dir():
            inner = [p for p in src.iterdir() if p.is_dir() and (p / folder.name).is_dir()]
            hint = f"; did you mean {inner[0]}?" if len(inner) == 1 else ""
            raise AdafuseError(f"{folder}: no such folder{hint}")
    frames: list[RGBDPeopleFrame] = []
    for rgb in sorted(rgb_dir.glob("*.ppm")):
        m = _NAME.match(rgb.stem)
        if m is None:
            problems.report(bad(rgb, "name is not <sequence>_<frame>_<camera> "
                                "(e.g. seq0_0001_0.ppm)"))
            continue
        depth = depth_dir / f"{rgb.stem}.pgm"
        if not depth.is_file():
            problems.report(bad(rgb, f"frame {rgb.stem} has no depth image depth/{depth.name}"))
            continue
        frames.append(RGBDPeopleFrame(
            name=rgb.stem, sequence=f"{m.group('seq')}_cam{int(m.group('camera'))}",
            camera=int(m.group("camera")), frame_number=int(m.group("frame")), rgb=rgb,
            depth=depth))
    if not frames:
        raise AdafuseError(f"{rgb_dir}: no frames (<name>.ppm with depth/<name>.pgm)")
    names = {f.name for f in frames}
    boxes: dict[str, list[TrackBox]] = defaultdict(list)
    bad_frames: set[str] = set()
    track_files = sorted(ann_dir.glob("*.txt"))
    if not track_files:
        raise AdafuseError(f"{ann_dir}: no track annotation files (*.txt)")
    for track_id, path in enumerate(track_files, start=1):
        found, bad_here = parse_track_file(path, track_id=track_id, problems=problems)
        bad_frames |= bad_here
        for tb in found:
            if tb.image not in names:
                problems.report(bad(path, f"image {tb.image} has no rgb/{tb.image}.ppm with "
                                    "its depth image", tb.line))
                continue
            boxes[tb.image].append(tb)
    frames = [f for f in frames if f.name not in bad_frames]
    frames.sort(key=lambda f: (f.camera, f.frame_number, f.name))
    return frames, dict(boxes)


def random_splits(frames: list[RGBDPeopleFrame], *, seed: int, train: int, val: int,
                  test: int) -> dict[str, str]:
    """Frame name -> split, the paper's protocol: per camera, ``train`` frames drawn at
    random for training, ``test`` others for testing, ``val`` of the training frames carved out
    as ``val`` (train keeps ``train - val``), the rest ``unused``. The draw depends only on
    ``seed``, the camera and the sorted frame names."""
    if val >= train:
        raise AdafuseError(f"--val-per-camera ({val}) must be smaller than "
                           f"--train-per-camera ({train})")
    by_camera: dict[int, list[str]] = defaultdict(list)
    for f in frames:
        by_camera[f.camera].append(f.name)
    out = {}
    for camera in sorted(by_camera):
        names = sorted(by_camera[camera])
        if len(names) < train + test:
            raise AdafuseError(
                f"camera {camera} has {len(names)} frames, fewer than --train-per-camera "
                f"{train} + --test-per-camera {test}")
        rng = np.random.default_rng(np.random.SeedSequence([seed, camera]))
        order = rng.permutation(len(names))
        for rank, i in enumerate(order):
            if rank < val:
                out[names[i]] = "val"
            elif rank < train:
                out[names[i]] = "train"
            elif rank < train + test:
                out[names[i]] = "test"
            else:
                out[names[i]] = "unused"
    return out


def _transform(box_xywh: tuple[float, float, float, float], width: int, height: int,
               rotate: str) -> tuple[Box | None, bool]:
    """(clipped and rotated box or None, whether clipping changed it)."""
    full = xywh_to_xyxy(box_xywh)
    clipped = clip_box(full, width, height)
    if clipped is None:
        return None, True
    return rotate_box(clipped, width, height, rotate), clipped != full


def load_rgbd_people_frame(frame: RGBDPeopleFrame, boxes: list[TrackBox], *, split: str,
                           options: RGBDPeopleOptions, problems: ProblemLog) -> Frame:
    """Read, check and convert one frame (module docstring). Raises BadInputError for an
    unreadable or truncated image, a depth image that is not 16-bit single-channel, and a
    depth image whose size differs from the colour image's."""
    rgb = read_color(frame.rgb)
    raw = read_depth16(frame.depth)
    h, w = rgb.shape[:2]
    if raw.shape != (h, w):
        raise bad(frame.depth, f"depth is {raw.shape[1]}x{raw.shape[0]} but the colour image "
                  f"{frame.rgb.name} is {w}x{h}")
    disparity = raw.byteswap() if options.swap_bytes else raw
    depth = rotate_image(disparity_to_mm(disparity), options.rotate)
    people = []
    timestamp = None
    for tb in boxes:
        timestamp = tb.timestamp if timestamp is None else timestamp
        rgb_box, rgb_cut = _transform(tb.rgb_box, w, h, options.rotate)
        depth_box, depth_cut = _transform(tb.depth_box, w, h, options.rotate)
        main, cut = (rgb_box, rgb_cut) if options.boxes == "rgb" else (depth_box, depth_cut)
        if main is None:
            problems.note("boxes outside the image dropped")
            continue
        extra = {"visible": tb.visible, "source": f"{tb.path.name}:{tb.line}",
                 "bbox_rgb": _xywh(rgb_box), "bbox_depth": _xywh(depth_box)}
        distance = 0.0 if depth_box is None else box_distance_m(depth, depth_box)
        people.append(Person(box=main, ignore=not tb.visible, truncated=cut,
                             track_id=tb.track_id, distance_m=distance, extra=extra))
    images = {"rgb": rotate_image(rgb, options.rotate), "depth": depth}
    return Frame(source_id=frame.name, sequence=frame.sequence, frame_index=frame.frame_number,
                 split=split, timestamp=timestamp, images=images, people=people,
                 extra={"camera": frame.camera})


def _xywh(box: Box | None) -> list[float] | None:
    return None if box is None else [round(float(v), 3) for v in xyxy_to_xywh(box)]


def _intrinsics(out_width: int, out_height: int, rotate: str) -> dict[str, float | str]:
    """The colour camera's intrinsics for the written (rotated) images."""
    width, height = rotated_size(out_width, out_height, rotate)  # as stored
    k = {key: v * width / 640.0 for key, v in INTRINSICS_640.items()}
    if rotate == "cw":  # (x, y) -> (height - y, x)
        k = {"fx": k["fy"], "fy": k["fx"], "cx": height - k["cy"], "cy": k["cx"]}
    elif rotate == "ccw":  # (x, y) -> (y, width - x)
        k = {"fx": k["fy"], "fy": k["fx"], "cx": k["cy"], "cy": width - k["cx"]}
    return {"width": out_width, "height": out_height, **{key: round(v, 3) for key, v in k.items()},
            "source": "third-party calibration of the colour camera (METHOD.md)"}


def convert_rgbd_people(src: str | Path, dst: str | Path, *, options: RGBDPeopleOptions,
                        overwrite: bool, problems: ProblemLog,
                        progress: bool = True) -> ConversionSummary:
    """Convert the RGB-D People folder ``src`` (the one holding rgb/, depth/,
    track_annotations/) into the project dataset ``dst``."""
    src, dst = Path(src), Path(dst)
    if options.rotate not in ROTATIONS:
        raise AdafuseError(f"--rotate must be one of {', '.join(ROTATIONS)}, got "
                           f"{options.rotate!r}")
    if options.boxes not in ("rgb", "depth"):
        raise AdafuseError(f"--boxes must be rgb or depth, got {options.boxes!r}")
    if not src.is_dir():
        raise AdafuseError(f"{src}: no such dataset folder")
    check_output(dst, overwrite=overwrite, sources=(src,))
    frames, boxes = scan_rgbd_people(src, problems=problems)
    split_of = random_splits(frames, seed=options.split_seed, train=options.train_per_camera,
                             val=options.val_per_camera, test=options.test_per_camera)
    modalities = {"rgb": "png, 8-bit RGB",
                  "depth": "png, 16-bit millimetres from Kinect disparity, 0 = no reading"}
    config = {"converter": CONVERTER, "source": str(src.resolve()), "options": asdict(options)}
    with DatasetWriter(out=dst, overwrite=overwrite, modalities=modalities, config=config,
                       sources=(src,)) as writer:
        write_frames(items=frames, writer=writer, problems=problems, progress=progress,
                     desc="rgbd-people",
                     load=lambda f: load_rgbd_people_frame(f, boxes.get(f.name, []),
                                                           split=split_of[f.name],
                                                           options=options, problems=problems))
        o = options
        first = writer.images[0] if writer.images else {"width": 640, "height": 480}
        summary = writer.finish(
            description="RGB-D People, Unihall (Spinello & Arras 2011), converted by adafuse",
            info={"source": str(src.resolve()), "capture_fps": 30,
                  "frame_steps": {s: 1 for s in sorted({f.sequence for f in frames})},
                  "rotate": o.rotate, "boxes": o.boxes},
            intrinsics=_intrinsics(first["width"], first["height"], o.rotate),
            ignore_policy="people not fully visible (visibility 0) are ignored: "
                          "no reward, no penalty",
            split_protocol=f"random frames per camera, seed {o.split_seed}: "
                           f"{o.train_per_camera} train (of which {o.val_per_camera} val), "
                           f"{o.test_per_camera} test, the rest unused")
    summary.skipped = problems.count
    summary.notes.update(problems.notes)
    return summary
