"""The benchmark's tables: `table_rows` turns the evaluation reports of every seed into the
rows of the paper's Table III (mean and standard deviation over seeds), and `write_reports`
writes them as ``results.md``, ``results.json``, ``results.csv`` and ``index.html``.

Rows per architecture: each single expert, then for each fusion set (RGB-D, RGB-D-OF) average,
channel fusion, switching, late fusion and MoDE, as in the paper. Numbers are percent; a cell
with several seeds reads ``mean ± std`` (sample standard deviation over seeds).
"""

from __future__ import annotations

import csv
import html
import io
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from adafuse.engine.benchmark import fusion_sets, set_name, stage2_settings
from adafuse.engine.matching import (
    ImageResult,
    interpolated_ap,
    match_detections,
    precision_recall_curve,
)

__all__ = ["Row", "format_table", "frames_as_images", "method_keys", "table_rows", "write_reports"]

IOUS = (0.6, 0.4)
METRICS = ("ap", "recall", "eer")


@dataclass
class Row:
    """One method of one architecture over all seeds.

    ``values[(iou, subset, metric)]`` lists one number per seed (fractions, NaN where
    undefined); ``gate[condition][modality]`` the per-seed mean frame gate weights.
    """

    arch: str
    input: str
    method: str
    key: str  # the method's name in the evaluation report
    values: dict[tuple[float, str, str], list[float]] = field(default_factory=dict)
    gate: dict[str, dict[str, list[float]]] = field(default_factory=dict)

    def stat(self, iou: float, subset: str, metric: str) -> tuple[float, float]:
        """(mean, sample std) over seeds, NaN where undefined."""
        xs = np.asarray([v for v in self.values.get((iou, subset, metric), [])
                         if not math.isnan(v)], float)
        if xs.size == 0:
            return math.nan, math.nan
        return float(xs.mean()), float(xs.std(ddof=1)) if xs.size > 1 else math.nan


def method_keys(modalities: Sequence[str]) -> list[tuple[str, str, str]]:
    """(input, method, report key) in the paper's row order."""
    rows = [(set_name([m]), "expert", f"expert:{m}") for m in modalities]
    for mods in fusion_sets(modalities):
        tag = set_name(mods).lower().replace("-", "")
        rows += [(set_name(mods), "average", f"average-{tag}"),
                 (set_name(mods), "channel fusion", f"expert:{'+'.join(mods)}"),
                 (set_name(mods), "switching", f"mode-{tag}/switching"),
                 (set_name(mods), "late fusion", f"late-{tag}"),
                 (set_name(mods), "MoDE", f"mode-{tag}")]
    return rows


def table_rows(reports: Mapping[str, Mapping[str, Any]], modalities: Sequence[str],
               archs: Sequence[str]) -> list[Row]:
    """Rows from ``reports`` (``"seed<S>/<arch>"`` -> `evaluate_runs` report); a method no
    report has is left out."""
    rows = []
    for arch in archs:
        mine = [r for k, r in reports.items() if k.split("/", 1)[1] == arch]
        for inp, method, key in method_keys(modalities):
            entries = [r["methods"][key] for r in mine if key in r["methods"]]
            if not entries:
                continue
            row = Row(arch=arch, input=inp, method=method, key=key)
            for e in entries:
                for iou in IOUS:
                    for subset, res in e[f"iou_{iou}"].items():
                        for metric in METRICS:
                            v = res.get(metric)
                            row.values.setdefault((iou, subset, metric), []).append(
                                math.nan if v is None else float(v))
                for cond, w in e.get("mean_frame_weights_by_condition", {}).items():
                    for mod, v in w.items():
                        row.gate.setdefault(cond, {}).setdefault(mod, []).append(float(v))
            rows.append(row)
    return rows


def _cell(mean: float, std: float) -> str:
    if math.isnan(mean):
        return "n/a"
    return f"{100 * mean:.1f}" + ("" if math.isnan(std) else f" ± {100 * std:.1f}")


def _subsets(rows: Sequence[Row]) -> list[str]:
    keys = dict.fromkeys(s for r in rows for (iou, s, _m) in r.values if iou == IOUS[0])
    return list(keys)


def main_table(rows: Sequence[Row]) -> tuple[list[str], list[list[str]]]:
    """Table III: input, method, then AP / recall and EER at each IoU (percent)."""
    head = ["arch", "input", "method"]
    for iou in IOUS:
        head += [f"AP / recall @{iou}", f"EER @{iou}"]
    body = []
    for r in rows:
        line = [r.arch, r.input, r.method]
        for iou in IOUS:
            line.append(f"{_cell(*r.stat(iou, 'all', 'ap'))} / "
                        f"{_cell(*r.stat(iou, 'all', 'recall'))}")
            line.append(_cell(*r.stat(iou, "all", "eer")))
        body.append(line)
    return head, body


def condition_table(rows: Sequence[Row]) -> tuple[list[str], list[list[str]]]:
    """AP at IoU 0.6 per condition label (and far outdoor people)."""
    subsets = _subsets(rows)
    head = ["arch", "input", "method", *subsets]
    body = [[r.arch, r.input, r.method, *(_cell(*r.stat(IOUS[0], s, "ap")) for s in subsets)]
            for r in rows]
    return head, body


def gate_table(rows: Sequence[Row]) -> tuple[list[str], list[list[str]]]:
    """MoDE's mean frame gate weight per condition (frames with every sensor present)."""
    mode_rows = [r for r in rows if r.method == "MoDE" and r.gate]
    mods = list(dict.fromkeys(m for r in mode_rows for w in r.gate.values() for m in w))
    head = ["arch", "input", "condition", *(f"g_{m}" for m in mods)]
    body = []
    for r in mode_rows:
        for cond, w in r.gate.items():
            cells = []
            for m in mods:
                xs = np.asarray(w.get(m, []), float)
                cells.append("n/a" if xs.size == 0 else f"{xs.mean():.2f}"
                             + (f" ± {xs.std(ddof=1):.2f}" if xs.size > 1 else ""))
            body.append([r.arch, r.input, cond, *cells])
    return head, body


def format_table(head: Sequence[str], body: Sequence[Sequence[str]]) -> str:
    """Fixed-width text for the terminal."""
    widths = [max(len(h), *(len(b[i]) for b in body)) if body else len(h)
              for i, h in enumerate(head)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(head, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.ljust(w) for c, w in zip(b, widths, strict=True)) for b in body]
    return "\n".join(lines)


def _markdown(head: Sequence[str], body: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(b) + " |" for b in body]
    return "\n".join(lines)


def _html_table(head: Sequence[str], body: Sequence[Sequence[str]]) -> str:
    th = "".join(f"<th>{html.escape(h)}</th>" for h in head)
    trs = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in b) + "</tr>"
                  for b in body)
    return f"<table><thead><tr>{th}</tr></thead><tbody>{trs}</tbody></table>"


_TABLES = (
    ("AP / recall and EER on the test split (percent), as in the paper's Table III",
     main_table),
    ("AP per condition (percent, IoU 0.6)", condition_table),
    ("MoDE's mean gate weight per condition (frames with every sensor present)", gate_table),
)


def write_reports(out: str | Path, rows: Sequence[Row], *, header: Sequence[str],
                  figures: Sequence[tuple[str, str]], summary: Mapping[str, Any]) -> list[Path]:
    """Write results.md, results.json, results.csv and index.html into ``out``.

    ``header``: lines describing the run (data, seeds, settings, machine); ``figures``:
    (caption, path relative to ``out``); ``summary``: extra fields for results.json.
    """
    import json

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tables = [(title, *fn(rows)) for title, fn in _TABLES]
    md = ["# adafuse benchmark", ""]
    for line in header:
        md += [line, ""]
    for title, head, body in tables:
        md += [f"## {title}", "", _markdown(head, body), ""]
    md += ["## Figures", ""]
    md += [f"![{cap}]({rel})\n\n{cap}\n" for cap, rel in figures]
    (out / "results.md").write_text("\n".join(md))

    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["arch", "input", "method", "key", "iou", "subset", "metric", "seed", "value"])
    for r in rows:
        for (iou, subset, metric), vals in r.values.items():
            for seed, v in enumerate(vals):
                w.writerow([r.arch, r.input, r.method, r.key, iou, subset, metric, seed,
                            "" if math.isnan(v) else f"{v:.6f}"])
    (out / "results.csv").write_text(buf.getvalue())

    def stats(r: Row) -> dict[str, Any]:
        res: dict[str, Any] = {}
        for (iou, subset, metric), vals in r.values.items():
            mean, std = r.stat(iou, subset, metric)
            res.setdefault(f"iou_{iou}", {}).setdefault(subset, {})[metric] = {
                "mean": None if math.isnan(mean) else mean,
                "std": None if math.isnan(std) else std,
                "per_seed": [None if math.isnan(v) else v for v in vals]}
        return res

    (out / "results.json").write_text(json.dumps({
        **summary, "header": list(header),
        "rows": [{"arch": r.arch, "input": r.input, "method": r.method, "key": r.key,
                  "metrics": stats(r), "gate": r.gate} for r in rows],
    }, indent=2) + "\n")

    parts = ["<!doctype html><html><head><meta charset='utf-8'><title>adafuse benchmark"
             "</title><style>body{font-family:sans-serif;max-width:1100px;margin:2em auto}"
             "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;"
             "padding:3px 8px;text-align:right}th{background:#eee}img{max-width:100%}"
             "</style></head><body><h1>adafuse benchmark</h1>"]
    parts += [f"<p>{html.escape(h)}</p>" for h in header if h]
    for title, head, body in tables:
        parts += [f"<h2>{html.escape(title)}</h2>", _html_table(head, body)]
    parts.append("<h2>Figures</h2>")
    parts += [f"<figure><img src='{html.escape(rel)}' alt='{html.escape(cap)}'>"
              f"<figcaption>{html.escape(cap)}</figcaption></figure>" for cap, rel in figures]
    parts += ["<p>Also: <a href='results.md'>results.md</a>, <a href='results.json'>"
              "results.json</a>, <a href='results.csv'>results.csv</a>.</p></body></html>"]
    (out / "index.html").write_text("\n".join(parts))
    return [out / n for n in ("results.md", "results.json", "results.csv", "index.html")]


def frames_as_images(frames: Sequence[dict[str, Any]], annotations: dict[str, Any],
                     scale: float) -> list[ImageResult]:
    """`ImageResult`s from one method's per-frame records (boxes in the evaluated image,
    i.e. times ``scale``) and the dataset's COCO ground truth (original pixels)."""
    gts: dict[int, list[dict[str, Any]]] = {}
    for a in annotations["annotations"]:
        gts.setdefault(int(a["image_id"]), []).append(a)
    images = []
    for f in frames:
        dets = np.asarray(f["detections"], np.float64).reshape(-1, 5)
        people = gts.get(int(f["image_id"]), [])
        xywh = np.asarray([a["bbox"] for a in people], np.float64).reshape(-1, 4)
        images.append(ImageResult(
            det_boxes=dets[:, :4] / scale, det_scores=dets[:, 4],
            gt_boxes=np.concatenate((xywh[:, :2], xywh[:, :2] + xywh[:, 2:]), axis=1),
            gt_ignore=np.asarray([bool(a.get("ignore", 0)) for a in people], bool),
            condition=str(f.get("condition", ""))))
    return images


def pr_curve(frames: Sequence[dict[str, Any]], annotations: dict[str, Any], scale: float,
             iou: float = 0.6) -> tuple[np.ndarray, np.ndarray, float]:
    """(recall, precision, all-point AP) of one method's per-frame records."""
    m = match_detections(frames_as_images(frames, annotations, scale), iou)
    precision, recall, _ = precision_recall_curve(m.outcome, m.scores, int(m.num_gt.sum()),
                                                  m.order)
    return recall, precision, interpolated_ap(precision, recall)


def write_figures(result: Any, out: Path, *, log: Callable[[str], None] = print
                  ) -> list[tuple[str, str]]:
    """PR curves, gate timelines and qualitative frames of the first seed and architecture
    (``result``: a `BenchmarkResult`); returns (caption, path relative to ``out``)."""
    import json

    from adafuse.data.annotations import load_dataset_index
    from adafuse.engine.plots import plot_gate_timeline, plot_pr_curves, plot_qualitative_frames

    cfg = result.config
    group = result.groups[0]
    frames_path = Path(cfg.out) / Path(group["report"]).with_suffix(".frames.json")
    frames = json.loads(frames_path.read_text())
    ann = load_dataset_index(Path(cfg.data))
    figures: list[tuple[str, str]] = []
    where = f"seed {group['seed']}, {group['arch']}"
    keys = [(inp, method, key) for inp, method, key in method_keys(cfg.modalities)
            if key in frames]
    for mods in fusion_sets(cfg.modalities):
        name = set_name(mods)
        chosen = [(inp, method, key) for inp, method, key in keys
                  if inp == name or (method == "expert" and inp in name.split("-"))]
        curves = {f"{inp} {method}": pr_curve(frames[key], ann, cfg.scale)
                  for inp, method, key in chosen}
        rel = f"figures/pr_{name.lower()}.png"
        plot_pr_curves(curves, out / rel, title=f"precision-recall at IoU 0.6, {name} "
                       f"({where}, test split)")
        figures.append((f"Precision-recall curves of the {name} methods and their experts "
                        f"at IoU 0.6 ({where}).", rel))
        tag = name.lower().replace("-", "")
        mode = f"mode-{tag}"
        if mode in frames:
            rel = f"figures/gate_timeline_{tag}.png"
            plot_gate_timeline(frames[mode], out / rel, title=f"MoDE {name}: mean gate weight "
                               f"per frame ({where})")
            figures.append((f"MoDE {name}'s mean gate weight per frame along the longest test "
                            "sequence, conditions shaded (the paper's Fig. 3).", rel))
            rel = f"figures/qualitative_{tag}.png"
            plot_qualitative_frames(cfg.data, frames[mode], ann, out / rel, scale=cfg.scale,
                                    title=f"MoDE {name} detections, one test frame per "
                                    "condition (score, then gate weight per expert)")
            figures.append((f"MoDE {name} on one test frame per condition: RGB and depth, "
                            "detections with score and gate weights, ground truth dashed "
                            "(the paper's Fig. 4).", rel))
    log(f"wrote {len(figures)} figures into {out / 'figures'}")
    return figures


def _machine() -> str:
    import os
    import platform

    import torch

    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    return (f"{platform.system()} {platform.machine()}, {os.cpu_count()} CPU cores, {gpu}, "
            f"Python {platform.python_version()}, torch {torch.__version__}")


def _stage2_line(cfg: Any) -> str:
    """"MoDE adamw lr 0.001, late fusion sgd lr 0.005": each trained fusion's stage 2."""
    parts = []
    for method, label in (("mode", "MoDE"), ("late", "late fusion")):
        st = stage2_settings(cfg, method)
        parts.append(f"{label} {st['optimizer']} lr {st['lr']}")
    cache = " (from cached expert maps)" if getattr(cfg, "expert_cache", False) else ""
    return ", ".join(parts) + cache


def report_benchmark(result: Any, *, command: str, log: Callable[[str], None] = print
                     ) -> list[Path]:
    """Tables, figures and index.html of a `BenchmarkResult` into its output folder; prints
    the main table. Returns the written report files."""
    import json

    cfg = result.config
    out = Path(cfg.out)
    rows = table_rows(result.reports, cfg.modalities, cfg.archs)
    first = next(iter(result.reports.values()))
    info = json.loads((Path(cfg.data) / "synth_config.json").read_text()) if (
        Path(cfg.data) / "synth_config.json").is_file() else {}
    data_line = f"Data: `{cfg.data}`, test split, {first['frames']} frames"
    if info:
        data_line += (f" (InOutDoor-Sim, seed {info.get('seed')}, "
                      f"{info.get('width')}x{info.get('height')})")
    secs = ", ".join(f"{k} {v / 60:.1f} min" for k, v in result.seconds.items())
    header = [
        f"Command: `{command}`",
        data_line,
        f"Seeds: {cfg.seeds} (training seeds; the data is fixed). Architectures: "
        f"{', '.join(cfg.archs)}. Expert steps: {cfg.expert_iters}, fusion steps: "
        f"{cfg.fusion_iters} ({_stage2_line(cfg)}), image scale {cfg.scale}.",
        f"Machine: {_machine()}. Wall time: {secs}.",
        "Switching is the trained MoDE gate used hard (its argmax expert alone); channel "
        "fusion is one expert trained on the stacked channels.",
    ]
    if cfg.given_experts:
        header.append("Experts not trained here, used as they are: " + ", ".join(
            f"{m} `{run}`" for m, run in cfg.given_experts) + " (their own training steps; "
            "the expert steps above do not apply to them).")
    figures = write_figures(result, out, log=log)
    paths = write_reports(out, rows, header=header, figures=figures,
                          summary={"config": cfg.to_dict(), "seconds": result.seconds,
                                   "trained": result.trained, "reused": result.reused})
    head, body = main_table(rows)
    log("")
    log(format_table(head, body))
    log("")
    log(f"report: {out / 'index.html'} (also results.md, results.json, results.csv)")
    return paths
