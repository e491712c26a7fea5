"""``adafuse convert bag``: `convert_bag` writes a recording's frames into the own-data layout
(docs/datasets.md, "Your own data"), staged in a hidden folder beside the destination and
renamed at the end; `BagConvertSummary` says what it wrote.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
from tqdm import tqdm

from adafuse.core.errors import AdafuseError
from adafuse.data.real.bags.pairing import DEFAULT_TOLERANCE_S
from adafuse.data.real.bags.recording import Recording, open_recording
from adafuse.data.real.writer import CONFIG_NAME, check_output

__all__ = ["BagConvertSummary", "convert_bag"]


@dataclass
class BagConvertSummary:
    """What `convert_bag` wrote."""

    out: Path
    frames: int
    left_out: Counter
    topics: dict[str, str | None]
    size: str | None

    def format(self) -> str:
        lines = [f"wrote {self.frames} frames ({self.size or 'no images'}) to {self.out}: "
                 "rgb/, depth/ (16-bit mm), annotations.json (no boxes yet), splits.json"]
        lines.append("  topics: " + ", ".join(f"{s} {t}" for s, t in self.topics.items() if t))
        for why, n in sorted(self.left_out.items()):
            lines.append(f"  left out: {n} frame(s) {why}")
        return "\n".join(lines)


def convert_bag(src: str | Path, dst: str | Path, *, rgb_topic: str | None = None,
                depth_topic: str | None = None, tolerance_s: float = DEFAULT_TOLERANCE_S,
                rgb_info_topic: str | None = None, depth_info_topic: str | None = None,
                every: int = 1, sequence: str | None = None, split: str = "train",
                overwrite: bool = False, progress: bool = True,
                warn: Callable[[str], None] | None = None) -> BagConvertSummary:
    """Write a recording's frames into the own-data layout (docs/datasets.md, "Your own
    data"), ready for an annotation tool and then ``adafuse convert own``::

        DST/rgb/<seq>/<frame>.png     8-bit colour
        DST/depth/<seq>/<frame>.png   16-bit millimetres, 0 = no reading
        DST/annotations.json          COCO: images with the bag stamps, no annotations yet
        DST/splits.json               {split: [seq]}
        DST/convert_config.json       the bag, topics and options

    Every ``every``-th frame that has both sensors (where the recording has both) is written;
    ``<frame>`` is its index among the recording's frames, six digits, so that the gaps show.
    Image records keep ``frame_index``, ``timestamp`` (s), ``stamp_ns``, ``stamps_ns`` and
    ``bag_time_ns`` and ``previous_image_id`` (the previous frame written). Written into a
    hidden folder beside DST and renamed at the end: an error leaves nothing in DST.
    """
    src, dst = Path(src), Path(dst)
    if every < 1:
        raise AdafuseError(f"--every must be at least 1, got {every}")
    check_output(dst, overwrite=overwrite, sources=(src,) if src.is_dir() else ())
    seq = sequence or (src.stem if src.suffix else src.name)
    left_out: Counter = Counter()
    with open_recording(src, rgb_topic=rgb_topic, depth_topic=depth_topic,
                        tolerance_s=tolerance_s, rgb_info_topic=rgb_info_topic,
                        depth_info_topic=depth_info_topic, progress=progress,
                        warn=warn) as rec:
        staging = Path(tempfile.mkdtemp(prefix=f".{dst.name}.partial-",
                                        dir=dst.resolve().parent))
        try:
            images = _write_frames(rec, staging, seq, every=every, left_out=left_out,
                                   progress=progress)
            if not images:
                raise AdafuseError(f"{src}: no frame to write ({dict(left_out) or 'none'})")
            data = {
                "info": {"description": f"frames of {src.name}, no boxes yet",
                         "source": str(src.resolve()), "topics": rec.topics,
                         "pair_tolerance_s": tolerance_s},
                "licenses": [], "images": images, "annotations": [],
                "categories": [{"id": 1, "name": "person", "supercategory": "person"}]}
            (staging / "annotations.json").write_text(json.dumps(data, indent=1) + "\n")
            (staging / "splits.json").write_text(json.dumps({split: [seq]}) + "\n")
            (staging / CONFIG_NAME).write_text(json.dumps({
                "converter": "adafuse.convert.bag", "source": str(src.resolve()),
                "options": {"topics": rec.topics, "every": every, "split": split,
                            "pair_tolerance_s": tolerance_s,
                            "info_topics": [rgb_info_topic, depth_info_topic]}}, indent=2)
                + "\n")
            _swap_in(staging, dst, overwrite=overwrite)
        finally:
            if staging.exists():
                shutil.rmtree(staging, ignore_errors=True)
        first = images[0]
        return BagConvertSummary(out=dst, frames=len(images), left_out=left_out,
                                 topics=rec.topics, size=f"{first['width']}x{first['height']}")


def _write_frames(rec: Recording, staging: Path, seq: str, *, every: int, left_out: Counter,
                  progress: bool) -> list[dict[str, Any]]:
    images: list[dict[str, Any]] = []
    candidates = [f for f in rec.frames if set(f.messages) == set(rec.sensors)]
    if len(candidates) < len(rec.frames):
        left_out["without a partner message (a dropped message)"] += \
            len(rec.frames) - len(candidates)
    chosen = candidates[::every]
    if len(chosen) < len(candidates):
        left_out[f"skipped by --every {every}"] += len(candidates) - len(chosen)
    for frame in tqdm(chosen, desc="convert bag", unit="frame", disable=not progress):
        got, problems = rec.read(frame)
        if problems:
            raise AdafuseError(next(iter(problems.values())))
        rel = f"{seq}/{frame.index:06d}.png"
        h = w = None
        for sensor, img in got.items():
            assert img is not None
            path = staging / sensor / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            if not cv2.imwrite(str(path), img, [cv2.IMWRITE_PNG_COMPRESSION, 3]):
                raise AdafuseError(f"{path}: cannot write the image")
            h, w = img.shape[:2]
        record = {"id": len(images) + 1, "file_name": rel, "width": int(w), "height": int(h),
                  "frame_index": frame.index, "timestamp": frame.stamp_ns / 1e9,
                  "previous_image_id": images[-1]["id"] if images else None,
                  **frame.record()}
        images.append(record)
    return images


def _swap_in(staging: Path, dst: Path, *, overwrite: bool) -> None:
    """Move the finished ``staging`` folder to ``dst``; an old converted dataset there (with
    ``overwrite``) is moved aside first and deleted last."""
    check_output(dst, overwrite=overwrite)
    old = None
    if dst.exists():
        old = dst.resolve().parent / f".{dst.name}.old-{os.getpid()}"
        dst.rename(old)
    staging.rename(dst)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
