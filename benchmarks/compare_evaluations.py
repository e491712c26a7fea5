"""Compare two ``adafuse evaluate --out`` reports number by number.

Every number under ``methods`` (AP, VOC07/101-point AP, COCO AP, LAMR, EER, recall,
precision/F1, counts, per condition and per size, mean gate weights): how many there are, how
many differ, the largest difference, and which fields differ. For checking that a change to
the evaluation's code path gives the same results, e.g. a report written at an older commit
against one written now on the same runs and frames::

    python benchmarks/compare_evaluations.py old.json new.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any


def numbers(tree: Any, path: tuple[str, ...] = ()) -> dict[tuple[str, ...], float]:
    """Every int or float leaf of a JSON tree by its key path (booleans excluded)."""
    if isinstance(tree, dict):
        out: dict[tuple[str, ...], float] = {}
        for k, v in tree.items():
            out.update(numbers(v, (*path, str(k))))
        return out
    if isinstance(tree, int | float) and not isinstance(tree, bool):
        return {path: float(tree)}
    return {}


def _read(path: str) -> dict:
    p = Path(path)
    try:
        report = json.loads(p.read_text())
    except (OSError, ValueError) as exc:
        sys.exit(f"error: {p}: cannot read a JSON report ({exc})")
    if not isinstance(report, dict) or "methods" not in report:
        sys.exit(f"error: {p}: not an adafuse evaluate --out report (no 'methods')")
    return report


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("first", help="a report (adafuse evaluate --out FILE.json)")
    ap.add_argument("second", help="the report to compare it with")
    ap.add_argument("--show", type=int, default=10, help="largest differences listed (10)")
    args = ap.parse_args(argv)
    a, b = numbers(_read(args.first)["methods"]), numbers(_read(args.second)["methods"])
    only = sorted(set(a) ^ set(b))
    common = sorted(set(a) & set(b))

    def diff(k: tuple[str, ...]) -> float:
        x, y = a[k], b[k]
        if math.isnan(x) and math.isnan(y):
            return 0.0
        return abs(x - y) if not (math.isnan(x) or math.isnan(y)) else math.inf

    differ = [k for k in common if diff(k) > 0]
    print(f"{len(common)} numbers in both reports, {len(only)} in one only, "
          f"{len(differ)} differ")
    if differ:
        worst = max(diff(k) for k in differ)
        fields = sorted({k[-1] for k in differ})
        print(f"largest difference {worst:.3g}; fields that differ: {', '.join(fields)}")
        for k in sorted(differ, key=diff, reverse=True)[:args.show]:
            print(f"  {'/'.join(k)}: {a[k]!r} vs {b[k]!r}")
    for k in only[:args.show]:
        print(f"  only in {'first' if k in a else 'second'}: {'/'.join(k)}")


if __name__ == "__main__":
    main()
