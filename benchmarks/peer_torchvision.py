"""A peer from the field's standard library: torchvision's Faster R-CNN MobileNetV3-Large 320
FPN, trained from scratch (``weights=None, weights_backbone=None``: nothing can be downloaded)
on the same inputs as an adafuse expert for the same wall-clock budget, and scored with
adafuse's evaluator on the same test split.

    .venv/bin/python benchmarks/peer_torchvision.py --data data/sim --modality rgb \\
        --minutes 11 --scale 0.5 --threads 1 --out runs/peer-rgb

Inputs: the expert's own (`DetectionDataset`: RGB, or jet depth for ``--modality depth``,
mean-subtracted 0-255 pixels, resized by ``--scale``), with the same training augmentation
(flips, camera-only colour jitter), divided by 64 to unit scale for the network (its
``image_mean`` 0 and ``image_std`` 1). torchvision's detector has no "ignore" label, so
ignored people are left out of its targets (their windows may become background). Training:
AdamW lr 1e-3, weight decay 1e-4, batch 2, linear warm-up over 100 steps, until ``--minutes``
of training are spent; then the test split is detected (score threshold 0.05, NMS 0.3, at
most 100 per image, as adafuse's experts) and evaluated at IoU 0.6 and 0.4 by condition.
Writes OUT/test_eval.json and prints a table.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from torchvision.models.detection import fasterrcnn_mobilenet_v3_large_320_fpn

from adafuse.data.augment import TrainAugmentation
from adafuse.data.loader import DetectionDataset
from adafuse.engine.matching import ImageResult
from adafuse.engine.metrics import evaluate_by_condition, evaluate_by_size

INPUT_STD = 64.0


def build_peer(min_size: int) -> torch.nn.Module:
    return fasterrcnn_mobilenet_v3_large_320_fpn(
        weights=None, weights_backbone=None, num_classes=2, min_size=min_size,
        max_size=int(min_size * 4 / 3) + 1, image_mean=[0.0] * 3, image_std=[1.0] * 3,
        box_score_thresh=0.05, box_nms_thresh=0.3, box_detections_per_img=100)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, type=Path)
    p.add_argument("--modality", default="rgb", choices=("rgb", "depth"))
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--minutes", type=float, default=11.0, help="training wall-clock budget")
    p.add_argument("--scale", type=float, default=0.5)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)

    aug = TrainAugmentation(flip_probability=0.5, hue_degrees=20.0, saturation=0.3,
                            brightness=0.25, contrast=0.25)
    train = DetectionDataset(root=args.data, split="train", modality=args.modality,
                             scale=args.scale, augmentation=aug)
    test = DetectionDataset(root=args.data, split="test", modality=args.modality,
                            scale=args.scale)
    height = train[0].size[0]
    model = build_peer(min_size=height)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=1e-4)
    rng = np.random.default_rng(args.seed)
    start, step, losses = time.perf_counter(), 0, []
    model.train()
    while time.perf_counter() - start < 60 * args.minutes:
        images, targets = [], []
        for i in rng.integers(0, len(train), 2):
            s = train[(int(i), int(rng.integers(1 << 31)))]
            keep = ~s.ignore
            images.append(s.image / INPUT_STD)
            targets.append({"boxes": s.boxes[keep].reshape(-1, 4),
                            "labels": torch.ones(int(keep.sum()), dtype=torch.int64)})
        for g in opt.param_groups:
            g["lr"] = 1e-3 * min(1.0, (step + 1) / 100)
        loss = sum(model(images, targets).values())
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        step += 1
        if step % 50 == 0:
            print(f"step {step}: loss {np.mean(losses[-50:]):.3f} "
                  f"({time.perf_counter() - start:.0f} s)", flush=True)
    train_s = time.perf_counter() - start

    model.eval()
    results = []
    with torch.no_grad():
        for i in range(len(test)):
            s = test[i]
            det = model([s.image / INPUT_STD])[0]
            results.append(ImageResult(det["boxes"].numpy(), det["scores"].numpy(),
                                       s.boxes.numpy(), s.ignore.numpy(), s.condition,
                                       s.distances.numpy()))
    report = {"steps": step, "train_seconds": train_s, "threads": args.threads,
              "scale": args.scale, "modality": args.modality}
    for iou in (0.6, 0.4):
        report[f"iou_{iou}"] = {k: v.as_dict() for k, v in
                                evaluate_by_condition(results, iou).items()}
        report[f"by_size_iou_{iou}"] = {k: v.as_dict() for k, v in
                                        evaluate_by_size(results, test[0].size[0], iou).items()}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "test_eval.json").write_text(json.dumps(report, indent=2) + "\n")
    r6 = report["iou_0.6"]
    print(f"fasterrcnn_mobilenet_v3_large_320_fpn from scratch, {args.modality}, {step} steps "
          f"in {train_s / 60:.1f} min ({args.threads} threads), test split of {args.data}:")
    print("| AP / recall @0.6 | AP @0.4 | " + " | ".join(k for k in r6 if k != "all") + " |")
    print(f"| {100 * r6['all']['ap']:.1f} / {100 * r6['all']['recall']:.1f} | "
          f"{100 * report['iou_0.4']['all']['ap']:.1f} | "
          + " | ".join(f"{100 * v['ap']:.1f}" for k, v in r6.items() if k != "all") + " |")


if __name__ == "__main__":
    main()
