"""Figures from evaluation records (matplotlib, PNG).

`plot_gate_timeline`: the paper's Fig. 3 — each expert's mean gate weight per frame along a
test sequence, with the frames' condition labels shaded behind and stretches where a sensor
was missing hatched. Input: the per-frame records ``adafuse evaluate --out`` writes
(``FILE.frames.json``, one list per method) or ``train-fusion``'s ``test_frames.json``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from adafuse.core.errors import AdafuseError

__all__ = ["CONDITION_COLOURS", "plot_gate_timeline"]

CONDITION_COLOURS = {"bright_indoor": "#fff3b0", "dark_indoor": "#b8b8d8",
                     "outdoor": "#c6e8c6", "motion_blur": "#f4c7c3", "unknown": "#eeeeee"}


def plot_gate_timeline(frames: Sequence[dict[str, Any]], out: str | Path, *,
                       title: str = "", sequence: str | None = None) -> Path:
    """Write the timeline PNG for one method's per-frame records; returns the path.

    ``sequence``: which sequence to draw (default: the one with the most frames).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not frames:
        raise AdafuseError("no frames to plot")
    if not frames[0].get("frame_weights"):
        raise AdafuseError("these records have no gate weights (a single expert or late "
                           "fusion); plot a mode, switching or average run")
    seqs: dict[str, list[dict[str, Any]]] = {}
    for f in frames:
        seqs.setdefault(str(f.get("sequence", "")), []).append(f)
    if sequence is None:
        sequence = max(seqs, key=lambda s: len(seqs[s]))
    if sequence not in seqs:
        raise AdafuseError(f"no frames of sequence {sequence!r}; have {', '.join(seqs)}")
    rows = sorted(seqs[sequence], key=lambda f: f["frame_index"])
    mods = list(rows[0]["frame_weights"])
    x = np.array([f["frame_index"] for f in rows], dtype=float)
    fig, ax = plt.subplots(figsize=(11, 3.6), dpi=110)
    # Condition bands: each frame owns the span up to the middle of its neighbours.
    edges = np.concatenate(([x[0] - 0.5], (x[1:] + x[:-1]) / 2, [x[-1] + 0.5]))
    seen: set[str] = set()
    for i, f in enumerate(rows):
        cond = f.get("condition", "unknown")
        ax.axvspan(edges[i], edges[i + 1], color=CONDITION_COLOURS.get(cond, "#eeeeee"),
                   lw=0, label=cond if cond not in seen else None)
        seen.add(cond)
        missing = [m for m, p in f.get("present", {}).items() if not p]
        if missing:
            ax.axvspan(edges[i], edges[i + 1], facecolor="none", hatch="///",
                       edgecolor="#888888", lw=0,
                       label="sensor missing" if "missing" not in seen else None)
            seen.add("missing")
    for m in mods:
        y = np.array([math.nan if f["frame_weights"].get(m) is None else f["frame_weights"][m]
                      for f in rows])
        ax.plot(x, y, lw=1.8, marker=".", ms=4, label=f"g_{m}")
    ax.set_xlim(edges[0], edges[-1])
    ax.set_ylim(0, 1)
    ax.set_xlabel(f"frame of {sequence}")
    ax.set_ylabel("mean gate weight")
    ax.set_title(title or "gate weight per frame (mean over the frame's detections)")
    ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8, frameon=False)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out
