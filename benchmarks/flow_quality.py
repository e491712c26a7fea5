"""How well each optical-flow method separates walking people from the background, per condition.

    .venv/bin/python benchmarks/flow_quality.py DATA [--split train] [--every 3]

No network is trained: for frame pairs of one split (the previous kept frame of a sequence and
the current one, as the loader pairs them), every method of `adafuse.data.flow.FLOW_METHODS`
that runs here (and any named with ``--methods``) computes flow, and for every counted walking
person of the current frame and for background boxes of the same size drawn where no person
is, the 90th percentile of the flow magnitude inside the box is taken. The figures printed:

* ``AUC``: the probability that a walking person's box has the larger value than a background
  box of the same frame (0.5: flow tells them apart no better than chance);
* ``person`` and ``background``: the median of those values in pixels;
* ``inside``: where the flow lies, the median over walking people of the share of the flow
  magnitude summed over the person's box grown by half its width and height on each side that
  falls inside the box itself (0.25 for flow spread evenly over the grown box; 1.0: all of
  it on the person's current box). Flow computed from the previous frame to the current one
  lies where the person *was*; a method whose flow lies where they are now scores higher.

Standing people are left out (their flow is zero whatever the method). Meant for the train or
val split, so that choosing a method never looks at test frames. Nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import time
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from adafuse.data.flow import FLOW_METHODS, brox_available, compute_flow


def _grey_pair(a: np.ndarray, b: np.ndarray, stretch: bool, sigma: float):
    """Grey versions of two BGR frames; ``stretch``: one gain for both, so that their joint 99th
    percentile maps to 255 (dark frames use the whole range); ``sigma``: Gaussian blur."""
    pa = cv2.cvtColor(a, cv2.COLOR_BGR2GRAY).astype(np.float32)
    pb = cv2.cvtColor(b, cv2.COLOR_BGR2GRAY).astype(np.float32)
    if stretch:
        gain = 255.0 / max(np.percentile(np.concatenate((pa.ravel(), pb.ravel())), 99), 1.0)
        pa, pb = pa * gain, pb * gain
    if sigma > 0:
        pa = cv2.GaussianBlur(pa, (0, 0), sigma)
        pb = cv2.GaussianBlur(pb, (0, 0), sigma)
    return (np.clip(pa, 0, 255).astype(np.uint8), np.clip(pb, 0, 255).astype(np.uint8))


def _dis(stretch: bool, sigma: float, alpha: float = 20.0, iterations: int = 5):
    """DIS, preset MEDIUM; ``alpha`` and ``iterations``: its variational refinement's
    smoothness weight and iteration count (OpenCV's defaults 20 and 5)."""
    def flow(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        pa, pb = _grey_pair(a, b, stretch, sigma)
        dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
        dis.setVariationalRefinementAlpha(alpha)
        dis.setVariationalRefinementIterations(iterations)
        return dis.calc(pa, pb, None)
    return flow


def _farneback_current(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Farneback from the current frame to the previous one, negated: the motion that brought
    each pixel of the *current* frame where it is, so flow lies on the current silhouette
    (the library's Farneback parameters, the frames swapped)."""
    return -compute_flow(b, a, "farneback")


# Variants tried beside the library's methods (not part of adafuse; the chosen one is added
# to adafuse.data.flow once measured).
VARIANTS = {
    "dis-blur1.5": _dis(False, 1.5),
    "dis-stretch": _dis(True, 0.0),
    "dis-stretch-blur1.5": _dis(True, 1.5),
    "dis-smooth": _dis(False, 0.0, alpha=60.0, iterations=10),
    "farneback-current": _farneback_current,
}


def box_statistic(magnitude: np.ndarray, box: tuple[int, int, int, int]) -> float:
    """90th percentile of ``magnitude`` (H, W) inside the ``(x0, y0, x1, y1)`` pixel box."""
    x0, y0, x1, y1 = box
    patch = magnitude[y0:y1, x0:x1]
    return float(np.percentile(patch, 90)) if patch.size else 0.0


def inside_share(magnitude: np.ndarray, box: tuple[int, int, int, int]) -> float:
    """Share of ``magnitude`` summed over ``box`` grown by half its size on each side (clipped
    to the image) that lies inside ``box`` (``x0, y0, x1, y1`` pixels); NaN without flow."""
    x0, y0, x1, y1 = box
    w, h = x1 - x0, y1 - y0
    height, width = magnitude.shape
    grown = magnitude[max(0, y0 - h // 2):min(height, y1 + h // 2),
                      max(0, x0 - w // 2):min(width, x1 + w // 2)].sum()
    inside = magnitude[y0:y1, x0:x1].sum()
    return float(inside / grown) if grown > 0 else float("nan")


def background_boxes(rng: np.random.Generator, occupied: np.ndarray, w: int, h: int,
                     count: int) -> list[tuple[int, int, int, int]]:
    """Up to ``count`` boxes of size (w, h) that overlap no occupied pixel (H, W bool)."""
    height, width = occupied.shape
    boxes = []
    for _ in range(20 * count):
        if len(boxes) == count or w >= width or h >= height:
            break
        x0 = int(rng.integers(0, width - w))
        y0 = int(rng.integers(0, height - h))
        if not occupied[y0:y0 + h, x0:x0 + w].any():
            boxes.append((x0, y0, x0 + w, y0 + h))
    return boxes


def auc(positives: list[float], negatives: list[float]) -> float:
    """P(positive > negative) + 0.5 P(tie), over all pairs."""
    if not positives or not negatives:
        return float("nan")
    p = np.asarray(positives)[:, None]
    n = np.asarray(negatives)[None, :]
    return float((p > n).mean() + 0.5 * (p == n).mean())


def frame_pairs(data: Path, split: str, every: int) -> list[tuple[dict, dict, list[dict]]]:
    """(previous image, current image, current annotations) for every ``every``-th pair."""
    ann = json.loads((data / "annotations.json").read_text())
    by_image = defaultdict(list)
    for a in ann["annotations"]:
        by_image[a["image_id"]].append(a)
    by_sequence = defaultdict(list)
    for img in ann["images"]:
        if img["split"] == split:
            by_sequence[img["sequence"]].append(img)
    pairs = []
    for images in by_sequence.values():
        images.sort(key=lambda im: im["frame_index"])
        for prev, curr in zip(images, images[1:], strict=False):
            pairs.append((prev, curr, by_image[curr["id"]]))
    return pairs[::every]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data", type=Path, help="dataset folder (adafuse synth's OUT)")
    parser.add_argument("--split", default="train", help="split to read (default: train)")
    parser.add_argument("--every", type=int, default=3, help="use every n-th frame pair")
    parser.add_argument("--methods", default=None,
                        help="comma-separated flow methods (default: those that run here)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the background boxes")
    args = parser.parse_args()

    methods = (args.methods.split(",") if args.methods else
               [m for m in FLOW_METHODS if m != "auto" and (m != "brox" or brox_available())]
               + list(VARIANTS))
    pairs = frame_pairs(args.data, args.split, args.every)
    if not pairs:
        raise SystemExit(f"{args.data}: no frame pairs in split {args.split!r}")
    # method -> condition -> ("person" | "background") -> values
    values: dict = {m: defaultdict(lambda: defaultdict(list)) for m in methods}
    seconds = defaultdict(float)
    rng = np.random.default_rng(args.seed)
    for prev, curr, people in tqdm(pairs, desc="frame pairs"):
        a = cv2.imread(str(args.data / prev["file_name"]), cv2.IMREAD_COLOR)
        b = cv2.imread(str(args.data / curr["file_name"]), cv2.IMREAD_COLOR)
        occupied = np.zeros(b.shape[:2], bool)
        for p in people:
            x, y, w, h = (int(round(v)) for v in p["bbox"])
            occupied[max(0, y - h // 4):y + h + h // 4, max(0, x - w // 4):x + w + w // 4] = True
        walking = [p for p in people if p.get("walking") and not p.get("ignore")]
        boxes = []
        for p in walking:
            x, y, w, h = (int(round(v)) for v in p["bbox"])
            boxes.append(((x, y, x + w, y + h),
                          background_boxes(rng, occupied, max(w, 2), max(h, 2), 4)))
        condition = curr["conditions"]["label"]
        for method in methods:
            start = time.perf_counter()
            flow = (VARIANTS[method](a, b) if method in VARIANTS
                    else compute_flow(a, b, method))
            seconds[method] += time.perf_counter() - start
            magnitude = np.hypot(flow[..., 0], flow[..., 1])
            for box, negatives in boxes:
                for key in (condition, "all"):
                    values[method][key]["person"].append(box_statistic(magnitude, box))
                    values[method][key]["inside"].append(inside_share(magnitude, box))
                    values[method][key]["background"].extend(
                        box_statistic(magnitude, n) for n in negatives)

    conditions = sorted({c for m in methods for c in values[m]} - {"all"}) + ["all"]
    print(f"{args.data} split {args.split}: {len(pairs)} frame pairs, walking people and "
          "background boxes; 90th-percentile flow magnitude in a box (px)")
    print("| method | ms per pair | " + " | ".join(f"{c} AUC" for c in conditions)
          + " | person px (all) | background px (all) | inside (all) |")
    print("|---|---:|" + "---:|" * len(conditions) + "---:|---:|---:|")
    for method in methods:
        v = values[method]
        cells = [f"{auc(v[c]['person'], v[c]['background']):.3f}" for c in conditions]
        print(f"| {method} | {1000 * seconds[method] / len(pairs):.0f} | " + " | ".join(cells)
              + f" | {np.median(v['all']['person']):.2f} | "
              f"{np.median(v['all']['background']):.2f} | "
              f"{np.nanmedian(v['all']['inside']):.3f} |")


if __name__ == "__main__":
    main()
