"""The report of ``adafuse robustness``, beside the benchmark's (`adafuse.engine.bench_report`):
P, mPC and rPC (`robustness_metrics`), the tables of every method from the finished cells
(`collect_tables`, `summarize_methods`) and ``robustness.{md,json,csv,png}`` (`write_reports`).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from adafuse.core.errors import AdafuseError
from adafuse.core.files import write_json
from adafuse.data.corruptions import CORRUPTIONS
from adafuse.engine.metrics import json_ready
from adafuse.engine.robustness_plan import DROPOUT_FRACTIONS, BenchGroup, Cell

__all__ = ["collect_tables", "combine_reports", "rank_by_mall", "robustness_metrics",
           "summarize_methods", "write_reports"]

# Method-name variants left out of the tables (they stay in the cell files).
_HIDDEN_VARIANT = "/boxes="


# --------------------------------------------------------------------------------------------
# metrics


def _nanmean(values: Sequence[float]) -> float:
    finite = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    return float(np.mean(finite)) if finite else float("nan")


def robustness_metrics(clean: float, corrupted: Mapping[str, Mapping[int, float]]
                       ) -> dict[str, float]:
    """P, mPC and rPC (Michaelis et al. 2019) from the clean AP and AP[corruption][severity]:
    mPC is the mean over corruptions of each corruption's mean over its severities (undefined
    APs, NaN, are left out of the means); rPC = mPC / P (NaN when P is 0 or undefined)."""
    per = [_nanmean(list(s.values())) for s in corrupted.values() if s]
    mpc = _nanmean(per)
    p = float("nan") if clean is None else float(clean)
    rpc = mpc / p if math.isfinite(p) and p > 0 and math.isfinite(mpc) else float("nan")
    return {"P": p, "mPC": mpc, "rPC": rpc}


def combine_reports(reports: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Several ``robustness.json`` (name -> report, e.g. one per dataset) in one table.

    Per method label present in every report: ``mean`` and ``std`` (population, NaN left out)
    of each metric over the reports, and ``per_report`` (name -> metric -> value). The reports
    must cover the same corruptions, severities and number of test frames per cell, or the
    means would mix different grids (AdafuseError naming the report that differs)."""
    if not reports:
        raise AdafuseError("no robustness report to combine")
    first_name, first = next(iter(reports.items()))

    def grid(report: Mapping[str, Any]) -> tuple[Any, ...]:
        meta = report.get("meta", {})
        frames = "all" if meta.get("frames") == meta.get("test_frames") else meta.get("frames")
        return (tuple(meta.get("corruptions", ())), tuple(meta.get("severities", ())), frames)

    for name, report in reports.items():
        if "methods" not in report or "meta" not in report:
            raise AdafuseError(f"{name}: not a robustness.json (no 'meta' and 'methods')")
        if grid(report) != grid(first):
            raise AdafuseError(
                f"{name}: another grid than {first_name} (corruptions, severities, frames per "
                f"cell: {grid(report)} against {grid(first)}); combine reports of one grid")
    labels = [m for m in first["methods"] if all(m in r["methods"] for r in reports.values())]
    out: dict[str, dict[str, Any]] = {}
    for label in labels:
        per = {name: dict(r["methods"][label]["metrics"]) for name, r in reports.items()}
        keys = list(dict.fromkeys(k for m in per.values() for k in m))
        values = {k: [m.get(k) for m in per.values()] for k in keys}
        out[label] = {
            "mean": {k: _nanmean(v) for k, v in values.items()},
            "std": {k: _nanstd(v) for k, v in values.items()},
            "per_report": per}
    return out


def rank_by_mall(metrics: Mapping[str, Mapping[str, float]]) -> list[str]:
    """The labels of ``metrics`` (label -> metric -> value), highest mAll first; labels
    without a finite mAll last, in their given order."""
    def key(label: str) -> float:
        value = metrics[label].get("mAll")
        return -value if value is not None and math.isfinite(value) else math.inf
    return sorted(metrics, key=key)


def _nanstd(values: Sequence[float]) -> float:
    finite = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    return float(np.std(finite)) if finite else float("nan")


# --------------------------------------------------------------------------------------------
# tables and reports


def collect_tables(groups: Sequence[BenchGroup], plans: Mapping[str, list[Cell]],
                   done: Mapping[tuple[str, str], dict[str, Any]]) -> dict[str, Any]:
    """Per method label: per group, cell key -> the cell's method entry; plus the cell list.
    Labels are the method names, prefixed by the architecture when the bench has several."""
    archs = list(dict.fromkeys(g.arch for g in groups))
    methods: dict[str, dict[str, dict[str, Any]]] = {}
    for g in groups:
        for cell in plans[g.key]:
            res = done[(g.key, cell.key)]
            for name, entry in res["methods"].items():
                if _HIDDEN_VARIANT in name:
                    continue
                label = name if len(archs) == 1 else f"{g.arch}/{name}"
                methods.setdefault(label, {}).setdefault(g.key, {})[cell.key] = entry
    cells: dict[str, Cell] = {}
    for g in groups:
        for cell in plans[g.key]:
            cells.setdefault(cell.key, cell)
    frames = {f"{g}/{c}": r["frames"] for (g, c), r in done.items()}
    return {"methods": methods, "cells": cells, "frames": frames}


def mean_over_all_cells(corrupted: Mapping[str, Mapping[int, float]],
                        metrics: Mapping[str, float]) -> float:
    """The mean AP over corruptions and missing sensors together: each corruption's mean over
    its severities, each ``missing_<x>`` AP and each ``dropout_<x>``'s mean over severities
    (``metrics["mean_dropout_<x>"]``), every one weighing the same (undefined APs left out). A
    robot loses a sensor as often as it sees fog: a fusion that detects nothing with a sensor
    unplugged scores 0 there, which mPC does not show."""
    values = [_nanmean(list(by_severity.values())) for by_severity in corrupted.values()]
    values += [v for k, v in metrics.items() if k.startswith(("missing_", "mean_dropout_"))]
    return _nanmean(values)


def _ap(entry: Mapping[str, Any] | None) -> float:
    if entry is None or entry.get("ap") is None:
        return float("nan")
    return float(entry["ap"])


def summarize_methods(tables: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """Per method label: P, mPC, rPC (overall, RGB and depth corruptions), AP per cell
    (mean over groups/seeds), mean gate weights per cell; each metric also per group."""
    cells: dict[str, Cell] = tables["cells"]
    out: dict[str, dict[str, Any]] = {}
    for label, per_group in tables["methods"].items():
        per_seed: dict[str, dict[str, float]] = {}
        for gkey, by_cell in per_group.items():
            clean = _ap(by_cell.get("clean"))
            image: dict[str, dict[int, float]] = {}
            for key, entry in by_cell.items():
                c = cells[key]
                if c.kind == "image":
                    image.setdefault(c.corruption, {})[int(c.severity or 0)] = _ap(entry)
            m = robustness_metrics(clean, image)
            for src in ("rgb", "depth"):
                sub = {k: v for k, v in image.items() if CORRUPTIONS[k].source == src}
                if sub:
                    m[f"mPC_{src}"] = robustness_metrics(clean, sub)["mPC"]
            dropout: dict[str, list[float]] = {}
            for key, c in cells.items():
                if key not in by_cell:
                    continue
                if c.kind == "missing":
                    m[key] = _ap(by_cell[key])
                elif c.kind == "dropout":
                    dropout.setdefault(c.corruption, []).append(_ap(by_cell[key]))
            for name, aps in dropout.items():
                m[f"mean_{name}"] = _nanmean(aps)
            m["mAll"] = mean_over_all_cells(image, m)
            per_seed[gkey] = m
        keys = list(dict.fromkeys(k for m in per_seed.values() for k in m))
        metrics = {k: _nanmean([m.get(k, float("nan")) for m in per_seed.values()])
                   for k in keys}
        spread = ({k: float(np.nanstd([m.get(k, float("nan")) for m in per_seed.values()]))
                   for k in keys} if len(per_seed) > 1 else {})
        ap = {key: _nanmean([_ap(bc.get(key)) for bc in per_group.values() if key in bc])
              for key in cells if any(key in bc for bc in per_group.values())}
        weights: dict[str, dict[str, float]] = {}
        for key in cells:
            ws = [bc[key]["mean_weights"] for bc in per_group.values()
                  if key in bc and bc[key].get("mean_weights")]
            if ws:
                weights[key] = {m: _nanmean([w.get(m) for w in ws]) for m in ws[0]}
        first = next(iter(per_group.values()))
        some = next(iter(first.values()))
        out[label] = {"metrics": metrics, "std_over_seeds": spread, "seeds": len(per_seed),
                      "per_group": per_seed, "ap": ap, "mean_weights": weights,
                      "modalities": some.get("modalities", [])}
    return out


def _pct(x: float | None, digits: int = 1) -> str:
    if x is None or not math.isfinite(float(x)):
        return "n/a"
    return f"{100 * float(x):.{digits}f}"


def _curves(cells: Mapping[str, Cell]) -> dict[str, list[tuple[str, str]]]:
    """Per plotted corruption: (x tick, cell key) in order; clean first, a missing_<x> cell
    ends its dropout_<x> curve as ``all`` (or makes a two-point missing_<x> curve)."""
    curves: dict[str, list[tuple[str, str]]] = {}
    for key, c in cells.items():
        if c.kind in ("image", "dropout"):
            curves.setdefault(c.corruption, [("0", "clean")]).append((str(c.severity), key))
    for key, c in cells.items():
        if c.kind == "missing":
            name = f"dropout_{c.target}" if f"dropout_{c.target}" in curves else key
            curves.setdefault(name, [("0", "clean")]).append(("all", key))
    return curves


def write_reports(out: Path, meta: dict[str, Any], tables: Mapping[str, Any],
                  summary: Mapping[str, dict[str, Any]]) -> list[Path]:
    """Write ``out/robustness.{json,csv,md,png}`` from `collect_tables` and
    `summarize_methods`; returns the md, json, csv and png paths."""
    cells: dict[str, Cell] = tables["cells"]
    json_path, csv_path = out / "robustness.json", out / "robustness.csv"
    md_path, png_path = out / "robustness.md", out / "robustness.png"
    write_json(json_path, json_ready({
        "meta": meta,
        "cells": {k: {"corruption": c.corruption, "severity": c.severity, "kind": c.kind}
                  for k, c in cells.items()},
        "methods": summary}))
    with open(csv_path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["method", "group", "cell", "corruption", "severity", "ap", "ap_iou_0.4",
                    "recall", "frames_without_input"])
        for label, per_group in tables["methods"].items():
            for gkey, by_cell in per_group.items():
                for key, e in by_cell.items():
                    c = cells[key]
                    w.writerow([label, gkey, key, c.corruption,
                                "" if c.severity is None else c.severity,
                                *("" if e.get(k) is None else f"{e[k]:.4f}"
                                  for k in ("ap", "ap_iou_0.4", "recall")),
                                e.get("frames_without_input", 0)])
    md_path.write_text(_markdown(meta, cells, summary))
    _figure(png_path, meta, cells, summary)
    return [md_path, json_path, csv_path, png_path]


def _markdown(meta: Mapping[str, Any], cells: Mapping[str, Cell],
              summary: Mapping[str, dict[str, Any]]) -> str:
    lines = [
        "# Robustness benchmark", "",
        f"Benchmark `{meta['bench']}`, data `{meta['data']}`, test split: "
        f"**{meta['frames']} of {meta['test_frames']} frames per cell** "
        f"({meta['frames_note']}; the same evenly spaced frames in every cell). "
        f"Groups: {', '.join(meta['groups'])}; corruption seed {meta['seed']}; severities "
        f"{', '.join(map(str, meta['severities']))}. Cells computed now "
        f"{meta['cells_computed']}, reused {meta['cells_reused']}; {meta['seconds']:.0f} s.",
        "",
        "AP at IoU 0.6 in percent. P = clean AP; mPC = mean over the RGB and depth corruptions "
        "of the mean over severities (Michaelis et al. 2019); rPC = mPC / P. Flow is "
        "recomputed from the corrupted RGB. Missing-sensor columns (not in mPC): `missing_x` "
        "= sensor x absent on every frame, `dropout_x` = mean over severities of x absent on "
        "random stretches. mAll = the mean over the corruptions (each over its severities) and "
        "the missing-sensor columns together, each weighing the same. Methods ranked by mAll. "
        "With several seeds: mean (± std over seeds).", "",
    ]
    if not summary:
        return "\n".join([*lines, "(no methods)", ""])
    cols = ["P", "mPC", "rPC", "mAll", "mPC_rgb", "mPC_depth"]
    cols += sorted({k for s in summary.values() for k in s["metrics"]
                    if k.startswith(("missing_", "mean_dropout_"))})
    cols = [c for c in cols if any(c in s["metrics"] for s in summary.values())]
    lines += ["## Summary", "", "| method | " + " | ".join(c.replace("mean_", "")
                                                           for c in cols) + " |",
              "|---|" + "---:|" * len(cols)]
    # Ranked: the order a user reads the summary in is the answer to "which is most robust".
    summary = {label: summary[label]
               for label in rank_by_mall({k: s["metrics"] for k, s in summary.items()})}
    for label, s in summary.items():
        row = []
        for c in cols:
            v = s["metrics"].get(c)
            txt = _pct(v)
            if s["std_over_seeds"].get(c) is not None and s["seeds"] > 1 and txt != "n/a":
                txt += f" ± {_pct(s['std_over_seeds'][c])}"
            row.append(txt)
        lines.append(f"| {label} | " + " | ".join(row) + " |")
    lines += ["", "## AP per corruption and severity", ""]
    for name, points in _curves(cells).items():
        spec = CORRUPTIONS.get(name)
        target = name.partition("_")[2]
        if spec:
            what = f"{spec.source}, {spec.family}: {spec.meaning}"
        elif name.startswith("missing_"):
            what = f"{target} absent on every frame (all)"
        else:
            what = (f"fraction of frames without {target}: "
                    + ", ".join(f"{f:g}" for f in DROPOUT_FRACTIONS)
                    + " at severities 1-5; all = every frame")
        lines += [f"### {name}", "", what, "",
                  "| method | " + " | ".join("clean" if t == "0" else t for t, _ in points)
                  + " | mean |", "|---|" + "---:|" * (len(points) + 1)]
        for label, s in summary.items():
            vals = [s["ap"].get(k) for _, k in points]
            sev = [v for (t, _), v in zip(points, vals, strict=True) if t not in ("0", "all")]
            lines.append(f"| {label} | " + " | ".join(_pct(v) for v in vals)
                         + f" | {_pct(_nanmean(sev)) if sev else 'n/a'} |")
        lines.append("")
    gated = {k: s for k, s in summary.items() if s["mean_weights"]}
    if gated:
        lines += ["## Mean expert weights under corruption", "",
                  "Mean per-frame gate weight of each expert (frames with every sensor present) "
                  "on clean frames and at each corruption's highest severity run: does the "
                  "gate turn away from the corrupted sensor?", ""]
        top: dict[str, str] = {}
        for key, c in cells.items():
            if c.kind == "image":
                cur = top.get(c.corruption)
                if cur is None or (cells[cur].severity or 0) < (c.severity or 0):
                    top[c.corruption] = key
        for label, s in gated.items():
            mods = list(next(iter(s["mean_weights"].values())))
            lines += [f"### {label}", "", "| cell | " + " | ".join(mods) + " |",
                      "|---|" + "---:|" * len(mods)]
            for key in ["clean", *top.values()]:
                w = s["mean_weights"].get(key)
                if w:
                    lines.append(f"| {key} | " + " | ".join(f"{w.get(m, float('nan')):.2f}"
                                                            for m in mods) + " |")
            lines.append("")
    return "\n".join(lines)


def _figure(path: Path, meta: Mapping[str, Any], cells: Mapping[str, Cell],
            summary: Mapping[str, dict[str, Any]]) -> None:
    """AP against severity, one panel per corruption, one line per method (PNG)."""
    # Imported here, as in `adafuse.engine.plots`: the Agg backend is chosen before pyplot
    # loads, and only a run that draws pays for the import.
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = _curves(cells)
    if not curves:
        curves = {"clean": [("0", "clean")]}
    ncols = min(4, len(curves))
    nrows = math.ceil(len(curves) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(3.4 * ncols, 2.6 * nrows + 0.9),
                             squeeze=False, sharey=True)
    colours = plt.get_cmap("tab20").colors
    handles = {}
    highest = 0.0
    for ax, (name, points) in zip(axes.flat, curves.items(), strict=False):
        xs = np.arange(len(points))
        for i, (label, s) in enumerate(summary.items()):
            ys = [100 * _ap({"ap": s["ap"].get(k)}) for _, k in points]
            expert = label.split("/")[-1].startswith("expert:")
            (line,) = ax.plot(xs, ys, marker="o", ms=3, lw=1.4, color=colours[i % 20],
                              ls="--" if expert else "-", label=label)
            handles.setdefault(label, line)
            highest = max([highest, *(y for y in ys if np.isfinite(y))])
        ax.set_xticks(xs, [t for t, _ in points])
        ax.set_title(name, fontsize=9)
        ax.grid(alpha=0.3)
    # Once, after every panel: the panels share y, and a limit set on the first would freeze
    # the range at that panel's data.
    axes[0, 0].set_ylim(0, 1.08 * highest + 0.5)
    for ax in axes.flat[len(curves):]:
        ax.set_visible(False)
    for ax in axes[:, 0]:
        ax.set_ylabel("AP@0.6 (%)")
    for ax in axes[-1, :]:
        ax.set_xlabel("severity")
    fig.suptitle(f"AP against corruption severity ({meta['frames']} of {meta['test_frames']} "
                 "test frames per point; dashed: single experts)", fontsize=10)
    fig.legend(list(handles.values()), list(handles), loc="lower center",
               ncol=min(4, len(handles)), fontsize=8, frameon=False)
    legend_rows = math.ceil(len(handles) / 4)
    fig.tight_layout(rect=(0, 0.04 + 0.035 * legend_rows, 1, 0.96))
    fig.savefig(path, dpi=110)
    plt.close(fig)
