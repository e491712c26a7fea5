"""Stage-1 training speed per recipe: images per second at 640x480 (and 320x240), the
backbone's achieved GFLOP/s next to this machine's matrix-multiply peak, and where a step's
time goes (torch.profiler's top operators, hard-negative mining on and off).

    .venv/bin/python benchmarks/train_speed.py                 # 2 CPU threads
    .venv/bin/python benchmarks/train_speed.py --threads 1 --recipes default

A step is the real one (`training_step` with the recipe's region sampler and arch, the
recipe's optimizer) on random images with three people each; data loading is not included
(the loader's cost per image is printed separately from ``--data`` when given). Timing is
the median of ``--steps`` steps after one warm-up step. Prints tables; nothing is asserted.
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import replace

import torch
from torch.profiler import ProfilerActivity, profile
from torch.utils.flop_counter import FlopCounterMode

from adafuse.data.loader import Batch
from adafuse.engine.train_expert import (
    RECIPES,
    build_optimizer,
    build_proposals,
    build_train_config,
    training_step,
)
from adafuse.models import build_expert
from adafuse.ops import RegionSampler


def matmul_gflops(n: int = 2048, repeats: int = 5) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t)
    return 2 * n**3 / statistics.median(times) / 1e9


def _batch(h: int, w: int) -> Batch:
    people = torch.tensor([[0.1, 0.2, 0.2, 0.8], [0.4, 0.3, 0.47, 0.6], [0.7, 0.1, 0.9, 0.9]])
    boxes = people * torch.tensor([w, h, w, h], dtype=torch.float32)
    return Batch(images=torch.randn(2, 3, h, w) * 64, boxes=[boxes, boxes],
                 ignore=[torch.zeros(3, dtype=torch.bool)] * 2, distances=[torch.ones(3)] * 2,
                 image_ids=[0, 1], conditions=["x", "x"], sizes=[(h, w)] * 2,
                 scales=[(1.0, 1.0)] * 2)


def measure(recipe: str, arch: str | None, size: tuple[int, int], steps: int,
            hard_negatives: bool = True, profile_top: int = 0) -> dict:
    h, w = size
    cfg = build_train_config(data=".", modality="rgb", out=".", recipe=recipe, arch=arch)
    if not hard_negatives:
        cfg = replace(cfg, hard_negative_fraction=0.0)
    torch.manual_seed(0)
    model = build_expert(cfg.arch).train()
    opt = build_optimizer(model, cfg)
    proposals = build_proposals(cfg, h)
    sampler = RegionSampler(regions_per_image=cfg.regions_per_image,
                            fg_fraction=cfg.fg_fraction,
                            hard_negative_fraction=cfg.hard_negative_fraction,
                            hard_negative_pool=cfg.hard_negative_pool)
    gen = torch.Generator().manual_seed(0)
    batch = _batch(h, w)

    def step() -> None:
        loss, _, _ = training_step(model, batch, proposals, sampler, gen, torch.device("cpu"))
        opt.zero_grad()
        loss.total.backward()
        opt.step()

    step()
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        step()
        times.append(time.perf_counter() - t)
    out = {"arch": cfg.arch, "images_per_s": 2.0 / statistics.median(times)}
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model.backbone(batch.images)
    t = time.perf_counter()
    with torch.no_grad():
        for _ in range(3):
            model.backbone(batch.images)
    out["backbone_gflops"] = counter.get_total_flops() / ((time.perf_counter() - t) / 3) / 1e9
    if profile_top:
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            step()
        rows = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)
        total = sum(e.self_cpu_time_total for e in rows)
        out["profile"] = [(e.key, e.self_cpu_time_total / total) for e in rows[:profile_top]]
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--steps", type=int, default=5, help="timed steps per measurement")
    p.add_argument("--recipes", nargs="+", default=list(RECIPES), choices=list(RECIPES))
    p.add_argument("--arch", default=None, help="override the recipes' architecture")
    p.add_argument("--top", type=int, default=8, help="operators listed from the profile")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    peak = matmul_gflops()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; matrix multiply "
          f"(2048^2 float32): {peak:.1f} GFLOP/s")
    print("| recipe | arch | size | images/s | without hard negatives | backbone GFLOP/s "
          "| % of matmul |")
    print("|---|---|---|---:|---:|---:|---:|")
    profiles = {}
    for recipe in args.recipes:
        for size in ((480, 640), (240, 320)):
            r = measure(recipe, args.arch, size, args.steps,
                        profile_top=args.top if size == (480, 640) else 0)
            plain = measure(recipe, args.arch, size, args.steps, hard_negatives=False)
            print(f"| {recipe} | {r['arch']} | {size[1]}x{size[0]} | {r['images_per_s']:.2f} "
                  f"| {plain['images_per_s']:.2f} | {r['backbone_gflops']:.1f} | "
                  f"{100 * r['backbone_gflops'] / peak:.0f}% |")
            if "profile" in r:
                profiles[recipe] = r["profile"]
    for recipe, rows in profiles.items():
        print(f"\n{recipe} at 640x480, share of a training step's self CPU time:")
        for name, share in rows:
            print(f"  {100 * share:5.1f}%  {name}")


if __name__ == "__main__":
    main()
