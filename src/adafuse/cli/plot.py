"""``adafuse plot``: figures from evaluation records."""

from __future__ import annotations

import argparse

from .common import HelpFormatter


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "plot",
        help="figures from evaluation records (the gate-weight timeline)",
        description="Draw the gate-weight timeline (the paper's Fig. 3): each expert's mean "
        "gate weight per frame along a test sequence, the condition labels shaded behind, "
        "frames with a missing sensor hatched. Reads FILE.frames.json from `adafuse evaluate "
        "--out FILE.json` or test_frames.json from a train-fusion run.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("frames", metavar="FRAMES.json", help="per-frame records")
    p.add_argument("--method", default=None,
                   help="which method of an evaluate FRAMES.json (default: a MoDE run)")
    p.add_argument("--sequence", default=None,
                   help="sequence to draw (default: the one with the most frames)")
    p.add_argument("--out", required=True, metavar="PNG", help="output image")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from adafuse.core.errors import AdafuseError
    from adafuse.engine.plots import plot_gate_timeline

    src, out = Path(args.frames), Path(args.out)
    if out.exists() and not args.overwrite:
        raise AdafuseError(f"{out}: exists; pass --overwrite to replace it")
    try:
        data = json.loads(src.read_text())
    except (OSError, ValueError) as exc:
        raise AdafuseError(f"{src}: cannot read per-frame records ({exc})") from None
    if isinstance(data, dict):
        weighted = [k for k, v in data.items() if v and v[0].get("frame_weights")]
        # Prefer a trained gate (a MoDE run itself, not its /variants) over average.
        weighted.sort(key=lambda k: ("/" in k, "mode" not in k, k))
        name = args.method or (weighted[0] if weighted else None)
        if name not in data:
            raise AdafuseError(f"{src}: no method {name!r}; it has {', '.join(data)}")
        frames, title = data[name], f"{name}: mean gate weight per frame"
    elif isinstance(data, list):
        frames, title = data, ""
    else:
        raise AdafuseError(f"{src}: expected a list of frame records or a dict of them")
    path = plot_gate_timeline(frames, out, title=title, sequence=args.sequence)
    print(f"wrote {path}")
    return 0
