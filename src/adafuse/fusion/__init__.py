"""Fusion of M experts' per-region outputs: the gating networks, MoDE and the paper's baselines.

Imports models' outputs (tensors) only; never data code.
"""

from .gating import (
    GATE_INPUTS,
    GATES,
    CifarNetGate,
    GoogLeNetGate,
    build_gate,
    person_log_odds,
)
from .late import LateFusionHead
from .mixture import (
    BOX_RULES,
    average_probs,
    box_weights,
    fused_boxes,
    gate_weights,
    mixture_nll,
    mixture_probs,
    switching_probs,
)
from .rules import (
    RULES,
    AverageRule,
    Fusion,
    FusionRule,
    LateFusionRule,
    MissingSensorError,
    MixtureRule,
    SwitchingRule,
    build_rule,
    check_sensors,
    fuse_regions,
    region_boxes,
    run_fusion_head,
)

__all__ = [
    "BOX_RULES",
    "RULES",
    "AverageRule",
    "Fusion",
    "FusionRule",
    "LateFusionRule",
    "MissingSensorError",
    "MixtureRule",
    "SwitchingRule",
    "build_rule",
    "check_sensors",
    "fuse_regions",
    "region_boxes",
    "run_fusion_head",
    "GATES",
    "GATE_INPUTS",
    "CifarNetGate",
    "GoogLeNetGate",
    "LateFusionHead",
    "average_probs",
    "box_weights",
    "build_gate",
    "fused_boxes",
    "gate_weights",
    "mixture_nll",
    "mixture_probs",
    "person_log_odds",
    "switching_probs",
]
