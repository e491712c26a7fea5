"""`adafuse robustness` reports of several datasets (or expert runs) in one table.

Reads each folder's ``robustness.json`` and prints, per method, P, mPC, rPC, mAll (the mean
over corruptions and missing-sensor cells together) and the missing-sensor APs as mean ± std
over the reports, then mAll and mPC per report, and MoDE's mAll minus every other method's per
report with their mean. Methods are ranked by mean mAll. ``--per-corruption`` adds AP per
corruption (the mean over its severities and the reports) and MoDE's mean gate weights. The
reports must share one grid (corruptions, severities, frames per cell).

    python benchmarks/robustness_datasets.py bench/k3/rob-s0 bench/k3/rob-s1 bench/k3/rob-s2
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from adafuse.core.errors import AdafuseError
from adafuse.engine.robustness_report import combine_reports, rank_by_mall

COLUMNS = ("P", "mPC", "rPC", "mAll", "missing_rgb", "missing_depth", "mean_dropout_rgb",
           "mean_dropout_depth")


def pct(x: float | None) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{100 * x:.1f}"


def read_report(folder: Path) -> dict:
    path = folder / "robustness.json"
    if not path.is_file():
        sys.exit(f"{folder}: no robustness.json (an `adafuse robustness --out` folder?)")
    try:
        return json.loads(path.read_text())
    except ValueError as exc:
        sys.exit(f"{path}: not JSON ({exc})")


def tables(combined: dict, names: list[str], reference: str | None) -> list[str]:
    """The combined tables, methods in the order of ``combined``."""
    cols = [c for c in COLUMNS if any(c in m["mean"] for m in combined.values())]
    lines = [f"over {len(names)} reports (mean ± std):", "",
             "| method | " + " | ".join(cols) + " |", "|---" * (1 + len(cols)) + "|"]
    for label, m in combined.items():
        cells = [pct(m["mean"].get(c)) + ("" if len(names) < 2 or not math.isfinite(
            m["std"].get(c, math.nan)) else f" ± {pct(m['std'][c])}") for c in cols]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines += ["", "per report (mAll / mPC):", "",
              "| method | " + " | ".join(names) + " |", "|---" * (1 + len(names)) + "|"]
    for label, m in combined.items():
        lines.append(f"| {label} | " + " | ".join(
            f"{pct(m['per_report'][n].get('mAll'))} / {pct(m['per_report'][n].get('mPC'))}"
            for n in names) + " |")
    if reference in combined:
        ref = combined[reference]["per_report"]
        lines += ["", f"{reference} mAll minus each method's, per report and their mean:", "",
                  "| method | " + " | ".join(names) + " | mean |",
                  "|---" * (2 + len(names)) + "|"]
        for label, m in combined.items():
            if label != reference:
                gaps = [None if ref[n].get("mAll") is None or m["per_report"][n].get("mAll")
                         is None else ref[n]["mAll"] - m["per_report"][n]["mAll"] for n in names]
                known = [g for g in gaps if g is not None]
                mean = sum(known) / len(known) if len(known) == len(gaps) else None
                lines.append(f"| {label} | " + " | ".join(pct(g) for g in gaps)
                             + f" | {pct(mean)} |")
    return lines


def corruption_table(reports: dict[str, dict], labels: list[str],
                     reference: str | None) -> list[str]:
    """AP per corruption (the mean over its severities, then over the reports) per method, and
    the reference method's mean gate weight on each sensor where the reports hold one."""
    first = next(iter(reports.values()))
    rows = ["clean", *first["meta"]["corruptions"]]
    severities = first["meta"]["severities"]

    def cells(row: str) -> list[str]:
        if row == "clean" or row.startswith("missing_"):
            return [row]
        return [f"{row}@{s}" for s in severities]

    def mean_over(values: list[float | None]) -> float | None:
        return None if not values or any(v is None for v in values) else sum(values) / len(values)

    def ap(label: str, row: str) -> float | None:
        return mean_over([mean_over([r["methods"][label]["ap"].get(c) for c in cells(row)])
                          for r in reports.values()])

    sensors = list(first["methods"].get(reference, {}).get("mean_weights", {}).get("clean", {}))
    lines = ["", "AP per corruption (mean over its severities and the reports"
             + (f"; {reference}'s mean gate weight per sensor" if sensors else "") + "):", "",
             "| corruption | " + " | ".join(labels + [f"w_{s}" for s in sensors]) + " |",
             "|---" * (1 + len(labels) + len(sensors)) + "|"]
    for row in rows:
        weights = [mean_over([mean_over([r["methods"][reference]["mean_weights"].get(c, {})
                                         .get(s) for c in cells(row)])
                              for r in reports.values()]) for s in sensors]
        lines.append(f"| {row} | " + " | ".join(pct(ap(label, row)) for label in labels)
                     + "".join(f" | {'n/a' if w is None else f'{w:.2f}'}" for w in weights)
                     + " |")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folders", nargs="+", type=Path, help="adafuse robustness --out folders")
    parser.add_argument("--reference", default="mode-rgbd",
                        help="the method whose mAll the others are subtracted from "
                             "(default: mode-rgbd)")
    parser.add_argument("--per-corruption", action="store_true",
                        help="also a table of AP per corruption (mean over severities and "
                             "reports) with the reference method's gate weights")
    args = parser.parse_args(argv)
    names = [str(f) for f in args.folders]
    try:
        reports = {str(f): read_report(f) for f in args.folders}
        combined = combine_reports(reports)
        combined = {label: combined[label]
                    for label in rank_by_mall({k: m["mean"] for k, m in combined.items()})}
    except AdafuseError as exc:
        sys.exit(f"error: {exc}")
    lines = tables(combined, names, args.reference)
    if args.per_corruption:
        lines += corruption_table(reports, list(combined), args.reference)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
