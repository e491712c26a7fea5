"""Frames for ``adafuse detect``: a dataset folder's split, or a plain folder of images.

Dataset folder (it holds ``annotations.json``: InOutDoor-Sim or a converted real dataset):
the frames of one split in sequence order, image ids from the annotations, so the COCO
results can be scored against ``annotations.json``.

Plain folder, for recordings without annotations::

    DIR/rgb/NAME.png     8-bit colour images (.png, .jpg, .jpeg, .bmp)
    DIR/depth/NAME.png   16-bit PNGs in millimetres (0 = no reading), registered to rgb

paired by file name without extension and processed in name order (zero-pad frame numbers:
``000010`` sorts after ``000009``). A name present in only one folder is a frame with the
other sensor missing, and a folder without ``depth/`` (or ``rgb/``) is a recording without
that sensor: MoDE renormalises over what is there. Image ids are 1, 2, ... in name order.

Bad sensor files: `FolderFrame.read_sensors` checks every file it reads and reports, per
sensor, why one cannot be used instead of raising: no such file (a dataset lists it), an
empty, truncated (a PNG without its closing IEND chunk, a JPEG without its end-of-image
marker) or undecodable file, the wrong bit depth (RGB must be 8-bit, depth a single-channel
16-bit PNG) or the wrong size (not the input's frame size, `FrameSource.frame_size`).
``adafuse detect`` runs such a frame without that sensor (`adafuse.deploy.run`).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from adafuse.core.errors import AdafuseError
from adafuse.data.annotations import load_dataset_index
from adafuse.data.real.problems import quiet_opencv

__all__ = ["RGB_SUFFIXES", "FolderFrame", "FrameSource", "SensorFrame", "open_source",
           "read_depth", "read_rgb"]

RGB_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")
SENSORS = ("rgb", "depth")

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"  # the 12-byte IEND chunk every PNG ends with
_JPEG_START, _JPEG_END = b"\xff\xd8", b"\xff\xd9"


def _read_bytes(path: Path, sensor: str) -> bytes:
    """The file's bytes, checked to be complete; AdafuseError naming the file otherwise."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise AdafuseError(f"{path}: no such {sensor} file") from None
    except OSError as exc:
        raise AdafuseError(f"{path}: cannot read the {sensor} file ({exc.strerror or exc})"
                           ) from None
    if not data:
        raise AdafuseError(f"{path}: empty {sensor} file")
    # libpng and libjpeg decode some cut-short files without an error (the missing rows
    # grey); a complete PNG ends with its IEND chunk and a complete JPEG with EOI.
    if data.startswith(_PNG_SIGNATURE) and not data.endswith(_PNG_END):
        raise AdafuseError(f"{path}: truncated {sensor} PNG (no IEND chunk at the end: the "
                           "file was cut short)")
    if data.startswith(_JPEG_START) and not data.rstrip(b"\x00").endswith(_JPEG_END):
        raise AdafuseError(f"{path}: truncated {sensor} JPEG (no end-of-image marker: the "
                           "file was cut short)")
    return data


def _describe(img: np.ndarray) -> str:
    channels = 1 if img.ndim == 2 else img.shape[2]
    return f"{img.dtype.itemsize * 8}-bit {channels}-channel {img.shape[1]}x{img.shape[0]}"


def read_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 BGR from an 8-bit colour (or grey) image file, as OpenCV's
    ``imread(path, IMREAD_COLOR)`` gives it; AdafuseError naming the file and what is wrong
    for a missing, empty, truncated, undecodable or 16-bit file."""
    data = _read_bytes(path, "rgb")
    # IMREAD_COLOR would quietly scale a 16-bit PNG (often a depth image in the wrong
    # folder) to 8 bits: the IHDR chunk's bit-depth byte says what the file holds.
    if data.startswith(_PNG_SIGNATURE) and len(data) > 24 and data[24] == 16:
        raise AdafuseError(f"{path}: rgb image is a 16-bit PNG; rgb frames must be 8-bit "
                           "colour (is it a depth image?)")
    with quiet_opencv():
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise AdafuseError(f"{path}: unreadable rgb image (OpenCV cannot decode it)")
    return img


def read_depth(path: Path) -> np.ndarray:
    """(H, W) uint16 millimetres from a single-channel 16-bit PNG, as
    `adafuse.data.modalities.read_depth_mm` reads it; AdafuseError naming the file and what is
    wrong for a missing, empty, truncated, undecodable or not 16-bit single-channel file."""
    data = _read_bytes(path, "depth")
    with quiet_opencv():
        depth = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if depth is None:
        raise AdafuseError(f"{path}: unreadable depth image (OpenCV cannot decode it)")
    if depth.ndim != 2 or depth.dtype != np.uint16:
        raise AdafuseError(f"{path}: depth must be a single-channel 16-bit PNG in "
                           f"millimetres, got {_describe(depth)}")
    return depth


@dataclass
class SensorFrame:
    """One frame's sensor images as read, and why the unusable ones were dropped.

    Attributes:
        images: sensor -> (H, W, 3) uint8 BGR (``rgb``) or (H, W) uint16 millimetres
            (``depth``); None where the frame has no file for it or its file is unusable.
        problems: sensor -> why its file cannot be used (the message names the file).
        absent: sensor -> why there is no file at all (a name missing from one folder of a
            recording, an image without that modality in a dataset): a missing sensor, not
            a bad file (``--strict`` stops at problems only).
    """

    images: dict[str, np.ndarray | None]
    problems: dict[str, str] = field(default_factory=dict)
    absent: dict[str, str] = field(default_factory=dict)

    @property
    def missing(self) -> dict[str, str]:
        """Every sensor treated as missing with its reason (absent first, then bad)."""
        return {**self.absent, **self.problems}

    @property
    def usable(self) -> bool:
        """Whether any sensor image was read."""
        return any(v is not None for v in self.images.values())


@dataclass
class FolderFrame:
    """One frame to detect on.

    Attributes:
        image_id: the COCO image id (dataset) or the 1-based position (plain folder).
        name: file stem used for the annotated frame (``<sequence>/<stem>``).
        sequence: the sequence it belongs to (a stream: optical flow restarts between them).
        files: sensor -> file path, only sensors that have a file for this frame.
        previous_image_id: the image id of the frame before it in its stream, if recorded
            (dataset ``previous_image_id``); None where the stream starts.
        size: (H, W) the input says the frame has (a dataset's ``height`` and ``width``);
            None where it does not say.
        absent: sensor -> why this frame has no file for a sensor the input has.
        extra: further fields for the frame's ``frames.json`` record (a bag's stamps).
    """

    image_id: int
    name: str
    sequence: str
    files: dict[str, Path]
    previous_image_id: int | None = None
    size: tuple[int, int] | None = None
    absent: dict[str, str] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)

    def read_sensors(self, *, sensors: Sequence[str] = SENSORS,
                     size: tuple[int, int] | None = None) -> SensorFrame:
        """Read the files of ``sensors``; a file that cannot be used is reported in
        `SensorFrame.problems` (and its image is None) instead of raising.

        Args:
            sensors: the sensors to read (``rgb``, ``depth``); others are not opened.
            size: the expected (H, W) (the frame's own `size` wins); a sensor of another
                size is a problem. None: only RGB and depth must agree, and where they do
                not, depth is the one dropped (it is registered to the RGB camera).
        """
        images: dict[str, np.ndarray | None] = dict.fromkeys(sensors)
        problems: dict[str, str] = {}
        for sensor in sensors:
            path = self.files.get(sensor)
            if path is None:
                continue
            try:
                images[sensor] = read_rgb(path) if sensor == "rgb" else read_depth(path)
            except AdafuseError as exc:
                problems[sensor] = str(exc)
        expected = self.size or size
        rgb, depth = images.get("rgb"), images.get("depth")
        if expected is None and rgb is not None and depth is not None \
                and rgb.shape[:2] != depth.shape:
            problems["depth"] = (f"{self.files['depth']}: depth image is {_wxh(depth.shape)}, "
                                 f"its rgb image {_wxh(rgb.shape)}; the sensors must be "
                                 "registered to the same pixels")
            images["depth"] = None
        for sensor, img in images.items():
            if img is not None and expected is not None and img.shape[:2] != tuple(expected):
                problems[sensor] = (f"{self.files[sensor]}: {sensor} image is "
                                    f"{_wxh(img.shape)}, the input's frames are "
                                    f"{_wxh(expected)}")
                images[sensor] = None
        absent = {s: why for s, why in self.absent.items() if s in sensors}
        return SensorFrame(images=images, problems=problems, absent=absent)

    def read(self) -> dict[str, np.ndarray | None]:
        """{"rgb": (H, W, 3) uint8 BGR or None, "depth": (H, W) uint16 mm or None}; raises
        AdafuseError at the first file that cannot be used (`read_sensors` reports them)."""
        got = self.read_sensors()
        if got.problems:
            raise AdafuseError(next(iter(got.problems.values())))
        return got.images


def _wxh(shape: Sequence[int]) -> str:
    return f"{shape[1]}x{shape[0]}"


@dataclass
class FrameSource:
    """The frames of an input, in processing order.

    Attributes:
        kind: ``"dataset"``, ``"folder"`` or ``"bag"`` (`adafuse.deploy.bags`).
        root: the input folder; split: the dataset split (None for a plain folder).
        frames: the frames.
        sensors: the sensors the input has at all.
    """

    kind: str
    root: Path
    split: str | None
    frames: list[FolderFrame]
    sensors: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.frames)

    def __iter__(self) -> Iterator[FolderFrame]:
        return iter(self.frames)

    @property
    def sequences(self) -> list[str]:
        """Sequence names in order of first appearance."""
        return list(dict.fromkeys(f.sequence for f in self.frames))

    def frame_size(self, sensors: Sequence[str] = SENSORS) -> tuple[int, int] | None:
        """(H, W) of the input's frames: the first frame's size where the input records it
        (a dataset), else the size of the first image among ``sensors`` that reads (RGB
        before depth within a frame); None when none does. A frame of another size is a
        bad frame (`FolderFrame.read_sensors`): the video and the optical-flow stream need
        one size."""
        for frame in self.frames:
            if frame.size is not None:
                return frame.size
            for sensor in sensors:
                if sensor in frame.files:
                    try:
                        img = (read_rgb if sensor == "rgb" else read_depth)(frame.files[sensor])
                    except AdafuseError:
                        continue
                    return (int(img.shape[0]), int(img.shape[1]))
        return None


def _dataset_source(root: Path, split: str) -> FrameSource:
    data = load_dataset_index(root)
    ann = root / "annotations.json"
    splits = data.get("splits", {})
    if split not in splits:
        raise AdafuseError(f"{ann}: no split {split!r}; it has {', '.join(splits) or 'none'} "
                           "(choose one with --split)")
    images: list[dict[str, Any]] = [im for im in data["images"] if im.get("split") == split]
    if not images:
        raise AdafuseError(f"{ann}: split {split!r} has no images")
    # The loader's frame order: by sequence, then frame index.
    images.sort(key=lambda im: (str(im.get("sequence", "")), int(im.get("frame_index", 0))))
    frames = []
    sensors: set[str] = set()
    for im in images:
        # A listed file that is not there is read (and reported) with the frame: one lost
        # file is a missing sensor on that frame, not a dataset that cannot be opened.
        files = {sensor: root / rel for sensor in SENSORS
                 if (rel := im.get("modalities", {}).get(sensor)) is not None}
        sensors.update(files)
        rgb_rel = im.get("modalities", {}).get("rgb") or im.get("file_name", f"{im['id']}")
        size = ((int(im["height"]), int(im["width"]))
                if im.get("height") and im.get("width") else None)
        frames.append(FolderFrame(image_id=int(im["id"]), name=Path(str(rgb_rel)).stem,
                                  sequence=str(im.get("sequence", "")), files=files,
                                  previous_image_id=im.get("previous_image_id"), size=size))
    for frame in frames:
        frame.absent = {s: f"image {frame.image_id} lists no {s} file in {ann}"
                        for s in sensors if s not in frame.files}
    return FrameSource(kind="dataset", root=root, split=split, frames=frames,
                       sensors=tuple(s for s in SENSORS if s in sensors))


def _folder_source(root: Path) -> FrameSource:
    rgb_dir, depth_dir = root / "rgb", root / "depth"
    if not rgb_dir.is_dir() and not depth_dir.is_dir():
        raise AdafuseError(f"{root}: neither a dataset (no annotations.json) nor a folder of "
                           "images (no rgb/ or depth/ sub-folder); see docs/deployment.md, "
                           "'Input folders'")
    by_stem: dict[str, dict[str, Path]] = {}
    if rgb_dir.is_dir():
        for p in rgb_dir.iterdir():
            if p.is_file() and p.suffix.lower() in RGB_SUFFIXES:
                if "rgb" in by_stem.get(p.stem, {}):
                    raise AdafuseError(f"{p}: a second rgb image named {p.stem!r} "
                                       f"({by_stem[p.stem]['rgb'].name})")
                by_stem.setdefault(p.stem, {})["rgb"] = p
    if depth_dir.is_dir():
        for p in depth_dir.iterdir():
            if p.is_file() and p.suffix.lower() == ".png":
                by_stem.setdefault(p.stem, {})["depth"] = p
    if not by_stem:
        raise AdafuseError(f"{root}: rgb/ and depth/ hold no images (rgb: "
                           f"{', '.join(RGB_SUFFIXES)}; depth: 16-bit .png)")
    frames = [FolderFrame(image_id=i + 1, name=stem, sequence="", files=by_stem[stem])
              for i, stem in enumerate(sorted(by_stem))]
    sensors = tuple(s for s in SENSORS if any(s in f.files for f in frames))
    for frame in frames:
        wanted = {"rgb": f"{rgb_dir / frame.name}{{{','.join(RGB_SUFFIXES)}}}",
                  "depth": f"{depth_dir / frame.name}.png"}
        frame.absent = {s: f"{wanted[s]}: no such file" for s in sensors
                        if s not in frame.files}
    return FrameSource(kind="folder", root=root, split=None, frames=frames, sensors=sensors)


def open_source(path: str | Path, split: str = "test") -> FrameSource:
    """The frames of a dataset folder's ``split`` or of a plain rgb/ + depth/ folder."""
    root = Path(path)
    if not root.is_dir():
        raise AdafuseError(f"{root}: no such input folder")
    if (root / "annotations.json").is_file():
        return _dataset_source(root, split)
    return _folder_source(root)
