"""``adafuse robustness``: every trained method of a benchmark folder under sensor corruptions.

The measure of Michaelis et al. 2019 (*Benchmarking Robustness in Object Detection*), extended
to depth and to missing sensors (docs/robustness.md):

* P: AP at IoU 0.6 on the clean test frames;
* mPC: the mean over corruptions c of the mean over severities s of AP(c, s), over the RGB and
  depth corruptions of `adafuse.data.corruptions` (flow is recomputed from the corrupted RGB);
* rPC = mPC / P.

Missing sensors are reported apart from mPC: ``missing_<x>`` (sensor or modality x absent on
every test frame) and ``dropout_<x>`` (absent on random stretches covering
`DROPOUT_FRACTIONS` of every sequence at severities 1-5). They reach the fusion as missing
(`adafuse.engine.evaluate.SensorDrop`): MoDE and average renormalise over the sensors present,
late fusion and the experts that need the sensor detect nothing on those frames.

Work is split into cells (one benchmark group = one seed and architecture, one corruption, one
severity), each one pass of `adafuse.engine.evaluate.evaluate_runs` over the same evenly spaced
test frames, written to ``OUT/cells/<group>/<cell>.json`` as soon as it is done with a digest
of everything it depends on: a rerun skips the cells whose digest matches (resume), and
recomputes those whose runs or settings changed.

Cost: every expert runs on every frame of every cell (~0.7 s per CifarNet expert and 640x480
frame on 2 CPU cores), so the number of frames per cell is chosen to fit a time budget
(`choose_frames`) unless ``max_images`` fixes it; the reports say how many frames were used.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import time
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from adafuse.core.errors import AdafuseError
from adafuse.core.files import read_json, write_json
from adafuse.data.corruptions import (
    CORRUPTIONS,
    DEFAULT_CORRUPTIONS,
    QUICK_CORRUPTIONS,
    SEVERITIES,
    FrameCorruption,
)
from adafuse.data.loader import load_dataset_index
from adafuse.data.modalities import get_modality
from adafuse.engine.evaluate import SensorDrop, evaluate_runs
from adafuse.engine.metrics import json_ready

__all__ = [
    "DROPOUT_FRACTIONS",
    "QUICK_SEVERITIES",
    "BenchGroup",
    "Cell",
    "RobustnessResult",
    "choose_frames",
    "dropout_stretches",
    "load_bench",
    "parse_severities",
    "plan_cells",
    "resolve_corruptions",
    "robustness_metrics",
    "run_robustness",
    "sensor_drops",
]

# dropout_<x> at severities 1-5: the fraction of every sequence's frames without the sensor,
# in DROPOUT_STRETCHES random stretches.
DROPOUT_FRACTIONS = (0.1, 0.2, 0.35, 0.5, 0.7)
DROPOUT_STRETCHES = 3
QUICK_SEVERITIES = (1, 3, 5)
QUICK_BUDGET_MINUTES = 4.0
# Frames timed per group to estimate the cost of a cell.
PROBE_FRAMES = 2
# Bump when the meaning of a cell changes (invalidates finished cells).
CELL_VERSION = 1
# Method-name variants left out of the tables (they stay in the cell files).
_HIDDEN_VARIANT = "/boxes="


# --------------------------------------------------------------------------------------------
# the benchmark folder


@dataclass(frozen=True)
class BenchGroup:
    """Runs evaluated together in one pass: one seed and architecture of the benchmark.

    Attributes:
        seed, arch: as in benchmark.json.
        runs: the run folders (absolute).
        modalities: every expert modality the runs use (their experts included).
    """

    seed: int
    arch: str
    runs: tuple[Path, ...]
    modalities: tuple[str, ...]

    @property
    def key(self) -> str:
        return f"seed{self.seed}-{self.arch}"

    @property
    def sensors(self) -> tuple[str, ...]:
        """The dataset sensors (``rgb``, ``depth``) the modalities read."""
        out: list[str] = []
        for m in self.modalities:
            for s in get_modality(m).sources:
                if s not in out:
                    out.append(s)
        return tuple(out)


def _run_modalities(run: Path, bench: Path) -> list[str]:
    """The expert modalities a train-expert or train-fusion run uses."""
    cfg = read_json(run / "config.json", "run config")
    if "modality" in cfg:
        return [str(cfg["modality"])]
    if "experts" not in cfg:
        raise AdafuseError(f"{run / 'config.json'}: neither a train-expert nor a train-fusion "
                           "run config")
    mods = []
    for e in cfg["experts"]:
        # Expert paths are stored as given to train-fusion: absolute, or relative to where it
        # ran (tried as is, then relative to the benchmark folder).
        path = next((p for p in (Path(e), bench / e) if (p / "config.json").is_file()), None)
        if path is None:
            raise AdafuseError(f"{run / 'config.json'}: expert run {e} not found (nor under "
                               f"{bench})")
        mods.append(str(read_json(path / "config.json", "run config")["modality"]))
    return mods


def load_bench(bench: str | Path) -> tuple[Path, list[BenchGroup]]:
    """(dataset folder, groups) of ``bench/benchmark.json`` (written by ``adafuse benchmark``:
    ``data`` and ``groups`` of ``seed``, ``arch`` and ``runs`` relative to the folder)."""
    bench = Path(bench)
    path = bench / "benchmark.json"
    if not path.is_file():
        raise AdafuseError(f"{path}: no benchmark.json (make the folder with `adafuse "
                           "benchmark`)")
    spec = read_json(path, "benchmark description")
    if not isinstance(spec, dict) or "data" not in spec or not spec.get("groups"):
        raise AdafuseError(f"{path}: needs 'data' and a non-empty 'groups' list")
    data = Path(spec["data"])
    if not data.is_absolute():
        data = bench / data
    groups = []
    for i, g in enumerate(spec["groups"]):
        try:
            seed, arch, rel = int(g["seed"]), str(g["arch"]), list(g["runs"])
        except (KeyError, TypeError, ValueError):
            raise AdafuseError(f"{path}: group {i} needs 'seed', 'arch' and 'runs'") from None
        runs = tuple((bench / r).resolve() for r in rel)
        for r in runs:
            if not (r / "config.json").is_file():
                raise AdafuseError(f"{r}: run folder of {path} group {i} has no config.json "
                                   "(not trained yet?)")
        mods: list[str] = []
        for r in runs:
            for m in _run_modalities(r, bench):
                if m not in mods:
                    mods.append(m)
        groups.append(BenchGroup(seed=seed, arch=arch, runs=runs, modalities=tuple(mods)))
    keys = [g.key for g in groups]
    if len(set(keys)) != len(keys):
        raise AdafuseError(f"{path}: two groups with the same seed and arch")
    return data, groups


# --------------------------------------------------------------------------------------------
# what to run


@dataclass(frozen=True)
class Cell:
    """One evaluation pass: ``corruption`` is ``clean``, a key of
    `adafuse.data.corruptions.CORRUPTIONS`, ``missing_<x>`` or ``dropout_<x>``; ``severity``
    is 1-5, or None for ``clean`` and ``missing_<x>``."""

    corruption: str
    severity: int | None = None

    @property
    def key(self) -> str:
        return self.corruption if self.severity is None else f"{self.corruption}@{self.severity}"

    @property
    def kind(self) -> str:
        """``clean``, ``image`` (a pixel corruption, in mPC), ``missing`` or ``dropout``."""
        if self.corruption == "clean":
            return "clean"
        if self.corruption in CORRUPTIONS:
            return "image"
        return self.corruption.split("_", 1)[0]

    @property
    def target(self) -> str:
        """The sensor or modality a missing_/dropout_ cell removes."""
        return self.corruption.split("_", 1)[1]


def parse_severities(text: str) -> tuple[int, ...]:
    """``1-5``, ``1,3,5`` or ``3`` -> sorted distinct severities in 1..5."""
    out: set[int] = set()
    try:
        for part in text.replace(" ", "").split(","):
            if "-" in part:
                a, b = (int(x) for x in part.split("-"))
                out.update(range(a, b + 1))
            elif part:
                out.add(int(part))
    except ValueError:
        raise AdafuseError(f"--severities {text!r}: expected e.g. 1-5 or 1,3,5") from None
    if not out or not out <= set(SEVERITIES):
        raise AdafuseError(f"--severities {text!r}: severities are 1-5")
    return tuple(sorted(out))


def _affected(target: str, modalities: Sequence[str]) -> list[str]:
    """Modalities that lose their input when sensor or modality ``target`` is missing: those
    reading it as a dataset sensor (flow reads the RGB camera) or stacking it (rgb+depth)."""
    return [m for m in modalities
            if target in get_modality(m).sources or target in m.split("+")]


def resolve_corruptions(names: Sequence[str], groups: Sequence[BenchGroup]) -> list[str]:
    """Expand keywords and check names: ``default``, ``quick`` (`QUICK_CORRUPTIONS` and each
    sensor missing on every frame), ``all``, ``rgb``, ``depth`` (the pixel
    corruptions of that sensor), ``sensors`` (missing_ and dropout_ of each sensor the runs
    read), a corruption name, ``missing_<x>`` or ``dropout_<x>`` with x a sensor or modality
    some group uses. Order kept, repeats dropped."""
    sensors = [s for g in groups for s in g.sensors]
    sensors = list(dict.fromkeys(sensors))
    targets = set(sensors) | {m for g in groups for m in g.modalities}
    missing = [f"{kind}_{s}" for s in sensors for kind in ("missing", "dropout")]
    keywords = {
        "default": [*DEFAULT_CORRUPTIONS, *missing],
        "quick": [*QUICK_CORRUPTIONS, *(f"missing_{s}" for s in sensors)],
        "all": [*CORRUPTIONS, *missing],
        "rgb": [n for n, c in CORRUPTIONS.items() if c.source == "rgb"],
        "depth": [n for n, c in CORRUPTIONS.items() if c.source == "depth"],
        "sensors": missing,
    }
    out: list[str] = []
    for name in names:
        if name in keywords:
            out.extend(keywords[name])
        elif name in CORRUPTIONS:
            out.append(name)
        elif name.startswith(("missing_", "dropout_")):
            target = name.split("_", 1)[1]
            if target not in targets:
                raise AdafuseError(f"--corruptions {name}: no run of the benchmark uses "
                                   f"{target!r} (sensors and modalities: "
                                   f"{', '.join(sorted(targets))})")
            out.append(name)
        else:
            raise AdafuseError(f"--corruptions: unknown {name!r}; choose from "
                               f"{', '.join(keywords)}, {', '.join(CORRUPTIONS)}, "
                               "missing_<sensor>, dropout_<sensor>")
    return list(dict.fromkeys(out))


def plan_cells(corruptions: Sequence[str], severities: Sequence[int],
               group: BenchGroup) -> list[Cell]:
    """The cells of one group: clean first, then every corruption at every severity
    (``missing_<x>`` once); missing_/dropout_ of what the group does not use are left out."""
    cells = [Cell("clean")]
    for name in corruptions:
        if name.startswith(("missing_", "dropout_")):
            if not _affected(name.split("_", 1)[1], group.modalities):
                continue
            if name.startswith("missing_"):
                cells.append(Cell(name))
                continue
        cells.extend(Cell(name, s) for s in severities)
    return cells


def dropout_stretches(fraction: float, *, count: int,
                      rng: np.random.Generator) -> list[tuple[float, float]]:
    """``count`` random disjoint [start, end) stretches of [0, 1) covering ``fraction`` in
    total: random lengths and random gaps between them (Dirichlet splits)."""
    if not 0 < fraction < 1:
        raise ValueError(f"fraction must be in (0, 1), got {fraction}")
    lengths = rng.dirichlet(np.ones(count)) * fraction
    gaps = rng.dirichlet(np.ones(count + 1)) * (1 - fraction)
    out, pos = [], 0.0
    for length, gap in zip(lengths, gaps[:-1], strict=True):
        start = pos + gap
        out.append((float(start), float(start + length)))
        pos = start + length
    return out


def sensor_drops(cell: Cell, modalities: Sequence[str], *, seed: int) -> list[SensorDrop]:
    """The `SensorDrop`s of a missing_/dropout_ cell (none for other cells): every modality
    that loses its input, on every frame or on the cell's random stretches (the same
    stretches, as fractions, in every sequence; deterministic from ``seed``)."""
    if cell.kind not in ("missing", "dropout"):
        return []
    mods = _affected(cell.target, modalities)
    if cell.kind == "missing":
        spans = [(0.0, 1.0)]
    else:
        assert cell.severity is not None
        rng = np.random.default_rng(np.random.SeedSequence(
            [seed, zlib.crc32(cell.corruption.encode()), cell.severity]))
        spans = dropout_stretches(DROPOUT_FRACTIONS[cell.severity - 1],
                                  count=DROPOUT_STRETCHES, rng=rng)
    return [SensorDrop(m, a, b) for m in mods for a, b in spans]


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


# --------------------------------------------------------------------------------------------
# running cells


def _run_fingerprint(run: Path) -> list[Any]:
    # A retrained run changes its weights file: size and modification time are enough here.
    w = run / "model.safetensors"
    st = w.stat() if w.is_file() else None
    return [str(run), st.st_size if st else None, st.st_mtime_ns if st else None]


def _cell_digest(cell: Cell, group: BenchGroup, *, data: Path, max_images: int | None,
                 seed: int, variants: bool) -> str:
    spec = CORRUPTIONS.get(cell.corruption)
    payload = {
        "version": CELL_VERSION, "cell": cell.key, "data": str(Path(data).resolve()),
        "split": "test", "max_images": max_images, "seed": seed, "variants": variants,
        "runs": [_run_fingerprint(r) for r in group.runs],
        "params": repr(spec.params) if spec else None,
        "dropout": [DROPOUT_FRACTIONS, DROPOUT_STRETCHES] if cell.kind == "dropout" else None,
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def _evaluate_cell(cell: Cell, group: BenchGroup, *, data: Path, max_images: int | None,
                   seed: int, device: str, progress: bool, variants: bool) -> dict[str, Any]:
    corruption = (FrameCorruption(name=cell.corruption, severity=int(cell.severity or 0),
                                  seed=seed) if cell.kind == "image" else None)
    drops = sensor_drops(cell, group.modalities, seed=seed)
    start = time.perf_counter()
    report, _ = evaluate_runs(list(group.runs), data=data, split="test", drops=drops,
                              device=device, max_images=max_images, progress=progress,
                              variants=variants, corruption=corruption)
    methods = {}
    for name, entry in report["methods"].items():
        table, table04 = entry["iou_0.6"], entry["iou_0.4"]
        methods[name] = {
            "modalities": entry["modalities"],
            "ap": table["all"]["ap"], "recall": table["all"]["recall"],
            "ap_iou_0.4": table04["all"]["ap"],
            "ap_by_subset": {k: v["ap"] for k, v in table.items()},
            "frames_without_input": entry.get("frames_without_input", 0),
            "mean_weights": entry.get("mean_frame_weights_by_condition", {}).get("all"),
        }
    return json_ready({
        "cell": cell.key, "corruption": cell.corruption, "severity": cell.severity,
        "group": group.key, "frames": report["frames"],
        "seconds": round(time.perf_counter() - start, 2),
        "drops": [vars(d) for d in drops], "methods": methods})


def choose_frames(*, budget_s: float, cells_per_group: Sequence[int],
                  seconds_per_frame: Sequence[float], available: int) -> int:
    """Frames per cell that fit ``budget_s``: each group's cells cost its seconds per frame
    times the frames; at least 2, at most ``available``."""
    per_frame = sum(n * s for n, s in zip(cells_per_group, seconds_per_frame, strict=True))
    if per_frame <= 0:
        return available
    return int(max(2, min(available, math.floor(budget_s / per_frame))))


@dataclass
class RobustnessResult:
    """What `run_robustness` did: the output files, the cells computed now and reused, the
    frames per cell (None = every test frame) and the summary per method label."""

    out: Path
    files: list[Path]
    computed: list[str]
    reused: list[str]
    max_images: int | None
    test_frames: int
    summary: dict[str, dict[str, Any]] = field(default_factory=dict)


def run_robustness(
    *,
    bench: str | Path,
    out: str | Path,
    corruptions: Sequence[str] = ("default",),
    severities: Sequence[int] = SEVERITIES,
    max_images: int | None = None,
    budget_minutes: float = 30.0,
    seed: int = 0,
    device: str = "auto",
    progress: bool = True,
    variants: bool = True,
    log: Callable[[str], None] = print,
) -> RobustnessResult:
    """Evaluate every method of ``bench`` (benchmark.json) on the test split clean and under
    every corruption and severity; write ``out/robustness.{md,json,csv,png}``.

    Args:
        corruptions: names or keywords (`resolve_corruptions`).
        severities: of 1..5 (missing_<x> has none).
        max_images: evenly spaced test frames per cell (the same frames in every cell);
            None = chosen to fit ``budget_minutes`` by a timing probe (a previous run in
            ``out`` with the same budget keeps its choice), or every frame when
            ``budget_minutes`` is 0.
        seed: seeds the corruptions and the dropout stretches.
        variants: also MoDE's gate used hard (``<run>/switching``).
    """
    started = time.perf_counter()
    bench = Path(bench).resolve()
    out = Path(out)
    data, groups = load_bench(bench)
    names = resolve_corruptions(corruptions, groups)
    severities = tuple(sorted(set(int(s) for s in severities)))
    if not severities or not set(severities) <= set(SEVERITIES):
        raise AdafuseError(f"severities must be in 1-5, got {severities}")
    ann = load_dataset_index(data)
    test_frames = sum(1 for im in ann["images"] if im.get("split") == "test")
    if not test_frames:
        raise AdafuseError(f"{data}: the test split has no frames")
    plans = {g.key: plan_cells(names, severities, g) for g in groups}
    out.mkdir(parents=True, exist_ok=True)
    settings_path = out / "robustness_settings.json"
    previous = read_json(settings_path, "settings") if settings_path.is_file() else {}
    frames_note = "fixed by --max-images"
    if max_images is not None:
        frames = min(int(max_images), test_frames)
    elif (previous.get("bench") == str(bench) and "frames" in previous
          and previous.get("budget_minutes") == budget_minutes):
        # Resume with the frames chosen before (its finished cells used them).
        frames = previous["frames"]
        frames_note = previous.get("frames_note", "kept from the previous run in this --out")
    elif budget_minutes and budget_minutes > 0:
        frames, frames_note = _probe_frames(groups, plans, data=data, seed=seed, device=device,
                                            budget_s=budget_minutes * 60, test_frames=test_frames,
                                            started=started, variants=variants, log=log)
    else:
        frames, frames_note = test_frames, "every test frame (no budget)"
    limit = None if frames >= test_frames else frames
    write_json(settings_path, {"bench": str(bench), "frames": frames, "frames_note": frames_note,
                               "test_frames": test_frames, "budget_minutes": budget_minutes})
    log(f"{frames} of {test_frames} test frames per cell, evenly spaced ({frames_note}); "
        f"{sum(map(len, plans.values()))} cells in {len(groups)} groups")

    todo, done = [], {}
    for g in groups:
        for cell in plans[g.key]:
            path = out / "cells" / g.key / f"{cell.key}.json"
            digest = _cell_digest(cell, g, data=data, max_images=limit, seed=seed,
                                  variants=variants)
            if path.is_file():
                try:
                    old = json.loads(path.read_text())
                except ValueError:
                    old = {}
                if old.get("digest") == digest:
                    done[(g.key, cell.key)] = old
                    continue
            todo.append((g, cell, path, digest))
    reused = [f"{g}/{c}" for g, c in done]
    if reused:
        log(f"resuming: {len(reused)} finished cells reused, {len(todo)} to compute")
    computed = []
    bar = tqdm(total=len(todo), desc="robustness", unit="cell", disable=not progress)
    for g, cell, path, digest in todo:
        bar.set_postfix_str(f"{g.key} {cell.key}")
        result = _evaluate_cell(cell, g, data=data, max_images=limit, seed=seed, device=device,
                                progress=progress, variants=variants)
        result["digest"] = digest
        path.parent.mkdir(parents=True, exist_ok=True)
        write_json(path, result)
        done[(g.key, cell.key)] = result
        computed.append(f"{g.key}/{cell.key}")
        bar.update(1)
    bar.close()
    tables = _collect(groups, plans, done)
    meta = {"bench": str(bench), "data": str(data), "split": "test", "frames": frames,
            "test_frames": test_frames, "frames_note": frames_note, "seed": seed,
            "severities": list(severities), "corruptions": names,
            "groups": [g.key for g in groups], "cells_computed": len(computed),
            "cells_reused": len(reused),
            "seconds": round(time.perf_counter() - started, 1)}
    summary = _summaries(tables)
    files = _write_outputs(out, meta, tables, summary)
    log(f"wrote {', '.join(str(f) for f in files)}")
    return RobustnessResult(out=out, files=files, computed=computed, reused=reused,
                            max_images=limit, test_frames=test_frames, summary=summary)


def _probe_frames(groups: Sequence[BenchGroup], plans: Mapping[str, list[Cell]], *,
                  data: Path, seed: int, device: str, budget_s: float, test_frames: int,
                  started: float, variants: bool,
                  log: Callable[[str], None]) -> tuple[int, str]:
    """Time PROBE_FRAMES clean frames per group, then `choose_frames` for the rest of the
    budget. The probe's seconds include loading the runs, so the estimate errs long."""
    costs = []
    for g in groups:
        t = time.perf_counter()
        evaluate_runs(list(g.runs), data=data, split="test", device=device,
                      max_images=PROBE_FRAMES, progress=False, variants=variants)
        costs.append((time.perf_counter() - t) / min(PROBE_FRAMES, test_frames))
        log(f"probe {g.key}: {costs[-1]:.2f} s per frame for {len(g.modalities)} experts")
    left = budget_s - (time.perf_counter() - started)
    frames = choose_frames(budget_s=left, cells_per_group=[len(plans[g.key]) for g in groups],
                           seconds_per_frame=costs, available=test_frames)
    note = (f"chosen to fit a {budget_s / 60:g}-minute budget at the probed "
            f"{sum(costs):.2f} s per frame over all groups")
    if frames < test_frames:
        note = "subsampled: " + note
    if frames < min(5, test_frames):
        log(f"warning: only {frames} frames per cell fit the budget; AP will be noisy (use "
            "--quick, fewer --corruptions or --severities, or a larger --budget-minutes)")
    return frames, note


# --------------------------------------------------------------------------------------------
# tables and reports


def _collect(groups: Sequence[BenchGroup], plans: Mapping[str, list[Cell]],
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


def _ap(entry: Mapping[str, Any] | None) -> float:
    if entry is None or entry.get("ap") is None:
        return float("nan")
    return float(entry["ap"])


def _summaries(tables: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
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


def _write_outputs(out: Path, meta: dict[str, Any], tables: Mapping[str, Any],
                   summary: Mapping[str, dict[str, Any]]) -> list[Path]:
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
        "random stretches. With several seeds: mean (± std over seeds).", "",
    ]
    if not summary:
        return "\n".join([*lines, "(no methods)", ""])
    cols = ["P", "mPC", "rPC", "mPC_rgb", "mPC_depth"]
    cols += sorted({k for s in summary.values() for k in s["metrics"]
                    if k.startswith(("missing_", "mean_dropout_"))})
    cols = [c for c in cols if any(c in s["metrics"] for s in summary.values())]
    lines += ["## Summary", "", "| method | " + " | ".join(c.replace("mean_", "")
                                                           for c in cols) + " |",
              "|---|" + "---:|" * len(cols)]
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
