"""How sure a comparison of methods is: each method's AP over several datasets and expert runs
with its spread, and every pair's paired difference with a bootstrap confidence interval
(``adafuse compare``; docs/evaluation.md, "Comparing methods").

A *cell* is one expert run of one dataset: one `adafuse benchmark` group (a training seed) of
one benchmark folder (a dataset), where every method was evaluated on the same test frames.
A method's figure is its mean AP over the cells. The bootstrap draws, per replicate, the cells
with replacement and, inside each drawn cell, its test frames with replacement (or whole
sequences: frames of one sequence are not independent), the same draw for every method, so
that differences are paired: what two methods share (a hard world, an unlucky expert run)
cancels. A frame drawn k times counts its people and detections k times (ties between the
copies of a frame merged). The interval of a difference is the central 95% of the replicates'
differences of the means; a difference is *resolved* when that interval excludes 0.

With one cell the cells are not resampled, and the interval says only how the test frames
could have fallen, not how another expert run or dataset would.

Cells of one dataset are not independent: its expert runs share the dataset's worlds, so the
flat draw above understates how another dataset would fall when datasets differ more than
runs do. With ``clusters`` (cell -> its dataset) the bootstrap is nested: each replicate draws
the datasets with replacement, then inside each drawn dataset its cells with replacement, then
the frames; with one dataset that is the flat draw.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from adafuse.core.errors import AdafuseError
from adafuse.core.files import read_json
from adafuse.data.annotations import condition_order, load_dataset_index
from adafuse.engine.bench_report import frames_as_images, method_keys
from adafuse.engine.matching import FALSE_POSITIVE, TRUE_POSITIVE, ImageResult, match_detections

__all__ = ["RESAMPLE_UNITS", "CellMatch", "Comparison", "Difference", "MethodSummary",
           "compare_benchmarks", "compare_cells", "default_reference", "format_comparison",
           "load_cells", "minus_each"]

RESAMPLE_UNITS = ("frames", "sequences")


@dataclass(frozen=True)
class CellMatch:
    """One method's matched detections on one cell's test frames, in rank order.

    Attributes:
        outcome: (D,) 1 true positive, 0 false positive (detections on ignored people left out).
        image: (D,) each detection's frame index.
        num_gt: (I,) people that count, per frame.
    """

    outcome: np.ndarray
    image: np.ndarray
    num_gt: np.ndarray

    @classmethod
    def of(cls, images: Sequence[ImageResult], iou_threshold: float) -> CellMatch:
        m = match_detections(images, iou_threshold)
        ranked = m.order[m.outcome[m.order] != -1]
        return cls(outcome=m.outcome[ranked].astype(np.int8), image=m.image[ranked],
                   num_gt=m.num_gt)

    def ap(self, weights: np.ndarray | None = None) -> float:
        """All-point AP with each frame counted ``weights[i]`` times ((I,) non-negative;
        default once): the same curve as `adafuse.engine.matching.interpolated_ap`'s."""
        w = np.ones(len(self.num_gt)) if weights is None else np.asarray(weights, np.float64)
        n = float((w * self.num_gt).sum())
        if n <= 0:
            return math.nan
        dw = w[self.image]
        keep = dw > 0
        dw, out = dw[keep], self.outcome[keep]
        if not len(out):
            return 0.0
        tp = np.cumsum(dw * (out == TRUE_POSITIVE))
        fp = np.cumsum(dw * (out == FALSE_POSITIVE))
        precision, recall = tp / (tp + fp), tp / n
        envelope = np.maximum.accumulate(precision[::-1])[::-1]
        return float(np.sum(np.diff(np.concatenate(([0.0], recall))) * envelope))


@dataclass
class MethodSummary:
    """A method's mean AP over the cells, the sample standard deviation over them (NaN with
    one), and the bootstrap interval of the mean."""

    method: str
    mean: float
    std: float
    low: float
    high: float
    cells: int


@dataclass
class Difference:
    """``first`` minus ``second``: the mean over the cells of the paired AP differences and
    its bootstrap interval; resolved when the interval excludes 0."""

    first: str
    second: str
    mean: float
    low: float
    high: float

    @property
    def resolved(self) -> bool:
        return self.low > 0 or self.high < 0

    @property
    def half_width(self) -> float:
        return (self.high - self.low) / 2


@dataclass
class Comparison:
    """Per subset (``all`` and each condition label): the methods and every pair."""

    cells: list[str]
    methods: list[str]
    subsets: dict[str, tuple[list[MethodSummary], list[Difference]]]
    settings: dict[str, Any] = field(default_factory=dict)
    # method -> how many cells have it, for methods that some cells lack (not compared)
    left_out: dict[str, int] = field(default_factory=dict)
    # cell -> method -> AP over all its test frames: where the spread over cells comes from
    per_cell: dict[str, dict[str, float]] = field(default_factory=dict)

    def as_json(self) -> dict[str, Any]:
        def num(x: float) -> float | None:
            return None if math.isnan(x) else float(x)

        return {"cells": self.cells, "methods": self.methods, "settings": self.settings,
                "left_out": self.left_out,
                "per_cell": {c: {m: num(ap) for m, ap in aps.items()}
                             for c, aps in self.per_cell.items()},
                "subsets": {
                    name: {"methods": [{**vars(s), "mean": num(s.mean), "std": num(s.std),
                                        "low": num(s.low), "high": num(s.high)} for s in sums],
                           "differences": [{"first": d.first, "second": d.second,
                                            "mean": num(d.mean), "low": num(d.low),
                                            "high": num(d.high), "resolved": d.resolved}
                                           for d in diffs]}
                    for name, (sums, diffs) in self.subsets.items()}}


def _groups(units: np.ndarray) -> list[np.ndarray]:
    return [np.flatnonzero(units == u) for u in dict.fromkeys(units.tolist())]


def compare_cells(cells: Mapping[str, Mapping[str, CellMatch]], *,
                  units: Mapping[str, np.ndarray] | None = None,
                  clusters: Mapping[str, str] | None = None, boot: int = 2000,
                  seed: int = 0, level: float = 0.95, progress: bool = False,
                  ) -> tuple[list[MethodSummary], list[Difference]]:
    """Summaries and every pairwise difference of the methods that every cell has.

    Args:
        cells: cell name -> method -> `CellMatch` (the methods of one cell on the same frames).
        units: cell name -> (I,) the resampling unit of each frame (e.g. its sequence); None:
            each frame its own.
        clusters: cell name -> its dataset, for the nested draw (datasets, then cells within
            a drawn dataset); None: the cells are drawn as one flat set.
        boot: bootstrap replicates; seed: their generator's seed.
    """
    names = list(cells)
    if not names:
        raise AdafuseError("nothing to compare: no cell")
    methods = [m for m in cells[names[0]] if all(m in cells[c] for c in names)]
    if not methods:
        raise AdafuseError("no method was evaluated in every cell")
    for c in names:
        frames = {len(cells[c][m].num_gt) for m in methods}
        if len(frames) != 1:
            raise AdafuseError(f"{c}: the methods were evaluated on different frames")
    point = np.array([[cells[c][m].ap() for m in methods] for c in names])  # (C, M)
    rng = np.random.default_rng(seed)
    groups = {c: _groups(np.asarray(units[c]) if units is not None
                         else np.arange(len(cells[c][methods[0]].num_gt))) for c in names}
    if clusters is not None and (missing := [c for c in names if c not in clusters]):
        raise AdafuseError(f"no dataset given for the cells {', '.join(missing)}")
    by_dataset = _groups(np.array([clusters[c] if clusters is not None else "" for c in names]))
    reps = np.empty((boot, len(methods)))
    for b in tqdm(range(boot), desc="bootstrap", disable=not progress, leave=False):
        aps = []
        for ci in _draw_cells(rng, by_dataset):
            c = names[int(ci)]
            g = groups[c]
            w = np.zeros(len(cells[c][methods[0]].num_gt))
            for gi in rng.integers(len(g), size=len(g)):
                w[g[gi]] += 1
            aps.append([cells[c][m].ap(w) for m in methods])
        reps[b] = np.nanmean(np.array(aps), axis=0) if aps else np.nan
    tail = 100 * (1 - level) / 2
    summaries = []
    for j, m in enumerate(methods):
        col = point[:, j]
        low, high = np.nanpercentile(reps[:, j], [tail, 100 - tail])
        summaries.append(MethodSummary(
            method=m, mean=float(np.nanmean(col)),
            std=float(np.nanstd(col, ddof=1)) if len(col) > 1 else math.nan,
            low=float(low), high=float(high), cells=len(col)))
    diffs = []
    for (i, a), (j, b) in itertools.combinations(enumerate(methods), 2):
        d = reps[:, i] - reps[:, j]
        low, high = np.nanpercentile(d, [tail, 100 - tail])
        diffs.append(Difference(first=a, second=b, mean=float(np.nanmean(point[:, i]
                                                                         - point[:, j])),
                                low=float(low), high=float(high)))
    return summaries, diffs


def _draw_cells(rng: np.random.Generator, by_dataset: list[np.ndarray]) -> list[int]:
    """One replicate's cells (indices, with repeats): the datasets drawn with replacement,
    then each drawn dataset's cells with replacement; a single cell is kept as it is."""
    if len(by_dataset) == 1 and len(by_dataset[0]) == 1:
        return [int(by_dataset[0][0])]
    datasets = (rng.integers(len(by_dataset), size=len(by_dataset)) if len(by_dataset) > 1
                else [0])
    return [int(c) for d in datasets
            for c in by_dataset[int(d)][rng.integers(len(by_dataset[int(d)]),
                                                     size=len(by_dataset[int(d)]))]]


@dataclass
class _Cell:
    name: str
    dataset: str  # the benchmark folder it came from
    images: dict[str, list[ImageResult]]  # method -> frames
    sequences: np.ndarray  # (I,) each frame's sequence


def load_cells(benches: Sequence[str | Path], *, arch: str | None = None) -> list[_Cell]:
    """Every group (training seed) of every benchmark folder as a cell: its methods' frames
    from the group's evaluation (``eval/seed<S>-<arch>.frames.json``) against the dataset's
    ground truth."""
    out = []
    for bench in benches:
        bench = Path(bench)
        spec = read_json(bench / "benchmark.json", "benchmark description")
        if not isinstance(spec, dict) or not spec.get("groups") or "data" not in spec:
            raise AdafuseError(f"{bench / 'benchmark.json'}: needs 'data' and a non-empty "
                               "'groups' list (written by adafuse benchmark)")
        data = Path(spec["data"]) if Path(spec["data"]).is_absolute() else bench / spec["data"]
        ann = load_dataset_index(data)
        scale = float(spec.get("scale", 1.0))
        # Report keys -> the table's names ("RGB-D MoDE"); keys it does not know keep theirs.
        labels = {key: f"{inp} {method}"
                  for inp, method, key in method_keys(spec.get("modalities", ()))}
        for g in spec["groups"]:
            if arch is not None and g.get("arch") != arch:
                continue
            path = bench / Path(g["report"]).with_suffix(".frames.json")
            frames = read_json(path, "per-frame records (run adafuse benchmark to the end)")
            methods = [k for k in labels if k in frames] + sorted(set(frames) - set(labels))
            name = f"{bench.name}/seed{g['seed']}-{g['arch']}"
            images = {labels.get(m, m): frames_as_images(frames[m], ann, scale)
                      for m in methods}
            first = frames[methods[0]] if methods else []
            out.append(_Cell(name=name, dataset=str(bench), images=images, sequences=np.array(
                [str(f.get("sequence", i)) for i, f in enumerate(first)])))
    if not out:
        raise AdafuseError("no benchmark group to compare" + (f" for --arch {arch}" if arch
                                                               else ""))
    return out


def _subsets(cells: Sequence[_Cell]) -> Iterator[tuple[str, dict[str, np.ndarray]]]:
    """("all", every frame) and each condition label's frames, per cell."""
    yield "all", {c.name: np.ones(len(c.sequences), bool) for c in cells}
    labels = condition_order([{"conditions": {"label": im.condition}}
                              for c in cells for im in next(iter(c.images.values()))])
    for label in labels:
        yield label, {c.name: np.array([im.condition == label for im in
                                        next(iter(c.images.values()))]) for c in cells}


def compare_benchmarks(benches: Sequence[str | Path], *, iou_threshold: float = 0.6,
                       boot: int = 2000, seed: int = 0, unit: str = "frames",
                       arch: str | None = None, by_condition: bool = True,
                       nested: bool = False, reference: str | None = None,
                       progress: bool = True) -> Comparison:
    """`compare_cells` on every group of the benchmark folders ``benches`` (one per dataset),
    over all test frames and, with ``by_condition``, per condition label; ``nested``: the
    bootstrap draws the folders, then the groups within each. ``reference``, a method the
    report will measure the others against, is checked before the bootstrap starts."""
    if unit not in RESAMPLE_UNITS:
        raise AdafuseError(f"resample unit must be one of {', '.join(RESAMPLE_UNITS)}")
    cells = load_cells(benches, arch=arch)
    if reference is not None and any(reference not in c.images for c in cells):
        everywhere = [m for m in cells[0].images if all(m in c.images for c in cells)]
        raise AdafuseError(f"reference method {reference!r} is not in every cell; the "
                           f"methods are: {', '.join(everywhere)}")
    subsets: dict[str, tuple[list[MethodSummary], list[Difference]]] = {}
    per_cell: dict[str, dict[str, float]] = {}
    for name, masks in _subsets(cells):
        if name != "all" and not by_condition:
            break
        matches = {c.name: {m: CellMatch.of([im for im, k in zip(ims, masks[c.name],
                                                                strict=True) if k],
                                            iou_threshold)
                            for m, ims in c.images.items()}
                   for c in cells if masks[c.name].any()}
        if name == "all":
            per_cell = {c: {m: match.ap() for m, match in ms.items()}
                        for c, ms in matches.items()}
        units = ({c.name: c.sequences[masks[c.name]] for c in cells if masks[c.name].any()}
                 if unit == "sequences" else None)
        clusters = {c.name: c.dataset for c in cells} if nested else None
        subsets[name] = compare_cells(matches, units=units, clusters=clusters, boot=boot,
                                      seed=seed, progress=progress)
    methods = [s.method for s in subsets["all"][0]]
    # Said in the report: a method silently missing from a table reads as one never run.
    present = [m for c in cells for m in c.images]
    left_out = {m: present.count(m) for m in dict.fromkeys(present) if m not in methods}
    return Comparison(cells=[c.name for c in cells], methods=methods, subsets=subsets,
                      settings={"iou_threshold": iou_threshold, "boot": boot, "seed": seed,
                                "unit": unit, "arch": arch, "level": 0.95,
                                "nested": nested},
                      left_out=left_out,
                      per_cell={c: {m: aps[m] for m in methods} for c, aps in per_cell.items()})


def default_reference(methods: Sequence[str]) -> str | None:
    """The method the others are measured against when none is named: the first MoDE."""
    return next((m for m in methods if m.endswith("MoDE")), None)


def minus_each(comp: Comparison, reference: str) -> dict[str, dict[str, Difference]]:
    """Per subset, ``reference`` minus each other method: the pair's difference as stored,
    or turned round (mean and interval negated) where ``reference`` is its second method."""
    if reference not in comp.methods:
        raise AdafuseError(f"reference method {reference!r} is not compared here; the "
                           f"methods are: {', '.join(comp.methods)}")
    rows: dict[str, dict[str, Difference]] = {}
    for name, (_, diffs) in comp.subsets.items():
        row = {}
        for d in diffs:
            if d.first == reference:
                row[d.second] = d
            elif d.second == reference:
                row[d.first] = Difference(reference, d.first, -d.mean, -d.high, -d.low)
        rows[name] = row
    return rows


def _reference_table(comp: Comparison, reference: str, subsets: Sequence[str]) -> list[str]:
    def signed(x: float) -> str:
        # + 0.0 turns -0.0 (a negated zero, or a tiny negative rounded) into +0.0
        return "n/a" if math.isnan(x) else f"{round(100 * x, 1) + 0.0:+.1f}"

    others = [m for m in comp.methods if m != reference]
    rows = minus_each(comp, reference)
    lines = ["", f"### {reference} minus each method", "",
             "Each pair's mean with its 95% interval, in bold where the interval excludes 0:",
             "", "| frames | " + " | ".join(others) + " |", "|---|" + "---|" * len(others)]
    for name in subsets:
        cells = []
        for m in others:
            d = rows[name].get(m)
            if d is None:
                cells.append("n/a")
                continue
            mean = f"**{signed(d.mean)}**" if d.resolved else signed(d.mean)
            cells.append(f"{mean} ({signed(d.low)} .. {signed(d.high)})")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def format_comparison(comp: Comparison, *, subsets: Sequence[str] | None = None,
                      reference: str | None = None) -> str:
    """Markdown: per subset, the methods' mean AP ± std over the cells with the 95% interval,
    then every pairwise difference with its interval and whether it is resolved; with
    ``reference``, last a table of that method minus each other one, a row per subset."""
    def pct(x: float) -> str:
        return "n/a" if math.isnan(x) else f"{100 * x:.1f}"

    s = comp.settings
    drawn = ("datasets, then cells within a dataset, then " if s.get("nested")
             else "cells, then ")
    plural = "s" if len(comp.cells) != 1 else ""
    lines = [f"{len(comp.cells)} cell{plural} (dataset x expert run): {', '.join(comp.cells)}",
             f"AP at IoU {s['iou_threshold']:g}; 95% intervals from {s['boot']} bootstrap "
             f"replicates ({drawn}{s['unit']} within a cell; seed {s['seed']})"]
    if comp.left_out:
        lines.append("Left out, not in every cell: " + ", ".join(
            f"{m} ({n} of {len(comp.cells)})" for m, n in comp.left_out.items()))
    subsets = list(subsets or comp.subsets)
    for name in subsets:
        sums, diffs = comp.subsets[name]
        lines += ["", f"### {name}", "", "| method | mean AP | std over cells | 95% interval |",
                  "|---|---|---|---|"]
        lines += [f"| {m.method} | {pct(m.mean)} | {pct(m.std)} | {pct(m.low)} .. "
                  f"{pct(m.high)} |" for m in sums]
        lines += ["", "| difference | mean | 95% interval | resolved |", "|---|---|---|---|"]
        lines += [f"| {d.first} - {d.second} | {pct(d.mean)} | {pct(d.low)} .. {pct(d.high)} "
                  f"| {'yes' if d.resolved else 'no'} |" for d in diffs]
        if name == "all" and len(comp.per_cell) > 1:
            lines += ["", "Each cell's AP over all its test frames:", "",
                      "| cell | " + " | ".join(comp.methods) + " |",
                      "|---|" + "---|" * len(comp.methods)]
            lines += [f"| {c} | " + " | ".join(pct(aps[m]) for m in comp.methods) + " |"
                      for c, aps in comp.per_cell.items()]
    if reference is not None and len(comp.methods) > 1:
        lines += _reference_table(comp, reference, subsets)
    return "\n".join(lines)
