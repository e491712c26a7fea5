"""One frame through every method at once: the evaluation's and `adafuse detect`'s region path.

After the backbones, a frame's experts score a fixed set of sliding windows (~24k at
320x240), and every method (each expert alone, each fused detector) keeps only detections
above the score threshold (0.05) after NMS. `RegionPipeline` computes exactly those, with
work in proportion to the windows that can be detected:

1. candidates: for an expert with a linear head on RoI Align maps (CifarNet-BN-Align), its
   logit of every window from the separable table (`AlignPrefilter`); for late fusion, its
   logits of every window from the same table (`LateFusionTable`: no pooled maps, no
   concatenation; it needs only experts whose region features are RoI Align maps, so it
   serves GoogLeNet-xxs-BN-Align's late fusion too). The candidates are the windows that
   some present expert, or late fusion, scores above the threshold (less
   `PREFILTER_MARGIN`, far above float rounding);
2. exact outputs on the candidates only: pooled maps (torchvision's ``roi_align``), each
   expert's head modules, boxes;
3. per method: the exact pruning of the evaluation (a rule bounded by its experts, such as
   MoDE, cannot score a region above the threshold that no present expert scores above it),
   the fusion head once per head and kept set (MoDE and switching share a gate), the rule
   (`adafuse.fusion.rules`, via `FusedDetector.fuse`), clipping, NMS, at most 100.

Experts without a linear RoI Align head score every window to find their candidates. With
one hidden FC layer on RoI Align maps (GoogLeNet-xxs-BN-Align, ResNet-18-Align) that layer
comes from per-bin maps without any window's pooled maps (`FastRCNNHead.window_scores`), and
step 2 pools the candidates' maps alone; with RoI max pooling (CifarNet, GoogLeNet-xxs) their
own modules score every distinct RoI. Rules not bounded by their experts (other than late
fusion with its table) make every method score every window: the reference path, which
``candidates=False`` forces for everything. Both give the same detections up to float32
rounding (tests/test_pipeline.py).

Per-frame weights are the mean over the frame's detections; with none, over the regions some
present expert scores above the threshold (NaN if there are none).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from adafuse.fusion import LateFusionRule, MissingSensorError, check_sensors
from adafuse.models.expert import ExpertOutput, FastRCNNExpert
from adafuse.ops.align_table import AlignWindowTable
from adafuse.ops.boxes import postprocess_detections

from .fused import FusedDetector, detections_from_output
from .tables import (
    PREFILTER_MARGIN,
    AlignPrefilter,
    LateFusionTable,
    build_align_table,
    head_is_linear,
    probability_logit,
)

__all__ = ["PIPELINE_STAGES", "FrameOutput", "RegionPipeline", "features_are_aligned_maps",
           "uses_table"]

PERSON = 1

# The timed stages after the backbones (seconds, `RegionPipeline.__call__`'s ``timings``).
PIPELINE_STAGES = ("table", "pooling", "heads", "fusion", "nms")


@dataclass
class FrameOutput:
    """One method's detections on one frame.

    Attributes:
        boxes: (D, 4) float (x1, y1, x2, y2) pixels; scores: (D,) person probabilities.
        weights: (D, M) each detection's expert weights ((D, 0) for an expert alone).
        frame_weights: (M,) the frame's mean expert weight ((0,) for an expert alone).
        skipped: why the method could not run on this frame (a sensor it needs is
            missing; no detections then), or None.
    """

    boxes: Tensor
    scores: Tensor
    weights: Tensor
    frame_weights: Tensor
    skipped: str | None = None


def features_are_aligned_maps(expert: FastRCNNExpert) -> bool:
    """Whether the expert's region features (what late fusion reads) are RoI Align of its
    backbone map as they are, no layer between: then late fusion's table applies to it,
    whatever its own head does after (CifarNet-BN-Align, GoogLeNet-xxs-BN-Align,
    ResNet-18-Align)."""
    return expert.head.pooling == "align" and isinstance(expert.head.conv, nn.Identity)


def uses_table(expert: FastRCNNExpert) -> bool:
    """Whether the pipeline finds the expert's candidates from the window table (a linear
    head on RoI Align maps) instead of scoring every window."""
    return expert.head.pooling == "align" and head_is_linear(expert.head)


def _empty(m: int, weight: float = float("nan"), skipped: str | None = None) -> FrameOutput:
    return FrameOutput(boxes=torch.zeros((0, 4)), scores=torch.zeros(0),
                       weights=torch.zeros((0, m)), frame_weights=torch.full((m,), weight),
                       skipped=skipped)


class RegionPipeline:
    """Every method's detections on a frame from its experts' feature maps.

    Args:
        experts: modality -> expert; each method's experts must be these modules.
        detectors: name -> fused detector over some of ``experts``.
        singles: modalities whose expert is also a method alone.
        score_threshold: detections keep regions above this fused probability (0.05).
        nms_threshold: NMS IoU (0.3). max_detections: per frame (100).
        candidates: the candidate path (step 1 of the module docstring); False scores
            every window with every expert (the reference).
    """

    def __init__(self, *, experts: Mapping[str, FastRCNNExpert],
                 detectors: Mapping[str, FusedDetector], singles: Sequence[str] = (),
                 score_threshold: float = 0.05, nms_threshold: float = 0.3,
                 max_detections: int = 100, candidates: bool = True) -> None:
        self.experts = dict(experts)
        for name, det in detectors.items():
            for mod, e in zip(det.modalities, det.experts, strict=True):
                if self.experts.setdefault(mod, e) is not e:
                    raise ValueError(f"detector {name!r} has another {mod} expert than the "
                                     "others; one pass shares one expert per modality")
        unknown = [m for m in singles if m not in self.experts]
        if unknown:
            raise ValueError(f"no expert for the single-expert methods {unknown}")
        self.detectors = dict(detectors)
        self.singles = tuple(singles)
        self.score_threshold = float(score_threshold)
        self.nms_threshold = float(nms_threshold)
        self.max_detections = int(max_detections)
        self.candidates = bool(candidates)
        self._prefilters = {m: AlignPrefilter.from_head(e.head) for m, e in self.experts.items()
                            if candidates and uses_table(e)}
        # Experts that score every window without pooled maps (step 2 pools their candidates):
        # GoogLeNet-xxs-BN-Align, ResNet-18-Align.
        self._map_free = {m for m, e in self.experts.items()
                          if candidates and not uses_table(e) and e.head.scores_without_maps}
        # Modalities whose candidate maps a fused method reads; an expert that is only a
        # method alone needs its candidates' scores and boxes, not their pooled maps.
        self._maps_read = {m for d in self.detectors.values() for m in d.modalities}
        self._late_tables = {
            name: LateFusionTable(head=d.fusion_head, feature_shape=d.experts[0].feature_shape)
            for name, d in self.detectors.items()
            if candidates and isinstance(d.rule, LateFusionRule)
            and LateFusionTable.applies(d.fusion_head)
            and all(features_are_aligned_maps(self.experts[m]) for m in d.modalities)}
        # Every window where a rule is neither bounded by its experts nor has a table.
        self._score_all = not candidates or any(
            not d.rule.bounded_by_experts and name not in self._late_tables
            for name, d in self.detectors.items())
        self._tables: dict[tuple, tuple[Tensor, AlignWindowTable]] = {}

    def _table(self, windows: Tensor, feature_size: tuple[int, int], expert: FastRCNNExpert
               ) -> AlignWindowTable:
        """The window table of this window tensor and map size (built once; the evaluation
        passes one tensor per image size)."""
        head = expert.head
        key = (windows.data_ptr(), tuple(windows.shape), tuple(feature_size), head.pool_size,
               head.spatial_scale)
        held = self._tables.get(key)
        if held is None or held[0] is not windows:
            held = (windows, build_align_table(windows, feature_size, head))
            self._tables[key] = held
        return held[1]

    @torch.no_grad()
    def __call__(self, feature_maps: Mapping[str, Tensor], windows: Tensor,
                 image_size: tuple[int, int], present: Mapping[str, bool],
                 timings: dict[str, float] | None = None) -> dict[str, FrameOutput]:
        """Every method's `FrameOutput` on one frame.

        Args:
            feature_maps: modality -> its expert's (1, C, H', W') backbone map, for (at least)
                every present modality a method reads.
            windows: (R, 4) the sliding windows, (x1, y1, x2, y2) input pixels.
            image_size: (H, W) for clipping.
            present: modality -> whether its sensor delivered the frame.
            timings: seconds are added per stage (`PIPELINE_STAGES`) when given.
        """
        clock = _Clock(timings)
        thr = self.score_threshold
        used = self._used(feature_maps, present)
        # 1. Candidates (every window where a method has no exact bound).
        keep, full, scores = self._candidates(feature_maps, windows, present, used, clock)
        n = int(windows.shape[0])
        rows = (torch.arange(n, device=windows.device) if self._score_all
                else torch.nonzero(keep).squeeze(1))
        # 2. Exact outputs on the candidates.
        regions = windows[rows]
        outputs = {}
        for m in used:
            if m in scores:
                outputs[m] = self._pool_candidates(m, feature_maps[m], regions, rows, scores[m],
                                                   clock)
            elif m in full:
                outputs[m] = full[m] if self._score_all else full[m].select(keep)
            else:
                outputs[m] = self._score_windows(m, feature_maps[m], windows, regions, clock)
        clock.lap("heads")
        # 3. Every method.
        results: dict[str, FrameOutput] = {}
        for m in self.singles:
            if not present.get(m, False):
                results[m] = _empty(0, skipped=f"the {m} sensor is missing")
                continue
            out, e = outputs[m], self.experts[m]
            det = postprocess_detections(e.person_boxes(out.box_deltas, [regions]),
                                         out.class_probs[:, PERSON], image_size, thr,
                                         self.nms_threshold, self.max_detections)
            results[m] = FrameOutput(boxes=det.boxes, scores=det.scores,
                                     weights=torch.zeros((len(det), 0)),
                                     frame_weights=torch.zeros(0))
        clock.lap("nms")
        heads: dict[tuple, Tensor | None] = {}
        for name, d in self.detectors.items():
            results[name] = self._fuse(d, outputs, regions, image_size, present, heads, clock)
        return results

    def _used(self, feature_maps: Mapping[str, Tensor], present: Mapping[str, bool]
              ) -> list[str]:
        """The present modalities some method reads (each must have its feature map)."""
        used = [m for m in self.experts if present.get(m, False) and (
            m in self.singles or any(m in d.modalities for d in self.detectors.values()))]
        missing = [m for m in used if m not in feature_maps]
        if missing:
            raise ValueError(f"no feature map for the present modalities {missing}")
        return used

    @torch.no_grad()
    def candidate_mask(self, feature_maps: Mapping[str, Tensor], windows: Tensor,
                       present: Mapping[str, bool]) -> Tensor:
        """(R,) bool: the windows the pipeline scores exactly (step 1); no method can detect
        a window outside them. All windows on the reference path."""
        used = self._used(feature_maps, present)
        keep, _, _ = self._candidates(feature_maps, windows, present, used, _Clock(None))
        return torch.ones_like(keep) if self._score_all else keep

    def _candidates(self, feature_maps: Mapping[str, Tensor], windows: Tensor,
                    present: Mapping[str, bool], used: Sequence[str], clock: _Clock
                    ) -> tuple[Tensor, dict[str, ExpertOutput], dict[str, tuple[Tensor, Tensor]]]:
        """The candidate mask (R,); the outputs on every window of the experts that score
        every window with their modules; the class logits (R, 2) and box deltas (R, 8) of
        every window of the experts that score them without pooled maps (``_map_free``)."""
        floor = probability_logit(self.score_threshold) - PREFILTER_MARGIN
        keep = torch.zeros(int(windows.shape[0]), dtype=torch.bool, device=windows.device)
        if self._score_all:  # every window is scored anyway: no table to consult
            return keep, {}, {}
        for m in used:
            if m in self._prefilters:
                table = self._table(windows, feature_maps[m].shape[-2:], self.experts[m])
                keep |= self._prefilters[m].logits(feature_maps[m], table) > floor
        for name, late in self._late_tables.items():
            mods = self.detectors[name].modalities
            if all(present.get(m, False) for m in mods):
                table = self._table(windows, feature_maps[mods[0]].shape[-2:],
                                    self.experts[mods[0]])
                logits = late.logits([feature_maps[m] for m in mods], table)
                keep |= (logits[:, PERSON] - logits[:, 1 - PERSON]) > floor
        clock.lap("table")
        full: dict[str, ExpertOutput] = {}
        scores: dict[str, tuple[Tensor, Tensor]] = {}
        for m in used:
            if m in self._map_free:
                scores[m] = self.experts[m].head.window_scores(feature_maps[m], [windows])
                keep |= torch.softmax(scores[m][0], dim=1)[:, PERSON] > self.score_threshold
            elif m not in self._prefilters:
                full[m] = self.experts[m].score_feature_map(feature_maps[m], [windows])
                keep |= full[m].class_probs[:, PERSON] > self.score_threshold
        clock.lap("heads")
        return keep, full, scores

    def _pool_candidates(self, m: str, fmap: Tensor, regions: Tensor, rows: Tensor,
                         scores: tuple[Tensor, Tensor], clock: _Clock) -> ExpertOutput:
        """Expert m's outputs on the candidate windows ``regions`` (rows ``rows`` of the
        windows) from its every-window ``scores`` (logits, deltas): only the candidates'
        maps (what the gate reads) are pooled, by torchvision's RoI Align, and only where a
        fused method reads them: an expert alone gets (K, 0, P, P) maps. (An expert early in
        training has nearly every window as a candidate; train-expert's validations pooled
        them all for nothing, see benchmarks/expert_eval_stages.py.)"""
        head = self.experts[m].head
        if m in self._maps_read:
            features = head.conv(head.pool(fmap, [regions]))
        else:
            features = fmap.new_zeros((int(regions.shape[0]), 0, head.pool_size, head.pool_size))
        clock.lap("pooling")
        return _candidate_output(features, scores[0][rows], scores[1][rows], fmap)

    def _score_windows(self, m: str, fmap: Tensor, windows: Tensor, regions: Tensor,
                       clock: _Clock) -> ExpertOutput:
        """Expert m's outputs on the candidate windows ``regions``, as its head computes them
        in eval mode: torchvision's RoI Align of those few windows, then the head's layers
        (with more than ``DEDUP_MIN_REGIONS`` candidates the head's own separable path)."""
        e = self.experts[m]
        head = e.head
        if self._score_all or regions.shape[0] > head.DEDUP_MIN_REGIONS:
            out = e.score_feature_map(fmap, [windows if self._score_all else regions])
            clock.lap("pooling")
            return out
        maps = head.pool(fmap, [regions])
        clock.lap("pooling")
        features = head.conv(maps)
        hidden = head.fc(features)
        return _candidate_output(features, head.cls_score(hidden), head.bbox_pred(hidden), fmap)

    def _fuse(self, d: FusedDetector, outputs: Mapping[str, ExpertOutput], regions: Tensor,
              image_size: tuple[int, int], present: Mapping[str, bool],
              heads: dict[tuple, Tensor | None], clock: _Clock) -> FrameOutput:
        m = d.num_experts
        flags = tuple(bool(present.get(k, False)) for k in d.modalities)
        if not any(flags):
            return _empty(m, skipped="every sensor is missing")
        mask = torch.tensor(flags, device=regions.device)
        try:
            # Before any work: where the rule cannot run without a sensor.
            check_sensors(d.rule, mask[None], d.box_source, d.modalities)
        except MissingSensorError as exc:
            return _empty(m, skipped=str(exc))
        # A missing expert's outputs are never read (weight 0, maps zeroed): any stand-in.
        stand_in = next(outputs[k] for k, f in zip(d.modalities, flags, strict=True) if f)
        outs = [outputs[k] if f else stand_in for k, f in zip(d.modalities, flags, strict=True)]
        regs = regions
        if d.rule.bounded_by_experts:
            best = torch.stack([o.class_probs[:, PERSON] for o, f in zip(outs, flags,
                                                                         strict=True) if f])
            keep = best.amax(0) > self.score_threshold
            if not bool(keep.any()):
                return _empty(m)
            if not bool(keep.all()):
                outs = [o.select(keep) for o in outs]
                regs = regions[keep]
        # The gate shared by methods over the same experts, sensors and regions (MoDE and
        # switching): computed once.
        key = (id(d.fusion_head), d.modalities, flags, d.rule.bounded_by_experts)
        if d.fusion_head is not None and key not in heads:
            heads[key] = d.head_output(outs, mask)
        head_output = heads.get(key)
        fused = d.fuse(outs, [regs], mask, head_output=head_output)
        clock.lap("fusion")
        det = detections_from_output(fused, image_size, [image_size], self.score_threshold,
                                     self.nms_threshold, self.max_detections)[0]
        clock.lap("nms")
        return FrameOutput(boxes=det.boxes, scores=det.scores, weights=det.weights,
                           frame_weights=det.frame_weights)


def _candidate_output(features: Tensor, logits: Tensor, deltas: Tensor, fmap: Tensor
                      ) -> ExpertOutput:
    """An expert's `ExpertOutput` on one frame's K candidates: (K, C, P, P) maps, (K, 2)
    logits, (K, 8) deltas, and the frame's (1, C, H', W') map for its frame features."""
    return ExpertOutput(distinct_features=features, class_logits=logits,
                        class_probs=torch.softmax(logits, dim=1), box_deltas=deltas,
                        regions_per_image=(int(features.shape[0]),),
                        frame_features=fmap.mean(dim=(2, 3)))


class _Clock:
    """Adds the seconds since the previous lap to ``timings[stage]`` (nothing without one)."""

    def __init__(self, timings: dict[str, float] | None) -> None:
        self.timings = timings
        self.last = time.perf_counter()

    def lap(self, stage: str) -> None:
        if self.timings is None:
            return
        now = time.perf_counter()
        self.timings[stage] = self.timings.get(stage, 0.0) + now - self.last
        self.last = now
