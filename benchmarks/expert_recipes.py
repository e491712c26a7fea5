"""Stage-1 recipe ablation: the default recipe, the paper's, and the default with one change
undone at a time, trained with the same steps on the same data; test AP for each.

    .venv/bin/adafuse synth --out data/sim --quiet
    .venv/bin/python benchmarks/expert_recipes.py --data data/sim --out runs/recipes \\
        --modality rgb --scale 0.5 --iters 2000

Every variant is one `adafuse train-expert` run (``--jobs`` at a time, the cores shared out);
finished runs are reused. Prints a table (AP / recall at IoU 0.6 and 0.4, mean IoU of the true
positives, AP per condition at 0.6, training images per second) and writes OUT/results.json.
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from expert_runs import add_run_options, threads_per_run, train_expert_run

# name -> train-expert options (on top of --data, --modality, --iters, --scale).
VARIANTS: dict[str, list[str]] = {
    "default": ["--recipe", "default"],
    "paper": ["--recipe", "paper"],
    # The default with RoI max pooling (the paper's pooling; the default recipe until RoI Align
    # measured better). The rows after it undo one more part of that max-pooling default,
    # as docs/results.md measured them.
    "max-pooling": ["--recipe", "default", "--arch", "cifarnet-bn"],
    "no-normalisation": ["--recipe", "default", "--arch", "cifarnet",
                         "--first-conv-lr-mult", str(1 / 64)],  # Adam: undo conv1's 1/64 init
    "sgd": ["--recipe", "default", "--arch", "cifarnet-bn", "--optimizer", "sgd", "--lr", "0.01",
            "--weight-decay", "0.0001"],
    "constant-lr": ["--recipe", "default", "--arch", "cifarnet-bn", "--lr-schedule", "step",
                    "--warmup-iters", "0"],
    "64-regions": ["--recipe", "default", "--arch", "cifarnet-bn", "--regions-per-image", "64"],
    "no-hard-negatives": ["--recipe", "default", "--arch", "cifarnet-bn",
                          "--hard-negative-fraction", "0"],
    "no-augmentation": ["--recipe", "default", "--arch", "cifarnet-bn", "--no-augment"],
}


def train(name: str, args: argparse.Namespace, threads: int) -> dict:
    return train_expert_run(args.out / f"{args.modality}-{name}", [
        "--data", str(args.data), "--modality", args.modality, "--iters", str(args.iters),
        "--scale", str(args.scale), "--val-every", str(args.iters), *VARIANTS[name]], threads)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, type=Path, help="dataset folder")
    p.add_argument("--out", required=True, type=Path, help="output folder (reused)")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    add_run_options(p)
    args = p.parse_args()

    start = time.perf_counter()
    threads = threads_per_run(args)
    with ThreadPoolExecutor(args.jobs) as pool:
        futures = {n: pool.submit(train, n, args, threads) for n in args.variants}
        reports = {n: f.result() for n, f in futures.items()}

    conditions = [k for k in reports[args.variants[0]]["iou_0.6"] if k != "all"]
    print(f"{args.modality}, {args.iters} steps, scale {args.scale}, test split of {args.data} "
          "(percent; per-condition columns: AP at IoU 0.6)")
    print("| variant | AP / recall @0.6 | AP / recall @0.4 | mean IoU of TPs @0.4 | "
          + " | ".join(conditions) + " | train img/s |")
    print("|---|---|---|---:|" + "---:|" * len(conditions) + "---:|")
    for n in args.variants:
        r6, r4 = reports[n]["iou_0.6"], reports[n]["iou_0.4"]
        cells = " | ".join(f"{100 * r6[c]['ap']:.1f}" for c in conditions)
        miou = r4["all"].get("mean_iou_tp")
        print(f"| {n} | {100 * r6['all']['ap']:.1f} / {100 * r6['all']['recall']:.1f} | "
              f"{100 * r4['all']['ap']:.1f} / {100 * r4['all']['recall']:.1f} | "
              f"{'n/a' if miou is None else f'{miou:.2f}'} | {cells} | "
              f"{reports[n]['images_per_second']:.1f} |")
    (args.out / "results.json").write_text(json.dumps(
        {"args": {k: str(v) for k, v in vars(args).items()}, "test": reports}, indent=2) + "\n")
    print(f"({time.perf_counter() - start:.0f} s)")


if __name__ == "__main__":
    main()
