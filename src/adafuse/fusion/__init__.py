"""Fusion of M experts' per-region outputs: the gating networks, MoDE and the paper's baselines.

Imports models' outputs (tensors) only; never data code.
"""

from .gating import GATE_INPUTS, GATES, CifarNetGate, GoogLeNetGate, build_gate
from .late import LateFusionHead
from .mixture import (
    average_probs,
    gate_weights,
    mixture_nll,
    mixture_probs,
    switching_probs,
)

__all__ = [
    "GATES",
    "GATE_INPUTS",
    "CifarNetGate",
    "GoogLeNetGate",
    "LateFusionHead",
    "average_probs",
    "build_gate",
    "gate_weights",
    "mixture_nll",
    "mixture_probs",
    "switching_probs",
]
