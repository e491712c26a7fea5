"""End-to-end detection speed of a deployed model on 640x480 RGB-D frames, by stage, next to
torchvision's Faster R-CNN MobileNetV3-Large 320 FPN in the same run, then frames per second
and memory over a long stream.

    .venv/bin/python benchmarks/detect_speed.py                  # mode-rgbd-cifarnet, 2 threads
    .venv/bin/python benchmarks/detect_speed.py --frames 40 --stream 1000 --data data/sim

Per frame, the MoDE detector gets the raw sensor arrays (uint8 RGB, uint16 depth in mm) and
its time covers everything up to the final boxes: encoding (BGR, jet depth, means), flow (for
models with a flow expert), backbones, window table, pooling, heads, fusion, NMS. Faster R-CNN
(``fasterrcnn_mobilenet_v3_large_320_fpn(weights=None, weights_backbone=None)``: untrained,
its speed does not depend on its weights much; it resizes the frame to 320 px on the short
side itself) gets the same RGB frame as a float tensor, conversion included. The two run
alternately frame by frame, so load from other processes hits both alike. The reference
path (the evaluation's: torchvision ``roi_pool`` on every window) runs on a few frames to
show the speed-up and that the detections agree.

Frames: a dataset folder's frames (``--data``; its first split with frames), else a small
InOutDoor-Sim default-preset dataset (640x480) generated into a temporary folder. The stream
cycles through them.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch


def rss_mib() -> tuple[float, float]:
    """(current, peak) resident memory of this process in MiB, from /proc/self/status."""
    cur = peak = float("nan")
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                cur = int(line.split()[1]) / 1024
            elif line.startswith("VmHWM:"):
                peak = int(line.split()[1]) / 1024
    except OSError:
        pass
    return cur, peak


def load_frames(data: Path | None, count: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Up to ``count`` (rgb RGB uint8, depth uint16 mm) pairs."""
    from adafuse.deploy.sources import open_source

    if data is None:
        from adafuse.data.synth.dataset import SynthConfig, generate_dataset

        tmp = Path(tempfile.mkdtemp(prefix="adafuse-detect-speed-"))
        data = tmp / "sim"
        # The default preset has one world per sequence: at least one frame for each.
        n = max(count, len(SynthConfig.resolve(preset="default").specs()))
        print(f"generating {n} default-preset frames (640x480) into {data} ...")
        generate_dataset(data, SynthConfig.resolve(preset="default", frames=n),
                         workers=2, progress=False, contact_sheet=False)
    frames = []
    for split in ("test", "val", "train"):
        try:
            src = open_source(data, split)
        except Exception:  # noqa: BLE001 - a split may be absent
            continue
        for f in src:
            s = f.read()
            frames.append((np.ascontiguousarray(s["rgb"][..., ::-1]), s["depth"]))
            if len(frames) >= count:
                return frames
    if not frames:
        sys.exit(f"{data}: no frames")
    return frames


def compare_ap(det, data: Path | None) -> None:
    """AP at IoU 0.6 of the fast path and of the evaluation on the whole test split."""
    from adafuse.data.multimodal import MultiModalDataset
    from adafuse.engine.fused_eval import detect_all
    from adafuse.engine.matching import ImageResult
    from adafuse.engine.metrics import evaluate_by_condition

    if data is None:
        sys.exit("--ap needs --data (a dataset folder with a test split)")
    ds = MultiModalDataset(root=data, split="test", modalities=list(det.modalities))
    t0 = time.perf_counter()
    ref = detect_all(ds, det.model.proposals.build(ds[0].size[0]), fused={"m": det.fused},
                     device=torch.device("cpu"))["m"].frames
    t_ref = time.perf_counter() - t0
    fast, identical, t_fast = [], 0, 0.0
    for rec, r in zip(ds.images, ref, strict=True):
        rgb = cv2.imread(str(Path(data) / rec["modalities"]["rgb"]))[..., ::-1]
        depth = cv2.imread(str(Path(data) / rec["modalities"]["depth"]), cv2.IMREAD_UNCHANGED)
        t0 = time.perf_counter()
        res = det(rgb, depth)
        t_fast += time.perf_counter() - t0
        fast.append(ImageResult(det_boxes=res.boxes, det_scores=res.scores,
                                gt_boxes=r.result.gt_boxes, gt_ignore=r.result.gt_ignore,
                                condition=r.result.condition,
                                gt_distances=r.result.gt_distances))
        same = (len(res) == len(r.result.det_scores)
                and np.allclose(res.scores, r.result.det_scores, atol=1e-5)
                and np.allclose(res.boxes, r.result.det_boxes, atol=1e-3))
        identical += bool(same)
    ap_ref = evaluate_by_condition([r.result for r in ref], 0.6)["all"].ap
    ap_fast = evaluate_by_condition(fast, 0.6)["all"].ap
    print(f"\ntest split, {len(ref)} frames: AP at IoU 0.6 {100 * ap_fast:.2f} (fast path, "
          f"{1000 * t_fast / len(ref):.0f} ms/frame) vs {100 * ap_ref:.2f} (evaluation code, "
          f"{1000 * t_ref / len(ref):.0f} ms/frame incl. data loading); identical detection "
          f"lists on {identical}/{len(ref)} frames (elsewhere NMS broke near-ties, scores "
          "~1e-7 apart, the other way)")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default="mode-rgbd-cifarnet")
    p.add_argument("--data", type=Path, default=None, help="dataset folder (default: generate)")
    p.add_argument("--frames", type=int, default=20, help="distinct frames, timed per frame")
    p.add_argument("--reference-frames", type=int, default=3,
                   help="frames also run through the evaluation's (slow) region path")
    p.add_argument("--stream", type=int, default=1000, help="frames of the memory stream")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--ap", action="store_true",
                   help="also detect on every frame of the --data test split with the fast path "
                   "and with the evaluation's code (adafuse.engine.fused_eval.detect_all) and "
                   "compare their AP at IoU 0.6 (minutes)")
    args = p.parse_args()

    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    import torchvision

    from adafuse.deploy import Detector

    print(f"load average before: {os.getloadavg()[0]:.1f} (the machine has "
          f"{os.cpu_count()} CPUs; other processes slow both detectors alike)")
    frames = load_frames(args.data, args.frames)
    h, w = frames[0][0].shape[:2]
    det = Detector.load(args.model)
    frcnn = torchvision.models.detection.fasterrcnn_mobilenet_v3_large_320_fpn(
        weights=None, weights_backbone=None).eval()

    def run_frcnn(rgb: np.ndarray) -> float:
        t0 = time.perf_counter()
        with torch.inference_mode():
            x = torch.from_numpy(rgb).permute(2, 0, 1).float().div_(255.0)
            frcnn([x])
        return time.perf_counter() - t0

    for rgb, depth in frames[:2]:  # warm-up: window plans, oneDNN kernels
        det(rgb, depth)
        run_frcnn(rgb)
    mode_t, frcnn_t, stages = [], [], []
    for rgb, depth in frames:
        t0 = time.perf_counter()
        res = det(rgb, depth)
        mode_t.append(time.perf_counter() - t0)
        stages.append(res.timings)
        frcnn_t.append(run_frcnn(rgb))
    med_m, med_f = statistics.median(mode_t), statistics.median(frcnn_t)
    print(f"\n{args.model} vs Faster R-CNN MobileNetV3-Large 320 FPN, {w}x{h} RGB-D frames, "
          f"{args.threads} threads, {len(frames)} frames each (alternating)")
    print(f"{'':34s}{'median ms':>10s}{'mean ms':>9s}")
    print(f"{args.model + ' (end to end)':34s}{1000 * med_m:10.1f}"
          f"{1000 * statistics.mean(mode_t):9.1f}")
    for k in stages[0]:
        vals = [s[k] for s in stages]
        print(f"  {k:32s}{1000 * statistics.median(vals):10.1f}"
              f"{1000 * statistics.mean(vals):9.1f}")
    print(f"{'fasterrcnn_mobilenet_v3_large_320':34s}{1000 * med_f:10.1f}"
          f"{1000 * statistics.mean(frcnn_t):9.1f}")
    print(f"ratio (median {args.model} / Faster R-CNN): {med_m / med_f:.2f} "
          f"(target <= 0.5: {'met' if med_m / med_f <= 0.5 else 'missed'}); load average "
          f"{os.getloadavg()[0]:.1f}")

    if args.stream:
        marks = sorted({1, 10, 100, *range(0, args.stream + 1, max(1, args.stream // 4))}
                       - {0} | {args.stream})
        print(f"\nstream of {args.stream} frames ({len(frames)} distinct, cycled); RSS of the "
              "whole process (torch, both detectors)")
        print(f"{'frames':>8s}{'frames/s':>10s}{'RSS MiB':>9s}{'peak MiB':>10s}")
        t0 = time.perf_counter()
        for i in range(1, args.stream + 1):
            rgb, depth = frames[i % len(frames)]
            det(rgb, depth)
            if i in marks:
                cur, peak = rss_mib()
                print(f"{i:8d}{i / (time.perf_counter() - t0):10.1f}{cur:9.0f}{peak:10.0f}",
                      flush=True)
    if args.reference_frames:
        ref = Detector(model=det.model, fast=False)
        ref_t, diffs, same = [], [], 0
        for rgb, depth in frames[:args.reference_frames]:
            t0 = time.perf_counter()
            r = ref(rgb, depth)
            ref_t.append(time.perf_counter() - t0)
            f = det(rgb, depth)
            if len(r) == len(f):
                same += 1
                if len(r):  # sorted: near-tied detections may come in another order
                    diffs.append(float(np.abs(np.sort(r.scores) - np.sort(f.scores)).max()))
        print(f"evaluation's region path (the experts' own heads on every window, "
              f"Detector(fast=False)): {1000 * statistics.median(ref_t):.0f} ms per frame, "
              f"{statistics.median(ref_t) / med_m:.1f}x the fast path; same detection count "
              f"on {same}/{len(ref_t)} frames, max difference of the sorted scores "
              f"{max(diffs) if diffs else 0.0:.1e}")

    if args.ap:
        compare_ap(det, args.data)

    return 0


if __name__ == "__main__":
    sys.exit(main())
