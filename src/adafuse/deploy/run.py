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

Here: `detect_to_folder`, the detection loop and the signals; the files are written by
`adafuse.deploy.output.OutputWriter`, and `adafuse.deploy.resume` reads them back to resume.
"""

from __future__ import annotations

import contextlib
import shutil
import signal
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from adafuse.core.errors import AdafuseError
from adafuse.deploy.detector import Detector
from adafuse.deploy.output import RUN_MARKER, FramesDone, OutputWriter, frame_label
from adafuse.deploy.resume import load_for_resume, prime_stream, redraw_done, run_settings
from adafuse.deploy.sources import FrameSource, open_source

__all__ = ["CHECKPOINT_SECONDS", "DetectSummary", "Terminated", "detect_to_folder",
           "prepare_out_dir"]

# Seconds between the JSON checkpoints of a run. Each checkpoint rewrites the whole files, so
# the interval also grows to 20x the last write's time (at most ~5% of the run spent saving).
CHECKPOINT_SECONDS = 10.0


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
    settings = run_settings(detector, src, draw_threshold=draw_threshold,
                            write_frames=write_frames, write_video=write_video,
                            video_format=video_format, fps=fps)
    loaded = load_for_resume(out, settings, frames) if resume else None
    if loaded is None:
        prepare_out_dir(out, overwrite)
        done = FramesDone(records=[], results=[])
    else:
        done, previous_run = loaded
        if previous_run.get("complete") and len(done.records) == len(frames):
            return _summary(out, done, previous_run, resumed_from=len(done.records))
    writer = OutputWriter(out=out, detector=detector, src=src, frames=frames,
                          settings=settings, done=done, size=src.frame_size(detector.sensors),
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
            redraw_done(writer, progress=progress)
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


def _summary(out: Path, done: FramesDone, run: dict[str, Any], *, resumed_from: int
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


def _run_frames(writer: OutputWriter, *, start: int, progress: bool,
                checkpoint_seconds: float) -> None:
    """Detect on the frames from ``start`` on, appending each to the writer's records."""
    detector, frames = writer.detector, writer.frames
    previous_id, previous_sequence = prime_stream(writer, start)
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
                _warn(f"warning: frame {frame_label(frame)} (image {frame.image_id}): "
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
