"""``adafuse demo``: the paper's experiment on InOutDoor-Sim in one command.

Two ways, each with a ``quick`` variant (`DEMO_SIZES`):

* from the shipped experts (the default): the dataset the shipped models were trained on
  (InOutDoor-Sim's default preset), the shipped RGB, depth and RGB-D channel-fusion experts
  used as they are (their 6000-step training does not fit a demo on 2 cores), and stage 2
  trained here: MoDE and late fusion on the val split; average and switching need no
  training. Then every method on the test split. The caller (the CLI) turns the shipped models
  into run folders (`adafuse.deploy.zoo.write_expert_run`) and passes them as
  ``given_experts``.
* from scratch: a smaller InOutDoor-Sim (320x240), every expert (RGB, depth, optical flow),
  channel fusion, MoDE, late fusion and average for RGB-D and RGB-D-OF trained here, with
  short schedules.

Both run `adafuse.engine.benchmark` with one seed and write its report folder (tables,
figures, index.html). Rerunning reuses the dataset, the trained runs and the evaluation.
Measured times are in the README (they are not typed here).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from adafuse.core.errors import AdafuseError
from adafuse.data.synth.dataset import SynthConfig, generate_dataset
from adafuse.engine.bench_report import report_benchmark
from adafuse.engine.benchmark import BenchmarkConfig, run_benchmark
from adafuse.engine.experts_io import read_run_config

__all__ = ["DEMO_SIZES", "DemoSize", "demo_benchmark_config", "demo_size", "run_demo"]


@dataclass(frozen=True)
class DemoSize:
    """Dataset and training sizes of one demo variant. ``None`` dataset fields take the
    default preset's values (so the data are exactly `adafuse synth`'s default)."""

    frames: int | None  # InOutDoor-Sim frames over all sequences (train, val, test)
    worlds: tuple[int, int, int] | None  # sequences (one world each) of train, val, test
    size: tuple[int, int] | None  # (width, height)
    expert_iters: int  # steps of the experts trained here (shipped ones: their own)
    fusion_iters: int
    fusion_lr: float | None  # None: `BenchmarkConfig`'s per-method stage 2
    val_images: int  # frames of each run's final validation
    test_images: int | None  # evenly spaced test frames evaluated (None: all)
    modalities: tuple[str, ...] = ("rgb", "depth", "flow")
    scale: float = 1.0
    # (modality, shipped model name): experts used as they are; empty = train everything
    shipped: tuple[tuple[str, str], ...] = ()
    fusion_optimizer: str | None = None  # None: the benchmark's per-method stage 2


_SHIPPED = (("rgb", "cifarnet-rgb"), ("depth", "cifarnet-depth"),
            ("rgb+depth", "channel-rgbd-cifarnet"))

# Sized for 2 CPU cores. From the shipped experts: their own data and image scale (640x480
# frames at --scale 0.5), the benchmark's stage 2 (1500 steps: MoDE with AdamW at 0.001, late
# fusion with SGD at 0.005, each measured best in docs/results.md), all 192 test frames.
# From scratch: short schedules on 320x240 frames, stage 2 with SGD at 0.005 for both (what
# its timing and table were measured with).
DEMO_SIZES = {
    "shipped": DemoSize(frames=None, worlds=None, size=None, expert_iters=6000,
                        fusion_iters=1500, fusion_lr=None, val_images=40, test_images=None,
                        modalities=("rgb", "depth"), scale=0.5, shipped=_SHIPPED),
    "shipped-quick": DemoSize(frames=352, worlds=None, size=None, expert_iters=6000,
                              fusion_iters=300, fusion_lr=None, val_images=10,
                              test_images=48, modalities=("rgb", "depth"), scale=0.5,
                              shipped=_SHIPPED),
    "scratch": DemoSize(frames=400, worlds=(8, 2, 2), size=(320, 240), expert_iters=600,
                        fusion_iters=300, fusion_lr=0.005, val_images=10, test_images=40,
                        fusion_optimizer="sgd"),
    "scratch-quick": DemoSize(frames=200, worlds=(4, 2, 2), size=(320, 240),
                              expert_iters=150, fusion_iters=60, fusion_lr=0.005,
                              val_images=5, test_images=16, fusion_optimizer="sgd"),
}


def demo_size(*, quick: bool, from_scratch: bool) -> DemoSize:
    """The `DEMO_SIZES` entry of the CLI's ``--quick`` / ``--from-scratch``."""
    return DEMO_SIZES[("scratch" if from_scratch else "shipped") + ("-quick" if quick else "")]


def _dataset(out: Path, size: DemoSize, seed: int, progress: bool,
             log: Callable[[str], None]) -> Path:
    """The demo's InOutDoor-Sim in ``out/inoutdoor-sim``, generated unless the folder holds
    one with the same settings."""
    cfg = SynthConfig.resolve(preset="default", seed=seed, frames=size.frames,
                              size=size.size, worlds=size.worlds)
    data = out / "inoutdoor-sim"
    saved = data / "synth_config.json"
    if saved.is_file():
        have = json.loads(saved.read_text())
        want = json.loads(json.dumps(asdict(cfg)))
        diff = [k for k in want if have.get(k) != want[k]]
        if diff:
            raise AdafuseError(f"{data}: holds an InOutDoor-Sim with other settings "
                               f"({', '.join(diff)}); choose another --out or delete it")
        log(f"reusing the dataset in {data}")
        return data
    log(f"generating InOutDoor-Sim ({sum(cfg.frames)} frames, {cfg.width}x{cfg.height}) "
        f"into {data}")
    generate_dataset(data, cfg, progress=progress)
    return data


def demo_benchmark_config(out: Path, data: Path, size: DemoSize, *,
                          given_experts: Sequence[tuple[str, str]] = (), jobs: int = 2,
                          device: str = "auto", progress: bool = True) -> Any:
    """The `BenchmarkConfig` the demo runs (``out/benchmark``)."""
    if {m for m, _ in given_experts} != {m for m, _ in size.shipped}:
        raise AdafuseError("the demo needs exactly the experts of its variant: "
                           + (", ".join(m for m, _ in size.shipped) or "none"))
    return BenchmarkConfig(data=str(data), out=str(out / "benchmark"), seeds=1,
                           archs=(_experts_arch(given_experts),), modalities=size.modalities,
                           expert_iters=size.expert_iters, fusion_iters=size.fusion_iters,
                           fusion_lr=size.fusion_lr, fusion_optimizer=size.fusion_optimizer,
                           scale=size.scale,
                           val_images=size.val_images, max_test_images=size.test_images,
                           given_experts=tuple((m, str(r)) for m, r in given_experts),
                           jobs=jobs, device=device, progress=progress)


# The from-scratch demo's experts: CifarNet-BN with RoI max pooling, the architecture its
# 15-minute timing was measured with (RoI Align evaluates every window without max pooling's
# shared-window shortcut, slower on 2 cores).
SCRATCH_ARCH = "cifarnet-bn"


def _experts_arch(given_experts: Sequence[tuple[str, str]]) -> str:
    """The architecture of the given expert runs (the benchmark groups by it), or
    `SCRATCH_ARCH` when the demo trains its own."""
    archs = {modality: read_run_config(run)[1].get("arch") for modality, run in given_experts}
    if len(set(archs.values())) > 1:
        raise AdafuseError("the demo's experts must share one architecture, got "
                           + ", ".join(f"{m} {a}" for m, a in archs.items()))
    return next(iter(archs.values()), SCRATCH_ARCH)


def run_demo(out: str | Path, *, size: DemoSize, given_experts: Sequence[tuple[str, str]] = (),
             jobs: int = 2, seed: int = 0, device: str = "auto", progress: bool = True,
             command: str = "adafuse demo", log: Callable[[str], None] = print
             ) -> dict[str, Any]:
    """Dataset, benchmark and report under ``out``; returns the paths and timings.

    ``given_experts``: (modality, run folder) for each of ``size.shipped``.
    """
    out = Path(out)
    start = time.perf_counter()
    data = _dataset(out, size, seed, progress, log)
    synth_s = time.perf_counter() - start
    cfg = demo_benchmark_config(out, data, size, given_experts=given_experts, jobs=jobs,
                                device=device, progress=progress)
    result = run_benchmark(cfg, log=log)
    result.seconds["dataset"] = synth_s
    paths = report_benchmark(result, command=command, log=log)
    result.seconds["total"] = time.perf_counter() - start
    return {"benchmark": cfg.out, "paths": paths, "seconds": result.seconds,
            "result": result}
