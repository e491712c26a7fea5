"""Finding people against placing their boxes: AP at IoU 0.4, 0.5 and 0.6 and the mean IoU of
the true positives, per method, from evaluation files.

    .venv/bin/python benchmarks/box_quality.py EVAL.json [EVAL.json ...] [--methods m1,m2]

EVAL.json is what `adafuse evaluate --out` or `adafuse benchmark` (its ``eval/`` folder) wrote.
A detector whose AP falls fast from IoU 0.4 to 0.6 while its AP at 0.4 is high finds people
and places their boxes loosely; the mean IoU of its true positives at IoU 0.4 (over every
counted person it found) says by how much. Nothing is computed again: the figures are the
evaluation's own, over all conditions of its split.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

THRESHOLDS = ("0.4", "0.5", "0.6")


def rows(path: Path, methods: list[str] | None) -> list[tuple[str, list[float], float]]:
    """(method, AP at each of `THRESHOLDS` in percent, mean IoU of the TPs at IoU 0.4) of one
    evaluation file; SystemExit naming the file when it is not one."""
    try:
        report = json.loads(path.read_text())
        found = report["methods"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        sys.exit(f"{path}: not an adafuse evaluation file ({type(exc).__name__}: {exc})")
    names = methods or list(found)
    missing = [m for m in names if m not in found]
    if missing:
        sys.exit(f"{path}: no method {', '.join(missing)}; it has {', '.join(found)}")
    out = []
    for name in names:
        at = {t: found[name][f"iou_{t}"]["all"] for t in THRESHOLDS}
        out.append((name, [100.0 * at[t]["ap"] for t in THRESHOLDS], at["0.4"]["mean_iou_tp"]))
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("evaluations", nargs="+", type=Path, metavar="EVAL.json")
    p.add_argument("--methods", type=lambda s: [m for m in s.split(",") if m], default=None,
                   help="comma-separated methods to print (default: every method of each file)")
    args = p.parse_args(argv)
    table = [(path, rows(path, args.methods)) for path in args.evaluations]  # every file read
    print(f"{'file':42s} {'method':22s} " + " ".join(f"AP@{t:>4s}" for t in THRESHOLDS)
          + "  mean IoU of TPs @0.4")
    for path, found in table:
        for name, aps, iou in found:
            print(f"{path.name[:42]:42s} {name[:22]:22s} "
                  + " ".join(f"{a:7.1f}" for a in aps) + f"  {iou:.3f}")


if __name__ == "__main__":
    main()
