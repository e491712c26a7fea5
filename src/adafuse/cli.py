"""The ``adafuse`` command line: the only place that parses arguments."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from adafuse import __version__
from adafuse.core.errors import AdafuseError


def _cmd_synth(args: argparse.Namespace) -> int:
    from adafuse.data.synth.dataset import (
        SynthConfig,
        generate_dataset,
        load_annotations,
        parse_size,
        summarize,
    )

    size = parse_size(args.size) if args.size else None
    cfg = SynthConfig.resolve(preset=args.preset, seed=args.seed, frames=args.frames, size=size)
    start = time.perf_counter()
    ann = generate_dataset(args.out, cfg, overwrite=args.overwrite, workers=args.workers,
                           progress=not args.quiet, contact_sheet=not args.no_contact_sheet)
    elapsed = time.perf_counter() - start
    n = sum(cfg.frames)
    print(f"wrote {n} frames ({cfg.width}x{cfg.height}) to {args.out} in {elapsed:.1f} s "
          f"({n / elapsed:.1f} frames/s)")
    print(summarize(load_annotations(ann)))
    if not args.no_contact_sheet:
        print(f"contact sheet: {Path(args.out) / 'contact_sheet.png'}")
    return 0


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {value}")
    return value


def _non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    from adafuse.data.synth.sequences import PRESETS

    parser = argparse.ArgumentParser(
        prog="adafuse",
        description="Adaptive multimodal fusion for people detection: a mixture of deep "
        "experts (RGB, depth, optical flow) with a learned per-region gate.",
    )
    parser.add_argument("--version", action="version", version=f"adafuse {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    synth = sub.add_parser(
        "synth",
        help="generate InOutDoor-Sim, the synthetic changing-conditions RGB-D people dataset",
        description="Generate InOutDoor-Sim: four RGB-D sequences from a robot driving from "
        "bright and dark corridors into a street at midday or dusk, with shaking (motion "
        "blur), rendered with physically motivated camera and depth sensor models. Writes PNG "
        "frames, a COCO annotations.json and a contact sheet. The same seed gives "
        "byte-identical output.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    synth.add_argument("--out", required=True, help="output folder (must be empty or absent)")
    presets = ", ".join(f"{k} ({sum(p.frames)} frames, {p.width}x{p.height})"
                        for k, p in PRESETS.items())
    synth.add_argument("--preset", default="default", choices=list(PRESETS), metavar="PRESET",
                       help=f"dataset size: {presets}")
    synth.add_argument("--seed", type=_non_negative_int, default=0, help="random seed")
    synth.add_argument("--frames", type=_positive_int, default=None,
                       help="total frames, split over the four sequences like the preset")
    synth.add_argument("--size", default=None, metavar="WxH",
                       help="image size, e.g. 320x240 (default: the preset's)")
    synth.add_argument("--workers", type=_positive_int, default=None,
                       help="processes rendering sequences in parallel (default: CPU count)")
    synth.add_argument("--overwrite", action="store_true",
                       help="replace an existing InOutDoor-Sim dataset in --out")
    synth.add_argument("--no-contact-sheet", action="store_true",
                       help="skip writing contact_sheet.png")
    synth.add_argument("--quiet", action="store_true", help="no progress bar")
    synth.set_defaults(func=_cmd_synth)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except AdafuseError as exc:
        print(f"adafuse {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"adafuse {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
