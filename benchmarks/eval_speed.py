"""Evaluation speed: adafuse's metrics against pycocotools' COCOeval on the same detections.

Synthesises (seeded) frames with people-shaped ground truth and a fixed number of detections
per frame (jittered copies of the people with high scores, background boxes with low ones),
then times `adafuse.engine.metrics.average_precision` (matching and every metric, from the
per-frame arrays) and COCOeval's evaluate + accumulate (from already built COCO objects; their
construction is timed apart) at one IoU threshold, and prints both APs (101-point: the same
number where no person is ignored) and the ratio.

    .venv/bin/python benchmarks/eval_speed.py [--frames 10000] [--detections 100] [--iou 0.6]
        [--people 4] [--ignored 0.0] [--seed 0] [--coco-thresholds one|coco]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import time

import numpy as np

from adafuse.engine.matching import ImageResult
from adafuse.engine.metrics import COCO_IOU_THRESHOLDS, average_precision, coco_objects


def synthesize(frames: int, detections: int, people: float, ignored: float,
               seed: int) -> list[ImageResult]:
    """``frames`` 640x480 frames: Poisson(``people``) people 40-300 px tall, aspect 0.35-0.45,
    a fraction ``ignored`` of them ignored; ``detections`` boxes each: up to two jittered
    copies per person (score U(0.3, 1)), the rest anywhere (score U(0, 0.7))."""
    rng = np.random.default_rng(seed)
    images = []
    for _ in range(frames):
        m = int(min(rng.poisson(people), detections // 2))
        h = rng.uniform(40, 300, m)
        w = h * rng.uniform(0.35, 0.45, m)
        x, y = rng.uniform(0, 640 - w), rng.uniform(0, 480 - h)
        gt = np.stack([x, y, x + w, y + h], axis=1)
        hits = gt[rng.integers(0, m, 2 * m)] if m else np.zeros((0, 4))
        size = np.concatenate([hits[:, 2:] - hits[:, :2]] * 2, axis=1)
        hits = hits + rng.normal(0, 0.08, hits.shape) * size
        n_bg = detections - len(hits)
        bh = rng.uniform(40, 300, n_bg)
        bw = bh * rng.uniform(0.3, 0.5, n_bg)
        bx, by = rng.uniform(0, 640 - bw), rng.uniform(0, 480 - bh)
        background = np.stack([bx, by, bx + bw, by + bh], axis=1)
        boxes = np.concatenate([hits, background])
        boxes[:, 2:] = np.maximum(boxes[:, 2:], boxes[:, :2] + 1)  # jitter kept boxes valid
        scores = np.concatenate([rng.uniform(0.3, 1.0, len(hits)), rng.uniform(0, 0.7, n_bg)])
        images.append(ImageResult(boxes, scores, gt, rng.random(m) < ignored))
    return images


def time_adafuse(images: list[ImageResult], iou: float) -> tuple[float, float]:
    start = time.perf_counter()
    r = average_precision(images, iou, interpolation="101-point")
    return time.perf_counter() - start, r.ap


def time_coco(images: list[ImageResult], thresholds: list[float],
              iou: float) -> tuple[float, float, float]:
    """(seconds building the COCO objects, seconds of evaluate + accumulate, AP at ``iou``)."""
    from pycocotools.cocoeval import COCOeval

    start = time.perf_counter()
    gt, res = coco_objects(images)
    prepared = time.perf_counter()
    ev = COCOeval(gt, res, "bbox")
    ev.params.iouThrs = np.asarray(thresholds)
    ev.params.maxDets = [max(100, max(len(im.det_scores) for im in images))]
    ev.params.areaRng, ev.params.areaRngLbl = [[0.0, 1e5**2]], ["all"]
    with contextlib.redirect_stdout(io.StringIO()):
        ev.evaluate()
        ev.accumulate()
    done = time.perf_counter()
    row = int(np.argmin(np.abs(np.asarray(thresholds) - iou)))
    return prepared - start, done - prepared, float(ev.eval["precision"][row, :, 0, 0, 0].mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=10_000)
    parser.add_argument("--detections", type=int, default=100, help="per frame")
    parser.add_argument("--people", type=float, default=4.0, help="mean people per frame")
    parser.add_argument("--ignored", type=float, default=0.0, help="fraction ignored")
    parser.add_argument("--iou", type=float, default=0.6)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--coco-thresholds", choices=("one", "coco"), default="one",
                        help="COCOeval at --iou only, or at its 10 thresholds 0.50:0.95")
    args = parser.parse_args()

    start = time.perf_counter()
    average_precision(synthesize(2, 3, 1, 0, 0))  # numba: compile, or load its disk cache
    warm = time.perf_counter() - start
    images = synthesize(args.frames, args.detections, args.people, args.ignored, args.seed)
    n_det = sum(len(im.det_scores) for im in images)
    n_gt = sum(len(im.gt_ignore) for im in images)
    n_ign = sum(int(im.gt_ignore.sum()) for im in images)
    ours_s, ours_ap = time_adafuse(images, args.iou)
    thresholds = [args.iou] if args.coco_thresholds == "one" else list(COCO_IOU_THRESHOLDS)
    prep_s, coco_s, coco_ap = time_coco(images, thresholds, args.iou)

    print(f"{args.frames} frames x {args.detections} detections ({n_det} in all), {n_gt} "
          f"people ({n_ign} ignored), seed {args.seed}, IoU {args.iou}")
    print(f"{'evaluator':58s} {'seconds':>8s} {'AP (101-point)':>15s}")
    print(f"{'adafuse metrics: matching + all metrics':58s} {ours_s:8.2f} {ours_ap:15.6f}")
    print(f"{f'pycocotools COCOeval evaluate + accumulate ({len(thresholds)} IoU)':58s} "
          f"{coco_s:8.2f} {coco_ap:15.6f}")
    print(f"{'pycocotools building COCO objects (not in the ratio)':58s} {prep_s:8.2f}")
    print(f"{'adafuse first call (numba compile or cache load)':58s} {warm:8.2f}")
    print(f"ratio COCOeval / adafuse: {coco_s / ours_s:.1f}x")


if __name__ == "__main__":
    main()
