"""The output folder of ``adafuse detect`` as a run writes it (`OutputWriter`): the frame
records and COCO results of the frames done, the annotated frames and videos, and the
checkpoints of ``results.json``, ``frames.json`` and ``run.json`` (`adafuse.deploy.run`
lists the files; `adafuse.deploy.resume` reads them back to continue a run).

The JSON files are written compact, in insertion order and atomically
(`adafuse.core.files.write_json`): each checkpoint rewrites them whole, and a run stopped at
any moment leaves valid files for the frames done.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from adafuse import __version__
from adafuse.core.errors import AdafuseError
from adafuse.core.files import write_json
from adafuse.deploy.annotate import VideoSink, draw_frame
from adafuse.deploy.detector import STAGES, Detector, FrameDetections, MissingSensorError
from adafuse.deploy.inputs import SENSORS, jet_depth_bgr, sensors_for
from adafuse.deploy.sources import FolderFrame, FrameSource, SensorFrame

__all__ = ["RUN_MARKER", "FramesDone", "OutputWriter", "frame_label", "given_images"]

RUN_MARKER = "run.json"


def _save_json(path: Path, obj: Any) -> None:
    # Compact and in insertion order: these files are rewritten every checkpoint.
    write_json(path, obj, indent=1, sort_keys=False)


@dataclass
class FramesDone:
    """The frames an output holds: one frames.json record and its results.json entries
    each, in frame order."""

    records: list[dict[str, Any]]
    results: list[list[dict[str, Any]]]
    seconds: float = 0.0


def _empty(detector: Detector, present: tuple[bool, ...]) -> FrameDetections:
    m = len(detector.modalities)
    return FrameDetections(boxes=np.zeros((0, 4), np.float32), scores=np.zeros(0, np.float32),
                           weights=np.zeros((0, m), np.float32),
                           frame_weights=np.full(m, np.nan, np.float32),
                           modalities=detector.modalities, present=present,
                           timings=dict.fromkeys(STAGES, 0.0))


def frame_label(frame: FolderFrame) -> str:
    """``sequence/name`` (``name`` outside sequences), as the captions and warnings say."""
    return f"{frame.sequence + '/' if frame.sequence else ''}{frame.name}"


def _views(sensors: dict[str, np.ndarray | None]) -> dict[str, np.ndarray]:
    """The sensors' images for drawing: RGB (already BGR) and jet depth (BGR)."""
    views = {}
    if sensors.get("rgb") is not None:
        views["rgb"] = sensors["rgb"]
    if sensors.get("depth") is not None:
        views["depth"] = jet_depth_bgr(sensors["depth"])
    return views


def given_images(detector: Detector, images: dict[str, np.ndarray | None]
                 ) -> dict[str, np.ndarray | None]:
    """The read images (RGB as BGR, as OpenCV reads it) in the detector's channel order."""
    given = {s: images.get(s) for s in SENSORS}
    if given["rgb"] is not None and detector.encoder.color_order == "rgb":
        given["rgb"] = given["rgb"][..., ::-1]
    return given


class OutputWriter:
    """The output folder of one `detect_to_folder` call: records, results, annotated frames,
    video sinks and the checkpoints."""

    def __init__(self, *, out: Path, detector: Detector, src: FrameSource,
                 frames: list[FolderFrame], settings: dict[str, Any], done: FramesDone,
                 size: tuple[int, int] | None, draw_threshold: float, write_frames: bool,
                 write_video: bool, video_format: str, fps: float, strict: bool) -> None:
        self.out, self.detector, self.src, self.frames = out, detector, src, frames
        self.settings, self.done, self.size = settings, done, size
        self.draw_threshold, self.write_frames = draw_threshold, write_frames
        self.write_video, self.video_format, self.fps = write_video, video_format, fps
        self.strict = strict
        self.panels = detector.sensors
        self.sequences = list(dict.fromkeys(f.sequence for f in frames))
        self.per_sequence = {s: sum(f.sequence == s for f in frames) for s in self.sequences}
        self.sinks: dict[str, VideoSink] = {}
        self.videos: list[Path] = []
        self.seconds = done.seconds
        self.last_save, self.save_cost = time.perf_counter(), 0.0

    # -- counts over every frame done ------------------------------------------------------

    @property
    def count(self) -> int:
        return len(self.done.records)

    def counts(self) -> dict[str, Any]:
        records = self.done.records
        per_sensor = {s: sum(s in r.get("missing_sensors", {}) for r in records)
                      for s in self.panels}
        reasons = [r["no_detections_because"] for r in records if "no_detections_because" in r]
        totals = dict.fromkeys(STAGES, 0.0)
        for r in records:
            for k, v in r.get("timings_ms", {}).items():
                totals[k] = totals.get(k, 0.0) + v / 1000.0
        n = len(records)
        return {
            "frames": n, "detections": sum(r["detections"] for r in records),
            "skipped": len(reasons), "why_not_run": reasons[-1] if reasons else None,
            "sensor_problems": sum(bool(r.get("missing_sensors")) for r in records),
            "bad_files": sum(bool(r.get("bad_sensor_files")) for r in records),
            "per_sensor": per_sensor,
            "mean": {k: (v / n if n else 0.0) for k, v in totals.items()},
        }

    # -- saving -----------------------------------------------------------------------------

    def save(self, *, complete: bool, stopped: str | None = None) -> None:
        """results.json, frames.json, then run.json (resuming trusts frames.json; a results
        entry of a frame not in it yet is dropped then)."""
        t0 = time.perf_counter()
        records = self.done.records[:]
        # A frame's results are appended just before its record: an interrupt between the
        # two leaves results of a frame that is not done.
        _save_json(self.out / "results.json",
                   [e for r in self.done.results[:len(records)] for e in r])
        _save_json(self.out / "frames.json", records)
        c = self.counts()
        d = self.detector
        _save_json(self.out / RUN_MARKER, {
            "adafuse": __version__, "model": d.name,
            "model_source": str(d.model.source) if d.model.source else None,
            "modalities": list(d.modalities), "method": d.model.method,
            "input": str(self.src.root), "input_kind": self.src.kind, "split": self.src.split,
            "complete": complete, "stopped": stopped,
            "frames": c["frames"], "frames_in_input": len(self.frames),
            "detections": c["detections"], "frames_without_detections_run": c["skipped"],
            "why_not_run": c["why_not_run"],
            "frames_with_missing_sensors": c["sensor_problems"],
            "frames_with_bad_sensor_files": c["bad_files"],
            "missing_per_sensor": c["per_sensor"], "strict": self.strict,
            "seconds": round(self.seconds, 3),
            "frames_per_second_with_io_and_drawing": round(
                c["frames"] / self.seconds if self.seconds > 0 else 0.0, 3),
            "mean_stage_ms": {k: round(1000 * v, 3) for k, v in c["mean"].items()},
            "score_threshold": d.score_threshold, "nms_threshold": d.nms_threshold,
            "max_detections": d.max_detections, "fast": d.fast,
            "videos": [p.name for p in self.videos], "settings": self.settings,
        })
        self.last_save = time.perf_counter()
        self.save_cost = self.last_save - t0

    def maybe_checkpoint(self, checkpoint_seconds: float) -> None:
        if time.perf_counter() - self.last_save >= max(checkpoint_seconds, 20 * self.save_cost):
            self.save(complete=False)

    def close_videos(self) -> None:
        for sink in self.sinks.values():
            path = sink.close()
            if path is not None and path not in self.videos:
                self.videos.append(path)
        self.sinks = {}

    # -- one frame --------------------------------------------------------------------------

    def read(self, frame: FolderFrame) -> SensorFrame:
        return frame.read_sensors(sensors=self.panels, size=frame.size or self.size)

    def draw(self, frame: FolderFrame, images: dict[str, np.ndarray | None],
             result: FrameDetections, *, jpeg: bool) -> str | None:
        """Draw the frame into its video and (``jpeg``) its annotated JPEG; returns the
        JPEG's path relative to the output (None where none was written)."""
        size = frame.size or self.size
        if not (self.write_frames or self.write_video) or size is None:
            return None  # size None: no frame of the input has a usable image
        image = draw_frame(_views(images), result, sensors=self.panels, size=size,
                           draw_threshold=self.draw_threshold, caption=frame_label(frame))
        rel = None
        if self.write_frames and jpeg:
            rel = Path("frames") / (frame.sequence or "frames") / f"{frame.name}.jpg"
            (self.out / rel).parent.mkdir(parents=True, exist_ok=True)
            if not cv2.imwrite(str(self.out / rel), image, [cv2.IMWRITE_JPEG_QUALITY, 90]):
                raise AdafuseError(f"{self.out / rel}: cannot write the annotated frame")
        if self.write_video:
            if frame.sequence not in self.sinks:
                name = "video" if len(self.sequences) == 1 else f"video-{frame.sequence}"
                self.sinks[frame.sequence] = VideoSink(
                    base=self.out / name, fps=self.fps,
                    expected_frames=self.per_sequence[frame.sequence], prefer=self.video_format)
            self.sinks[frame.sequence].write(image)
        return None if rel is None else str(rel)

    def detect(self, frame: FolderFrame, read: SensorFrame
               ) -> tuple[FrameDetections, str | None, bool]:
        """The frame's detections, why it has none where the model could not run, and
        whether it was skipped for want of any usable sensor."""
        detector = self.detector
        if not read.usable:
            # Nothing to encode: the optical-flow stream breaks here as after a frame
            # without RGB.
            detector.reset()
            none = (False,) * len(detector.modalities)
            why = "; ".join(f"{s}: {v}" for s, v in read.missing.items()) or \
                "no sensor file for this frame"
            return (_empty(detector, none),
                    f"{detector.cannot_run_because(none)}; no usable sensor on this frame "
                    f"({why})", True)
        try:
            return detector.detect(given_images(detector, read.images)), None, False
        except MissingSensorError as exc:
            detector.reset()
            present = tuple(all(read.images.get(s) is not None for s in sensors_for(m))
                            for m in detector.modalities)
            return _empty(detector, present), str(exc), False
