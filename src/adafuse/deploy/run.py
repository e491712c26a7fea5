"""``adafuse detect``: a model over a dataset split or a folder of images, to files.

Writes into ``OUT/``:

* ``results.json``: COCO results, one entry per detection: ``image_id``, ``category_id`` (1,
  person), ``bbox`` [x, y, w, h] pixels, ``score`` and ``gate_weights`` {modality: weight};
  for a dataset input scorable with pycocotools against its ``annotations.json``;
* ``frames.json``: per frame: image id, sequence, file name, which sensors were present, the
  frame's gate weights, its detection count, per-stage times, and why it has no detections
  where the model could not run (late fusion or a single expert without its sensor);
* ``frames/<sequence>/<name>.jpg``: annotated frames (`adafuse.deploy.annotate.draw_frame`);
* ``video.mp4`` (``video-<sequence>.mp4`` for several sequences), or ``.gif`` where OpenCV
  cannot write MP4;
* ``run.json``: the model, input, split, frame count, frames per second and mean stage times.

An existing ``OUT`` is never overwritten unless ``overwrite`` is set, and then only if it is
an earlier ``adafuse detect`` output (it holds ``run.json``) or empty.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm.auto import tqdm

from adafuse import __version__
from adafuse.core.errors import AdafuseError
from adafuse.deploy.annotate import VideoSink, draw_frame
from adafuse.deploy.detector import STAGES, Detector, FrameDetections, MissingSensorError
from adafuse.deploy.inputs import jet_depth_bgr, sensors_for
from adafuse.deploy.sources import FrameSource, open_source

__all__ = ["DetectSummary", "detect_to_folder", "prepare_out_dir"]

RUN_MARKER = "run.json"


@dataclass
class DetectSummary:
    """What `detect_to_folder` did: frame counts, speed and the files it wrote."""

    frames: int
    detections: int
    skipped: int
    seconds: float
    frames_per_second: float
    mean_timings: dict[str, float]
    out: Path
    videos: list[Path]


def prepare_out_dir(out: Path, overwrite: bool) -> None:
    """Create ``out``; refuse an existing non-empty folder unless ``overwrite`` and it is an
    earlier detect output."""
    if out.exists():
        if not out.is_dir():
            raise AdafuseError(f"{out}: exists and is not a folder")
        if any(out.iterdir()):
            if not overwrite:
                raise AdafuseError(f"{out}: exists; pass --overwrite to replace it")
            if not (out / RUN_MARKER).is_file():
                raise AdafuseError(f"{out}: exists and is not an adafuse detect output (no "
                                   f"{RUN_MARKER}); refusing to replace it")
            shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)


def _empty(detector: Detector, present: tuple[bool, ...]) -> FrameDetections:
    m = len(detector.modalities)
    return FrameDetections(boxes=np.zeros((0, 4), np.float32), scores=np.zeros(0, np.float32),
                           weights=np.zeros((0, m), np.float32),
                           frame_weights=np.full(m, np.nan, np.float32),
                           modalities=detector.modalities, present=present,
                           timings=dict.fromkeys(STAGES, 0.0))


def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=1) + "\n")
    tmp.replace(path)


def detect_to_folder(
    detector: Detector,
    source: FrameSource | str | Path,
    out: str | Path,
    *,
    split: str = "test",
    overwrite: bool = False,
    max_frames: int | None = None,
    draw_threshold: float = 0.3,
    write_frames: bool = True,
    write_video: bool = True,
    video_format: str = "mp4",
    fps: float = 10.0,
    progress: bool = True,
) -> DetectSummary:
    """Run ``detector`` over ``source`` (a `FrameSource` or an input folder, see
    `adafuse.deploy.sources`) and write the files listed in the module docstring."""
    src = source if isinstance(source, FrameSource) else open_source(source, split)
    out = Path(out)
    prepare_out_dir(out, overwrite)
    frames = src.frames if max_frames is None else src.frames[:max_frames]
    panels = detector.sensors
    sequences = list(dict.fromkeys(f.sequence for f in frames))
    per_sequence = {s: sum(f.sequence == s for f in frames) for s in sequences}
    sinks: dict[str, VideoSink] = {}
    results: list[dict[str, Any]] = []
    records: list[dict[str, Any]] = []
    totals = dict.fromkeys(STAGES, 0.0)
    skipped, skip_reason = 0, ""
    previous_id: int | None = None
    previous_sequence: str | None = None
    t_start = time.perf_counter()
    bar = tqdm(frames, desc="detect", unit="frame", disable=not progress)
    for i, frame in enumerate(bar):
        sensors = frame.read()  # RGB as BGR, as OpenCV reads it
        given = dict(sensors)
        if given["rgb"] is not None and detector.encoder.color_order == "rgb":
            given["rgb"] = given["rgb"][..., ::-1]
        # A new stream where the sequence changes, or where the dataset records another
        # previous frame than the one just processed (optical flow restarts from zero).
        if frame.sequence != previous_sequence or (
                frame.previous_image_id is not None and frame.previous_image_id != previous_id):
            detector.reset()
        previous_id, previous_sequence = frame.image_id, frame.sequence
        try:
            result = detector.detect(given)
            reason = None
        except MissingSensorError as exc:
            skipped, skip_reason = skipped + 1, str(exc)
            detector.reset()
            present = tuple(all(sensors.get(s) is not None for s in sensors_for(m))
                            for m in detector.modalities)
            result, reason = _empty(detector, present), str(exc)
        for k, v in result.timings.items():
            totals[k] += v
        results.extend(result.to_coco(frame.image_id))
        rel = Path("frames") / (frame.sequence or "frames") / f"{frame.name}.jpg"
        record = {"image_id": frame.image_id, "sequence": frame.sequence,
                  "files": {k: str(v) for k, v in frame.files.items()},
                  "present": dict(zip(detector.modalities, result.present, strict=True)),
                  "frame_gate_weights": result.frame_gate_weights,
                  "detections": len(result),
                  "timings_ms": {k: round(1000 * v, 2) for k, v in result.timings.items()}}
        if reason:
            record["no_detections_because"] = reason
        if write_frames or write_video:
            views = _views(sensors)
            shape = next(iter(v.shape for v in views.values()))
            image = draw_frame(views, result, sensors=panels, size=shape[:2],
                               draw_threshold=draw_threshold,
                               caption=f"{frame.sequence + '/' if frame.sequence else ''}"
                                       f"{frame.name}")
            if write_frames:
                (out / rel).parent.mkdir(parents=True, exist_ok=True)
                if not cv2.imwrite(str(out / rel), image, [cv2.IMWRITE_JPEG_QUALITY, 90]):
                    raise AdafuseError(f"{out / rel}: cannot write the annotated frame")
                record["annotated"] = str(rel)
            if write_video:
                if frame.sequence not in sinks:
                    name = "video" if len(sequences) == 1 else f"video-{frame.sequence}"
                    sinks[frame.sequence] = VideoSink(base=out / name, fps=fps,
                                                      expected_frames=per_sequence[
                                                          frame.sequence],
                                                      prefer=video_format)
                sinks[frame.sequence].write(image)
        records.append(record)
        elapsed = time.perf_counter() - t_start
        bar.set_postfix(fps=f"{(i + 1) / elapsed:.1f}", dets=len(result))
    bar.close()
    seconds = time.perf_counter() - t_start
    videos = [p for p in (s.close() for s in sinks.values()) if p is not None]
    n = len(frames)
    mean = {k: (v / n if n else 0.0) for k, v in totals.items()}
    _write_json(out / "results.json", results)
    _write_json(out / "frames.json", records)
    summary = DetectSummary(frames=n, detections=len(results), skipped=skipped, seconds=seconds,
                            frames_per_second=n / seconds if seconds > 0 else 0.0,
                            mean_timings=mean, out=out, videos=videos)
    _write_json(out / RUN_MARKER, {
        "adafuse": __version__, "model": detector.name,
        "model_source": str(detector.model.source) if detector.model.source else None,
        "modalities": list(detector.modalities), "method": detector.model.method,
        "input": str(src.root), "input_kind": src.kind, "split": src.split,
        "frames": n, "detections": len(results), "frames_without_detections_run": skipped,
        "why_not_run": skip_reason or None, "seconds": round(seconds, 3),
        "frames_per_second_with_io_and_drawing": round(summary.frames_per_second, 3),
        "mean_stage_ms": {k: round(1000 * v, 3) for k, v in mean.items()},
        "score_threshold": detector.score_threshold, "nms_threshold": detector.nms_threshold,
        "max_detections": detector.max_detections, "fast": detector.fast,
        "videos": [p.name for p in videos],
    })
    return summary


def _views(sensors: dict[str, np.ndarray | None]) -> dict[str, np.ndarray]:
    """The sensors' images for drawing: RGB (already BGR) and jet depth (BGR)."""
    views = {}
    if sensors.get("rgb") is not None:
        views["rgb"] = sensors["rgb"]
    if sensors.get("depth") is not None:
        views["depth"] = jet_depth_bgr(sensors["depth"])
    return views
