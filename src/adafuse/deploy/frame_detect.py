"""One frame through a loaded model: how an encoded frame's arrays become boxes, scores and
expert weights. `FrameRunner` is what `adafuse.Detector` runs per frame, after encoding and
the sensor checks (`adafuse.deploy.detector` describes both paths and their speed):

* RoI max pooling experts with ``fast=True`` (`FrameRunner._detect_fast`): the backbones on
  channels-last copies of the weights, side by side in the expert threads, each expert's RoI
  pooling table (`adafuse.deploy.regions.RoIPoolPlan`), the linear pre-filter where it
  applies, then the heads and the model's fusion rule once per distinct rounded window and
  the boxes per window, clipping, NMS and at most ``max_detections``;
* otherwise (RoI Align experts, and ``fast=False`` for every model) the evaluation's region
  path after the backbones (`FrameRunner._detect_pipeline`, `adafuse.detector.RegionPipeline`):
  with candidates for RoI Align experts, every window for ``fast=False`` (the reference).

Both return the frame's boxes (in the model's input pixels), scores, per-detection expert
weights and frame weights as tensors; `adafuse.Detector` turns them into `FrameDetections`.
"""

from __future__ import annotations

import copy
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from adafuse.core.errors import AdafuseError
from adafuse.deploy.inputs import EncodedFrame
from adafuse.deploy.regions import FlatHeads, LinearPrefilter, RoIPoolPlan, head_is_linear
from adafuse.deploy.zoo import ShippedModel
from adafuse.detector import FusedDetector, FusedOutput, RegionPipeline, detections_from_output
from adafuse.detector.tables import PREFILTER_MARGIN, probability_logit
from adafuse.fusion import region_boxes
from adafuse.models import ExpertOutput, FastRCNNExpert
from adafuse.ops.sampling import PERSON

__all__ = ["FrameRunner"]

# What `FrameRunner.run` gives: boxes (D, 4), scores (D,), weights (D, M), frame weights.
Detections = tuple[Tensor, Tensor, Tensor, Tensor]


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



class FrameRunner:
    """The per-frame computation of one `adafuse.Detector` (see the module docstring).

    Args:
        model: the `ShippedModel` (its modalities, windows, box source and fusion head).
        experts: the model's experts, on ``device`` in eval mode; fused: its
            `FusedDetector` there (None for a single expert or channel fusion).
        device: where the computation runs.
        score_threshold, nms_threshold, max_detections, fast, expert_threads: as for
            `adafuse.Detector`.

    Attributes:
        backbones: the fast path's channels-last copies of the experts' backbones.
        pipelines: {candidates: `RegionPipeline`} (True: with candidates, False: every
            window, the reference).
        prefilters: RoI max pooling's linear pre-filters per expert, or None.
        flat: `FlatHeads` of the max-pooling fast path, or None.
        align: whether the experts use RoI Align (their fast path is the pipeline's).
        pool: the expert threads, or None (the experts in turn).
    """

    def __init__(self, *, model: ShippedModel, experts: list[FastRCNNExpert],
                 fused: FusedDetector | None, device: torch.device, score_threshold: float,
                 nms_threshold: float, max_detections: int, fast: bool,
                 expert_threads: int | None) -> None:
        self.model, self.modalities = model, model.modalities
        self.experts, self.fused, self.device = experts, fused, device
        self.score_threshold, self.nms_threshold = score_threshold, nms_threshold
        self.max_detections, self.fast = max_detections, fast
        # The pooling tables are RoI max pooling's; RoI Align experts have their own fast path.
        self.align = any(e.head.pooling == "align" for e in self.experts)
        # The fast path's backbones: copies with channels-last weights. With them oneDNN
        # picks its channels-last kernels for any input layout (4x faster for CifarNet at
        # 640x480, same arithmetic up to float rounding); the model itself is untouched.
        self.backbones: list[nn.Module] = [
            copy.deepcopy(e.backbone).to(memory_format=torch.channels_last)
            for e in self.experts] if fast else []
        # The evaluation's region path (`RegionPipeline`): with candidates (the fast path of
        # RoI Align experts) and without (the reference, fast=False).
        singles = () if self.fused is not None else (model.modalities[0],)
        detectors = {model.name: self.fused} if self.fused is not None else {}
        by_modality = dict(zip(model.modalities, self.experts, strict=True))
        self.pipelines = {
            candidates: RegionPipeline(experts=by_modality, detectors=detectors,
                                       singles=singles, score_threshold=self.score_threshold,
                                       nms_threshold=self.nms_threshold,
                                       max_detections=self.max_detections,
                                       candidates=candidates)
            for candidates in (True, False)}
        # RoI max pooling's fast path: the pre-filter needs every expert's class layer to read
        # the pooled maps linearly, and a fusion bounded by its experts (not late fusion).
        self.prefilters = ([LinearPrefilter.from_head(e.head) for e in self.experts]
                           if not self.align and all(head_is_linear(e.head)
                                                     for e in self.experts)
                           and (self.fused is None or self.fused.rule.bounded_by_experts)
                           else None)
        head = model.fusion_head
        self.flat = (FlatHeads(experts=self.experts, fusion_head=head).to(self.device)
                     if not self.align and FlatHeads.applies(self.experts, head) else None)
        self._regions: dict[tuple[int, int], Tensor] = {}
        self._plans: dict[tuple[int, int, int, int], RoIPoolPlan] = {}
        self._lock = threading.Lock()  # expert threads may ask for the same plan
        self._expert_threads = expert_threads
        self.pool = self._expert_pool(expert_threads) if self.fast and not self.align else None
        self._pool_pid = os.getpid()

    def run(self, frame: EncodedFrame, present: list[bool], timings: dict[str, float]
            ) -> Detections:
        """The detections of ``frame`` (its sensors checked: the model can run with the
        modalities marked ``present``): boxes in the model's input pixels, scores, weights
        and frame weights; seconds are added to ``timings`` per stage."""
        regions = self._regions_for(frame.size)
        run = self._detect_fast if self.fast and not self.align else self._detect_pipeline
        return run(frame, regions, present, timings)

    def close(self) -> None:
        """Stop the expert threads (also done when the runner is garbage collected)."""
        if self.pool is not None:
            self.pool.shutdown(wait=False)
            self.pool = None

    def __del__(self) -> None:
        pool = getattr(self, "pool", None)
        if pool is not None:
            pool.shutdown(wait=False)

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
        fmap = self.backbones[k](x)
        t1 = time.perf_counter()
        plan = self._plan_for(size, (int(fmap.shape[-2]), int(fmap.shape[-1])))
        table = plan.table(fmap)
        logits = (self.prefilters[k].logits(plan, table) if self.prefilters is not None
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
        backbones = max(r[3] for r in done.values()) if self.pool is not None else sum(
            r[3] for r in done.values())
        timings["backbones"] += backbones
        timings["heads"] += wall - backbones
        if self.prefilters is not None:
            best = torch.stack([r[2] for r in done.values()]).amax(dim=0)
            floor = probability_logit(self.score_threshold) - PREFILTER_MARGIN
            rows = torch.nonzero(best > floor).squeeze(1)
        else:
            rows = torch.arange(plan.num_distinct, device=self.device)
        return plan, tables, rows, frames

    def _run_per_expert(self, jobs: dict[int, tuple]) -> dict[int, Any]:
        """{k: (fn, *args)} -> {k: fn(*args)}, in the expert threads when there are several
        jobs and a pool, else in turn."""
        if self.pool is not None and self._pool_pid != os.getpid():
            # A forked child has the pool object but not its threads: make new ones.
            self.pool = self._expert_pool(self._expert_threads)
            self._pool_pid = os.getpid()
        if self.pool is None or len(jobs) < 2:
            return {k: fn(*args) for k, (fn, *args) in jobs.items()}
        futures = {k: self.pool.submit(_no_grad, fn, *args) for k, (fn, *args) in jobs.items()}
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
        flat, m = self.flat, len(self.experts)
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
                     timings: dict[str, float]) -> Detections:
        """The fast path of RoI max pooling experts: experts and fusion once per distinct
        rounded window (identical pooled maps give identical outputs), boxes per window.
        Returns boxes, scores, weights and frame weights as `run` does."""
        plan, tables, rows, frames = self._tables(frame, timings)
        size, m, thr = frame.size, len(self.modalities), self.score_threshold
        if self.flat is not None:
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
                         timings: dict[str, float]) -> Detections:
        """The evaluation's region path (`RegionPipeline`) after the backbones: with
        candidates for RoI Align experts (``fast``: the backbones on channels-last weights),
        every window otherwise (``fast=False``, the reference)."""
        fmaps = {}
        for k, m in enumerate(self.modalities):
            if m in frame.images:
                t0 = time.perf_counter()
                x = frame.images[m].to(self.device)
                if self.fast:
                    fmaps[m] = self.backbones[k](x.contiguous(memory_format=torch.channels_last))
                else:
                    fmaps[m] = self.experts[k].backbone(x)
                timings["backbones"] += time.perf_counter() - t0
        out = self.pipelines[self.fast](fmaps, regions, frame.size,
                                        dict(zip(self.modalities, present, strict=True)),
                                        timings)
        d = next(iter(out.values()))
        if self.fused is None:
            return d.boxes, d.scores, torch.ones((len(d.scores), 1)), torch.ones(1)
        return d.boxes, d.scores, d.weights, d.frame_weights
