"""MoDE's gate weights on the people it finds, grouped by a person attribute of the ground truth
(by default ``walking``: does the gate trust optical flow more for walking people than for
standing ones?).

    .venv/bin/python benchmarks/gate_by_person.py BENCH [BENCH ...] [--attribute walking]

For every benchmark folder (``adafuse benchmark``'s OUT: its benchmark.json names the dataset
and image scale, its eval/*.frames.json hold each method's detections with their gate
weights), MoDE and switching (the methods with a gate) and every counted person of the
test split: the highest-scoring detection that overlaps the person at IoU >= ``--iou`` is the
person's detection, and its weights are the gate's trust for that person. Prints, per method
and attribute value, how many people there are, the share found, and the mean weight of each
expert on the found ones. Nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import torch
from torchvision.ops import box_convert, box_iou


def person_weights(bench: Path, attribute: str, iou: float) -> dict[str, dict]:
    """method -> {attribute value -> {"people": n, "found": k, "weights": (k, M) list,
    "modalities": names}} for one benchmark folder."""
    spec = json.loads((bench / "benchmark.json").read_text())
    data = Path(spec["data"]) if Path(spec["data"]).is_absolute() else bench / spec["data"]
    scale = float(spec.get("scale", 1.0))
    ann = json.loads((data / "annotations.json").read_text())
    people = defaultdict(list)  # image id -> [(xyxy box, attribute value)]
    for a in ann["annotations"]:
        if not a.get("ignore", False) and not a.get("iscrowd", 0):
            people[a["image_id"]].append((a["bbox"], a.get(attribute)))
    out: dict[str, dict] = {}
    for group in spec["groups"]:
        frames = json.loads((bench / Path(group["report"]).with_suffix(".frames.json"))
                            .read_text())
        for method, records in frames.items():
            if not method.startswith("mode"):  # the gated methods (switching: mode/switching)
                continue
            stats = out.setdefault(f"seed{group['seed']}/{method}", {})
            for rec in records:
                gt = people.get(rec["image_id"], [])
                if not gt:
                    continue
                boxes = box_convert(torch.tensor([b for b, _ in gt], dtype=torch.float64),
                                    "xywh", "xyxy")
                det = torch.tensor(rec["detections"], dtype=torch.float64).reshape(-1, 5)
                overlap = (box_iou(boxes, det[:, :4] / scale) if len(det)
                           else torch.zeros(len(gt), 0))
                for k, (_, value) in enumerate(gt):
                    s = stats.setdefault(str(value), {"people": 0, "weights": [],
                                                      "modalities": rec["modalities"]})
                    s["people"] += 1
                    hits = torch.nonzero(overlap[k] >= iou).flatten()
                    if len(hits):
                        best = hits[det[hits, 4].argmax()]
                        s["weights"].append(rec["detection_weights"][int(best)])
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("benches", nargs="+", type=Path, help="adafuse benchmark folders")
    parser.add_argument("--attribute", default="walking",
                        help="ground-truth person field to group by (default: walking)")
    parser.add_argument("--iou", type=float, default=0.6, help="IoU that makes a detection "
                        "the person's (default: 0.6, the tables' threshold)")
    args = parser.parse_args()
    for bench in args.benches:
        print(f"{bench} (people grouped by {args.attribute}, IoU {args.iou})")
        for method, groups in person_weights(bench, args.attribute, args.iou).items():
            for value, s in sorted(groups.items()):
                w = torch.tensor(s["weights"]).mean(0).tolist() if s["weights"] else []
                mean = ", ".join(f"g_{m} {x:.2f}" for m, x in zip(s["modalities"], w, strict=False))
                print(f"  {method:22s} {args.attribute}={value:5s} people {s['people']:4d}, "
                      f"found {len(s['weights']) / s['people']:5.1%}: {mean}")


if __name__ == "__main__":
    main()
