"""Where one expert's evaluation spends its time, trained and untrained, per frame.

    .venv/bin/python benchmarks/expert_eval_stages.py RUN_DIR --data DATA [--frames 4]
        [--split val] [--threads 1]

For a train-expert run, and for an untrained expert of its architecture (seeded random
weights: nearly every window scores above the 0.05 threshold, as early in training), runs the
evaluation's region path (`adafuse.detector.RegionPipeline` with the expert alone, as
train-expert's validation and ``adafuse evaluate`` of an expert run use it) on ``--frames`` evenly
spaced frames of a split and prints seconds per frame per stage (backbone, table, heads,
pooling, nms), the candidates per frame and the total. Times are of this machine with whatever
else runs on it: compare the rows of one run. Nothing is asserted.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from adafuse.data.loader import DetectionDataset
from adafuse.detector import RegionPipeline
from adafuse.engine.experts_io import load_expert_run
from adafuse.engine.train_expert import build_proposals
from adafuse.models import build_expert
from adafuse.models.expert import FastRCNNExpert


def stage_seconds(model: FastRCNNExpert, frames: list, proposals) -> tuple[dict, float, float]:
    """(stage -> seconds per frame, candidates per frame, total seconds per frame)."""
    pipeline = RegionPipeline(experts={"e": model}, detectors={}, singles=("e",))
    timings: dict[str, float] = {}
    candidates = 0
    total = 0.0
    with torch.no_grad():
        for s in frames:
            windows = proposals(s.size)
            start = time.perf_counter()
            fmap = model.backbone(s.image[None])
            timings["backbone"] = timings.get("backbone", 0.0) + time.perf_counter() - start
            pipeline({"e": fmap}, windows, s.size, {"e": True}, timings=timings)
            total += time.perf_counter() - start
            candidates += int(pipeline.candidate_mask({"e": fmap}, windows, {"e": True}).sum())
    n = len(frames)
    return {k: v / n for k, v in timings.items()}, candidates / n, total / n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a finished train-expert run folder")
    parser.add_argument("--data", type=Path, required=True, help="the dataset folder")
    parser.add_argument("--split", default="val", help="split to read (default: val)")
    parser.add_argument("--frames", type=int, default=4, help="evenly spaced frames (4)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (1)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    run = load_expert_run(args.run)
    cfg = run.config
    ds = DetectionDataset(root=args.data, split=args.split, modality=cfg.modality,
                          scale=cfg.scale)
    picks = np.linspace(0, len(ds) - 1, min(args.frames, len(ds))).round().astype(int)
    frames = [ds[int(i)] for i in picks]
    proposals = build_proposals(cfg, int(frames[0].image.shape[-2]))
    torch.manual_seed(0)
    untrained = build_expert(cfg.arch, in_channels=frames[0].image.shape[0]).eval()
    print(f"{args.run} ({cfg.arch}, {cfg.modality}), {len(frames)} {args.split} frames of "
          f"{args.data}, {args.threads} thread(s); seconds per frame")
    stages = ("backbone", "table", "heads", "pooling", "nms")
    print("| expert | candidates | " + " | ".join(stages) + " | total |")
    print("|---|---:|" + "---:|" * (len(stages) + 1))
    for name, model in (("trained", run.model), ("untrained", untrained)):
        seconds, candidates, total = stage_seconds(model, frames, proposals)
        print(f"| {name} | {candidates:.0f} | "
              + " | ".join(f"{seconds.get(k, 0.0):.3f}" for k in stages) + f" | {total:.3f} |")


if __name__ == "__main__":
    main()
