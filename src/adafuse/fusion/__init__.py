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

__all__ = [
    "BOX_RULES",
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
