"""The region pipeline against its reference, and stage 2 cached against uncached, in one run.

1. Evaluation: `adafuse.engine.fused_eval.detect_all` (what ``adafuse evaluate`` and the
   benchmark run) of the RGB and depth experts alone, MoDE, switching (the MoDE gate used
   hard), average and late fusion on the same test frames, once on the reference path (every
   window scored by every expert; the evaluation as it was before the candidate path) and
   once on the candidate path. Per stage: seconds per frame (decode, backbones, table,
   pooling, heads, fusion, nms), minor page faults per frame, and the largest difference of
   any detection's score and box between the two.
2. A stage-2 step (MoDE): `fusion_training_step` plus backward and AdamW step, on batches of
   the val split decoded and run through the backbones every step, against the same batches
   from `ExpertMapCache` (its one-off build time printed apart).

Times are of this machine with whatever else runs on it: compare the ratios, which come from
one run. Needs a dataset and stage-2 runs, e.g. after ``adafuse demo``::

    python benchmarks/region_pipeline.py --data demo/inoutdoor-sim \\
        --fusion demo/benchmark/runs/seed0/cifarnet-bn-align/mode-rgbd \\
                 demo/benchmark/runs/seed0/cifarnet-bn-align/late-rgbd --frames 24 --steps 30
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import numpy as np
import torch

from adafuse.core.errors import AdafuseError
from adafuse.data.annotations import load_dataset_index
from adafuse.data.multimodal import MultiModalDataset, collate_multimodal
from adafuse.detector import PIPELINE_STAGES, FusedDetector
from adafuse.engine.experts_io import load_expert_run, load_fusion_head, shared_proposals
from adafuse.engine.fused_eval import detect_all
from adafuse.engine.stage2_cache import ExpertMapCache, collate_cached
from adafuse.engine.train_fusion import (
    build_fused_detector,
    build_fusion_config,
    build_fusion_optimizer,
    fusion_training_step,
)
from adafuse.ops import RegionSampler

STAGES = ("decode", "backbones", *PIPELINE_STAGES)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="demo/inoutdoor-sim",
                    help="dataset folder (default demo/inoutdoor-sim, the demo's)")
    ap.add_argument("--fusion", nargs="+", required=True, metavar="RUN_DIR",
                    help="train-fusion runs over the same experts: a mode run (its gate also "
                    "gives switching) and optionally a late run")
    ap.add_argument("--frames", type=int, default=24,
                    help="evenly spaced test frames evaluated on each path (default 24)")
    ap.add_argument("--steps", type=int, default=30,
                    help="stage-2 steps timed each way (default 30; 0 skips the part)")
    ap.add_argument("--threads", type=int, default=None,
                    help="torch threads (default: torch's, the machine's cores)")
    ap.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    return ap.parse_args(argv)


def _load(args: argparse.Namespace):
    fusion_cfgs = []
    for run in args.fusion:
        path = Path(run) / "config.json"
        if not path.is_file():
            raise AdafuseError(f"{path}: not found; --fusion takes train-fusion run folders")
        fusion_cfgs.append((Path(run), json.loads(path.read_text())))
    expert_dirs = fusion_cfgs[0][1]["experts"]
    if any(c["experts"] != expert_dirs for _, c in fusion_cfgs):
        raise AdafuseError("the --fusion runs fuse different experts; give runs of one set")
    runs = [load_expert_run(d) for d in expert_dirs]
    experts = [r.model.eval() for r in runs]
    mods = [r.modality for r in runs]
    detectors: dict[str, FusedDetector] = {}
    for run_dir, cfg in fusion_cfgs:
        head = load_fusion_head(run_dir, cfg, runs)
        method = cfg["method"]
        detectors[method] = FusedDetector(experts=experts, modalities=mods, method=method,
                                          fusion_head=head,
                                          box_source=cfg.get("box_source", "gated"))
        if method == "mode":
            detectors["switching"] = FusedDetector(experts=experts, modalities=mods,
                                                   method="switching", fusion_head=head)
    detectors["average"] = FusedDetector(experts=experts, modalities=mods, method="average",
                                         fusion_head=None)
    return runs, dict(zip(mods, experts, strict=True)), detectors


def _minor_faults() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def evaluation(args: argparse.Namespace, runs, experts, detectors) -> dict:
    index = load_dataset_index(Path(args.data))
    mods = list(experts)
    scale = runs[0].config.scale
    test = MultiModalDataset(root=args.data, split="test", modalities=mods, scale=scale,
                             annotations=index)
    proposals = shared_proposals(runs, test[0].size[0])
    out: dict = {"frames": min(args.frames, len(test)), "windows": len(proposals(test[0].size))}
    results = {}
    for path in ("reference", "candidates"):
        timings: dict[str, float] = {}
        faults = _minor_faults()
        t0 = time.perf_counter()
        results[path] = detect_all(test, proposals, fused=detectors, experts=experts,
                                   device=torch.device("cpu"), max_images=args.frames,
                                   reference=path == "reference", timings=timings,
                                   progress=True)
        wall = time.perf_counter() - t0
        n = out["frames"]
        out[path] = {"s_per_frame": wall / n,
                     "stages_ms_per_frame": {k: 1000 * timings.get(k, 0.0) / n for k in STAGES},
                     "minor_faults_per_frame": (_minor_faults() - faults) / n}
    worst = {"score": 0.0, "box": 0.0, "count_mismatches": 0}
    for name, ref in results["reference"].items():
        for a, b in zip(ref.frames, results["candidates"][name].frames, strict=True):
            if len(a.result.det_scores) != len(b.result.det_scores):
                worst["count_mismatches"] += 1
                continue
            if len(a.result.det_scores):
                worst["score"] = max(worst["score"], float(np.abs(
                    a.result.det_scores - b.result.det_scores).max()))
                worst["box"] = max(worst["box"], float(np.abs(
                    a.result.det_boxes - b.result.det_boxes).max()))
    out["max_difference"] = worst
    out["speedup"] = out["reference"]["s_per_frame"] / out["candidates"]["s_per_frame"]
    return out


def stage2(args: argparse.Namespace, runs) -> dict:
    cfg = build_fusion_config(data=args.data, method="mode", experts=[str(r.run_dir)
                                                                      for r in runs],
                              out="unused", optimizer="adamw")
    det = build_fused_detector("mode", runs)
    det.freeze_experts()
    for e in det.experts:
        e.set_dropout(relu_p=cfg.relu_dropout, fc_p=cfg.fc_dropout)
    index = load_dataset_index(Path(args.data))
    val = MultiModalDataset(root=args.data, split="val", modalities=list(det.modalities),
                            scale=runs[0].config.scale, annotations=index)
    proposals = shared_proposals(runs, val[0].size[0])
    sampler = RegionSampler(regions_per_image=cfg.regions_per_image,
                            fg_fraction=cfg.fg_fraction,
                            hard_negative_fraction=cfg.hard_negative_fraction,
                            hard_negative_pool=cfg.hard_negative_pool)
    order = np.random.default_rng(0).permutation(len(val))[:2 * args.steps].reshape(-1, 2)
    t0 = time.perf_counter()
    cache = ExpertMapCache(dataset=val, experts=list(det.experts), device=torch.device("cpu"),
                           proposals=proposals, progress=True)
    build = time.perf_counter() - t0
    out: dict = {"steps": len(order), "cache_build_s": build,
                 "cache_mb": cache.nbytes / 2**20, "val_frames": len(val)}
    for name, batch_of in (("uncached", lambda ix: collate_multimodal([val[i] for i in ix])),
                           ("cached", lambda ix: collate_cached([cache[i] for i in ix]))):
        head = det.fusion_head
        optimizer = build_fusion_optimizer(head, cfg)
        det.train()
        t0 = time.perf_counter()
        for step, ix in enumerate(order):
            torch.manual_seed(step)
            g = torch.Generator().manual_seed(step)
            res = fusion_training_step(det, head, batch_of(ix), proposals, sampler, g,
                                       torch.device("cpu"), relu_dropout=cfg.relu_dropout)
            optimizer.zero_grad()
            res.loss.backward()
            optimizer.step()
        out[f"{name}_s_per_step"] = (time.perf_counter() - t0) / len(order)
    out["speedup"] = out["uncached_s_per_step"] / out["cached_s_per_step"]
    return out


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        runs, experts, detectors = _load(args)
        report = {"threads": torch.get_num_threads(), "methods": ["expert:" + m for m in experts]
                  + list(detectors)}
        report["evaluation"] = evaluation(args, runs, experts, detectors)
        if args.steps > 0:
            report["stage2"] = stage2(args, runs)
    except AdafuseError as exc:
        sys.exit(f"error: {exc}")
    ev = report["evaluation"]
    print(f"evaluation of {', '.join(report['methods'])} on {ev['frames']} test frames "
          f"({ev['windows']} windows each), {report['threads']} torch threads:")
    print(f"{'path':<11}" + "".join(f"{s:>10}" for s in (*STAGES, "total")) + "  faults/frame")
    for path in ("reference", "candidates"):
        r = ev[path]
        print(f"{path:<11}" + "".join(f"{r['stages_ms_per_frame'][s]:>10.0f}" for s in STAGES)
              + f"{1000 * r['s_per_frame']:>10.0f}  {r['minor_faults_per_frame']:>12.0f}")
    print("(ms per frame)")
    d = ev["max_difference"]
    print(f"candidates {ev['speedup']:.1f}x faster than the reference; largest difference: "
          f"score {d['score']:.1e}, box {d['box']:.1e} px, frames with another detection "
          f"count {d['count_mismatches']}")
    if "stage2" in report:
        s = report["stage2"]
        print(f"stage 2 (MoDE, {s['steps']} steps of 2 val frames): uncached "
              f"{1000 * s['uncached_s_per_step']:.0f} ms/step, cached "
              f"{1000 * s['cached_s_per_step']:.0f} ms/step ({s['speedup']:.1f}x); the cache "
              f"of {s['val_frames']} frames took {s['cache_build_s']:.1f} s, "
              f"{s['cache_mb']:.0f} MB")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
