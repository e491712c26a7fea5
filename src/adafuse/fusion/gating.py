"""Gating networks: per region, one logit per expert from the experts' concatenated features.

The input r(x) is the concatenation along channels of the M experts' per-region maps, each
(R, C, P, P) (CifarNet experts: RoI-pooled conv3 maps, C = 64; GoogLeNet-xxs: the 1x1/128 conv
maps after RoI pooling, C = 128; P = 6). The output is (R, M) logits xi; `mixture.gate_weights`
turns them into g = softmax(xi).

Gate inputs (`GATE_INPUTS`): ``"regions"`` is the paper's gate, which sees the region alone;
``"regions+frame"`` also gives the CifarNet gate each expert's frame context, the mean of its
whole backbone feature map (C values per expert and image, the same for every region of the
frame): how dark, blurred or sunlit the frame looks to each sensor, which a region's own
window does not always show; ``"regions+scores"`` also gives it each expert's person
log-odds for the region (log p_person - log p_background, one value per expert): what each
expert concluded, besides the maps it concluded it from.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

__all__ = ["GATES", "GATE_INPUTS", "CifarNetGate", "GoogLeNetGate", "build_gate",
           "concat_features", "person_log_odds", "region_mlp"]

GATE_INPUTS = ("regions", "regions+frame", "regions+scores")


def concat_features(features: Sequence[Tensor], present: Tensor | None = None) -> Tensor:
    """(R, C, P, P) per expert -> (R, M*C, P, P). Missing experts' blocks are zeros.

    ``present``: (M,) bool. Zeros are what a gate trained with sensor dropout sees for a missing
    sensor; its weight is removed by `gate_weights` in any case.
    """
    if present is None:
        return torch.cat(list(features), dim=1)
    blocks = [f if bool(p) else torch.zeros_like(f) for f, p in zip(features, present, strict=True)]
    return torch.cat(blocks, dim=1)


def person_log_odds(expert_probs: Tensor, limit: float = 10.0) -> Tensor:
    """(R, M, 2) experts' class probabilities -> (R, M) log p_person - log p_background, the
    gate's score input, clamped to +-``limit`` (a saturated softmax would give +-inf)."""
    logp = torch.log(expert_probs.clamp_min(1e-12))
    return (logp[..., 1] - logp[..., 0]).clamp(-limit, limit)


def region_mlp(in_features: int, hidden: int, out_features: int) -> nn.Sequential:
    """flatten -> FC ``hidden`` + ReLU -> FC ``out_features``: the paper's two-layer head on
    flattened region maps, shared by the CifarNet gate and late fusion."""
    return nn.Sequential(nn.Flatten(), nn.Linear(in_features, hidden), nn.ReLU(inplace=True),
                         nn.Linear(hidden, out_features))


class CifarNetGate(nn.Module):
    """The paper's gate for CifarNet experts: flatten -> FC ``hidden`` + ReLU -> FC M.

    With ``frame_context`` the first layer also reads each expert's frame context (M blocks
    of C values after the M*C*P*P region values), so the gate can tell the frame's conditions
    from the window's content. With ``expert_scores`` it also reads the M experts' person
    log-odds of the region (after the region values and any frame context).

    Args:
        num_experts: M.
        feature_channels: C of each expert's maps (64 for CifarNet).
        pool_size: P (6).
        hidden: width of the hidden layer (64 in the paper).
        frame_context: whether `forward` takes the experts' frame context.
        expert_scores: whether `forward` takes the experts' person log-odds.
    """

    def __init__(self, *, num_experts: int, feature_channels: int = 64, pool_size: int = 6,
                 hidden: int = 64, frame_context: bool = False,
                 expert_scores: bool = False) -> None:
        super().__init__()
        if num_experts < 2:
            raise ValueError(f"a gate needs at least 2 experts, got {num_experts}")
        self.num_experts = num_experts
        self.frame_context = bool(frame_context)
        self.expert_scores = bool(expert_scores)
        in_features = num_experts * feature_channels * pool_size**2
        if self.frame_context:
            in_features += num_experts * feature_channels
        if self.expert_scores:
            in_features += num_experts
        self.layers = region_mlp(in_features, hidden, num_experts)

    def forward(self, features: Sequence[Tensor], present: Tensor | None = None,
                context: Sequence[Tensor] | None = None, scores: Tensor | None = None
                ) -> Tensor:
        """M tensors (R, C, P, P) [and with ``frame_context`` M tensors (R, C), each region's
        frame context per expert; with ``expert_scores`` (R, M) person log-odds] -> (R, M)
        gate logits. ``present`` zeroes missing experts' blocks of all of them."""
        x = concat_features(features, present).flatten(1)
        if self.frame_context:
            if context is None or len(context) != self.num_experts:
                raise ValueError(f"this gate reads the frame context of its {self.num_experts} "
                                 "experts; pass context (one (R, C) tensor per expert)")
            x = torch.cat([x, concat_features(context, present)], dim=1)
        elif context is not None:
            raise ValueError("this gate reads no frame context; context given")
        if self.expert_scores:
            if scores is None or scores.shape != (x.shape[0], self.num_experts):
                raise ValueError(f"this gate reads its {self.num_experts} experts' person "
                                 "log-odds; pass scores of shape (R, M)")
            if present is not None:
                scores = scores * present.to(scores.dtype)
            x = torch.cat([x, scores], dim=1)
        elif scores is not None:
            raise ValueError("this gate reads no expert scores; scores given")
        return self.layers(x)


class GoogLeNetGate(nn.Module):
    """The gate for GoogLeNet-xxs experts (paper and release): conv 3x3/``conv_channels`` (no
    padding) + ReLU -> FC ``hidden`` + ReLU -> FC M.

    Args:
        num_experts: M.
        feature_channels: C of each expert's maps (128: the 1x1 conv after RoI pooling).
        pool_size: P (6, so the conv leaves 4x4).
        conv_channels: 128. hidden: 128.
    """

    def __init__(self, *, num_experts: int, feature_channels: int = 128, pool_size: int = 6,
                 conv_channels: int = 128, hidden: int = 128) -> None:
        super().__init__()
        if num_experts < 2:
            raise ValueError(f"a gate needs at least 2 experts, got {num_experts}")
        if pool_size < 3:
            raise ValueError(f"pool_size must be at least 3 for the 3x3 conv, got {pool_size}")
        self.num_experts = num_experts
        side = pool_size - 2
        self.layers = nn.Sequential(
            nn.Conv2d(num_experts * feature_channels, conv_channels, 3),
            nn.ReLU(inplace=True),
            nn.Flatten(),
            nn.Linear(conv_channels * side * side, hidden),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, num_experts),
        )

    frame_context = False
    expert_scores = False

    def forward(self, features: Sequence[Tensor], present: Tensor | None = None,
                context: Sequence[Tensor] | None = None, scores: Tensor | None = None
                ) -> Tensor:
        """M tensors (R, C, P, P) -> (R, M) gate logits."""
        if context is not None or scores is not None:
            raise ValueError("the GoogLeNet-xxs gate reads regions only; context or scores "
                             "given")
        return self.layers(concat_features(features, present))


# The gate that goes with each expert architecture.
# CifarNet-BN experts give the same (64, 6, 6) maps per region as CifarNet: the same gate.
# ResNet-18 experts carry GoogLeNet-xxs's head, whose 1x1/128 conv gives (128, 6, 6) maps.
GATES: dict[str, type[nn.Module]] = {"cifarnet": CifarNetGate, "cifarnet-bn": CifarNetGate,
                                     "cifarnet-bn-align": CifarNetGate,
                                     "googlenet-xxs": GoogLeNetGate,
                                     "googlenet-xxs-bn-align": GoogLeNetGate,
                                     "googlenet-xxs-bn-align-s8": GoogLeNetGate,
                                     "resnet18-align": GoogLeNetGate}


def build_gate(arch: str, num_experts: int, feature_channels: int, pool_size: int = 6,
               gate_input: str = "regions") -> nn.Module:
    """The gate for experts of architecture ``arch`` reading ``gate_input`` (one of
    `GATE_INPUTS`; ``"regions"`` is the paper's gate)."""
    if arch not in GATES:
        raise ValueError(f"unknown expert architecture {arch!r} for a gate; choose one of "
                         + ", ".join(repr(k) for k in GATES))
    if gate_input not in GATE_INPUTS:
        raise ValueError(f"unknown gate input {gate_input!r}; choose one of "
                         + ", ".join(repr(k) for k in GATE_INPUTS))
    gate = GATES[arch]
    if gate_input == "regions":
        return gate(num_experts=num_experts, feature_channels=feature_channels,
                    pool_size=pool_size)
    if gate is not CifarNetGate:
        raise ValueError(f"gate input {gate_input!r} is built for CifarNet experts only, "
                         f"not {arch!r}")
    return gate(num_experts=num_experts, feature_channels=feature_channels,
                pool_size=pool_size, frame_context=gate_input == "regions+frame",
                expert_scores=gate_input == "regions+scores")
