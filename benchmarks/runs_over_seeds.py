"""AP of train-fusion (or train-expert) runs repeated over dataset seeds, side by side.

Each pattern names one run per dataset seed with ``{s}`` for the seed; the script reads each
run's own test evaluation (``test_eval.json``, written at the end of training) and prints a
markdown row per pattern: AP at IoU 0.6 on every seed, the mean and sample standard deviation,
and the mean per condition. `benchmarks/dataset_seeds.py` does the same for whole
`adafuse benchmark` folders.

    python benchmarks/runs_over_seeds.py "runs/stage2-tv/mode-s{s}" "runs/stage2-tv/late-s{s}"
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

from dataset_seeds import CONDITIONS


def test_ap(run: Path, iou: str = "iou_0.6") -> dict[str, float]:
    """The run's AP in percent per condition ("all" included)."""
    path = run / "test_eval.json"
    if not path.is_file():
        sys.exit(f"{run}: no test_eval.json (a finished run without --no-test-eval?)")
    try:
        table = json.loads(path.read_text())[iou]
    except (ValueError, KeyError) as exc:
        sys.exit(f"{path}: not a test evaluation ({exc})")
    return {c: 100 * cell["ap"] for c, cell in table.items()}


def row(pattern: str, seeds: list[int]) -> str:
    aps = [test_ap(Path(pattern.format(s=s))) for s in seeds]
    overall = [a["all"] for a in aps]
    spread = f" ± {statistics.stdev(overall):.1f}" if len(overall) > 1 else ""
    cells = [f"{v:.1f}" for v in overall] + [f"{statistics.mean(overall):.1f}{spread}"]
    cells += [f"{statistics.mean(a[c] for a in aps):.1f}" for c in CONDITIONS]
    return f"| {pattern} | " + " | ".join(cells) + " |"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("patterns", nargs="+", help="run folders with {s} for the seed")
    parser.add_argument("--seeds", default="0,1,2", help="dataset seeds (default: 0,1,2)")
    args = parser.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    for p in args.patterns:
        if "{s}" not in p:
            sys.exit(f"{p}: the pattern needs {{s}} where the seed goes")
    print("| runs | " + " | ".join(f"seed {s}" for s in seeds) + " | mean ± std | "
          + " | ".join(CONDITIONS) + " |")
    print("|---" * (2 + len(seeds) + len(CONDITIONS)) + "|")
    for p in args.patterns:
        print(row(p, seeds))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
