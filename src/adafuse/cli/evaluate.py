"""``adafuse evaluate``: AP of trained experts and fused detectors on one split."""

from __future__ import annotations

import argparse
from pathlib import Path

from .common import HelpFormatter, positive_int


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate",
        help="AP of expert and fusion runs on a split, optionally with sensors missing",
        description="Evaluate train-expert and train-fusion runs together on one split: "
        "every expert runs once per frame and every fusion method reuses its outputs. Prints "
        "AP at IoU 0.6 (and writes 0.4 too) overall, per condition and for far people "
        "outdoors; with --out also writes the report and per-frame detections with gate "
        "weights. --drop-sensor simulates an unplugged sensor for a stretch of every "
        "sequence: MoDE and average renormalise over the sensors present, late fusion and "
        "that sensor's expert then detect nothing.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("runs", nargs="+", metavar="RUN_DIR", help="train-expert or train-fusion "
                   "run folders (one expert per modality)")
    p.add_argument("--data", required=True, help="dataset folder holding annotations.json")
    p.add_argument("--split", default="test", help="split to evaluate")
    p.add_argument("--drop-sensor", action="append", default=[], metavar="MOD[:START-END]",
                   help="sensor missing on frames in [START, END) of every sequence "
                   "(fractions, e.g. depth:0.4-0.7; MOD alone = all frames); repeatable")
    p.add_argument("--out", default=None, metavar="FILE.json",
                   help="write the report here and per-frame records to FILE.frames.json "
                   "(never overwrites without --overwrite)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    p.add_argument("--max-images", type=positive_int, default=None,
                   help="at most this many evenly spaced frames (default: all)")
    p.add_argument("--no-variants", action="store_true",
                   help="do not also report each MoDE run's gate used hard (switching) and "
                   "with the other box source")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from adafuse.core.errors import AdafuseError
    from adafuse.engine.common import write_json
    from adafuse.engine.evaluate import evaluate_runs, format_report, parse_sensor_drop

    out = Path(args.out) if args.out else None
    frames_out = out.with_suffix(".frames.json") if out else None
    if out and not args.overwrite:
        for path in (out, frames_out):
            if path.exists():
                raise AdafuseError(f"{path}: exists; pass --overwrite to replace it")
    drops = [parse_sensor_drop(t) for t in args.drop_sensor]
    report, frames = evaluate_runs(args.runs, data=args.data, split=args.split, drops=drops,
                                   device=args.device, max_images=args.max_images,
                                   progress=not args.quiet, variants=not args.no_variants)
    print(format_report(report, 0.6))
    for name, entry in report["methods"].items():
        if entry.get("frames_without_input"):
            print(f"  {name}: no input on {entry['frames_without_input']} frames "
                  f"({entry['why_no_input']})")
        for cond, w in entry.get("mean_frame_weights_by_condition", {}).items():
            print(f"  {name} mean weight {cond:15s} "
                  + "  ".join(f"{m} {v:.2f}" for m, v in w.items()))
    if out:
        out.parent.mkdir(parents=True, exist_ok=True)
        write_json(out, report)
        write_json(frames_out, frames)
        print(f"wrote {out} and {frames_out}")
    return 0
