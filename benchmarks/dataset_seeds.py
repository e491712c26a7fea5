"""Mean and spread of one benchmark over several datasets (e.g. InOutDoor-Sim seeds 0, 1, 2).

`adafuse benchmark --seeds N` varies the training seed on one dataset; this script puts
finished `adafuse benchmark` folders of *different* datasets side by side (other worlds, train
and test alike), which is the stronger test of a method's lead. It reads each folder's
``results.json`` and prints, per method, the AP at IoU 0.6 on every dataset, the mean and
sample standard deviation over the datasets, the same per condition, and MoDE's margin over
the best single expert and over late fusion on each dataset.

    python benchmarks/dataset_seeds.py runs/bench-s0 runs/bench-s1 runs/bench-s2 \
        --out runs/dataset-seeds.md
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

CONDITIONS = ("bright_indoor", "dark_indoor", "motion_blur", "outdoor", "outdoor_far")


def load_results(folder: Path) -> dict:
    path = folder / "results.json"
    if not path.is_file():
        sys.exit(f"{folder}: no results.json (run `adafuse benchmark --out {folder}` first)")
    try:
        return json.loads(path.read_text())
    except ValueError as exc:
        sys.exit(f"{path}: not JSON ({exc})")


def row_ap(row: dict, condition: str = "all", iou: str = "iou_0.6") -> float | None:
    """The row's AP (mean over its training seeds) in percent, or None where not measured."""
    cell = row["metrics"].get(iou, {}).get(condition, {}).get("ap")
    return None if cell is None or cell.get("mean") is None else 100 * cell["mean"]


def mean_std(values: list[float]) -> str:
    if not values:
        return "n/a"
    if len(values) == 1:
        return f"{values[0]:.1f}"
    return f"{statistics.mean(values):.1f} ± {statistics.stdev(values):.1f}"


def table(results: list[dict], names: list[str]) -> list[str]:
    """Markdown lines: one row per (input, method) found in every folder."""
    keyed = [{(r["input"], r["method"]): r for r in res["rows"]} for res in results]
    order = [k for k in keyed[0] if all(k in kd for kd in keyed[1:])]
    head = ["input", "method", *names, "mean ± std", *CONDITIONS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for key in order:
        rows = [kd[key] for kd in keyed]
        per_data = [row_ap(r) for r in rows]
        cells = [f"{v:.1f}" if v is not None else "n/a" for v in per_data]
        by_cond = [mean_std([v for v in (row_ap(r, c) for r in rows) if v is not None])
                   for c in CONDITIONS]
        lines.append("| " + " | ".join([*key, *cells, mean_std([v for v in per_data
                                                                   if v is not None]),
                                         *by_cond]) + " |")
    return lines


def margins(results: list[dict], names: list[str], inputs: str = "RGB-D") -> list[str]:
    """MoDE minus the best single expert of its inputs and minus late fusion, per dataset."""
    singles = {"RGB-D": ("RGB", "D"), "RGB-D-OF": ("RGB", "D", "OF")}[inputs]
    lines = [f"| {inputs} MoDE minus | " + " | ".join(names) + " | mean ± std |",
             "|" + "---|" * (len(names) + 2)]
    gaps: dict[str, list[float]] = {"best expert": [], "late fusion": [], "average": [],
                                    "channel fusion": []}
    for res in results:
        keyed = {(r["input"], r["method"]): r for r in res["rows"]}
        mode = keyed.get((inputs, "MoDE"))
        if mode is None:
            return []
        experts = [row_ap(keyed[(s, "expert")]) for s in singles if (s, "expert") in keyed]
        gaps["best expert"].append(row_ap(mode) - max(experts))
        for method in ("late fusion", "average", "channel fusion"):
            if (inputs, method) in keyed:
                gaps[method].append(row_ap(mode) - row_ap(keyed[(inputs, method)]))
    for what, values in gaps.items():
        if len(values) == len(results):
            lines.append(f"| {what} | " + " | ".join(f"{v:+.1f}" for v in values)
                         + f" | {mean_std(values)} |")
    return lines


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("benches", nargs="+", type=Path, help="finished benchmark folders")
    p.add_argument("--names", nargs="+", default=None,
                   help="column names of the folders (default: the folder names)")
    p.add_argument("--out", type=Path, default=None, help="also write the tables here (.md)")
    args = p.parse_args()
    names = args.names or [b.name for b in args.benches]
    if len(names) != len(args.benches):
        sys.exit(f"--names: {len(names)} names for {len(args.benches)} folders")
    results = [load_results(b) for b in args.benches]
    lines = ["AP at IoU 0.6 in percent, test split of each dataset:", "",
             *table(results, names), ""]
    for inputs in ("RGB-D", "RGB-D-OF"):
        extra = margins(results, names, inputs)
        if extra:
            lines += [*extra, ""]
    text = "\n".join(lines)
    print(text)
    if args.out:  # a report derived from the folders: rewritten on every run
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
