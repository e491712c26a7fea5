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
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from adafuse.core.errors import AdafuseError
from adafuse.fusion import (
    BOX_RULES,
    LateFusionHead,
    average_probs,
    build_gate,
    fused_boxes,
    gate_weights,
    mixture_probs,
    person_log_odds,
)
from adafuse.models.expert import ExpertOutput, FastRCNNExpert
from adafuse.ops.boxes import postprocess_detections
from adafuse.ops.sampling import PERSON

__all__ = ["FUSION_METHODS", "FusedDetections", "FusedDetector", "FusedOutput",
           "MissingSensorError", "build_fusion_head", "detections_from_output",
           "frame_context", "gate_input_of"]

FUSION_METHODS = ("mode", "late", "average", "switching")


class MissingSensorError(AdafuseError, ValueError):
    """A fusion method that needs every sensor was given a frame with one missing."""


@dataclass
class FusedOutput:
    """Per-region outputs of `FusedDetector.forward` (R regions of all images, image order).

    Attributes:
        fused_probs: (R, C) fused class probabilities (C = 2: background, person).
        weights: (R, M) the per-region weight of each expert in the fusion (gate for mode,
            one-hot for switching, uniform over present experts for average and late fusion);
            missing experts have weight 0.
        gate_logits: (R, M) the gate's logits (mode, switching) or None.
        late_logits: (R, C) late fusion's logits or None.
        expert_probs: (R, M, C) each expert's softmax output.
        expert_boxes: (R, M, 4) each expert's regressed person box, input pixels.
        boxes: (R, 4) the fused detector's boxes (see ``box_source``).
        regions_per_image: regions of each image.
    """

    fused_probs: Tensor
    weights: Tensor
    gate_logits: Tensor | None
    late_logits: Tensor | None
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


def frame_context(outputs: Sequence[ExpertOutput], image_index: Tensor, mask: Tensor
                  ) -> list[Tensor]:
    """Each expert's frame context per row: M tensors (N, C), row n the frame features of
    image ``image_index[n]``, zeros where ``mask`` (N, M) marks the expert missing."""
    context = []
    for k, o in enumerate(outputs):
        if o.frame_features is None:
            raise ValueError("the gate reads the experts' frame context, but an expert output "
                             "has no frame_features")
        context.append(o.frame_features[image_index] * mask[:, k].to(o.frame_features.dtype)
                       .view(-1, 1))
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
    """

    def __init__(
        self,
        *,
        experts: Sequence[FastRCNNExpert],
        modalities: Sequence[str],
        method: str,
        fusion_head: nn.Module | None,
        box_source: str = "gated",
    ) -> None:
        super().__init__()
        if len(experts) != len(modalities) or len(experts) < 2:
            raise AdafuseError(f"need M >= 2 experts with one modality each, got "
                               f"{len(experts)} experts and modalities {list(modalities)}")
        if method not in FUSION_METHODS:
            raise AdafuseError(f"unknown fusion method {method!r}; choose one of "
                               + ", ".join(FUSION_METHODS))
        shapes = {e.feature_shape for e in experts}
        if len(shapes) != 1:
            raise AdafuseError(f"experts have different region feature shapes {sorted(shapes)}; "
                               "fuse experts of one architecture")
        if (fusion_head is None) != (method == "average"):
            need = "has no" if method == "average" else "needs a"
            raise AdafuseError(f"fusion method {method!r} {need} fusion head")
        if box_source not in BOX_RULES and box_source not in modalities:
            raise AdafuseError(f"box source {box_source!r} is neither one of {BOX_RULES} nor "
                               f"one of the modalities {', '.join(modalities)}")
        self.experts = nn.ModuleList(experts)
        self.modalities = tuple(modalities)
        self.method = method
        self.fusion_head = fusion_head
        self.box_source = box_source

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
    def _head_inputs(outputs: Sequence[ExpertOutput], mask: Tensor, present: Tensor | None
                     ) -> tuple[list[Tensor], Tensor | None, Tensor]:
        """The fusion head's input maps, one (N, C, P, P) tensor per expert, the row of
        each region in them (None: row r is region r) and the image of each row (N,).

        When every expert keeps its maps per distinct RoI (eval mode on many windows) the
        experts pooled the same windows, so their ``feature_rows`` agree and the head needs
        one row per distinct RoI: a dense frame's gate then reads a fraction of the maps.
        A missing sensor's maps are zeros, as in stage-2 sensor dropout.
        """
        rows = outputs[0].feature_rows
        region_image = outputs[0].region_image()
        shared = (rows is not None and (present is None or present.dim() == 1)
                  and all(o.feature_rows is not None and torch.equal(o.feature_rows, rows)
                          for o in outputs[1:]))
        if shared:
            distinct, rows = torch.unique(rows, return_inverse=True)
            features = [o.distinct_features[distinct] for o in outputs]
            if not bool(mask.all()):
                # present is per frame here, so the mask is the same on every row.
                features = [f * mask[0, k].to(f.dtype) for k, f in enumerate(features)]
            # A distinct RoI belongs to one image (the RoIs carry their batch index).
            distinct_image = torch.zeros(len(distinct), dtype=torch.int64,
                                         device=region_image.device)
            distinct_image[rows] = region_image
            return features, rows, distinct_image
        features = [o.features * mask[:, k].to(o.features.dtype).view(-1, 1, 1, 1)
                    for k, o in enumerate(outputs)]
        return features, None, region_image

    def fuse(self, outputs: Sequence[ExpertOutput], proposals: Sequence[Tensor],
             present: Tensor | None = None) -> FusedOutput:
        """Combine M experts' outputs for the regions ``proposals``.

        ``present``: (M,) or (R, M) bool, None = all present.
        """
        m = self.num_experts
        probs = torch.stack([o.class_probs for o in outputs], dim=1)  # (R, M, C)
        r = probs.shape[0]
        mask = (torch.ones((r, m), dtype=torch.bool, device=probs.device) if present is None
                else present.to(device=probs.device, dtype=torch.bool).expand(r, m))
        if not bool(mask.any(dim=1).all()):
            raise MissingSensorError("every sensor is missing for some frame: nothing to fuse")
        features, rows, row_image = self._head_inputs(outputs, mask, present)
        gate_logits = late_logits = None
        if self.method in ("mode", "switching"):
            row_mask = mask[0].expand(len(row_image), m) if rows is not None else mask
            extra = {}
            if self.fusion_head.frame_context:
                extra["context"] = frame_context(outputs, row_image, row_mask)
            if self.fusion_head.expert_scores:
                scores = person_log_odds(probs)
                if rows is not None:
                    # Regions that share a distinct RoI share its maps, hence its scores.
                    scores = scores.new_zeros((len(row_image), m)).index_copy_(0, rows, scores)
                extra["scores"] = scores * row_mask.to(scores.dtype)
            gate_logits = self.fusion_head(features, **extra)
            gate_logits = gate_logits if rows is None else gate_logits[rows]
            weights = gate_weights(gate_logits, mask)
            if self.method == "switching":
                weights = nn.functional.one_hot(weights.argmax(dim=1), m).to(probs.dtype)
            fused = mixture_probs(weights, probs)
        elif self.method == "average":
            fused = average_probs(probs, mask)
            weights = mask.to(probs.dtype) / mask.sum(dim=1, keepdim=True)
        else:
            if not bool(mask.all()):
                missing = [n for n, p in zip(self.modalities, mask.all(dim=0), strict=True)
                           if not bool(p)]
                raise MissingSensorError(
                    f"late fusion needs every sensor, but {', '.join(missing)} is missing; "
                    "its classifier was fitted to all experts' features (use mode or average, "
                    "which renormalise over the sensors present)")
            late_logits = self.fusion_head(features)
            late_logits = late_logits if rows is None else late_logits[rows]
            fused = torch.softmax(late_logits, dim=1)
            weights = torch.full((r, m), 1.0 / m, dtype=probs.dtype, device=probs.device)
        expert_boxes = torch.stack(
            [e.person_boxes(o.box_deltas, proposals) for e, o in zip(self.experts, outputs,
                                                                    strict=True)], dim=1)
        if self.box_source in BOX_RULES:
            boxes = fused_boxes(weights, probs[:, :, PERSON], expert_boxes, self.box_source)
        else:
            k = self.modalities.index(self.box_source)
            if not bool(mask[:, k].all()):
                raise MissingSensorError(f"boxes come from the {self.box_source} expert, whose "
                                         "sensor is missing (use box source 'gated')")
            boxes = expert_boxes[:, k]
        return FusedOutput(fused_probs=fused, weights=weights, gate_logits=gate_logits,
                           late_logits=late_logits, expert_probs=probs,
                           expert_boxes=expert_boxes, boxes=boxes,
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
