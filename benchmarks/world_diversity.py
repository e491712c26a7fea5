"""Does world diversity make the RGB expert transfer? Train it on the first N training worlds of
one InOutDoor-Sim dataset (same steps, same val and test worlds) and print test AP for each N.

    .venv/bin/adafuse synth --out data/sim --quiet
    .venv/bin/python benchmarks/world_diversity.py --data data/sim --out runs/diversity \
        [--recipe paper] [--scale 0.5] [--iters 2000]

For each N a view of the dataset is made in OUT/data-wN: symlinks to the dataset's image
folders and an annotations.json without the training frames of the other worlds (the val and
test splits are untouched). Then `adafuse train-expert` runs on it (``--jobs`` at a time, each
process on its share of the cores), and its test_eval.json is read back. Runs that finished are
reused. Prints a table (AP and recall at IoU 0.6 and 0.4, AP per condition); writes
OUT/results.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from expert_runs import add_run_options, threads_per_run, train_expert_run


def make_view(data: Path, view: Path, n_worlds: int) -> int:
    """OUT/data-wN with the first ``n_worlds`` training sequences; returns its training frames."""
    ann = json.loads((data / "annotations.json").read_text())
    train = ann["splits"]["train"]
    if n_worlds > len(train):
        sys.exit(f"{data} has {len(train)} training worlds; cannot keep {n_worlds}")
    keep = set(train[:n_worlds])
    images = [im for im in ann["images"] if im["split"] != "train" or im["sequence"] in keep]
    ids = {im["id"] for im in images}
    ann = {**ann, "images": images,
           "annotations": [a for a in ann["annotations"] if a["image_id"] in ids],
           "splits": {**ann["splits"], "train": train[:n_worlds]}}
    view.mkdir(parents=True, exist_ok=True)
    for folder in ann["modalities"]:
        link = view / ann["modalities"][folder]["folder"]
        if not link.exists():
            link.symlink_to((data / ann["modalities"][folder]["folder"]).resolve())
    (view / "annotations.json").write_text(json.dumps(ann))
    return sum(1 for im in images if im["split"] == "train")


def train(view: Path, run: Path, args: argparse.Namespace, threads: int) -> dict:
    return train_expert_run(run, ["--data", str(view), "--modality", args.modality,
                                  "--recipe", args.recipe, "--iters", str(args.iters),
                                  "--scale", str(args.scale), "--val-every", str(args.iters)],
                            threads)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, type=Path, help="InOutDoor-Sim dataset folder")
    p.add_argument("--out", required=True, type=Path, help="output folder (reused)")
    p.add_argument("--worlds", type=int, nargs="+", default=[2, 6, 16],
                   help="numbers of training worlds to compare")
    p.add_argument("--recipe", default="default", help="train-expert --recipe (its arch)")
    add_run_options(p)
    args = p.parse_args()

    start = time.perf_counter()
    threads = threads_per_run(args)
    views = {n: args.out / f"data-w{n}" for n in args.worlds}
    frames = {n: make_view(args.data, views[n], n) for n in args.worlds}
    with ThreadPoolExecutor(args.jobs) as pool:
        futures = {n: pool.submit(train, views[n], args.out / f"{args.modality}-w{n}", args,
                                  threads) for n in args.worlds}
        reports = {n: f.result() for n, f in futures.items()}

    conditions = [k for k in reports[args.worlds[0]]["iou_0.6"] if k != "all"]
    print(f"{args.modality}, recipe {args.recipe}, {args.iters} steps, scale {args.scale}, "
          f"test split of {args.data} (AP / recall in percent)")
    print("| training worlds | training frames | AP / recall @0.6 | AP / recall @0.4 | "
          + " | ".join(conditions) + " |")
    print("|---:|---:|---|---|" + "---:|" * len(conditions))
    for n in args.worlds:
        r6, r4 = reports[n]["iou_0.6"], reports[n]["iou_0.4"]
        cells = " | ".join(f"{100 * r6[c]['ap']:.1f}" for c in conditions)
        print(f"| {n} | {frames[n]} | {100 * r6['all']['ap']:.1f} / "
              f"{100 * r6['all']['recall']:.1f} | {100 * r4['all']['ap']:.1f} / "
              f"{100 * r4['all']['recall']:.1f} | {cells} |")
    (args.out / "results.json").write_text(json.dumps(
        {"args": {k: str(v) for k, v in vars(args).items()}, "training_frames": frames,
         "test": reports}, indent=2) + "\n")
    print(f"({time.perf_counter() - start:.0f} s; per-condition columns: AP at IoU 0.6)")


if __name__ == "__main__":
    main()
