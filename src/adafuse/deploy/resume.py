"""Resuming ``adafuse detect`` (``resume``): what an output must share with the command that
continues it, reading back the frames it holds, and the state a resumed run starts from.

* `run_settings`: the settings a resumed run must share with the run it continues (the
  model's digest among them), recorded in ``run.json``;
* `load_for_resume`: the frames done by an earlier run, checked against ``run.json``'s
  settings, the input's frames and each other; refused with a message saying what differs;
* `redraw_done`: the frames done drawn again into the new video from their saved detections
  (an MP4 cannot be appended to);
* `prime_stream`: the detector's stream state (the previous RGB frame, for optical flow) as
  the uninterrupted run had it.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from adafuse.core.errors import AdafuseError
from adafuse.core.files import read_json
from adafuse.core.settings import settings_diff
from adafuse.deploy.detector import Detector, FrameDetections
from adafuse.deploy.output import RUN_MARKER, FramesDone, OutputWriter, given_images
from adafuse.deploy.sources import FolderFrame, FrameSource

__all__ = ["load_for_resume", "prime_stream", "redraw_done", "run_settings"]


_NOT_RESUMABLE = "the output cannot be resumed (pass --overwrite to start again)"


def _model_sha256(detector: Detector) -> str:
    """A digest of everything in the model that changes detections: weights, fusion rule,
    box source, scale, windows and flow settings (a retrained run in the same folder
    differs). Not `adafuse.core.files.tensor_digest`: another digest (dtypes, shapes, sorted
    names, no settings) would refuse to resume the outputs written before."""
    model = detector.model
    h = hashlib.sha256(repr((model.arch, model.modalities, model.method, model.box_source,
                             model.scale, model.proposals, model.flow)).encode())
    modules = [*model.experts, *([model.fusion_head] if model.fusion_head is not None else [])]
    for module in modules:
        for name, tensor in module.state_dict().items():
            h.update(name.encode())
            h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def run_settings(detector: Detector, src: FrameSource, *, draw_threshold: float,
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


def load_for_resume(out: Path, settings: dict[str, Any], frames: list[FolderFrame]
                    ) -> tuple[FramesDone, dict[str, Any]] | None:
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
    done = FramesDone(records=records, results=[by_id[r["image_id"]] for r in records],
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


def redraw_done(writer: OutputWriter, *, progress: bool) -> None:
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


def prime_stream(writer: OutputWriter, start: int) -> tuple[int | None, str | None]:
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
            detector.encoder.encode(given_images(detector, {"rgb": rgb}))
    return record["image_id"], record["sequence"]
