"""figures from evaluation records: gate-weight timeline, precision-recall curves, qualitative
frames

Figures from the per-frame records of `adafuse evaluate --out FILE.json` (FILE.frames.json,
every method) or of a train-fusion run (test_frames.json). --kind timeline (the paper's Fig. 3):
each expert's mean gate weight per frame along a test sequence, conditions shaded, frames with a
missing sensor hatched. --kind pr: precision-recall curves of the chosen methods in one plot
(needs --data for the ground truth). --kind frames (the paper's Fig. 4): one frame per
condition, RGB beside colourised depth, one method's detections with score and gate weights
(needs --data). `adafuse benchmark` draws all three itself.
"""

from __future__ import annotations

import argparse

from .common import add_command, positive_float

KINDS = ("timeline", "pr", "frames")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "plot", __doc__)
    p.add_argument("frames", metavar="FRAMES.json", help="per-frame records")
    p.add_argument("--kind", choices=KINDS, default="timeline", help="which figure")
    p.add_argument("--method", action="append", default=None,
                   help="method(s) of an evaluate FRAMES.json (timeline and frames: one, "
                   "default a MoDE run; pr: repeatable, default all)")
    p.add_argument("--data", default=None,
                   help="the evaluated dataset folder (pr and frames)")
    p.add_argument("--scale", type=positive_float, default=None,
                   help="the runs' --scale (default: read from the evaluate report FILE.json "
                   "beside FILE.frames.json, else 1)")
    p.add_argument("--iou", type=positive_float, default=0.6, help="IoU threshold (pr)")
    p.add_argument("--sequence", default=None,
                   help="sequence to draw (timeline; default: the one with the most frames)")
    p.add_argument("--out", required=True, metavar="PNG", help="output image")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from adafuse.core.errors import AdafuseError
    from adafuse.engine.plots import plot_gate_timeline, plot_pr_curves, plot_qualitative_frames

    src, out = Path(args.frames), Path(args.out)
    if out.exists() and not args.overwrite:
        raise AdafuseError(f"{out}: exists; pass --overwrite to replace it")
    try:
        data = json.loads(src.read_text())
    except (OSError, ValueError) as exc:
        raise AdafuseError(f"{src}: cannot read per-frame records ({exc})") from None
    if isinstance(data, list):
        data = {"run": data}
    if not isinstance(data, dict) or not all(isinstance(v, list) for v in data.values()):
        raise AdafuseError(f"{src}: expected a list of frame records or a dict of them")
    if args.kind in ("pr", "frames") and not args.data:
        raise AdafuseError(f"--kind {args.kind} needs --data (the evaluated dataset folder)")
    for name in args.method or []:
        if name not in data:
            raise AdafuseError(f"{src}: no method {name!r}; it has {', '.join(data)}")

    def one_weighted_method() -> str:
        if args.method:
            return args.method[0]
        weighted = [k for k, v in data.items() if v and v[0].get("frame_weights")]
        # Prefer a trained gate (a MoDE run itself, not its /variants) over average.
        weighted.sort(key=lambda k: ("/" in k, "mode" not in k, k))
        if not weighted:
            raise AdafuseError(f"{src}: no gate weights in these records (a single expert or "
                               "late fusion); plot a mode, switching or average run")
        return weighted[0]

    if args.kind == "timeline":
        name = one_weighted_method()
        path = plot_gate_timeline(data[name], out, title=f"{name}: mean gate weight per frame",
                                  sequence=args.sequence)
        print(f"wrote {path}")
        return 0

    from adafuse.data.annotations import load_dataset_index
    from adafuse.engine.bench_report import pr_curve

    scale = args.scale
    report_path = src.with_name(src.name.replace(".frames.json", ".json"))
    if scale is None and report_path != src and report_path.is_file():
        scale = json.loads(report_path.read_text()).get("scale")
    ann = load_dataset_index(Path(args.data))
    if args.kind == "pr":
        names = args.method or list(data)
        curves = {n: pr_curve(data[n], ann, scale or 1.0, args.iou) for n in names}
        path = plot_pr_curves(curves, out, title=f"precision-recall at IoU {args.iou}")
    else:
        name = one_weighted_method()
        path = plot_qualitative_frames(args.data, data[name], ann, out, scale=scale or 1.0,
                                       title=f"{name}: one frame per condition")
    print(f"wrote {path}")
    return 0
