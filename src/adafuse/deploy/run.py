"""``adafuse detect``: a model over a dataset split or a folder of images, to files.

Writes into ``OUT/``:

* ``results.json``: COCO results, one entry per detection: ``image_id``, ``category_id`` (1,
  person), ``bbox`` [x, y, w, h] pixels, ``score`` and ``gate_weights`` {modality: weight};
  for a dataset input scorable with pycocotools against its ``annotations.json``;
* ``frames.json``: per frame: image id, sequence, file name, which sensors were present, the
  frame's gate weights, its detection count, per-stage times, ``missing_sensors`` {sensor:
  why} where a sensor file was missing or unusable, and ``no_detections_because`` where the
  model could not run (late fusion or a single expert without its sensor, or no usable sensor
  at all: then also ``skipped``);
* ``frames/<sequence>/<name>.jpg``: annotated frames (`adafuse.deploy.annotate.draw_frame`);
* ``video.mp4`` (``video-<sequence>.mp4`` for several sequences), or ``.gif`` where OpenCV
  cannot write MP4;
* ``run.json``: the model, input, split, settings, frame counts, frames per second and mean
  stage times, and whether the run is ``complete``.

Bad sensor files: a file that is missing, unreadable, truncated, of the wrong bit depth or of
the wrong size (`adafuse.deploy.sources.FolderFrame.read_sensors`) is that sensor missing on
that frame: one warning line, the reason in ``frames.json``, and the frame runs with the other
sensors (MoDE, switching and average renormalise). ``strict`` stops at the first bad file.

Stopping and resuming: ``results.json``, ``frames.json`` and ``run.json`` are replaced
atomically (a temporary file, then ``os.replace``) every `CHECKPOINT_SECONDS` or so, at the
end, and on an error, Ctrl-C (SIGINT) or SIGTERM before the exception goes on (the video is
closed first), so they always hold valid JSON for the frames done. ``resume`` continues an
incomplete output after its last frame, refusing one made with other settings or another
model; the video is drawn again from the saved detections of the frames done before.

An existing ``OUT`` is never overwritten unless ``overwrite`` is set, and then only if it is
an earlier ``adafuse detect`` output (it holds ``run.json``) or empty.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import shutil
import signal
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm.auto import tqdm

from adafuse import __version__
from adafuse.core.errors import AdafuseError
from adafuse.core.files import read_json, write_json
from adafuse.core.settings import settings_diff
from adafuse.deploy.annotate import VideoSink, draw_frame
from adafuse.deploy.detector import STAGES, Detector, FrameDetections, MissingSensorError
from adafuse.deploy.inputs import SENSORS, jet_depth_bgr, sensors_for
from adafuse.deploy.sources import FolderFrame, FrameSource, SensorFrame, open_source

__all__ = ["CHECKPOINT_SECONDS", "DetectSummary", "Terminated", "detect_to_folder",
           "prepare_out_dir"]

RUN_MARKER = "run.json"
# Seconds between the JSON checkpoints of a run. Each checkpoint rewrites the whole files, so
# the interval also grows to 20x the last write's time (at most ~5% of the run spent saving).
CHECKPOINT_SECONDS = 10.0


_NOT_RESUMABLE = "the output cannot be resumed (pass --overwrite to start again)"


def _save_json(path: Path, obj: Any) -> None:
    # Compact and in insertion order: these files are rewritten every checkpoint.
    write_json(path, obj, indent=1, sort_keys=False)


class Terminated(KeyboardInterrupt):
    """SIGTERM during `detect_to_folder`, raised as Ctrl-C is so that the outputs are saved
    on the way out (Python's default SIGTERM ends the process without unwinding)."""


@dataclass
class DetectSummary:
    """What `detect_to_folder` did: frame counts, speed and the files it wrote.

    ``frames`` counts every frame of the output, the ``resumed_from`` done by earlier runs
    included; ``seconds`` and ``frames_per_second`` are those of the detection loops of all
    runs together; ``sensor_problems`` counts the frames with a missing or unusable sensor
    file, ``bad_files`` those with an unusable one."""

    frames: int
    detections: int
    skipped: int
    seconds: float
    frames_per_second: float
    mean_timings: dict[str, float]
    out: Path
    videos: list[Path]
    sensor_problems: int = 0
    bad_files: int = 0
    resumed_from: int = 0


def prepare_out_dir(out: Path, overwrite: bool) -> None:
    """Create ``out``; refuse an existing non-empty folder unless ``overwrite`` and it is an
    earlier detect output."""
    if out.exists():
        if not out.is_dir():
            raise AdafuseError(f"{out}: exists and is not a folder")
        if any(out.iterdir()):
            if not overwrite:
                raise AdafuseError(f"{out}: exists; pass --overwrite to replace it (or "
                                   "--resume to continue an interrupted run)")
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



def _model_sha256(detector: Detector) -> str:
    """A digest of everything in the model that changes detections: weights, fusion rule,
    box source, scale, windows and flow settings (a retrained run in the same folder
    differs)."""
    model = detector.model
    h = hashlib.sha256(repr((model.arch, model.modalities, model.method, model.box_source,
                             model.scale, model.proposals, model.flow)).encode())
    modules = [*model.experts, *([model.fusion_head] if model.fusion_head is not None else [])]
    for module in modules:
        for name, tensor in module.state_dict().items():
            h.update(name.encode())
            h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def _settings(detector: Detector, src: FrameSource, *, draw_threshold: float,
              write_frames: bool, write_video: bool, video_format: str, fps: float
              ) -> dict[str, Any]:
    """What a resumed run must share with the run it continues (JSON types). Not the frame
    count: a resumed run may go further than the one it continues (a larger --max-frames, a
    recording that has grown)."""
    return json.loads(json.dumps({
        "model": detector.name, "model_sha256": _model_sha256(detector),
        "input": str(src.root.resolve()), "input_kind": src.kind, "split": src.split,
        "score_threshold": detector.score_threshold,
        "nms_threshold": detector.nms_threshold, "max_detections": detector.max_detections,
        "fast": detector.fast, "draw_threshold": draw_threshold, "write_frames": write_frames,
        "write_video": write_video, "video_format": video_format, "fps": fps,
    }))


@dataclass
class _Done:
    """The frames an output holds: one frames.json record and its results.json entries
    each, in frame order."""

    records: list[dict[str, Any]]
    results: list[list[dict[str, Any]]]
    seconds: float = 0.0


def _load_for_resume(out: Path, settings: dict[str, Any], frames: list[FolderFrame]
                     ) -> tuple[_Done, dict[str, Any]] | None:
    """The frames done by an earlier run into ``out`` and its run.json, or None where there
    is nothing to resume (no ``out``, or an empty one: a fresh run)."""
    if not out.exists() or (out.is_dir() and not any(out.iterdir())):
        return None
    marker = out / RUN_MARKER
    if not out.is_dir() or not marker.is_file():
        raise AdafuseError(f"{out}: exists and is not an adafuse detect output (no "
                           f"{RUN_MARKER}); cannot resume it")
    run = read_json(marker, "detect run", hint=_NOT_RESUMABLE)
    old = run.get("settings") if isinstance(run, dict) else None
    if not isinstance(old, dict):
        raise AdafuseError(f"{marker}: no settings recorded (written by an older adafuse "
                           "detect); cannot resume it, pass --overwrite to start again")
    changed = [f"{k}: {old.get(k)!r} there, {settings[k]!r} now"
               for k in sorted(settings_diff(old, settings))]
    if changed:
        raise AdafuseError(f"{out}: made with other settings or another model ("
                           + "; ".join(changed) + "); resume with the command that made it, or "
                           "pass --overwrite to start again")
    records = read_json(out / "frames.json", "frame records", hint=_NOT_RESUMABLE)
    entries = read_json(out / "results.json", "COCO results", hint=_NOT_RESUMABLE)
    if not isinstance(records, list) or not isinstance(entries, list):
        raise AdafuseError(f"{out}: frames.json and results.json must be JSON lists")
    if len(records) > len(frames):
        raise AdafuseError(f"{out / 'frames.json'}: {len(records)} frames done, more than the "
                           f"{len(frames)} of this run (a smaller --max-frames, or the input "
                           "lost frames); pass --overwrite to start again")
    for k, (rec, frame) in enumerate(zip(records, frames, strict=False)):
        # File names, not paths: the same input may be spelt otherwise (relative, absolute).
        if rec.get("image_id") != frame.image_id or {
                s: Path(p).name for s, p in rec.get("files", {}).items()} != {
                s: p.name for s, p in frame.files.items()}:
            raise AdafuseError(f"{out / 'frames.json'}: frame {k + 1} is image "
                               f"{rec.get('image_id')} ({rec.get('files')}), the input's is "
                               f"{frame.image_id} ({frame.name}); the input changed since (pass "
                               "--overwrite to start again)")
    # results.json is written before frames.json, so it may hold a frame more: drop it.
    by_id: dict[int, list[dict[str, Any]]] = {r["image_id"]: [] for r in records}
    for entry in entries:
        if entry.get("image_id") in by_id:
            by_id[entry["image_id"]].append(entry)
    for rec in records:
        if len(by_id[rec["image_id"]]) != rec.get("detections"):
            raise AdafuseError(f"{out}: results.json has {len(by_id[rec['image_id']])} "
                               f"detections of image {rec['image_id']}, frames.json "
                               f"{rec.get('detections')}; pass --overwrite to start again")
    done = _Done(records=records, results=[by_id[r["image_id"]] for r in records],
                 seconds=float(run.get("seconds") or 0.0))
    return done, run


def _stored_result(record: dict[str, Any], entries: list[dict[str, Any]],
                   modalities: tuple[str, ...]) -> FrameDetections:
    """A frame's detections as saved (rounded as in results.json), to draw it again."""
    m = len(modalities)
    boxes = np.array([[x, y, x + w, y + h] for x, y, w, h in (e["bbox"] for e in entries)],
                     np.float32).reshape(-1, 4)
    frame_weights = [record["frame_gate_weights"].get(k) for k in modalities]
    return FrameDetections(
        boxes=boxes, scores=np.array([e["score"] for e in entries], np.float32),
        weights=np.array([[e["gate_weights"][k] for k in modalities] for e in entries],
                         np.float32).reshape(-1, m),
        frame_weights=np.array([np.nan if w is None else w for w in frame_weights],
                               np.float32),
        modalities=modalities, present=tuple(bool(record["present"][k]) for k in modalities))


@contextlib.contextmanager
def _sigterm_raises() -> Iterator[None]:
    """SIGTERM raises `Terminated` in the main thread while the block runs."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        raise Terminated(f"signal {signum}")

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextlib.contextmanager
def _signals_held() -> Iterator[list[int]]:
    """SIGINT and SIGTERM wait while the block runs (the final save is not cut short by a
    second Ctrl-C); yields the list of the signals that came meanwhile."""
    came: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield came
        return
    previous = {s: signal.signal(s, lambda signum, frame: came.append(signum))
                for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield came
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def _frame_label(frame: FolderFrame) -> str:
    return f"{frame.sequence + '/' if frame.sequence else ''}{frame.name}"


def _views(sensors: dict[str, np.ndarray | None]) -> dict[str, np.ndarray]:
    """The sensors' images for drawing: RGB (already BGR) and jet depth (BGR)."""
    views = {}
    if sensors.get("rgb") is not None:
        views["rgb"] = sensors["rgb"]
    if sensors.get("depth") is not None:
        views["depth"] = jet_depth_bgr(sensors["depth"])
    return views


def _given(detector: Detector, images: dict[str, np.ndarray | None]
           ) -> dict[str, np.ndarray | None]:
    """The read images (RGB as BGR, as OpenCV reads it) in the detector's channel order."""
    given = {s: images.get(s) for s in SENSORS}
    if given["rgb"] is not None and detector.encoder.color_order == "rgb":
        given["rgb"] = given["rgb"][..., ::-1]
    return given


class _Writer:
    """The output folder of one `detect_to_folder` call: records, results, annotated frames,
    video sinks and the checkpoints."""

    def __init__(self, *, out: Path, detector: Detector, src: FrameSource,
                 frames: list[FolderFrame], settings: dict[str, Any], done: _Done,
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
                           draw_threshold=self.draw_threshold, caption=_frame_label(frame))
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
            return detector.detect(_given(detector, read.images)), None, False
        except MissingSensorError as exc:
            detector.reset()
            present = tuple(all(read.images.get(s) is not None for s in sensors_for(m))
                            for m in detector.modalities)
            return _empty(detector, present), str(exc), False


def _warn(message: str) -> None:
    # Through tqdm, so that the progress bar is redrawn below the line instead of broken.
    tqdm.write(message, file=sys.stderr)


def detect_to_folder(
    detector: Detector,
    source: FrameSource | str | Path,
    out: str | Path,
    *,
    split: str = "test",
    overwrite: bool = False,
    resume: bool = False,
    strict: bool = False,
    max_frames: int | None = None,
    draw_threshold: float = 0.3,
    write_frames: bool = True,
    write_video: bool = True,
    video_format: str = "mp4",
    fps: float = 10.0,
    progress: bool = True,
    checkpoint_seconds: float = CHECKPOINT_SECONDS,
) -> DetectSummary:
    """Run ``detector`` over ``source`` (a `FrameSource` or an input folder, see
    `adafuse.deploy.sources`) and write the files listed in the module docstring.

    Args:
        overwrite: replace an existing output of an earlier detect run.
        resume: continue the output in ``out`` after its last frame (a fresh run where
            ``out`` does not exist or is empty); refused for an output made with other
            settings or another model (``max_frames`` may differ: a larger one extends a
            complete output). Excludes ``overwrite``.
        strict: stop at the first bad sensor file (AdafuseError naming it) instead of
            running that frame without the sensor.
        checkpoint_seconds: seconds between saves of the JSON files during the run.

    Raises AdafuseError for a bad input or output folder (and, with ``strict``, a bad sensor
    file); on any exception, Ctrl-C or SIGTERM (raised as `Terminated`) the frames done are
    saved and the video closed before it propagates."""
    if resume and overwrite:
        raise AdafuseError("--resume continues an output and --overwrite replaces it: pass "
                           "one of them")
    src = source if isinstance(source, FrameSource) else open_source(source, split)
    out = Path(out)
    frames = src.frames if max_frames is None else src.frames[:max_frames]
    settings = _settings(detector, src, draw_threshold=draw_threshold,
                         write_frames=write_frames, write_video=write_video,
                         video_format=video_format, fps=fps)
    loaded = _load_for_resume(out, settings, frames) if resume else None
    if loaded is None:
        prepare_out_dir(out, overwrite)
        done = _Done(records=[], results=[])
    else:
        done, previous_run = loaded
        if previous_run.get("complete") and len(done.records) == len(frames):
            return _summary(out, done, previous_run, resumed_from=len(done.records))
    writer = _Writer(out=out, detector=detector, src=src, frames=frames, settings=settings,
                     done=done, size=src.frame_size(detector.sensors),
                     draw_threshold=draw_threshold, write_frames=write_frames,
                     write_video=write_video, video_format=video_format, fps=fps,
                     strict=strict)
    resumed_from = writer.count
    if loaded is None:
        writer.save(complete=False)  # run.json from the start: the folder is a detect output
    elif resumed_from:
        _warn(f"note: resuming {out} after frame {resumed_from} of {len(frames)}")
    stopped: str | None = "error"
    try:
        with _sigterm_raises():
            _redraw(writer, progress=progress)
            _run_frames(writer, start=resumed_from, progress=progress,
                        checkpoint_seconds=checkpoint_seconds)
        stopped = None
    except Terminated:
        stopped = "SIGTERM"
        raise
    except KeyboardInterrupt:
        stopped = "interrupted (Ctrl-C)"
        raise
    except Exception as exc:
        stopped = f"error: {exc}"
        raise
    finally:
        with _signals_held() as came:
            try:
                writer.close_videos()
            finally:
                writer.save(complete=stopped is None, stopped=stopped)
    if came:  # during the final save of a finished run: the run is saved, now stop
        raise Terminated(f"signal {came[0]}") if came[0] == signal.SIGTERM \
            else KeyboardInterrupt()
    c = writer.counts()
    return DetectSummary(frames=c["frames"], detections=c["detections"], skipped=c["skipped"],
                         seconds=writer.seconds,
                         frames_per_second=c["frames"] / writer.seconds
                         if writer.seconds > 0 else 0.0,
                         mean_timings=c["mean"], out=out, videos=list(writer.videos),
                         sensor_problems=c["sensor_problems"], bad_files=c["bad_files"],
                         resumed_from=resumed_from)


def _summary(out: Path, done: _Done, run: dict[str, Any], *, resumed_from: int
             ) -> DetectSummary:
    """The summary of an output that is already complete (``resume`` has nothing to do)."""
    records = done.records
    seconds = float(run.get("seconds") or 0.0)
    return DetectSummary(
        frames=len(records), detections=sum(r["detections"] for r in records),
        skipped=sum("no_detections_because" in r for r in records), seconds=seconds,
        frames_per_second=len(records) / seconds if seconds > 0 else 0.0,
        mean_timings={k: v / 1000.0 for k, v in run.get("mean_stage_ms", {}).items()},
        out=out, videos=[out / v for v in run.get("videos", [])],
        sensor_problems=sum(bool(r.get("missing_sensors")) for r in records),
        bad_files=sum(bool(r.get("bad_sensor_files")) for r in records),
        resumed_from=resumed_from)


def _redraw(writer: _Writer, *, progress: bool) -> None:
    """Draw the frames an earlier run did into the new video (an MP4 cannot be appended to),
    from their saved detections and the sensor files; their JPEGs are already there."""
    if not writer.write_video or not writer.count:
        return
    modalities = writer.detector.modalities
    todo = zip(writer.frames, writer.done.records, writer.done.results, strict=False)
    for frame, record, entries in tqdm(todo, total=writer.count, desc="redraw video",
                                       unit="frame", disable=not progress):
        writer.draw(frame, writer.read(frame).images,
                    _stored_result(record, entries, modalities), jpeg=False)


def _prime_stream(writer: _Writer, start: int) -> tuple[int | None, str | None]:
    """Where a resumed run starts inside a stream, the detector's stream state as the
    uninterrupted run had it: the previous frame's RGB for optical flow (where that frame
    ran: a frame that could not run resets the stream). Returns the previous frame's image id
    and sequence."""
    if start == 0:
        return None, None
    record, frame = writer.done.records[start - 1], writer.frames[start - 1]
    detector = writer.detector
    if detector.encoder.needs_flow and "no_detections_because" not in record:
        rgb = writer.read(frame).images.get("rgb")
        if rgb is not None:
            detector.encoder.encode(_given(detector, {"rgb": rgb}))
    return record["image_id"], record["sequence"]


def _run_frames(writer: _Writer, *, start: int, progress: bool,
                checkpoint_seconds: float) -> None:
    """Detect on the frames from ``start`` on, appending each to the writer's records."""
    detector, frames = writer.detector, writer.frames
    previous_id, previous_sequence = _prime_stream(writer, start)
    t_loop = time.perf_counter()
    seconds_before = writer.seconds
    bar = tqdm(frames[start:], desc="detect", unit="frame", disable=not progress,
               initial=start, total=len(frames))
    try:
        for i, frame in enumerate(bar):
            read = writer.read(frame)
            if writer.strict and read.problems:
                raise AdafuseError(f"{next(iter(read.problems.values()))} (--strict stops at "
                                   "the first bad sensor file; without it the frame runs "
                                   "without that sensor)")
            if read.missing:
                _warn(f"warning: frame {_frame_label(frame)} (image {frame.image_id}): "
                      + "; ".join(f"{s} treated as missing: {why}"
                                  for s, why in read.missing.items()))
            # A new stream where the sequence changes, or where the dataset records another
            # previous frame than the one just processed (optical flow restarts from zero).
            if frame.sequence != previous_sequence or (
                    frame.previous_image_id is not None
                    and frame.previous_image_id != previous_id):
                detector.reset()
            previous_id, previous_sequence = frame.image_id, frame.sequence
            result, reason, skipped = writer.detect(frame, read)
            record: dict[str, Any] = {
                "image_id": frame.image_id, "sequence": frame.sequence,
                "files": {k: str(v) for k, v in frame.files.items()},
                "present": dict(zip(detector.modalities, result.present, strict=True)),
                "frame_gate_weights": result.frame_gate_weights,
                "detections": len(result),
                "timings_ms": {k: round(1000 * v, 2) for k, v in result.timings.items()}}
            record.update(frame.extra)
            if read.missing:
                record["missing_sensors"] = read.missing
            if read.problems:
                record["bad_sensor_files"] = sorted(read.problems)
            if reason:
                record["no_detections_because"] = reason
            if skipped:
                record["skipped"] = True
            annotated = writer.draw(frame, read.images, result, jpeg=True)
            if annotated is not None:
                record["annotated"] = annotated
            writer.done.results.append(result.to_coco(frame.image_id))
            writer.done.records.append(record)
            writer.seconds = seconds_before + time.perf_counter() - t_loop
            writer.maybe_checkpoint(checkpoint_seconds)
            bar.set_postfix(fps=f"{(i + 1) / max(1e-9, time.perf_counter() - t_loop):.1f}",
                            dets=len(result))
    finally:
        writer.seconds = seconds_before + time.perf_counter() - t_loop
        bar.close()
