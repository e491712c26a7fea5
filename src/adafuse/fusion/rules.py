"""Fusion rules: the one place where M experts' region outputs become a fused probability.

A rule (`FusionRule`) maps, for N regions,

* ``probs`` (N, M, C): each expert's class probabilities (C = 2: background, person),
* ``present`` (N, M) bool: the experts whose sensor delivered the region's frame,
* ``head_output``: what the rule's trainable head gave for those regions ((N, M) gate logits,
  (N, C) late-fusion logits; None for a rule without a head),

to a `Fusion`: fused probabilities (N, C) and each expert's weight (N, M). `fuse_regions`
adds the boxes (`BOX_RULES` or one expert's). Whatever computes the head's output (the fused
detector on region maps, the deploy path on gathered features, the evaluation's window table
for late fusion, the ONNX graph) hands it to the same rule, so each rule's arithmetic is
written once, here. `run_fusion_head` is the one way to run a head on region maps.

A rule of your own is a subclass of `FusionRule` (``name``, ``needs_every_sensor``,
``bounded_by_experts``, `combine`) passed as ``FusedDetector(rule=...)``; nothing else changes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from adafuse.core.errors import AdafuseError

from .gating import person_log_odds
from .mixture import BOX_RULES, average_probs, fused_boxes, gate_weights, mixture_probs

__all__ = ["RULES", "AverageRule", "Fusion", "FusionRule", "LateFusionRule",
           "MissingSensorError", "MixtureRule", "SwitchingRule", "build_rule", "check_sensors",
           "fuse_regions", "region_boxes", "run_fusion_head"]

PERSON = 1


class MissingSensorError(AdafuseError, ValueError):
    """A fusion method that needs every sensor was given a frame with one missing."""


@dataclass
class Fusion:
    """What a rule gives for N regions.

    Attributes:
        probs: (N, C) fused class probabilities.
        weights: (N, M) each expert's weight (sums to 1 over the present experts; 0 for a
            missing one).
        boxes: (N, 4) fused boxes, set by `fuse_regions` (None from `FusionRule.combine`).
    """

    probs: Tensor
    weights: Tensor
    boxes: Tensor | None = None


class FusionRule:
    """How M experts' per-region probabilities are combined; subclass to add one.

    Attributes:
        name: the method's name (``mode``, ``switching``, ``average``, ``late``).
        needs_every_sensor: the rule cannot run with a sensor missing (late fusion: its
            classifier was fitted to every expert's features).
        bounded_by_experts: the fused person probability never exceeds the largest present
            expert's (a convex combination), so a region that no present expert scores above
            a threshold cannot pass it: the evaluation skips such regions (exact pruning).
            False makes it score every region.
        head: the trainable module whose output `combine` reads (gate, late-fusion head), or
            None.
    """

    name = ""
    needs_every_sensor = False
    bounded_by_experts = True

    def __init__(self, head: nn.Module | None = None) -> None:
        self.head = head

    def combine(self, probs: Tensor, present: Tensor, head_output: Tensor | None) -> Fusion:
        """(N, M, C) probabilities, (N, M) bool presence, the head's output -> `Fusion`."""
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class MixtureRule(FusionRule):
    """MoDE: F = sum_i g_i p_i with g = softmax of the gate's logits over the present experts."""

    name = "mode"

    def combine(self, probs: Tensor, present: Tensor, head_output: Tensor | None) -> Fusion:
        weights = gate_weights(head_output, present)
        return Fusion(probs=mixture_probs(weights, probs), weights=weights)


class SwitchingRule(FusionRule):
    """The same gate used hard: the expert with the largest gate weight alone (ties go to the
    lower index)."""

    name = "switching"

    def combine(self, probs: Tensor, present: Tensor, head_output: Tensor | None) -> Fusion:
        choice = gate_weights(head_output, present).argmax(dim=1, keepdim=True)
        # one-hot by comparison: the same numbers as one_hot, and it traces to ONNX.
        experts = torch.arange(probs.shape[1], device=probs.device).view(1, -1)
        weights = (experts == choice).to(probs.dtype)
        return Fusion(probs=mixture_probs(weights, probs), weights=weights)


class AverageRule(FusionRule):
    """F = the mean of the present experts' probabilities; no head."""

    name = "average"

    def combine(self, probs: Tensor, present: Tensor, head_output: Tensor | None) -> Fusion:
        weights = present.to(probs.dtype) / present.sum(dim=1, keepdim=True).to(probs.dtype)
        return Fusion(probs=average_probs(probs, present), weights=weights)


class LateFusionRule(FusionRule):
    """The softmax of the late-fusion classifier's logits; uniform weights for the boxes."""

    name = "late"
    needs_every_sensor = True
    bounded_by_experts = False

    def combine(self, probs: Tensor, present: Tensor, head_output: Tensor | None) -> Fusion:
        n, m = probs.shape[:2]
        weights = torch.full((n, m), 1.0 / m, dtype=probs.dtype, device=probs.device)
        return Fusion(probs=torch.softmax(head_output, dim=1), weights=weights)


# The rule of each fusion method (`adafuse.detector.FUSION_METHODS`).
RULES: dict[str, type[FusionRule]] = {"mode": MixtureRule, "switching": SwitchingRule,
                                      "average": AverageRule, "late": LateFusionRule}


def build_rule(method: str, head: nn.Module | None) -> FusionRule:
    """The rule of ``method`` reading ``head`` (None for average)."""
    if method not in RULES:
        raise AdafuseError(f"unknown fusion method {method!r}; choose one of "
                           + ", ".join(RULES))
    return RULES[method](head)


def run_fusion_head(head: nn.Module, features: Sequence[Tensor], present: Tensor,
                    probs: Tensor | None = None, context: Sequence[Tensor] | None = None
                    ) -> Tensor:
    """A gate's or late-fusion head's output on region maps.

    Args:
        head: the gate (`adafuse.fusion.gating`) or `LateFusionHead` (or either wrapped by
            DistributedDataParallel).
        features: M tensors (N, C, P, P), each expert's maps of the N rows.
        present: (N, M) bool; a missing expert's maps (and context, and score) are zeros, as
            in stage-2 sensor dropout.
        probs: (N, M, C) the experts' probabilities, for a gate reading their scores.
        context: M tensors (N, C), each expert's frame context per row, for a gate reading it.

    Returns:
        (N, M) gate logits or (N, C) class logits.
    """
    mask = present.to(features[0].dtype)
    maps = [f * mask[:, k].view(-1, 1, 1, 1) for k, f in enumerate(features)]
    extra = {}
    inner = getattr(head, "module", head)  # what it reads, also through a DDP wrapper
    if getattr(inner, "frame_context", False):
        if context is None:
            raise ValueError("the gate reads the experts' frame context; pass context")
        extra["context"] = [c * mask[:, k].view(-1, 1) for k, c in enumerate(context)]
    if getattr(inner, "expert_scores", False):
        if probs is None:
            raise ValueError("the gate reads the experts' scores; pass probs")
        extra["scores"] = person_log_odds(probs) * mask
    return head(maps, **extra)


def _names(modalities: Sequence[str] | None, m: int) -> tuple[str, ...]:
    return tuple(modalities) if modalities is not None else tuple(str(k) for k in range(m))


def check_sensors(rule: FusionRule, present: Tensor, box_source: str = "gated",
                  modalities: Sequence[str] | None = None) -> None:
    """`MissingSensorError` where ``rule`` (or boxes from ``box_source``) cannot run with the
    experts ``present`` (N, M) bool: no sensor at all, a rule that needs every sensor, or
    boxes from a missing expert."""
    mods = _names(modalities, present.shape[1])
    if not bool(present.any(dim=1).all()):
        raise MissingSensorError("every sensor is missing for some frame: nothing to fuse")
    if rule.needs_every_sensor and not bool(present.all()):
        missing = [n for n, p in zip(mods, present.all(dim=0), strict=True) if not bool(p)]
        raise MissingSensorError(
            f"{rule.name} fusion needs every sensor, but {', '.join(missing)} is missing; "
            "its classifier was fitted to all experts' features (use mode or average, which "
            "renormalise over the sensors present)")
    if box_source not in BOX_RULES and not bool(present[:, mods.index(box_source)].all()):
        raise MissingSensorError(f"boxes come from the {box_source} expert, whose sensor is "
                                 "missing (use box source 'gated')")


def fuse_regions(rule: FusionRule, probs: Tensor, present: Tensor, head_output: Tensor | None,
                 expert_boxes: Tensor, *, box_source: str = "gated",
                 modalities: Sequence[str] | None = None, check: bool = True) -> Fusion:
    """The fused probabilities, weights and boxes of N regions.

    Args:
        rule: the fusion rule.
        probs: (N, M, C) each expert's probabilities; present: (N, M) bool.
        head_output: the rule's head on these regions (`run_fusion_head`, or an equal
            computation), None for a rule without a head.
        expert_boxes: (N, M, 4) each expert's regressed box (x1, y1, x2, y2) input pixels.
        box_source: ``"gated"`` or ``"posterior"`` (`adafuse.fusion.box_weights`), or one of
            ``modalities`` (that expert's boxes).
        check: refuse frames the rule or box source cannot run on (`MissingSensorError`);
            False for tracing, where the inputs are symbolic.
    """
    if check:
        check_sensors(rule, present, box_source, modalities)
    fusion = rule.combine(probs, present, head_output)
    fusion.boxes = region_boxes(fusion.weights, probs, expert_boxes, box_source, modalities)
    return fusion


def region_boxes(weights: Tensor, probs: Tensor, expert_boxes: Tensor, box_source: str,
                 modalities: Sequence[str] | None = None) -> Tensor:
    """(N, 4) boxes from the experts' (N, M, 4): averaged with the fusion's (N, M)
    ``weights`` by a box rule (`BOX_RULES`; ``probs`` (N, M, C) for ``posterior``), or one
    modality's expert's."""
    if box_source in BOX_RULES:
        return fused_boxes(weights, probs[:, :, PERSON], expert_boxes, box_source)
    return expert_boxes[:, _names(modalities, probs.shape[1]).index(box_source)]
