"""What ``adafuse robustness`` runs: the benchmark folder's groups (`load_bench`), the
corruptions and severities asked for (`resolve_corruptions`, `parse_severities`), each group's
cells (`plan_cells`) and the sensors a missing_/dropout_ cell removes (`sensor_drops`,
`dropout_stretches`).

`adafuse.engine.robustness` runs the cells; `adafuse.engine.robustness_report` writes the
report.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from adafuse.core.errors import AdafuseError
from adafuse.core.files import read_json
from adafuse.data.corruptions import (
    CORRUPTIONS,
    DEFAULT_CORRUPTIONS,
    QUICK_CORRUPTIONS,
    SEVERITIES,
)
from adafuse.data.modalities import get_modality
from adafuse.engine.evaluate import SensorDrop

__all__ = ["DROPOUT_FRACTIONS", "DROPOUT_STRETCHES", "BenchGroup", "Cell", "dropout_stretches",
           "load_bench", "parse_severities", "plan_cells", "resolve_corruptions", "sensor_drops"]

# dropout_<x> at severities 1-5: the fraction of every sequence's frames without the sensor,
# in DROPOUT_STRETCHES random stretches.
DROPOUT_FRACTIONS = (0.1, 0.2, 0.35, 0.5, 0.7)
DROPOUT_STRETCHES = 3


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

