"""The fused detector: M frozen experts, one per modality, and a fusion rule over their regions.

Every expert scores the same regions (one set of sliding windows per image) on its own
modality's image. The fusion rule turns the M per-region outputs into one person probability:

* ``mode``: the mixture of deep experts, F = sum_i g_i p_i with g = softmax of a gating
  network over the concatenated region features;
* ``switching``: the same trained gate used hard (the argmax expert alone);
* ``average``: F = (1/M) sum_i p_i, no training;
* ``late``: a classifier (FC 64 + ReLU -> FC 2) on the concatenated region features.

Boxes. Each expert regresses every region; ``box_source="gated"`` (the default) takes the
weighted mean of the experts' regressed boxes with the fusion's per-region weights (the gate's
for MoDE, one-hot for switching, uniform for average and late fusion); ``"posterior"`` weights
each expert's box by its share of the fused person probability (w_i p_i / sum_j w_j p_j, the
mixture's posterior of the expert that explains the person); a modality name (e.g. ``"rgb"``)
takes that expert's boxes, as the authors' release does with the RGB expert. Gated and
posterior boxes keep working when any sensor is missing; docs/results.md measures them.

Missing sensors: ``present`` (M,) bool marks the experts whose sensor delivered the frame. MoDE,
switching and average renormalise over the present experts; late fusion cannot and raises.

The arithmetic of each rule is `adafuse.fusion.rules`'s (`FusionRule.combine`,
`fuse_regions`); this module gathers the experts' outputs for it and runs the fusion head. A
rule of your own: ``FusedDetector(..., rule=MyRule(head))``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from adafuse.core.errors import AdafuseError
from adafuse.fusion import (
    BOX_RULES,
    FusionRule,
    LateFusionHead,
    MissingSensorError,
    build_gate,
    build_rule,
    check_sensors,
    fuse_regions,
    run_fusion_head,
)
from adafuse.models.expert import ExpertOutput, FastRCNNExpert
from adafuse.ops.boxes import postprocess_detections
from adafuse.ops.sampling import PERSON

__all__ = ["FUSION_METHODS", "FusedDetections", "FusedDetector", "FusedOutput",
           "MissingSensorError", "build_fusion_head", "detections_from_output",
           "frame_context", "gate_input_of"]

FUSION_METHODS = ("mode", "late", "average", "switching")


@dataclass
class FusedOutput:
    """Per-region outputs of `FusedDetector.forward` (R regions of all images, image order).

    Attributes:
        fused_probs: (R, C) fused class probabilities (C = 2: background, person).
        weights: (R, M) the per-region weight of each expert in the fusion (gate for mode,
            one-hot for switching, uniform over present experts for average and late fusion);
            missing experts have weight 0.
        head_output: the fusion head's output: (R, M) gate logits (mode, switching), (R, C)
            late fusion's logits, or None (average).
        expert_probs: (R, M, C) each expert's softmax output.
        expert_boxes: (R, M, 4) each expert's regressed person box, input pixels.
        boxes: (R, 4) the fused detector's boxes (see ``box_source``).
        regions_per_image: regions of each image.
    """

    fused_probs: Tensor
    weights: Tensor
    head_output: Tensor | None
    expert_probs: Tensor
    expert_boxes: Tensor
    boxes: Tensor
    regions_per_image: tuple[int, ...]


@dataclass
class FusedDetections:
    """Detections of one image after NMS.

    Attributes:
        boxes: (D, 4) float (x1, y1, x2, y2) pixels; scores: (D,) fused person probabilities.
        weights: (D, M) each detection's expert weights.
        frame_weights: (M,) the frame's mean expert weight over its detections (over all its
            regions when it has none): the paper's per-frame gate value.
    """

    boxes: Tensor
    scores: Tensor
    weights: Tensor
    frame_weights: Tensor


def build_fusion_head(method: str, arch: str, num_experts: int, feature_channels: int,
                      pool_size: int = 6, gate_input: str = "regions") -> nn.Module | None:
    """The trainable part of a fusion method: the gate for ``arch`` reading ``gate_input``
    (mode, switching; ``"regions"`` is the paper's), the late-fusion classifier (late), or
    None (average)."""
    if method not in FUSION_METHODS:
        raise AdafuseError(f"unknown fusion method {method!r}; choose one of "
                           + ", ".join(FUSION_METHODS))
    if num_experts < 2:
        raise AdafuseError(f"fusion needs at least 2 experts, got {num_experts}")
    if method in ("mode", "switching"):
        try:
            return build_gate(arch, num_experts, feature_channels, pool_size, gate_input)
        except ValueError as exc:
            raise AdafuseError(str(exc)) from None
    if gate_input != "regions":
        raise AdafuseError(f"gate input {gate_input!r} is for a gate (mode, switching), "
                           f"not {method}")
    if method == "late":
        return LateFusionHead(num_experts=num_experts, feature_channels=feature_channels,
                              pool_size=pool_size)
    return None


def gate_input_of(head: nn.Module | None) -> str:
    """What a fusion head reads (one of `GATE_INPUTS`): ``"regions+frame"`` for a gate with
    frame context, ``"regions+scores"`` for one with the experts' scores, else ``"regions"``."""
    if getattr(head, "frame_context", False):
        return "regions+frame"
    return "regions+scores" if getattr(head, "expert_scores", False) else "regions"


def frame_context(outputs: Sequence[ExpertOutput], image_index: Tensor) -> list[Tensor]:
    """Each expert's frame context per row: M tensors (N, C), row n the frame features (the
    mean of the expert's feature map) of image ``image_index[n]``."""
    context = []
    for o in outputs:
        if o.frame_features is None:
            raise ValueError("the gate reads the experts' frame context, but an expert output "
                             "has no frame_features")
        context.append(o.frame_features[image_index])
    return context


class FusedDetector(nn.Module):
    """M experts and a fusion rule; see the module docstring.

    Args:
        experts: M trained experts, one per modality, all with the same region feature shape.
        modalities: the M modality names, in the order the images are passed.
        method: one of `FUSION_METHODS`.
        fusion_head: the gate (mode, switching), `LateFusionHead` (late) or None (average);
            `build_fusion_head` makes the right one.
        box_source: ``"gated"``, ``"posterior"`` (`adafuse.fusion.box_weights`) or one of
            ``modalities``.
        rule: a `FusionRule` of your own instead of ``method``'s (its ``head`` is
            ``fusion_head``); ``method`` is then its name.
    """

    def __init__(
        self,
        *,
        experts: Sequence[FastRCNNExpert],
        modalities: Sequence[str],
        method: str,
        fusion_head: nn.Module | None,
        box_source: str = "gated",
        rule: FusionRule | None = None,
    ) -> None:
        super().__init__()
        if len(experts) != len(modalities) or len(experts) < 2:
            raise AdafuseError(f"need M >= 2 experts with one modality each, got "
                               f"{len(experts)} experts and modalities {list(modalities)}")
        if rule is None and method not in FUSION_METHODS:
            raise AdafuseError(f"unknown fusion method {method!r}; choose one of "
                               + ", ".join(FUSION_METHODS))
        shapes = {e.feature_shape for e in experts}
        if len(shapes) != 1:
            raise AdafuseError(f"experts have different region feature shapes {sorted(shapes)}; "
                               "fuse experts of one architecture")
        if rule is None and (fusion_head is None) != (method == "average"):
            need = "has no" if method == "average" else "needs a"
            raise AdafuseError(f"fusion method {method!r} {need} fusion head")
        if box_source not in BOX_RULES and box_source not in modalities:
            raise AdafuseError(f"box source {box_source!r} is neither one of {BOX_RULES} nor "
                               f"one of the modalities {', '.join(modalities)}")
        self.experts = nn.ModuleList(experts)
        self.modalities = tuple(modalities)
        self.fusion_head = fusion_head
        self.box_source = box_source
        if rule is None:
            rule = build_rule(method, fusion_head)
        elif rule.head is None:
            rule.head = fusion_head
        elif rule.head is not fusion_head:
            raise AdafuseError("the rule reads another head than fusion_head")
        self.rule = rule
        self.method = rule.name or method

    @property
    def num_experts(self) -> int:
        return len(self.experts)

    def freeze_experts(self) -> None:
        """No gradients into the experts (training stage 2: their learning rate is 0), and
        their batch normalisation, if any, kept in eval mode: in train mode it would normalise
        by each batch and update its running statistics, i.e. change the experts."""
        for p in self.experts.parameters():
            p.requires_grad_(False)
        self._experts_frozen = True
        self.train(self.training)

    _experts_frozen = False

    def train(self, mode: bool = True) -> FusedDetector:
        super().train(mode)
        if self._experts_frozen:
            for m in self.experts.modules():
                if isinstance(m, nn.modules.batchnorm._BatchNorm):
                    m.eval()
        return self

    def expert_outputs(self, images: Sequence[Tensor], proposals: Sequence[Tensor]
                       ) -> list[ExpertOutput]:
        """Each expert on its modality: M tensors (B, C_m, H, W) and B region tensors."""
        if len(images) != self.num_experts:
            raise ValueError(f"expected {self.num_experts} image tensors (one per modality "
                             f"{', '.join(self.modalities)}), got {len(images)}")
        return [e(x, proposals) for e, x in zip(self.experts, images, strict=True)]

    @staticmethod
    def _head_inputs(outputs: Sequence[ExpertOutput], per_frame: bool
                     ) -> tuple[list[Tensor], Tensor | None, Tensor]:
        """The fusion head's input maps, one (N, C, P, P) tensor per expert, the row of
        each region in them (None: row r is region r) and the image of each row (N,).

        When every expert keeps its maps per distinct RoI (eval mode on many windows) the
        experts pooled the same windows, so their ``feature_rows`` agree and the head needs
        one row per distinct RoI: a dense frame's gate then reads a fraction of the maps.
        """
        rows = outputs[0].feature_rows
        region_image = outputs[0].region_image()
        shared = (rows is not None and per_frame
                  and all(o.feature_rows is not None and torch.equal(o.feature_rows, rows)
                          for o in outputs[1:]))
        if shared:
            distinct, rows = torch.unique(rows, return_inverse=True)
            # A distinct RoI belongs to one image (the RoIs carry their batch index).
            distinct_image = torch.zeros(len(distinct), dtype=torch.int64,
                                         device=region_image.device)
            distinct_image[rows] = region_image
            return [o.distinct_features[distinct] for o in outputs], rows, distinct_image
        return [o.features for o in outputs], None, region_image

    def head_output(self, outputs: Sequence[ExpertOutput], present: Tensor | None = None
                    ) -> Tensor | None:
        """The fusion head's output for every region of ``outputs``: (R, M) gate logits or
        (R, C) late-fusion logits; None without a head. ``present``: (M,) or (R, M) bool,
        None = all present; a missing expert's maps are zeros."""
        if self.fusion_head is None:
            return None
        probs = torch.stack([o.class_probs for o in outputs], dim=1)  # (R, M, C)
        r, m = probs.shape[:2]
        mask = (torch.ones((r, m), dtype=torch.bool, device=probs.device) if present is None
                else present.to(device=probs.device, dtype=torch.bool).expand(r, m))
        per_frame = present is None or present.dim() == 1
        features, rows, row_image = self._head_inputs(outputs, per_frame)
        if rows is not None:
            # One frame's distinct RoIs: its presence on every row. Regions that share a
            # distinct RoI share its maps, hence its scores.
            row_mask = mask[:1].expand(len(row_image), m)
            probs = probs.new_zeros((len(row_image), *probs.shape[1:])).index_copy_(
                0, rows, probs)
        else:
            row_mask = mask
        context = (frame_context(outputs, row_image)
                   if getattr(self.fusion_head, "frame_context", False) else None)
        out = run_fusion_head(self.fusion_head, features, row_mask, probs, context)
        return out if rows is None else out[rows]

    def fuse(self, outputs: Sequence[ExpertOutput], proposals: Sequence[Tensor],
             present: Tensor | None = None, head_output: Tensor | None = None) -> FusedOutput:
        """Combine M experts' outputs for the regions ``proposals``.

        ``present``: (M,) or (R, M) bool, None = all present. ``head_output``: the fusion
        head's output on these regions when the caller has it already (the gate shared by
        MoDE and switching); computed here otherwise.
        """
        m = self.num_experts
        probs = torch.stack([o.class_probs for o in outputs], dim=1)  # (R, M, C)
        r = probs.shape[0]
        mask = (torch.ones((r, m), dtype=torch.bool, device=probs.device) if present is None
                else present.to(device=probs.device, dtype=torch.bool).expand(r, m))
        check_sensors(self.rule, mask, self.box_source, self.modalities)
        if head_output is None:
            head_output = self.head_output(outputs, present)
        expert_boxes = torch.stack(
            [e.person_boxes(o.box_deltas, proposals) for e, o in zip(self.experts, outputs,
                                                                    strict=True)], dim=1)
        fusion = fuse_regions(self.rule, probs, mask, head_output, expert_boxes,
                              box_source=self.box_source, modalities=self.modalities,
                              check=False)
        return FusedOutput(fused_probs=fusion.probs, weights=fusion.weights,
                           head_output=head_output, expert_probs=probs,
                           expert_boxes=expert_boxes, boxes=fusion.boxes,
                           regions_per_image=outputs[0].regions_per_image)

    def forward(self, images: Sequence[Tensor], proposals: Sequence[Tensor],
                present: Tensor | None = None) -> FusedOutput:
        """M image tensors (B, C_m, H, W), B region tensors (R_i, 4) -> `FusedOutput`."""
        return self.fuse(self.expert_outputs(images, proposals), proposals, present)

    @torch.no_grad()
    def detect(
        self,
        images: Sequence[Tensor],
        proposals: Sequence[Tensor],
        present: Tensor | None = None,
        image_sizes: Sequence[tuple[int, int]] | None = None,
        score_threshold: float = 0.05,
        nms_threshold: float = 0.3,
        max_detections: int = 100,
    ) -> list[FusedDetections]:
        """Detections per image (eval mode, restored afterwards): fused scores, boxes per
        ``box_source``, clipping, score threshold, NMS 0.3, at most 100."""
        was_training = self.training
        self.eval()
        try:
            out = self(images, proposals, present)
        finally:
            self.train(was_training)
        return detections_from_output(out, images[0].shape[-2:], image_sizes, score_threshold,
                                      nms_threshold, max_detections)


def detections_from_output(
    out: FusedOutput,
    batch_hw: Sequence[int],
    image_sizes: Sequence[tuple[int, int]] | None,
    score_threshold: float = 0.05,
    nms_threshold: float = 0.3,
    max_detections: int = 100,
) -> list[FusedDetections]:
    """Per-image `FusedDetections` from a `FusedOutput` (see `FusedDetector.detect`)."""
    n_images = len(out.regions_per_image)
    if image_sizes is None:
        image_sizes = [(int(batch_hw[0]), int(batch_hw[1]))] * n_images
    result = []
    scores = out.fused_probs[:, PERSON]
    splits = list(out.regions_per_image)
    for b, s, w, size in zip(out.boxes.split(splits), scores.split(splits),
                             out.weights.split(splits), image_sizes, strict=True):
        det = postprocess_detections(b, s, size, score_threshold, nms_threshold,
                                     max_detections)
        kept = w[det.region_indices]
        frame = kept.mean(dim=0) if kept.shape[0] > 0 else w.mean(dim=0)
        result.append(FusedDetections(boxes=det.boxes, scores=det.scores, weights=kept,
                                      frame_weights=frame))
    return result
