"""Figures from evaluation records (matplotlib, PNG).

`plot_gate_timeline`: the paper's Fig. 3 — each expert's mean gate weight per frame along a
test sequence, with the frames' condition labels shaded behind and stretches where a sensor
was missing hatched. Input: the per-frame records ``adafuse evaluate --out`` writes
(``FILE.frames.json``, one list per method) or ``train-fusion``'s ``test_frames.json``.

`plot_pr_curves`: precision against recall of several methods in one plot.

`plot_training_curves`: a training run's loss and validation AP over steps, from its log.csv.

`plot_qualitative_frames`: the paper's Fig. 4 — for one frame per condition, RGB beside
colourised depth, a method's detections with their score and per-expert gate weights, the
ground truth dashed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from adafuse.core.errors import AdafuseError

__all__ = ["CONDITION_COLOURS", "pick_frames_per_condition", "plot_gate_timeline",
           "plot_pr_curves", "plot_qualitative_frames", "plot_training_curves"]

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


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, out: str | Path) -> Path:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    _pyplot().close(fig)
    return out


def plot_pr_curves(curves: dict[str, tuple[Sequence[float], Sequence[float], float]],
                   out: str | Path, *, title: str = "") -> Path:
    """``curves``: method -> (recall, precision, AP), points in decreasing score order
    (fractions). One line per method, AP in the legend; returns the PNG path."""
    plt = _pyplot()
    if not curves:
        raise AdafuseError("no precision-recall curves to plot")
    fig, ax = plt.subplots(figsize=(6.4, 5.2), dpi=110)
    styles = ["-", "--", "-.", ":"]
    for i, (name, (rec, prec, ap)) in enumerate(curves.items()):
        ax.plot(np.asarray(rec), np.asarray(prec), lw=1.6, ls=styles[(i // 10) % 4],
                label=f"{name} (AP {100 * ap:.1f})")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.grid(alpha=0.3)
    ax.set_title(title or "precision-recall")
    ax.legend(fontsize=7, loc="upper right", frameon=False)
    fig.tight_layout()
    return _save(fig, out)


def pick_frames_per_condition(frames: Sequence[dict[str, Any]],
                              annotations: Sequence[dict[str, Any]]) -> dict[str, int]:
    """One image id per condition label of the per-frame records ``frames``: the frame with the
    most counted (not ignored) people in ``annotations`` (COCO entries), the earliest on
    ties; conditions in the order of `CONDITION_COLOURS`."""
    people: dict[int, int] = {}
    for a in annotations:
        if not a.get("ignore", 0):
            people[a["image_id"]] = people.get(a["image_id"], 0) + 1
    best: dict[str, tuple[int, int]] = {}
    for f in frames:
        cond, image_id = str(f.get("condition", "unknown")), int(f["image_id"])
        n = people.get(image_id, 0)
        if cond not in best or n > best[cond][0]:
            best[cond] = (n, image_id)
    order = [c for c in CONDITION_COLOURS if c in best] + sorted(set(best) - set(
        CONDITION_COLOURS))
    return {c: best[c][1] for c in order}


def plot_qualitative_frames(root: str | Path, frames: Sequence[dict[str, Any]],
                            annotations: dict[str, Any], out: str | Path, *,
                            scale: float = 1.0, score_threshold: float = 0.5,
                            max_detections: int = 6, title: str = "") -> Path:
    """One row per condition: RGB | colourised depth, with ``frames``' detections (records of
    one method from ``adafuse evaluate``; boxes in the evaluated image's pixels, i.e. scaled by
    ``scale``) above ``score_threshold`` (at most ``max_detections``, and the best one if none
    passes), labelled with score and gate weights; ground truth dashed (grey: ignored).
    ``annotations``: the dataset's COCO dict; ``root``: the dataset folder."""
    import cv2

    from adafuse.data.encoders import depth_to_jet

    plt = _pyplot()
    by_id = {int(f["image_id"]): f for f in frames}
    picks = pick_frames_per_condition(frames, annotations["annotations"])
    if not picks:
        raise AdafuseError("no frames to show")
    images = {im["id"]: im for im in annotations["images"]}
    gts: dict[int, list[dict[str, Any]]] = {}
    for a in annotations["annotations"]:
        gts.setdefault(a["image_id"], []).append(a)
    fig, axes = plt.subplots(len(picks), 2, figsize=(10, 3.9 * len(picks)), dpi=100,
                             squeeze=False)
    root = Path(root)
    for row, (cond, image_id) in enumerate(picks.items()):
        im, rec = images[image_id], by_id[image_id]
        files = im.get("modalities", {})
        rgb = cv2.imread(str(root / files.get("rgb", im["file_name"])), cv2.IMREAD_COLOR)
        if rgb is None:
            raise AdafuseError(f"{root / files.get('rgb', im['file_name'])}: unreadable image")
        panels = [("RGB", rgb[..., ::-1])]
        if "depth" in files:
            depth = cv2.imread(str(root / files["depth"]), cv2.IMREAD_UNCHANGED)
            if depth is None:
                raise AdafuseError(f"{root / files['depth']}: unreadable depth image")
            panels.append(("depth (jet, 0.5-8 m; black = no reading)", depth_to_jet(depth)))
        dets = sorted(zip(rec["detections"], rec.get("detection_weights") or
                          [[] for _ in rec["detections"]], strict=True),
                      key=lambda d: -d[0][4])
        shown = [d for d in dets if d[0][4] >= score_threshold][:max_detections] or dets[:1]
        mods = list(rec.get("modalities") or [])  # the order of each weights row
        for col in range(2):
            ax = axes[row][col]
            ax.axis("off")
            if col >= len(panels):
                continue
            name, img = panels[col]
            ax.imshow(img)
            ax.set_title(f"{cond} (image {image_id}): {name}", fontsize=9)
            for a in gts.get(image_id, []):
                x, y, w, h = a["bbox"]
                ax.add_patch(plt.Rectangle((x, y), w, h, fill=False, ls="--", lw=1.0,
                                           ec="#bbbbbb" if a.get("ignore") else "#00ff66"))
            for (x1, y1, x2, y2, score), weights in shown:
                x1, y1, x2, y2 = (v / scale for v in (x1, y1, x2, y2))
                ax.add_patch(plt.Rectangle((x1, y1), x2 - x1, y2 - y1, fill=False, lw=1.6,
                                           ec="#ff2060"))
                label = f"{score:.2f}"
                if len(weights) == len(mods) and mods:
                    label += " " + " ".join(f"{m[0]}{w:.2f}" for m, w in
                                            zip(mods, weights, strict=True))
                ax.text(x1, max(y1 - 3, 8), label, fontsize=7, color="white",
                        bbox={"facecolor": "#ff2060", "alpha": 0.75, "pad": 1, "lw": 0})
    fig.suptitle(title or "detections (red: score, then gate weight per expert by "
                 "initial), ground truth dashed", fontsize=10)
    fig.tight_layout()
    return _save(fig, out)


def plot_training_curves(log_csv: Path, out: Path, title: str) -> Path | None:
    """RUN_DIR/curves.png: the training loss and the validation AP over steps, from log.csv."""
    import csv

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not log_csv.is_file():
        return None
    with open(log_csv) as fh:
        rows = list(csv.DictReader(fh))
    loss = [(int(r["step"]), float(r["loss"])) for r in rows if r.get("loss")]
    val = [(int(r["step"]), 100 * float(r["val_ap"])) for r in rows if r.get("val_ap")]
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    if loss:
        ax.plot(*zip(*loss, strict=True), color="tab:blue", lw=1)
    ax.set(xlabel="step", ylabel="training loss", title=title)
    ax.yaxis.label.set_color("tab:blue")
    right = ax.twinx()
    if val:
        right.plot(*zip(*val, strict=True), "o-", color="tab:red")
    right.set_ylabel("validation AP @0.6 (%)", color="tab:red")
    right.set_ylim(bottom=0)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
