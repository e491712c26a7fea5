"""``adafuse demo``: the whole method on a small InOutDoor-Sim in one command.

Builds the dataset (`adafuse.data.synth`), runs the benchmark with one seed
(`adafuse.engine.benchmark`: every expert, channel fusion, MoDE, late fusion, average and
switching for RGB-D and RGB-D-OF), and writes the report folder (tables, figures,
index.html). Sizes are chosen for a 2-core CPU: `DEMO_SIZES` ``standard`` took 7.3 minutes
with the default recipe's experts on InOutDoor-Sim v2 (the target is at most 15; the paper
recipe's took 8.8 on format-1 data), ``quick`` 3.2 then (not re-measured). Rerunning reuses
the dataset, the trained runs and the evaluation.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from adafuse.core.errors import AdafuseError

__all__ = ["DEMO_SIZES", "DemoSize", "run_demo"]


@dataclass(frozen=True)
class DemoSize:
    """Dataset and training sizes of one demo variant."""

    frames: int  # InOutDoor-Sim frames over all sequences (train, val, test)
    worlds: tuple[int, int, int]  # sequences (one world each) of train, val, test
    width: int
    height: int
    expert_iters: int
    fusion_iters: int
    fusion_lr: float
    val_images: int  # frames of each run's final validation
    test_images: int  # evenly spaced test frames evaluated


# Sized for 2 CPU cores: the whole plan (5 experts, 6 fusions) trains at about 12-15 steps/s
# with two runs side by side, and the evaluation of all 13 methods costs about 1.5 s per
# 320x240 frame (default-recipe experts, v2 data: 6.1 min training, 1.0 min evaluation).
DEMO_SIZES = {
    "standard": DemoSize(frames=400, worlds=(8, 2, 2), width=320, height=240,
                         expert_iters=600, fusion_iters=300, fusion_lr=0.005, val_images=10,
                         test_images=40),
    "quick": DemoSize(frames=200, worlds=(4, 2, 2), width=320, height=240, expert_iters=150,
                      fusion_iters=60, fusion_lr=0.005, val_images=5, test_images=16),
}


def _dataset(out: Path, size: DemoSize, seed: int, progress: bool,
             log: Callable[[str], None]) -> Path:
    """The demo's InOutDoor-Sim in ``out/inoutdoor-sim``, generated unless the folder holds
    one with the same settings."""
    from adafuse.data.synth.dataset import SynthConfig, generate_dataset

    cfg = SynthConfig.resolve(preset="default", seed=seed, frames=size.frames,
                              size=(size.width, size.height), worlds=size.worlds)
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
    log(f"generating InOutDoor-Sim ({size.frames} frames, {size.width}x{size.height}) "
        f"into {data}")
    generate_dataset(data, cfg, progress=progress)
    return data


def run_demo(out: str | Path, *, quick: bool = False, jobs: int = 2, seed: int = 0,
             device: str = "auto", progress: bool = True, command: str = "adafuse demo",
             log: Callable[[str], None] = print) -> dict[str, Any]:
    """Dataset, benchmark and report under ``out``; returns the paths and timings."""
    from adafuse.engine.bench_report import report_benchmark
    from adafuse.engine.benchmark import BenchmarkConfig, run_benchmark

    out = Path(out)
    size = DEMO_SIZES["quick" if quick else "standard"]
    start = time.perf_counter()
    data = _dataset(out, size, seed, progress, log)
    synth_s = time.perf_counter() - start
    cfg = BenchmarkConfig(data=str(data), out=str(out / "benchmark"), seeds=1,
                          archs=("cifarnet-bn",), modalities=("rgb", "depth", "flow"),
                          expert_iters=size.expert_iters, fusion_iters=size.fusion_iters,
                          fusion_lr=size.fusion_lr, val_images=size.val_images,
                          max_test_images=size.test_images, jobs=jobs, device=device,
                          progress=progress)
    result = run_benchmark(cfg, log=log)
    result.seconds["dataset"] = synth_s
    paths = report_benchmark(result, command=command, log=log)
    result.seconds["total"] = time.perf_counter() - start
    return {"benchmark": cfg.out, "paths": paths, "seconds": result.seconds,
            "result": result}
