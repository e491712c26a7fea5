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
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from adafuse.core.errors import AdafuseError
from adafuse.data.loader import load_dataset_index
from adafuse.data.modalities import read_depth_mm

__all__ = ["RGB_SUFFIXES", "FolderFrame", "FrameSource", "open_source"]

RGB_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")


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
    """

    image_id: int
    name: str
    sequence: str
    files: dict[str, Path]
    previous_image_id: int | None = None

    def read(self) -> dict[str, np.ndarray | None]:
        """{"rgb": (H, W, 3) uint8 BGR or None, "depth": (H, W) uint16 mm or None}."""
        out: dict[str, np.ndarray | None] = {"rgb": None, "depth": None}
        if "rgb" in self.files:
            img = cv2.imread(str(self.files["rgb"]), cv2.IMREAD_COLOR)
            if img is None:
                raise AdafuseError(f"{self.files['rgb']}: missing or unreadable RGB image")
            out["rgb"] = img
        if "depth" in self.files:
            out["depth"] = read_depth_mm(self.files["depth"])
        return out


@dataclass
class FrameSource:
    """The frames of an input, in processing order.

    Attributes:
        kind: ``"dataset"`` or ``"folder"``.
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
        files = {}
        for sensor in ("rgb", "depth"):
            rel = im.get("modalities", {}).get(sensor)
            if rel is None:
                continue
            path = root / rel
            if not path.is_file():
                raise AdafuseError(f"{path}: missing {sensor} file of image {im['id']} "
                                   f"(listed in {ann})")
            files[sensor] = path
            sensors.add(sensor)
        rgb_rel = im.get("modalities", {}).get("rgb") or im.get("file_name", f"{im['id']}")
        frames.append(FolderFrame(image_id=int(im["id"]), name=Path(str(rgb_rel)).stem,
                                  sequence=str(im.get("sequence", "")), files=files,
                                  previous_image_id=im.get("previous_image_id")))
    return FrameSource(kind="dataset", root=root, split=split, frames=frames,
                       sensors=tuple(s for s in ("rgb", "depth") if s in sensors))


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
    sensors = tuple(s for s in ("rgb", "depth") if any(s in f.files for f in frames))
    return FrameSource(kind="folder", root=root, split=None, frames=frames, sensors=sensors)


def open_source(path: str | Path, split: str = "test") -> FrameSource:
    """The frames of a dataset folder's ``split`` or of a plain rgb/ + depth/ folder."""
    root = Path(path)
    if not root.is_dir():
        raise AdafuseError(f"{root}: no such input folder")
    if (root / "annotations.json").is_file():
        return _dataset_source(root, split)
    return _folder_source(root)
