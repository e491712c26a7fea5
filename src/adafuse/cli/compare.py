"""each method's AP over datasets and expert runs, and every pair's paired difference with a
95% bootstrap interval

Compare the methods of one or more `adafuse benchmark` folders (one per dataset; each
benchmark's --seeds K gives K expert runs with their fusions): every group is a cell, a
method's figure is its mean AP over the cells with the standard deviation over them, and every
pair of methods gets the mean of its paired AP differences with a 95% interval from a
bootstrap over cells and, within each, over test frames (or whole sequences with
--by-sequence). A difference whose interval excludes 0 is resolved. The expert runs of one
dataset share its worlds: --nested draws the datasets first, then the runs within each, for
an interval that says how another dataset would fall. Over all test frames and
per condition label; --out writes comparison.md and comparison.json (docs/evaluation.md,
"Comparing methods").
"""

from __future__ import annotations

import argparse
from pathlib import Path

from .common import add_command, positive_float, positive_int


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "compare", __doc__)
    p.add_argument("benches", nargs="+", metavar="BENCH_DIR",
                   help="adafuse benchmark output folders (each holds benchmark.json)")
    p.add_argument("--iou", type=positive_float, default=0.6,
                   help="IoU threshold of a match (the paper's 0.6)")
    p.add_argument("--boot", type=positive_int, default=2000, help="bootstrap replicates")
    p.add_argument("--seed", type=int, default=0, help="seed of the bootstrap draws")
    p.add_argument("--by-sequence", action="store_true",
                   help="resample whole test sequences within a cell instead of frames "
                   "(frames of one sequence are not independent; wider intervals)")
    p.add_argument("--nested", action="store_true",
                   help="draw the benchmark folders (datasets) with replacement, then the "
                   "expert runs within each, then the frames: wider intervals when datasets "
                   "differ more than expert runs do (default: every run an independent cell)")
    p.add_argument("--arch", default=None,
                   help="only the groups of this architecture (default: every group)")
    p.add_argument("--reference", default=None, metavar="METHOD",
                   help="end the report with METHOD minus each other method, a row per "
                   "subset, e.g. 'RGB-D late fusion' (default: the first MoDE compared)")
    p.add_argument("--no-conditions", action="store_true",
                   help="all test frames only, not also each condition label")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="write DIR/comparison.md and DIR/comparison.json (never over "
                   "existing ones without --overwrite)")
    p.add_argument("--overwrite", action="store_true", help="replace files in --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from adafuse.core.errors import AdafuseError
    from adafuse.core.files import atomic_write_text, write_json
    from adafuse.engine.comparison import compare_benchmarks, default_reference, format_comparison

    if args.iou > 1:
        raise AdafuseError(f"--iou must be in (0, 1], got {args.iou}")
    out = Path(args.out) if args.out else None
    if out and not args.overwrite:
        for name in ("comparison.md", "comparison.json"):
            if (out / name).exists():
                raise AdafuseError(f"{out / name}: exists; pass --overwrite to replace it")
    comp = compare_benchmarks(args.benches, iou_threshold=args.iou, boot=args.boot,
                              seed=args.seed,
                              unit="sequences" if args.by_sequence else "frames",
                              arch=args.arch, by_condition=not args.no_conditions,
                              nested=args.nested, reference=args.reference,
                              progress=not args.quiet)
    text = format_comparison(comp, reference=args.reference or default_reference(comp.methods))
    print(text)
    if out:
        atomic_write_text(out / "comparison.md", f"`{args.command_line}`\n\n{text}\n")
        write_json(out / "comparison.json", {"command": args.command_line, **comp.as_json()})
        print(f"wrote {out / 'comparison.md'} and {out / 'comparison.json'}")
    return 0
