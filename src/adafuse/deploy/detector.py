"""`Detector`: the Python API of a trained model on live frames.

    det = Detector.load("mode-rgbd-cifarnet")
    result = det(rgb, depth)            # (H, W, 3) uint8 RGB, (H, W) depth in mm
    result.boxes, result.scores         # (D, 4) (x1, y1, x2, y2) pixels, (D,)
    result.weights, result.frame_weights  # per detection (D, M) and per frame (M,)

It runs the evaluation's region path (`adafuse.detector.RegionPipeline`, what
``adafuse evaluate`` runs): every present expert's backbone, candidate windows, the model's
fusion rule (`adafuse.fusion.rules`) on the regions that can pass the threshold, then
clipping, NMS 0.3 and at most 100 detections (per frame: `adafuse.deploy.frame_detect`).

Missing sensors: pass None. MoDE, switching and average renormalise over the experts whose
sensors are there; late fusion, channel fusion (``rgb+depth``), a single expert without its
sensor and boxes taken from a missing expert raise `MissingSensorError` saying so.

Bad sensor frames: an array of the wrong shape or dtype (or an empty one, or a depth frame
of another size than the RGB frame) raises AdafuseError saying what is wrong. With
``on_bad_sensor="missing"`` it is a missing sensor on that frame instead (a camera that
delivers a garbled frame now and then): the frame runs with the other sensors, and
`FrameDetections.bad_sensors` says which one was dropped and why.

Streams: a model with a flow expert computes optical flow from the previous RGB frame passed
to the same detector; call `Detector.reset` between unrelated clips (the first frame of a
stream gets zero flow, as a sequence's first frame in the dataset).

Speed of RoI max pooling models (``fast=True``, the default; docs/deployment.md has the
measurements): the same quantities, computed with less work and fewer synchronisation points:

* backbones on channels-last copies of the weights (oneDNN's fast kernels for any input),
  the experts side by side in threads with one torch thread each (`expert_threads`);
* depth encoded by table look-up (`adafuse.deploy.inputs`);
* RoI max pooling by table look-up, once per distinct rounded window (10k of the 35.8k);
  for CifarNet a linear pre-filter skips the windows whose logit is clearly below the
  threshold, and the heads and the gate's first layer read the pooled maps in their
  gathered layout (`adafuse.deploy.regions`).

RoI Align experts (``cifarnet-bn-align``, the shipped models) sample each window at its
exact coordinates, so windows do not share pooled maps; they detect through the pipeline
itself: every window's logit from the separable window table, the exact heads on the few
hundred candidates (``fast=False``: every window scored, the pipeline's reference).

The max-pooling path pools exactly; its sums are in another order, so scores agree with the
evaluation's to float32 rounding (~1e-7). NMS then sometimes breaks a near-tie between two
overlapping windows (often two windows over the same feature cells) the other way, so a
frame's list can differ from the evaluation's in which of two near-equal windows is kept;
over the test split AP is the same (15.66 vs 15.65).
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from adafuse.core.device import resolve_device
from adafuse.core.errors import AdafuseError
from adafuse.deploy.frame_detect import FrameRunner
from adafuse.deploy.inputs import EncodedFrame, FrameEncoder, sensors_for
from adafuse.deploy.zoo import ShippedModel, load_model
from adafuse.detector import PIPELINE_STAGES, MissingSensorError
from adafuse.fusion import check_sensors

__all__ = ["STAGES", "Detector", "FrameDetections", "MissingSensorError"]

# The timed stages of one frame, in order (seconds in `FrameDetections.timings`).
STAGES = ("encode", "flow", "backbones", *PIPELINE_STAGES)


@dataclass
class FrameDetections:
    """Detections of one frame.

    Attributes:
        boxes: (D, 4) float32 (x1, y1, x2, y2) pixels of the frame as passed in.
        scores: (D,) float32 fused person probabilities, decreasing.
        weights: (D, M) float32 each detection's expert weights (the gate's for MoDE; one-hot
            for switching; uniform over present experts for average and late fusion; ones
            for a single expert); columns follow ``modalities``, missing experts get 0.
        frame_weights: (M,) the frame's mean expert weight over its detections (over its
            candidate regions when it has none; NaN when it has neither).
        modalities: the model's modalities; present: whether each one's sensors were there.
        timings: seconds per stage (`STAGES`).
        bad_sensors: sensor -> why its array was treated as missing
            (``on_bad_sensor="missing"``); empty when every array given was usable.
    """

    boxes: np.ndarray
    scores: np.ndarray
    weights: np.ndarray
    frame_weights: np.ndarray
    modalities: tuple[str, ...]
    present: tuple[bool, ...]
    timings: dict[str, float] = field(default_factory=dict)
    bad_sensors: dict[str, str] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.scores.shape[0])

    def gate_weights(self, index: int) -> dict[str, float]:
        """Detection ``index``'s weight per modality."""
        return {m: float(w) for m, w in zip(self.modalities, self.weights[index], strict=True)}

    @property
    def frame_gate_weights(self) -> dict[str, float | None]:
        """The frame's weight per modality (None where undefined)."""
        return {m: (None if np.isnan(w) else float(w))
                for m, w in zip(self.modalities, self.frame_weights, strict=True)}

    def to_coco(self, image_id: int, category_id: int = 1) -> list[dict[str, Any]]:
        """COCO results entries: ``image_id``, ``category_id``, ``bbox`` [x, y, w, h],
        ``score`` and ``gate_weights`` {modality: weight}."""
        out = []
        for i in range(len(self)):
            x1, y1, x2, y2 = (float(v) for v in self.boxes[i])
            out.append({"image_id": int(image_id), "category_id": int(category_id),
                        "bbox": [round(x1, 2), round(y1, 2), round(x2 - x1, 2),
                                 round(y2 - y1, 2)],
                        "score": round(float(self.scores[i]), 5),
                        "gate_weights": {m: round(w, 4) for m, w in
                                         self.gate_weights(i).items()}})
        return out

class Detector:
    """A loaded model that detects people in RGB-D frames; see the module docstring.

    One detector follows one stream (it keeps the previous frame for optical flow); use one
    per camera or thread.

    Args:
        model: a `ShippedModel` (`Detector.load` reads one by name or path).
        device: ``"cpu"``, ``"cuda"``, ``"cuda:N"`` or ``"auto"``.
        score_threshold: regions at or below this fused probability are dropped (0.05).
        nms_threshold: NMS IoU (0.3); max_detections: at most this many per frame (100).
        fast: the fast region path (see the module docstring) or the evaluation's.
        color_order: ``"rgb"`` or ``"bgr"`` (OpenCV) for RGB frames.
        depth_unit: ``"mm"`` (the dataset's 16-bit PNGs) or ``"m"`` for depth frames.
        expert_threads: threads running the experts side by side in the fast path, each
            with one torch thread (None: one per expert up to ``torch.get_num_threads()``;
            1: the experts in turn with torch's threads). Same results either way.
        on_bad_sensor: ``"raise"`` (AdafuseError for a sensor array of the wrong shape or
            dtype) or ``"missing"`` (that sensor is missing on the frame; the reason is in
            `FrameDetections.bad_sensors`).
    """

    def __init__(self, *, model: ShippedModel, device: str = "cpu",
                 score_threshold: float = 0.05, nms_threshold: float = 0.3,
                 max_detections: int = 100, fast: bool = True, color_order: str = "rgb",
                 depth_unit: str = "mm", expert_threads: int | None = None,
                 on_bad_sensor: str = "raise") -> None:
        if not 0 <= score_threshold < 1:
            raise AdafuseError(f"score_threshold must be in [0, 1), got {score_threshold}")
        if not 0 < nms_threshold <= 1:
            raise AdafuseError(f"nms_threshold must be in (0, 1], got {nms_threshold}")
        if max_detections < 1:
            raise AdafuseError(f"max_detections must be >= 1, got {max_detections}")
        self.model = model
        self.device = resolve_device(device)
        self.score_threshold = float(score_threshold)
        self.nms_threshold = float(nms_threshold)
        self.max_detections = int(max_detections)
        self.fast = bool(fast)
        self.experts = [e.to(self.device).eval() for e in model.experts]
        self.fused = model.fused_detector().to(self.device).eval() if model.is_fused else None
        self.encoder = FrameEncoder(modalities=model.modalities, scale=model.scale,
                                    flow=model.flow, color_order=color_order,
                                    depth_unit=depth_unit, on_bad_sensor=on_bad_sensor)
        # The per-frame computation (`adafuse.deploy.frame_detect`): backbones, windows,
        # heads, fusion, NMS.
        self._runner = FrameRunner(model=model, experts=self.experts, fused=self.fused,
                                   device=self.device, score_threshold=self.score_threshold,
                                   nms_threshold=self.nms_threshold,
                                   max_detections=self.max_detections, fast=self.fast,
                                   expert_threads=expert_threads)

    @classmethod
    def load(cls, path_or_name: str | os.PathLike[str], **kwargs: Any) -> Detector:
        """A detector for a shipped model name (e.g. ``"mode-rgbd-cifarnet"``), a shipped
        model folder or a training run folder; ``kwargs`` as for the constructor."""
        return cls(model=load_model(path_or_name), **kwargs)

    @property
    def name(self) -> str:
        return self.model.name

    @property
    def modalities(self) -> tuple[str, ...]:
        return self.model.modalities

    @property
    def sensors(self) -> tuple[str, ...]:
        """The sensors the model reads (``rgb``, ``depth``)."""
        return tuple(s for s in ("rgb", "depth")
                     if any(s in sensors_for(m) for m in self.modalities))

    def reset(self) -> None:
        """Start a new stream (the next frame gets zero optical flow)."""
        self.encoder.reset()

    @property
    def on_bad_sensor(self) -> str:
        """``"raise"`` or ``"missing"``: what a malformed sensor array does."""
        return self.encoder.on_bad_sensor

    def __call__(self, rgb: Any = None, depth: Any = None) -> FrameDetections:
        """Detect people in one frame: ``rgb`` (H, W, 3) uint8 and ``depth`` (H, W), numpy
        arrays or torch tensors, None for a missing sensor. See `FrameDetections`.

        Raises AdafuseError for an array of the wrong shape or dtype (``on_bad_sensor=
        "missing"``: that sensor is missing instead) and `MissingSensorError` where the model
        cannot run without the sensors missing."""
        return self.detect({"rgb": rgb, "depth": depth})

    def detect(self, sensors: Mapping[str, Any]) -> FrameDetections:
        """As calling the detector, with the sensors as a mapping."""
        t0 = time.perf_counter()
        frame = self.encoder.encode(sensors)
        encode = time.perf_counter() - t0 - frame.flow_seconds
        result = self.detect_encoded(frame)
        result.timings["encode"] = encode
        result.timings["flow"] = frame.flow_seconds
        return result

    def cannot_run_because(self, present: Sequence[bool]) -> str | None:
        """Why the model cannot run with only the modalities marked ``present`` (one bool
        per modality), as `MissingSensorError` would say; None where it can."""
        try:
            self._check_sensors(present)
        except MissingSensorError as exc:
            return str(exc)
        return None

    def close(self) -> None:
        """Stop the expert threads (also done when the detector is garbage collected)."""
        self._runner.close()

    # no_grad, not inference_mode: the experts' heads memoise their window tensors by version
    # counter, which inference tensors lack (and detect_all runs under no_grad too).
    @torch.no_grad()
    def detect_encoded(self, frame: EncodedFrame) -> FrameDetections:
        """Detections of an already encoded frame (`FrameEncoder.encode`)."""
        timings = dict.fromkeys(STAGES, 0.0)
        present = [frame.present[m] for m in self.modalities]
        try:
            self._check_sensors(present)
        except MissingSensorError as exc:
            if not frame.bad_sensors:
                raise
            # Say why the sensor is missing: it was given, but unusable.
            raise MissingSensorError(f"{exc}; dropped: " + "; ".join(
                f"{k}: {v}" for k, v in frame.bad_sensors.items())) from None
        boxes, scores, weights, frame_weights = self._runner.run(frame, present, timings)
        # Back to the pixels of the frame as given (the model may resize it).
        sy = frame.input_size[0] / frame.size[0]
        sx = frame.input_size[1] / frame.size[1]
        boxes = boxes.cpu() * torch.tensor([sx, sy, sx, sy], dtype=boxes.dtype)
        return FrameDetections(boxes=boxes.numpy().astype(np.float32),
                               scores=scores.cpu().numpy().astype(np.float32),
                               weights=weights.cpu().numpy().astype(np.float32),
                               frame_weights=frame_weights.cpu().numpy().astype(np.float32),
                               modalities=self.modalities, present=tuple(present),
                               timings=timings, bad_sensors=dict(frame.bad_sensors))

    # -- which sensors a frame needs ----------------------------------------------------------

    def _check_sensors(self, present: Sequence[bool]) -> None:
        mods = self.modalities
        missing = [m for m, p in zip(mods, present, strict=True) if not p]
        if not missing:
            return
        if self.fused is None:
            m = mods[0]
            need = " and ".join(sensors_for(m))
            kind = "channel fusion (rgb+depth)" if len(sensors_for(m)) > 1 else f"the {m} expert"
            raise MissingSensorError(f"{kind} of model {self.name!r} needs the {need} "
                                     f"sensor{'s' if len(sensors_for(m)) > 1 else ''}, "
                                     "missing on this frame (a MoDE or average model "
                                     "renormalises over the sensors present)")
        if len(missing) == len(mods):
            raise MissingSensorError(f"every sensor model {self.name!r} reads is missing")
        check_sensors(self.fused.rule, torch.tensor([list(present)]), self.fused.box_source,
                      mods)
