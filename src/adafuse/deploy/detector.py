"""`Detector`: the Python API of a trained model on live frames.

    det = Detector.load("mode-rgbd-cifarnet")
    result = det(rgb, depth)            # (H, W, 3) uint8 RGB, (H, W) depth in mm
    result.boxes, result.scores         # (D, 4) (x1, y1, x2, y2) pixels, (D,)
    result.weights, result.frame_weights  # per detection (D, M) and per frame (M,)

It runs the evaluation's region path (`adafuse.detector.RegionPipeline`, what
``adafuse evaluate`` runs): every present expert's backbone, candidate windows, the model's
fusion rule (`adafuse.fusion.rules`) on the regions that can pass the threshold, then
clipping, NMS 0.3 and at most 100 detections.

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

import copy
import os
import threading
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from adafuse.core.device import resolve_device
from adafuse.core.errors import AdafuseError
from adafuse.deploy.inputs import EncodedFrame, FrameEncoder, sensors_for
from adafuse.deploy.regions import FlatHeads, LinearPrefilter, RoIPoolPlan, head_is_linear
from adafuse.deploy.zoo import ShippedModel, load_model
from adafuse.detector import (
    PIPELINE_STAGES,
    FusedOutput,
    MissingSensorError,
    RegionPipeline,
    detections_from_output,
)
from adafuse.detector.tables import PREFILTER_MARGIN, probability_logit
from adafuse.fusion import check_sensors, region_boxes
from adafuse.models import ExpertOutput, FastRCNNExpert
from adafuse.ops.sampling import PERSON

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


def _placeholder(expert: FastRCNNExpert, n: int, device: torch.device) -> ExpertOutput:
    """Outputs of an expert whose sensor is missing: zeros. The fusion masks its features and
    gives it weight 0, so these values never reach a result (evaluation runs the expert on the
    unused image instead; 0 * p is 0 either way)."""
    c, p, _ = expert.feature_shape
    k = expert.head.num_classes
    return ExpertOutput(distinct_features=torch.zeros((n, c, p, p), device=device),
                        class_logits=torch.zeros((n, k), device=device),
                        class_probs=torch.zeros((n, k), device=device),
                        box_deltas=torch.zeros((n, 4 * k), device=device),
                        regions_per_image=(n,),
                        frame_features=torch.zeros((1, c), device=device))


def _flat_expert(flat: FlatHeads, k: int, plan: RoIPoolPlan, table: Tensor, rows: Tensor
                 ) -> tuple[Tensor, Tensor, Tensor | None]:
    """Expert k's probabilities, box deltas and gate term on the distinct windows ``rows``."""
    logits, deltas, term = flat.run(k, plan.gather(table, rows))
    return torch.softmax(logits, dim=1), deltas, term


def _single_threaded() -> None:
    torch.set_num_threads(1)


def _no_grad(fn: Any, *args: Any) -> Any:
    # Grad mode is per thread: the caller's no_grad does not reach the expert threads.
    with torch.no_grad():
        return fn(*args)


@dataclass
class _Entries:
    """Per distinct rounded window (n of them): what the fusion gives, before the boxes.

    Attributes:
        rows: (n,) the distinct windows (indices into the plan's entries).
        expert_probs: (n, M, C); deltas: (n, M, 4C) each expert's box deltas (zeros for a
            missing expert); fused_probs: (n, C); weights: (n, M).
    """

    rows: Tensor
    expert_probs: Tensor
    deltas: Tensor
    fused_probs: Tensor
    weights: Tensor
    head_output: Tensor | None = None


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
        # The pooling tables are RoI max pooling's; RoI Align experts have their own fast path.
        self._align = any(e.head.pooling == "align" for e in self.experts)
        # The fast path's backbones: copies with channels-last weights. With them oneDNN
        # picks its channels-last kernels for any input layout (4x faster for CifarNet at
        # 640x480, same arithmetic up to float rounding); the model itself is untouched.
        self._backbones = [copy.deepcopy(e.backbone).to(memory_format=torch.channels_last)
                           for e in self.experts] if fast else []
        self.fused = model.fused_detector().to(self.device).eval() if model.is_fused else None
        self.encoder = FrameEncoder(modalities=model.modalities, scale=model.scale,
                                    flow=model.flow, color_order=color_order,
                                    depth_unit=depth_unit, on_bad_sensor=on_bad_sensor)
        # The evaluation's region path (`RegionPipeline`): with candidates (the fast path of
        # RoI Align experts) and without (the reference, fast=False).
        singles = () if self.fused is not None else (model.modalities[0],)
        detectors = {model.name: self.fused} if self.fused is not None else {}
        experts = dict(zip(model.modalities, self.experts, strict=True))
        self._pipelines = {
            candidates: RegionPipeline(experts=experts, detectors=detectors, singles=singles,
                                       score_threshold=self.score_threshold,
                                       nms_threshold=self.nms_threshold,
                                       max_detections=self.max_detections,
                                       candidates=candidates)
            for candidates in (True, False)}
        # RoI max pooling's fast path: the pre-filter needs every expert's class layer to read
        # the pooled maps linearly, and a fusion bounded by its experts (not late fusion).
        self._prefilters = ([LinearPrefilter.from_head(e.head) for e in self.experts]
                            if not self._align and all(head_is_linear(e.head)
                                                       for e in self.experts)
                            and (self.fused is None or self.fused.rule.bounded_by_experts)
                            else None)
        head = model.fusion_head
        self._flat = (FlatHeads(experts=self.experts, fusion_head=head).to(self.device)
                      if not self._align and FlatHeads.applies(self.experts, head) else None)
        self._regions: dict[tuple[int, int], Tensor] = {}
        self._plans: dict[tuple[int, int, int, int], RoIPoolPlan] = {}
        self._lock = threading.Lock()  # expert threads may ask for the same plan
        self._expert_threads = expert_threads
        self._pool = (self._expert_pool(expert_threads) if self.fast and not self._align
                      else None)
        self._pool_pid = os.getpid()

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

    # -- the computation ---------------------------------------------------------------------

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

    def _expert_pool(self, expert_threads: int | None) -> ThreadPoolExecutor | None:
        """Threads that run the experts side by side, one torch thread each, or None.

        Why: every torch operation spreads over the intra-op threads and waits for all of
        them at its end; a frame is hundreds of small operations, and on a busy machine one
        descheduled thread stalls each of them (measured: two CifarNet backbones at 640x480
        took 0.74 s in turn with 2 threads vs 0.10 s side by side with 1 thread each, under a
        load average of 5 on 2 cores; the results are identical). ``None`` (auto) gives one
        thread per expert up to torch's thread count; 1 runs the experts in turn."""
        n = len(self.experts)
        want = min(n, torch.get_num_threads()) if expert_threads is None else expert_threads
        if want < 1:
            raise AdafuseError(f"expert_threads must be >= 1, got {expert_threads}")
        if want < 2 or n < 2 or self.device.type != "cpu":
            return None
        main_threads = torch.get_num_threads()
        pool = ThreadPoolExecutor(max_workers=min(want, n), thread_name_prefix="adafuse-expert",
                                  initializer=_single_threaded)
        # Start every worker now (the barrier holds each task until all run on distinct
        # threads), then restore torch's default for threads created later: OpenMP keeps the
        # thread count per thread, so the workers stay at one and this thread at its own.
        barrier = threading.Barrier(min(want, n), timeout=60)
        for f in [pool.submit(barrier.wait) for _ in range(min(want, n))]:
            f.result()
        torch.set_num_threads(main_threads)
        return pool

    def close(self) -> None:
        """Stop the expert threads (also done when the detector is garbage collected)."""
        if self._pool is not None:
            self._pool.shutdown(wait=False)
            self._pool = None

    def __del__(self) -> None:
        pool = getattr(self, "_pool", None)
        if pool is not None:
            pool.shutdown(wait=False)

    def _regions_for(self, size: tuple[int, int]) -> Tensor:
        with self._lock:
            if size not in self._regions:
                self._regions[size] = self.model.proposals.build(size[0])(size).to(
                    self.device)
            return self._regions[size]

    def _plan_for(self, size: tuple[int, int], feature_size: tuple[int, int]) -> RoIPoolPlan:
        key = (*size, *feature_size)
        regions = self._regions_for(size)
        with self._lock:
            return self._plan_locked(key, regions)

    def _plan_locked(self, key: tuple[int, int, int, int], regions: Tensor) -> RoIPoolPlan:
        feature_size = key[2:]
        if key not in self._plans:
            head = self.experts[0].head
            plan = RoIPoolPlan(boxes=regions, feature_size=feature_size,
                               pool_size=head.pool_size, spatial_scale=head.spatial_scale)
            self._plans[key] = plan.to(self.device)
        return self._plans[key]

    def _expert_tables(self, k: int, image: Tensor, size: tuple[int, int]
                       ) -> tuple[RoIPoolPlan, Tensor, Tensor | None, float, float, Tensor]:
        """Expert k's backbone (channels-last), pooling table and pre-filter logits; returns
        them with the backbone's and the rest's seconds and the frame features (1, C) (the
        context a gate may read). Runs in an expert thread."""
        t0 = time.perf_counter()
        x = image.to(self.device).contiguous(memory_format=torch.channels_last)
        fmap = self._backbones[k](x)
        t1 = time.perf_counter()
        plan = self._plan_for(size, (int(fmap.shape[-2]), int(fmap.shape[-1])))
        table = plan.table(fmap)
        logits = (self._prefilters[k].logits(plan, table) if self._prefilters is not None
                  else None)
        frame = fmap.mean(dim=(2, 3))
        return plan, table, logits, t1 - t0, time.perf_counter() - t1, frame

    def _tables(self, frame: EncodedFrame, timings: dict[str, float]
                ) -> tuple[RoIPoolPlan, dict[int, Tensor], Tensor, dict[int, Tensor]]:
        """Backbones, each present expert's pooling table, and the distinct rounded windows
        that can pass the threshold (all when the pre-filter does not apply). Returns the
        plan, {expert: table}, those distinct indices and {expert: frame features (1, C)}."""
        present = [k for k, m in enumerate(self.modalities) if m in frame.images]
        jobs = {k: (self._expert_tables, k, frame.images[self.modalities[k]], frame.size)
                for k in present}
        t0 = time.perf_counter()
        done = self._run_per_expert(jobs)
        wall = time.perf_counter() - t0
        plan = done[present[0]][0]
        tables = {k: r[1] for k, r in done.items()}
        frames = {k: r[5] for k, r in done.items()}
        # Stage times are wall-clock: with experts in parallel threads, the slowest's.
        backbones = max(r[3] for r in done.values()) if self._pool is not None else sum(
            r[3] for r in done.values())
        timings["backbones"] += backbones
        timings["heads"] += wall - backbones
        if self._prefilters is not None:
            best = torch.stack([r[2] for r in done.values()]).amax(dim=0)
            floor = probability_logit(self.score_threshold) - PREFILTER_MARGIN
            rows = torch.nonzero(best > floor).squeeze(1)
        else:
            rows = torch.arange(plan.num_distinct, device=self.device)
        return plan, tables, rows, frames

    def _run_per_expert(self, jobs: dict[int, tuple]) -> dict[int, Any]:
        """{k: (fn, *args)} -> {k: fn(*args)}, in the expert threads when there are several
        jobs and a pool, else in turn."""
        if self._pool is not None and self._pool_pid != os.getpid():
            # A forked child has the pool object but not its threads: make new ones.
            self._pool = self._expert_pool(self._expert_threads)
            self._pool_pid = os.getpid()
        if self._pool is None or len(jobs) < 2:
            return {k: fn(*args) for k, (fn, *args) in jobs.items()}
        futures = {k: self._pool.submit(_no_grad, fn, *args) for k, (fn, *args) in jobs.items()}
        return {k: f.result() for k, f in futures.items()}

    def _keep(self, probs: Tensor, present: list[bool]) -> Tensor | None:
        """(n,) bool: some present expert scores the entry above the threshold (None: no
        pruning, for a rule not bounded by its experts). probs: (n, M, C)."""
        if self.fused is not None and not self.fused.rule.bounded_by_experts:
            return None
        idx = [k for k, p in enumerate(present) if p]
        return probs[:, idx, PERSON].amax(dim=1) > self.score_threshold

    def _entries_flat(self, plan: RoIPoolPlan, tables: dict[int, Tensor], rows: Tensor,
                      present: list[bool], frames: dict[int, Tensor],
                      timings: dict[str, float]) -> _Entries:
        """Experts and fusion per distinct window with `FlatHeads` (CifarNet): the heads and
        the fusion head's first layer on features kept in the gathered layout, then the
        model's rule."""
        t0 = time.perf_counter()
        flat, m = self._flat, len(self.experts)
        n, classes = int(rows.shape[0]), flat.num_classes
        probs = torch.zeros((n, m, classes), device=self.device)
        deltas = torch.zeros((n, m, 4 * classes), device=self.device)
        terms = []
        heads = self._run_per_expert({k: (_flat_expert, flat, k, plan, table, rows)
                                      for k, table in tables.items()})
        for k, (p, d, term) in heads.items():
            probs[:, k] = p
            deltas[:, k] = d
            if term is not None:
                terms.append(term)
        keep = self._keep(probs, present)
        t1 = time.perf_counter()
        timings["heads"] += t1 - t0
        fusion = flat.fusion_logits(terms, frames) if terms else None
        if keep is not None:
            rows, probs, deltas = rows[keep], probs[keep], deltas[keep]
            fusion = None if fusion is None else fusion[keep]
        n = int(rows.shape[0])
        if self.fused is None:
            timings["fusion"] += time.perf_counter() - t1
            return _Entries(rows=rows, expert_probs=probs, deltas=deltas,
                            fused_probs=probs[:, 0],
                            weights=torch.ones((n, 1), device=self.device))
        mask = torch.tensor(present, device=self.device).expand(n, m)
        fused = self.fused.rule.combine(probs, mask, fusion)
        timings["fusion"] += time.perf_counter() - t1
        return _Entries(rows=rows, expert_probs=probs, deltas=deltas, fused_probs=fused.probs,
                        weights=fused.weights, head_output=fusion)

    def _entries_structured(self, plan: RoIPoolPlan, tables: dict[int, Tensor], rows: Tensor,
                            present: list[bool], regions: Tensor, frames: dict[int, Tensor],
                            timings: dict[str, float]) -> _Entries:
        """Experts per distinct window through their own head modules (any architecture),
        fused by FusedDetector.fuse."""
        t0 = time.perf_counter()
        outs = {}
        for k, table in tables.items():
            head = self.experts[k].head
            parts = []
            # Chunks bound the memory of heads without the pre-filter (all distinct windows).
            for chunk in rows.split(4096):
                features = head.conv(plan.pool(table, chunk))
                hidden = head.fc(features)
                parts.append((features, head.cls_score(hidden), head.bbox_pred(hidden)))
            logits = torch.cat([q[1] for q in parts])
            outs[k] = ExpertOutput(distinct_features=torch.cat([q[0] for q in parts]),
                                   class_logits=logits,
                                   class_probs=torch.softmax(logits, dim=1),
                                   box_deltas=torch.cat([q[2] for q in parts]),
                                   regions_per_image=(int(rows.shape[0]),),
                                   frame_features=frames[k])
        keep = self._keep(torch.stack([outs[k].class_probs if k in outs else
                                       torch.zeros_like(next(iter(outs.values())).class_probs)
                                       for k in range(len(self.experts))], dim=1), present)
        if keep is not None:
            outs = {k: o.select(keep) for k, o in outs.items()}
            rows = rows[keep]
        n = int(rows.shape[0])
        full = [outs[k] if k in outs else _placeholder(e, n, self.device)
                for k, e in enumerate(self.experts)]
        deltas = torch.stack([o.box_deltas for o in full], dim=1)
        t1 = time.perf_counter()
        timings["heads"] += t1 - t0
        if self.fused is None:
            probs = full[0].class_probs[:, None]
            return _Entries(rows=rows, expert_probs=probs, deltas=deltas,
                            fused_probs=probs[:, 0],
                            weights=torch.ones((n, 1), device=self.device))
        # Fused once per distinct window: any representative window gives the same
        # probabilities and weights (boxes are recomputed per window afterwards).
        out = self.fused.fuse(full, [regions[plan.first[rows]]],
                              torch.tensor(present, device=self.device))
        timings["fusion"] += time.perf_counter() - t1
        return _Entries(rows=rows, expert_probs=out.expert_probs, deltas=deltas,
                        fused_probs=out.fused_probs, weights=out.weights,
                        head_output=out.head_output)

    def _detect_fast(self, frame: EncodedFrame, regions: Tensor, present: list[bool],
                     timings: dict[str, float]) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The fast path of RoI max pooling experts: experts and fusion once per distinct
        rounded window (identical pooled maps give identical outputs), boxes per window.
        Returns boxes, scores, weights and frame weights as `detect_encoded` does."""
        plan, tables, rows, frames = self._tables(frame, timings)
        size, m, thr = frame.size, len(self.modalities), self.score_threshold
        if self._flat is not None:
            entries = self._entries_flat(plan, tables, rows, present, frames, timings)
        else:
            entries = self._entries_structured(plan, tables, rows, present, regions, frames,
                                               timings)
        t1 = time.perf_counter()
        # Windows whose distinct entry survived, and each one's row in the entries.
        position = torch.full((plan.num_distinct,), -1, dtype=torch.int64, device=self.device)
        position[entries.rows] = torch.arange(entries.rows.shape[0], device=self.device)
        at = position[plan.inverse]
        chosen = torch.nonzero(at >= 0).squeeze(1)
        at, regs = at[chosen], regions[chosen]
        if chosen.shape[0] == 0:
            timings["fusion"] += time.perf_counter() - t1
            return (torch.zeros((0, 4)), torch.zeros(0), torch.zeros((0, m)),
                    torch.full((m,), float("nan")) if self.fused is not None else torch.ones(1))
        deltas = entries.deltas[at]
        expert_boxes = torch.stack([e.person_boxes(deltas[:, k], [regs]) for k, e in
                                    enumerate(self.experts)], dim=1)
        weights = entries.weights[at]
        expert_probs = entries.expert_probs[at]
        boxes = (expert_boxes[:, 0] if self.fused is None else
                 region_boxes(weights, expert_probs, expert_boxes, self.model.box_source,
                              self.modalities))
        fused = FusedOutput(
            fused_probs=entries.fused_probs[at], weights=weights,
            head_output=None if entries.head_output is None else entries.head_output[at],
            expert_probs=expert_probs, expert_boxes=expert_boxes, boxes=boxes,
            regions_per_image=(int(chosen.shape[0]),))
        t2 = time.perf_counter()
        timings["fusion"] += t2 - t1
        d = detections_from_output(fused, size, [size], thr, self.nms_threshold,
                                   self.max_detections)[0]
        timings["nms"] = time.perf_counter() - t2
        return d.boxes, d.scores, d.weights, d.frame_weights

    def _detect_pipeline(self, frame: EncodedFrame, regions: Tensor, present: list[bool],
                         timings: dict[str, float]) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The evaluation's region path (`RegionPipeline`) after the backbones: with
        candidates for RoI Align experts (``fast``: the backbones on channels-last weights),
        every window otherwise (``fast=False``, the reference)."""
        fmaps = {}
        for k, m in enumerate(self.modalities):
            if m in frame.images:
                t0 = time.perf_counter()
                x = frame.images[m].to(self.device)
                if self.fast:
                    fmaps[m] = self._backbones[k](x.contiguous(memory_format=torch.channels_last))
                else:
                    fmaps[m] = self.experts[k].backbone(x)
                timings["backbones"] += time.perf_counter() - t0
        out = self._pipelines[self.fast](fmaps, regions, frame.size,
                                         dict(zip(self.modalities, present, strict=True)),
                                         timings)
        d = next(iter(out.values()))
        if self.fused is None:
            return d.boxes, d.scores, torch.ones((len(d.scores), 1)), torch.ones(1)
        return d.boxes, d.scores, d.weights, d.frame_weights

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
        regions = self._regions_for(frame.size)
        run = self._detect_fast if self.fast and not self._align else self._detect_pipeline
        boxes, scores, weights, frame_weights = run(frame, regions, present, timings)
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
