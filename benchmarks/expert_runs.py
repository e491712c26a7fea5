"""Shared by the benchmark scripts that compare expert runs: one `adafuse train-expert` run
in its own process, reused when finished and resumed from its checkpoint when interrupted."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path


def train_expert_run(run: Path, options: list[str], threads: int) -> dict:
    """Train ``run`` with ``adafuse train-expert --out run *options`` (``OMP_NUM_THREADS``
    = ``threads``; output to RUN.log beside it) unless it finished; its test_eval.json, with
    the run's training images per second added."""
    if not (run / "test_eval.json").is_file():
        adafuse = Path(sys.executable).parent / "adafuse"
        cmd = [str(adafuse), "train-expert", "--out", str(run), "--quiet", *options]
        if (run / "checkpoint.safetensors").is_file():
            cmd.append("--resume")
        run.parent.mkdir(parents=True, exist_ok=True)
        with open(run.parent / f"{run.name}.log", "w") as log:
            subprocess.run(cmd, check=True, stdout=log, stderr=subprocess.STDOUT,
                           env={**os.environ, "OMP_NUM_THREADS": str(threads)})
    report = json.loads((run / "test_eval.json").read_text())
    report["images_per_second"] = json.loads((run / "summary.json").read_text())[
        "images_per_second"]
    return report


def add_run_options(p) -> None:
    """The options every compared run shares: modality, steps, scale, and how many run at
    once on how many threads."""
    p.add_argument("--modality", default="rgb")
    p.add_argument("--iters", type=int, default=2000, help="training steps of every run")
    p.add_argument("--scale", type=float, default=1.0, help="image scale of training and test")
    p.add_argument("--jobs", type=int, default=2, help="runs trained at once")
    p.add_argument("--threads", type=int, default=None,
                   help="threads per run (default: the CPU count / --jobs)")


def threads_per_run(args) -> int:
    return args.threads or max(1, (os.cpu_count() or 1) // args.jobs)
