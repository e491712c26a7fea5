"""``adafuse robustness``: every trained method of a benchmark folder under sensor corruptions.

The measure of Michaelis et al. 2019 (*Benchmarking Robustness in Object Detection*), extended
to depth and to missing sensors (docs/robustness.md):

* P: AP at IoU 0.6 on the clean test frames;
* mPC: the mean over corruptions c of the mean over severities s of AP(c, s), over the RGB and
  depth corruptions of `adafuse.data.corruptions` (flow is recomputed from the corrupted RGB);
* rPC = mPC / P.

Missing sensors are reported apart from mPC: ``missing_<x>`` (sensor or modality x absent on
every test frame) and ``dropout_<x>`` (absent on random stretches covering
`adafuse.engine.robustness_plan.DROPOUT_FRACTIONS` of every sequence at severities 1-5). They
reach the fusion as missing (`adafuse.engine.evaluate.SensorDrop`): MoDE and average
renormalise over the sensors present, late fusion and the experts that need the sensor detect
nothing on those frames.

Work is split into cells (one benchmark group = one seed and architecture, one corruption, one
severity), each one pass of `adafuse.engine.evaluate.evaluate_runs` over the same evenly spaced
test frames, written to ``OUT/cells/<group>/<cell>.json`` as soon as it is done with a digest
of everything it depends on: a rerun skips the cells whose digest matches (resume), and
recomputes those whose runs or settings changed.

Cost: every expert runs on every frame of every cell (~0.7 s per CifarNet expert and 640x480
frame on 2 CPU cores), so the number of frames per cell is chosen to fit a time budget
(`choose_frames`) unless ``max_images`` fixes it; the reports say how many frames were used.

Planning the cells is `adafuse.engine.robustness_plan`'s, the report and figure
`adafuse.engine.robustness_report`'s; this module runs the cells.
"""

from __future__ import annotations

import hashlib
import json
import math
import multiprocessing
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from adafuse.core.device import set_cpu_threads
from adafuse.core.errors import AdafuseError
from adafuse.core.files import read_json, write_json
from adafuse.data.annotations import load_dataset_index
from adafuse.data.corruptions import CORRUPTIONS, SEVERITIES, FrameCorruption
from adafuse.engine.caltech import CaltechProtocol, protocol_record
from adafuse.engine.evaluate import evaluate_runs
from adafuse.engine.metrics import json_ready
from adafuse.engine.robustness_plan import (
    DROPOUT_FRACTIONS,
    DROPOUT_STRETCHES,
    BenchGroup,
    Cell,
    load_bench,
    plan_cells,
    resolve_corruptions,
    sensor_drops,
)
from adafuse.engine.robustness_report import collect_tables, summarize_methods, write_reports

__all__ = ["QUICK_SEVERITIES", "RobustnessResult", "choose_frames", "run_robustness"]

QUICK_SEVERITIES = (1, 3, 5)
QUICK_BUDGET_MINUTES = 4.0
# Frames timed per group to estimate the cost of a cell.
PROBE_FRAMES = 2
# Bump when the meaning of a cell changes (invalidates finished cells).
CELL_VERSION = 1


# --------------------------------------------------------------------------------------------
# running cells


def _run_fingerprint(run: Path) -> list[Any]:
    # A retrained run changes its weights file: size and modification time are enough here.
    w = run / "model.safetensors"
    st = w.stat() if w.is_file() else None
    return [str(run), st.st_size if st else None, st.st_mtime_ns if st else None]


def _cell_digest(cell: Cell, group: BenchGroup, *, data: Path, max_images: int | None,
                 seed: int, variants: bool, protocol: CaltechProtocol | None = None) -> str:
    spec = CORRUPTIONS.get(cell.corruption)
    payload = {
        "version": CELL_VERSION, "cell": cell.key, "data": str(Path(data).resolve()),
        "split": "test", "max_images": max_images, "seed": seed, "variants": variants,
        "runs": [_run_fingerprint(r) for r in group.runs],
        "params": repr(spec.params) if spec else None,
        "dropout": [DROPOUT_FRACTIONS, DROPOUT_STRETCHES] if cell.kind == "dropout" else None,
    }
    if protocol is not None:  # (absent for adafuse's matching: earlier cells keep their digest)
        payload["protocol"] = protocol_record(protocol)
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def _evaluate_cell(cell: Cell, group: BenchGroup, *, data: Path, max_images: int | None,
                   seed: int, device: str, progress: bool, variants: bool,
                   protocol: CaltechProtocol | None = None) -> dict[str, Any]:
    corruption = (FrameCorruption(name=cell.corruption, severity=int(cell.severity or 0),
                                  seed=seed) if cell.kind == "image" else None)
    drops = sensor_drops(cell, group.modalities, seed=seed)
    start = time.perf_counter()
    report, _ = evaluate_runs(list(group.runs), data=data, split="test", drops=drops,
                              device=device, max_images=max_images, progress=progress,
                              variants=variants, corruption=corruption, protocol=protocol)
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


def _cell_worker_init(threads: int) -> None:
    set_cpu_threads(threads)


def _cell_job(cell: Cell, group: BenchGroup, settings: dict[str, Any]) -> dict[str, Any]:
    return _evaluate_cell(cell, group, progress=False, **settings)


def _evaluate_cells(todo: Sequence[tuple[BenchGroup, Cell, Path, str]],
                    settings: dict[str, Any], *, jobs: int, progress: bool,
                    bar: Any) -> Iterator[tuple[tuple[BenchGroup, Cell, Path, str],
                                                dict[str, Any]]]:
    """Each cell of ``todo`` with its result, in this process (``jobs`` 1) or in ``jobs``
    processes, the CPU threads shared out between them, as they finish."""
    if jobs <= 1 or len(todo) <= 1:
        for item in todo:
            g, cell = item[0], item[1]
            bar.set_postfix_str(f"{g.key} {cell.key}")
            yield item, _evaluate_cell(cell, g, progress=progress, **settings)
        return
    import torch

    workers = min(jobs, len(todo))
    threads = max(1, torch.get_num_threads() // workers)
    # Spawned, not forked: no copy of this process's torch/OpenMP state in the workers.
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx,
                             initializer=_cell_worker_init, initargs=(threads,)) as pool:
        futures = {pool.submit(_cell_job, item[1], item[0], settings): item for item in todo}
        try:
            for future in as_completed(futures):
                item = futures[future]
                bar.set_postfix_str(f"{item[0].key} {item[1].key}")
                yield item, future.result()
        except BaseException:
            # An error or an interrupt: the finished cells are written, the rest dropped.
            pool.shutdown(wait=True, cancel_futures=True)
            raise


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
    protocol: CaltechProtocol | None = None,
    jobs: int = 1,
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
        protocol: every cell matched by the Caltech toolbox's rules
            (`adafuse.engine.caltech`) instead of adafuse's.
        jobs: cells evaluated at once in separate processes, the CPU threads shared out
            between them (on 2 cores two single-threaded cells finish sooner than one cell
            on two threads; the cells' figures do not depend on it).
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
                               "test_frames": test_frames, "budget_minutes": budget_minutes,
                               "protocol": protocol_record(protocol)})
    log(f"{frames} of {test_frames} test frames per cell, evenly spaced ({frames_note}); "
        f"{sum(map(len, plans.values()))} cells in {len(groups)} groups")

    todo, done = [], {}
    for g in groups:
        for cell in plans[g.key]:
            path = out / "cells" / g.key / f"{cell.key}.json"
            digest = _cell_digest(cell, g, data=data, max_images=limit, seed=seed,
                                  variants=variants, protocol=protocol)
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
    settings = {"data": data, "max_images": limit, "seed": seed, "device": device,
                "variants": variants, "protocol": protocol}
    for (g, cell, path, digest), result in _evaluate_cells(todo, settings, jobs=jobs,
                                                           progress=progress, bar=bar):
        result["digest"] = digest
        path.parent.mkdir(parents=True, exist_ok=True)
        write_json(path, result)
        done[(g.key, cell.key)] = result
        computed.append(f"{g.key}/{cell.key}")
        bar.update(1)
    bar.close()
    tables = collect_tables(groups, plans, done)
    meta = {"bench": str(bench), "data": str(data), "split": "test", "frames": frames,
            "test_frames": test_frames, "frames_note": frames_note, "seed": seed,
            "severities": list(severities), "corruptions": names,
            "groups": [g.key for g in groups], "cells_computed": len(computed),
            "cells_reused": len(reused),
            "seconds": round(time.perf_counter() - started, 1)}
    summary = summarize_methods(tables)
    files = write_reports(out, meta, tables, summary)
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

