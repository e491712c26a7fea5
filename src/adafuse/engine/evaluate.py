"""``adafuse evaluate``: AP of trained runs (experts and fused detectors) on one split.

Expert runs (``train-expert``) and fusion runs (``train-fusion``) can be mixed; every expert is
loaded and run once per frame (`adafuse.engine.fused_eval.detect_all`), so evaluating all
methods of one expert set costs about as much as evaluating its experts.

Sensor dropout at test time: ``drops`` lists ``(modality, start, end)`` with ``start`` and
``end`` fractions of each sequence's frames (0.4, 0.7 = the middle stretch); on those frames the
sensor is missing for every method.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from adafuse.core.device import resolve_device
from adafuse.core.errors import AdafuseError
from adafuse.data.annotations import condition_order, load_dataset_index
from adafuse.data.loader import RawCorruption
from adafuse.data.multimodal import MultiModalDataset, MultiModalSample
from adafuse.detector import FusedDetector
from adafuse.engine.caltech import CaltechProtocol, describe_protocol, protocol_record
from adafuse.engine.experts_io import (
    ExpertRun,
    flow_settings_for,
    load_expert_run,
    load_fusion_head,
    read_run_config,
    shared_proposals,
)
from adafuse.engine.fused_eval import detect_all
from adafuse.engine.metrics import evaluate_by_condition, evaluate_by_size
from adafuse.engine.train_fusion import (
    build_fused_detector,
    frames_report,
    mean_weights_by_condition,
)

__all__ = ["LAMR_IOU", "SensorDrop", "evaluate_runs", "format_lamr_report", "format_report",
           "parse_sensor_drop"]

# The IoU at which pedestrian benchmarks report the log-average miss rate.
LAMR_IOU = 0.5


@dataclass(frozen=True)
class SensorDrop:
    """The ``modality`` sensor is missing on frames in [start, end) of every sequence
    (fractions of the sequence's frames)."""

    modality: str
    start: float
    end: float


def parse_sensor_drop(text: str) -> SensorDrop:
    """``depth:0.4-0.7`` -> SensorDrop("depth", 0.4, 0.7); ``depth`` alone = the whole split."""
    mod, _, span = text.partition(":")
    if not mod:
        raise AdafuseError(f"--drop-sensor {text!r}: expected MODALITY[:START-END]")
    if not span:
        return SensorDrop(mod, 0.0, 1.0)
    try:
        a, b = (float(x) for x in span.split("-"))
    except ValueError:
        raise AdafuseError(f"--drop-sensor {text!r}: expected MODALITY:START-END with "
                           "fractions, e.g. depth:0.4-0.7") from None
    if not 0 <= a < b <= 1:
        raise AdafuseError(f"--drop-sensor {text!r}: need 0 <= START < END <= 1")
    return SensorDrop(mod, a, b)


def _sequence_positions(dataset: MultiModalDataset) -> list[float]:
    """Each frame's position in its sequence as a fraction in [0, 1)."""
    seqs = [str(im.get("sequence", "")) for im in dataset.images]
    counts: dict[str, int] = {}
    for s in seqs:
        counts[s] = counts.get(s, 0) + 1
    seen: dict[str, int] = {}
    pos = []
    for s in seqs:
        pos.append(seen.get(s, 0) / counts[s])
        seen[s] = seen.get(s, 0) + 1
    return pos


def evaluate_runs(
    run_dirs: Sequence[str | Path],
    *,
    data: str | Path,
    split: str = "test",
    drops: Sequence[SensorDrop] = (),
    device: str = "auto",
    max_images: int | None = None,
    progress: bool = True,
    variants: bool = True,
    box_variant: bool = True,
    corruption: RawCorruption | None = None,
    protocol: CaltechProtocol | None = None,
) -> tuple[dict[str, Any], dict[str, list[dict[str, Any]]]]:
    """AP at IoU 0.6 and 0.4 (overall, per condition, far outdoor people) of every run, and the
    per-frame records (detections, gate weights) of every run.

    With ``variants`` every MoDE run is also reported as ``<run>/switching`` (its gate used
    hard) and, with ``box_variant``, ``<run>/boxes=<other>`` (the other box source: the first
    modality's expert's boxes, or gated), at no extra expert cost.

    ``corruption`` corrupts the raw sensor data of every frame before encoding (flow is
    computed from the corrupted RGB); see `adafuse.data.loader.DetectionDataset`.

    ``protocol``: every table matched by the Caltech toolbox's rules
    (`adafuse.engine.caltech`) instead of adafuse's, its height range in the dataset's pixels
    (scaled here with the runs' ``--scale``); the report's ``protocol`` says which.

    Returns (report, frames): report["methods"][name] holds ``iou_0.6``/``iou_0.4`` tables
    (overall and per condition; ``iou_0.5`` too, for the log-average miss rate ``lamr``),
    ``by_size_iou_0.6``/``by_size_iou_0.4`` (per person height and distance,
    `adafuse.engine.metrics.evaluate_by_size`),
    ``mean_frame_weights_by_condition`` for fused methods and ``frames_without_input``.
    """
    dev = resolve_device(device)
    dirs = [Path(r) for r in run_dirs]
    if not dirs:
        raise AdafuseError("give at least one run folder to evaluate")
    expert_runs: dict[str, ExpertRun] = {}

    def expert(path: str | Path) -> ExpertRun:
        key = str(Path(path).resolve())
        if key not in expert_runs:
            expert_runs[key] = load_expert_run(path)
        return expert_runs[key]

    named_experts: dict[str, ExpertRun] = {}
    fused = {}
    for d in dirs:
        kind, cfg = read_run_config(d)
        if kind == "expert":
            r = expert(d)
            if r.modality in named_experts and named_experts[r.modality] is not r:
                raise AdafuseError(f"{d}: a second {r.modality} expert; evaluate one expert "
                                   "per modality at a time")
            named_experts[r.modality] = r
            continue
        runs = [expert(e) for e in cfg["experts"]]
        det = build_fused_detector(cfg["method"], runs, cfg.get("box_source", "gated"),
                                   fusion_head=load_fusion_head(d, cfg, runs))
        name = d.name
        if name in fused:
            name = str(d)
        fused[name] = det.to(dev)
        if variants and det.method == "mode":
            # The same trained gate used hard (the paper's switching baseline), and the
            # alternative box choice (the release's: the first expert's boxes).
            fused[f"{name}/switching"] = FusedDetector(
                experts=list(det.experts), modalities=det.modalities, method="switching",
                fusion_head=det.fusion_head, box_source=det.box_source)
            if not box_variant:
                continue
            other = det.modalities[0] if det.box_source == "gated" else "gated"
            fused[f"{name}/boxes={other}"] = FusedDetector(
                experts=list(det.experts), modalities=det.modalities, method="mode",
                fusion_head=det.fusion_head, box_source=other)
    by_mod: dict[str, ExpertRun] = {}
    for r in expert_runs.values():
        if r.modality in by_mod and by_mod[r.modality] is not r:
            raise AdafuseError(f"{r.run_dir} and {by_mod[r.modality].run_dir} are both "
                               f"{r.modality} experts; one pass evaluates one per modality")
        by_mod[r.modality] = r
    all_runs = list(by_mod.values())
    mods = [r.modality for r in all_runs]
    for dr in drops:
        if dr.modality not in mods:
            raise AdafuseError(f"--drop-sensor {dr.modality}: no evaluated run uses it "
                               f"(modalities: {', '.join(mods)})")
    ann = load_dataset_index(Path(data))
    scale = all_runs[0].config.scale
    if any(r.config.scale != scale for r in all_runs):
        raise AdafuseError("the runs were trained at different --scale; evaluate them apart")
    dataset = MultiModalDataset(root=data, split=split, modalities=mods, scale=scale,
                                flow=flow_settings_for(all_runs), annotations=ann,
                                corruption=corruption)
    proposals = shared_proposals(all_runs, dataset[0].size[0])
    positions = _sequence_positions(dataset)

    def present(pos: int, _sample: MultiModalSample) -> list[bool]:
        f = positions[pos]
        return [not any(dr.modality == m and dr.start <= f < dr.end for dr in drops)
                for m in mods]

    results = detect_all(dataset, proposals, fused=fused,
                         experts={m: r.model.to(dev) for m, r in named_experts.items()},
                         device=dev, present_fn=present if drops else None,
                         max_images=max_images, progress=progress)
    conditions = condition_order(dataset.parts[0].images)
    height = dataset[0].size[0]
    given_protocol, protocol = protocol, protocol.scaled(scale) if protocol else None
    report: dict[str, Any] = {
        "data": str(data), "split": split, "frames": len(next(iter(results.values())).frames),
        "drops": [vars(d) for d in drops], "runs": [str(d) for d in dirs],
        "protocol": protocol_record(given_protocol), "methods": {}}
    for name, res in results.items():
        entry: dict[str, Any] = {"modalities": list(res.modalities),
                                 "frames_without_input": res.skipped}
        if res.skipped:
            entry["why_no_input"] = res.skip_reason
        images = res.image_results()
        for iou in (0.6, 0.4):
            by = evaluate_by_condition(images, iou, conditions=conditions, protocol=protocol)
            entry[f"iou_{iou}"] = {k: v.as_dict() for k, v in by.items()}
            entry[f"by_size_iou_{iou}"] = {k: v.as_dict() for k, v in evaluate_by_size(
                images, height, iou, protocol=protocol).items()}
        # IoU 0.5 as well: the pedestrian benchmarks' (KAIST, LLVIP) log-average miss rate is
        # reported there (``lamr`` in every table; `format_lamr_report`).
        by = evaluate_by_condition(images, LAMR_IOU, conditions=conditions, protocol=protocol)
        entry[f"iou_{LAMR_IOU}"] = {k: v.as_dict() for k, v in by.items()}
        if name in fused and fused[name].method != "late":  # late fusion has no weights
            entry["mean_frame_weights_by_condition"] = mean_weights_by_condition(res)
        report["methods"][name] = entry
    frames = {name: frames_report(res) for name, res in results.items()}
    return report, frames


def format_report(report: dict[str, Any], iou: float = 0.6) -> str:
    """A table: one row per method; AP per subset, then recall and EER over all frames
    (percent)."""
    methods = report["methods"]
    if not methods:
        return "(no methods)"
    subsets = list(next(iter(methods.values()))[f"iou_{iou}"])
    width = max(len(n) for n in methods) + 2

    def pct(x: float | None) -> str:
        return "n/a" if x is None or math.isnan(x) else f"{100 * x:.1f}"

    lines = [f"AP at IoU {iou} (percent), {report['split']} split, {report['frames']} frames"
             + (f", sensors dropped: {report['drops']}" if report["drops"] else "")
             + (f"; {describe_protocol(report['protocol'])}"
                if report.get("protocol", {}).get("protocol", "adafuse") != "adafuse" else ""),
             "method".ljust(width) + "".join(f"{s[:13]:>14s}" for s in subsets)
             + f"{'recall':>9s}{'EER':>7s}"]
    for name, entry in methods.items():
        table = entry[f"iou_{iou}"]
        lines.append(name.ljust(width) + "".join(f"{pct(table[s]['ap']):>14s}" for s in subsets)
                     + f"{pct(table['all']['recall']):>9s}{pct(table['all']['eer']):>7s}")
    sized = [e.get(f"by_size_iou_{iou}") for e in methods.values()]
    if all(sized):
        bins = list(sized[0])
        lines += ["", f"AP at IoU {iou} (percent) by person height (px at 480 rows) and "
                  "distance", "method".ljust(width) + "".join(f"{b[:13]:>14s}" for b in bins)]
        for name, table in zip(methods, sized, strict=True):
            lines.append(name.ljust(width)
                         + "".join(f"{pct(table[b]['ap']):>14s}" for b in bins))
    return "\n".join(lines)


def format_lamr_report(report: dict[str, Any], iou: float = LAMR_IOU) -> str:
    """A table of the log-average miss rate (percent, lower is better) at ``iou``: one row per
    method, one column per subset (all, each condition label; the far-people subset left
    out); empty where the report has no table at that IoU."""
    methods = {n: e for n, e in report["methods"].items() if f"iou_{iou}" in e}
    if not methods:
        return ""
    subsets = [s for s in next(iter(methods.values()))[f"iou_{iou}"] if not s.endswith("_far")]
    width = max(len(n) for n in methods) + 2

    def pct(x: float | None) -> str:
        return "n/a" if x is None or math.isnan(x) else f"{100 * x:.1f}"

    lines = [f"log-average miss rate at IoU {iou} (percent, FPPI 1e-2..1e0; lower is better; "
             f"{describe_protocol(report.get('protocol'))})",
             "method".ljust(width) + "".join(f"{s[:13]:>14s}" for s in subsets)]
    for name, entry in methods.items():
        table = entry[f"iou_{iou}"]
        lines.append(name.ljust(width)
                     + "".join(f"{pct(table[s].get('lamr')):>14s}" for s in subsets))
    return "\n".join(lines)
