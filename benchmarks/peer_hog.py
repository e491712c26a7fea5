"""A detector that never saw our data: OpenCV 4's HOG + linear SVM people detector (Dalal and
Triggs, trained on INRIA photographs), on the RGB frames of a dataset split. Writes COCO
results that `adafuse evaluate` scores with the project's evaluator.

OpenCV 5 dropped ``HOGDescriptor_getDefaultPeopleDetector``, and adafuse's environment has
OpenCV 5, so this script runs in a separate environment with OpenCV 4 (it needs only cv2 and
numpy; it does not import adafuse):

    python3 -m venv /tmp/hogenv && /tmp/hogenv/bin/pip install "opencv-python-headless<5"
    /tmp/hogenv/bin/python benchmarks/peer_hog.py --data data/sim --out runs/hog/results.json
    .venv/bin/adafuse evaluate --gt data/sim/annotations.json \\
        --detections runs/hog/results.json --split test --by-condition

Settings: the image is upscaled by ``--upscale`` (default 2, so that people down to 64 px
reach the detector's 128 px window), window stride 8 px, pyramid scale 1.05, every window with
an SVM score above ``--hit-threshold`` kept (no grouping), then non-maximum suppression at
IoU 0.3 (the project's test NMS) and at most 100 per frame. The score is the SVM margin.
The detection window holds a margin around the person (INRIA's 64 x 128 crops have the person
about 96 px tall and 40 px wide); ``--box inner`` shrinks each window to that person-sized
box (12.5% off top and bottom, 18.75% off each side), ``--box window`` keeps the window.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np


def nms(boxes: np.ndarray, scores: np.ndarray, iou: float, keep_max: int) -> np.ndarray:
    """Greedy NMS (x1, y1, x2, y2), indices in decreasing score order."""
    order = np.argsort(-scores, kind="stable")
    keep: list[int] = []
    while order.size and len(keep) < keep_max:
        i = order[0]
        keep.append(int(i))
        rest = order[1:]
        x1 = np.maximum(boxes[i, 0], boxes[rest, 0])
        y1 = np.maximum(boxes[i, 1], boxes[rest, 1])
        x2 = np.minimum(boxes[i, 2], boxes[rest, 2])
        y2 = np.minimum(boxes[i, 3], boxes[rest, 3])
        inter = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
        area = lambda b: (b[..., 2] - b[..., 0]) * (b[..., 3] - b[..., 1])  # noqa: E731
        overlap = inter / (area(boxes[i]) + area(boxes[rest]) - inter)
        order = rest[overlap <= iou]
    return np.asarray(keep, np.int64)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, type=Path, help="dataset folder (annotations.json)")
    p.add_argument("--out", required=True, type=Path, help="COCO results file to write")
    p.add_argument("--split", default="test")
    p.add_argument("--upscale", type=float, default=2.0)
    p.add_argument("--hit-threshold", type=float, default=-0.5)
    p.add_argument("--box", choices=("inner", "window"), default="inner")
    p.add_argument("--threads", type=int, default=0,
                   help="OpenCV threads (0: OpenCV's default, every core); 1 for timings "
                        "taken beside other runs")
    args = p.parse_args()

    if not hasattr(cv2, "HOGDescriptor_getDefaultPeopleDetector"):
        raise SystemExit(f"OpenCV {cv2.__version__} has no HOG people detector (OpenCV 5 "
                         "dropped it); run this script with OpenCV 4, see its docstring")
    ann = json.loads((args.data / "annotations.json").read_text())
    images = [im for im in ann["images"] if im["split"] == args.split]
    if not images:
        raise SystemExit(f"{args.data}: no images in split {args.split!r}")
    if args.threads > 0:
        cv2.setNumThreads(args.threads)
    hog = cv2.HOGDescriptor()
    hog.setSVMDetector(cv2.HOGDescriptor_getDefaultPeopleDetector())
    results = []
    start = time.perf_counter()
    for k, im in enumerate(images):
        bgr = cv2.imread(str(args.data / im["modalities"]["rgb"]), cv2.IMREAD_COLOR)
        if bgr is None:
            raise SystemExit(f"{args.data / im['modalities']['rgb']}: cannot read")
        big = cv2.resize(bgr, None, fx=args.upscale, fy=args.upscale,
                         interpolation=cv2.INTER_LINEAR)
        rects, weights = hog.detectMultiScale(big, hitThreshold=args.hit_threshold,
                                              winStride=(8, 8), padding=(8, 8), scale=1.05,
                                              groupThreshold=0)
        if len(rects):
            r = np.asarray(rects, np.float64) / args.upscale
            boxes = np.concatenate([r[:, :2], r[:, :2] + r[:, 2:]], axis=1)
            if args.box == "inner":
                w, h = r[:, 2:3], r[:, 3:4]
                boxes += np.concatenate([0.1875 * w, 0.125 * h, -0.1875 * w, -0.125 * h], 1)
            scores = np.asarray(weights, np.float64).reshape(-1)
            for i in nms(boxes, scores, 0.3, 100):
                x1, y1, x2, y2 = boxes[i]
                results.append({"image_id": im["id"], "category_id": 1,
                                "bbox": [x1, y1, x2 - x1, y2 - y1], "score": float(scores[i])})
        if (k + 1) % 20 == 0 or k + 1 == len(images):
            print(f"{k + 1}/{len(images)} frames, {time.perf_counter() - start:.0f} s",
                  flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results))
    print(f"{len(results)} detections on {len(images)} frames -> {args.out} "
          f"({(time.perf_counter() - start) / len(images):.2f} s per frame)")


if __name__ == "__main__":
    main()
