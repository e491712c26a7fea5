"""The paper's Table I (RGB-D People) and Table III (InOutDoor) beside this project's figures
on their InOutDoor-Sim counterparts, read off finished `adafuse benchmark` folders.

Table I: one benchmark folder per dataset seed of the hallway preset with the depth, flow and
RGB experts (``--modalities depth,flow,rgb``), optionally each seed's RGB-D benchmark on the
same experts (``--rgbd``, same order); the paper's rows first, in its order, then the rows the
paper does not have. Our columns: AP at IoU 0.6 on every seed, the mean and sample standard
deviation over the seeds, and the means of recall and EER at IoU 0.6 and of EER at IoU 0.4
(the paper's Table II gives EER at 0.4 for its depth expert).

Table III: benchmark folders on the default preset (e.g. the demo's and a GoogLeNet one);
every architecture of every folder gets a column of AP / recall at IoU 0.6.

    python benchmarks/paper_tables.py table1 bench/hallway-s0 bench/hallway-s1 bench/hallway-s2 \\
        --rgbd bench/hallway-s0-rgbd bench/hallway-s1-rgbd bench/hallway-s2-rgbd
    python benchmarks/paper_tables.py table3 demo/benchmark bench/googlenet

The paper's figures are typed in from its tables (the seed paper in ../shared/seed/), as a
reference to read ours against; nothing here is a target.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

from dataset_seeds import mean_std

# (paper's input, paper's method, our input, our method, AP, recall, EER) at IoU 0.6
PAPER_TABLE_I = [
    ("Depth", "CifarNet", "D", "expert", 78.0, 88.0, 84.5),
    ("RGB", "CifarNet", "RGB", "expert", 66.5, 73.0, 71.8),
    ("OF", "CifarNet", "OF", "expert", 52.9, 58.2, 58.0),
    ("D-OF", "CifarNet average", "D-OF", "average", 69.3, 34.2, 78.6),
    ("D-OF", "CifarNet late fusion", "D-OF", "late fusion", 78.6, 86.0, 83.7),
    ("D-OF", "CifarNet MoDE", "D-OF", "MoDE", 78.1, 88.5, 86.0),
    ("RGB-D-OF", "CifarNet average", "D-OF-RGB", "average", 77.0, 83.8, 79.2),
    ("RGB-D-OF", "CifarNet late fusion", "D-OF-RGB", "late fusion", 88.0, 88.4, 88.2),
    ("RGB-D-OF", "CifarNet MoDE", "D-OF-RGB", "MoDE", 88.6, 90.0, 89.3),
]
PAPER_DEPTH_EER_IOU_04 = 93.7  # Table II: CifarNet on depth, EER at IoU 0.4

# (our input, our method) -> (paper's GoogLeNet-xxs AP, recall), (paper's CifarNet AP, recall)
PAPER_TABLE_III = {
    ("RGB", "expert"): ((70.0, 79.6), (55.3, 62.9)),
    ("D", "expert"): ((71.6, 78.9), None),
    ("RGB-D", "average"): ((71.1, 73.9), None),
    ("RGB-D", "channel fusion"): ((71.0, 79.4), None),
    ("RGB-D", "switching"): ((71.0, 73.9), None),
    ("RGB-D", "late fusion"): ((72.0, 76.3), None),
    ("RGB-D", "MoDE"): ((80.4, 81.1), None),
}


def load_results(folder: Path) -> dict:
    """A finished benchmark folder's results.json; exits with a message naming the folder."""
    path = folder / "results.json"
    if not path.is_file():
        sys.exit(f"{folder}: no results.json (not a finished `adafuse benchmark` folder)")
    try:
        results = json.loads(path.read_text())
        rows = results["rows"]
    except (ValueError, KeyError, TypeError) as exc:
        sys.exit(f"{path}: not a benchmark's results.json ({exc!r})")
    return {"rows": rows}


def metric(row: dict, name: str, iou: str = "iou_0.6") -> float | None:
    """The row's metric (``ap``, ``recall`` or ``eer``) over all frames, in percent."""
    cell = row["metrics"].get(iou, {}).get("all", {}).get(name)
    return None if cell is None or cell.get("mean") is None else 100 * cell["mean"]


def keyed_rows(results: dict, arch: str | None = None) -> dict[tuple[str, str], dict]:
    """{(input, method): row} of one architecture (the first one met when None)."""
    rows = results["rows"]
    if arch is None and rows:
        arch = rows[0]["arch"]
    return {(r["input"], r["method"]): r for r in rows if r["arch"] == arch}


def _mean(values: list[float | None]) -> str:
    known = [v for v in values if v is not None]
    return f"{statistics.mean(known):.1f}" if len(known) == len(values) and known else "n/a"


def table_one(seeds: list[dict], names: list[str], rgbd: list[dict] | None = None
              ) -> list[str]:
    """Markdown lines of Table I: the paper's rows, then ours that it has not (switching, and
    RGB-D from ``rgbd``, one result per seed in the same order); ``names`` head the seeds'
    columns."""
    if len(names) != len(seeds):
        raise ValueError(f"{len(names)} names for {len(seeds)} seeds")
    per_seed = [keyed_rows(r) for r in seeds]
    if rgbd is not None:
        if len(rgbd) != len(seeds):
            raise ValueError(f"{len(rgbd)} RGB-D folders for {len(seeds)} seeds")
        for rows, extra in zip(per_seed, rgbd, strict=True):
            rows.update({k: v for k, v in keyed_rows(extra).items() if k[0] == "RGB-D"})
    head = ["input", "method", "paper AP / recall", "paper EER", *names, "AP mean ± sd",
            "recall", "EER", "EER @0.4"]
    lines = ["| " + " | ".join(head) + " |", "|---|---|---|---:|" + "---:|" * (len(names) + 4)]

    def ours(key: tuple[str, str]) -> list[str]:
        rows = [s.get(key) for s in per_seed]
        if any(r is None for r in rows):
            return ["n/a"] * (len(names) + 4)
        aps = [metric(r, "ap") for r in rows]
        cells = [f"{v:.1f}" if v is not None else "n/a" for v in aps]
        return [*cells, mean_std([v for v in aps if v is not None]),
                _mean([metric(r, "recall") for r in rows]), _mean([metric(r, "eer") for r in rows]),
                _mean([metric(r, "eer", "iou_0.4") for r in rows])]

    for p_in, p_method, o_in, o_method, ap, recall, eer in PAPER_TABLE_I:
        paper_eer = f"{eer:.1f}" + (f" ({PAPER_DEPTH_EER_IOU_04:.1f} @0.4)" if o_in == "D" else "")
        lines.append("| " + " | ".join([p_in, p_method, f"{ap:.1f} / {recall:.1f}", paper_eer,
                                        *ours((o_in, o_method))]) + " |")
    in_paper = {(row[2], row[3]) for row in PAPER_TABLE_I}
    for key in per_seed[0]:
        if key not in in_paper and all(key in s for s in per_seed):
            label = "RGB-D-OF" if key[0] == "D-OF-RGB" else key[0]
            lines.append("| " + " | ".join([label, key[1], "", "", *ours(key)]) + " |")
    return lines


def table_three(benches: list[tuple[str, dict]]) -> list[str]:
    """Markdown lines of Table III: the paper's GoogLeNet-xxs and CifarNet columns, then AP /
    recall at IoU 0.6 of every architecture of every named benchmark."""
    columns: list[tuple[str, dict[tuple[str, str], dict]]] = []
    for name, results in benches:
        archs = list(dict.fromkeys(r["arch"] for r in results["rows"]))
        columns += [(f"{arch} ({name})" if len(benches) > 1 else arch,
                     keyed_rows(results, arch)) for arch in archs]
    head = ["input", "method", "paper GoogLeNet-xxs", "paper CifarNet",
            *[c[0] for c in columns]]
    lines = ["| " + " | ".join(head) + " |", "|---|---|" + "---|" * (len(head) - 2)]
    keys = list(PAPER_TABLE_III) + [k for _, rows in columns for k in rows
                                    if k not in PAPER_TABLE_III]
    for key in dict.fromkeys(keys):
        google, cifar = PAPER_TABLE_III.get(key, (None, None))
        cells = []
        for _, rows in columns:
            row = rows.get(key)
            ap, recall = (metric(row, "ap"), metric(row, "recall")) if row else (None, None)
            cells.append(f"{ap:.1f} / {recall:.1f}" if ap is not None and recall is not None
                         else "")
        paper = [f"{v[0]:.1f} / {v[1]:.1f}" if v else "" for v in (google, cifar)]
        lines.append("| " + " | ".join([*key, *paper, *cells]) + " |")
    return lines


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="table", required=True)
    one = sub.add_parser("table1", help="Table I (and Table II's EER at 0.4) on hallway seeds")
    one.add_argument("benches", nargs="+", type=Path,
                     help="one depth,flow,rgb benchmark folder per dataset seed")
    one.add_argument("--rgbd", nargs="+", type=Path, default=None,
                     help="each seed's RGB-D benchmark folder, in the same order")
    three = sub.add_parser("table3", help="Table III on the default preset")
    three.add_argument("benches", nargs="+", type=Path, help="finished benchmark folders")
    args = p.parse_args(argv)
    if args.table == "table1":
        rgbd = [load_results(b) for b in args.rgbd] if args.rgbd else None
        if rgbd is not None and len(rgbd) != len(args.benches):
            sys.exit(f"--rgbd: {len(rgbd)} folders for {len(args.benches)} benchmark folders")
        lines = table_one([load_results(b) for b in args.benches],
                          [b.name for b in args.benches], rgbd)
        title = ("Table I: the paper on RGB-D People, ours on the hallway preset (AP at IoU "
                 "0.6 in percent; recall and EER are means over the seeds)")
    else:
        lines = table_three([(b.name, load_results(b)) for b in args.benches])
        title = ("Table III: the paper on InOutDoor, ours on InOutDoor-Sim's default preset "
                 "(AP / recall at IoU 0.6 in percent)")
    print("\n".join([title, "", *lines]))


if __name__ == "__main__":
    main()
