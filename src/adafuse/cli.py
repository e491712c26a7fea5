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

def _cmd_train_expert(args: argparse.Namespace) -> int:
    from adafuse.engine.train_expert import build_train_config, format_ap_table, train_expert

    cfg = build_train_config(
        data=args.data, modality=args.modality, arch=args.arch, out=args.out, iters=args.iters,
        lr=args.lr, momentum=args.momentum, weight_decay=args.weight_decay,
        lr_step=args.lr_step, lr_gamma=args.lr_gamma, first_conv_lr_mult=args.first_conv_lr_mult,
        seed=args.seed, device=args.device, scale=args.scale, val_every=args.val_every,
        checkpoint_every=args.checkpoint_every, log_every=args.log_every, workers=args.workers,
        flow_method=args.flow_method, test_eval=not args.no_test_eval,
        max_eval_images=args.max_eval_images, progress=not args.quiet,
    )
    result = train_expert(cfg, resume=args.resume)
    if result.test is not None:
        print(f"test AP at IoU 0.6 after {result.step} steps ({args.arch}, {args.modality}):")
        print(format_ap_table(result.test))
    print(f"outputs in {args.out}: config.json, log.csv, checkpoint.safetensors, "
          f"model.safetensors{', test_eval.json' if result.test is not None else ''}")
    return 0


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {value}")
    return value


def _add_train_expert_parser(sub: argparse._SubParsersAction) -> None:
    from adafuse.data.flow import FLOW_METHODS
    from adafuse.data.modalities import MODALITIES
    from adafuse.engine.train_expert import ARCH_SOLVER_DEFAULTS

    p = sub.add_parser(
        "train-expert",
        help="training stage 1: train one Fast R-CNN expert (CifarNet or GoogLeNet-xxs) on "
        "one modality",
        description="Train one expert alone on the train split: SGD with momentum, the "
        "release's learning rate, weight decay and step schedule, dense sliding-window "
        "proposals, 2 images and 128 regions per batch. Logs to RUN_DIR/log.csv, validates on "
        "the val split, checkpoints atomically to RUN_DIR/checkpoint.safetensors and finally "
        "prints the test split's AP at IoU 0.6, overall and per condition. Runs unchanged "
        "under torchrun --nproc_per_node=N (DistributedDataParallel).",
        formatter_class=_HelpFormatter,
    )
    p.add_argument("--data", required=True, help="dataset folder holding annotations.json")
    p.add_argument("--modality", required=True, choices=list(MODALITIES),
                   help="input modality")
    arch_help = "; ".join(f"{a}: weight decay {d['weight_decay']}, lr x{d['lr_gamma']} every "
                          f"{int(d['lr_step'])} steps" for a, d in ARCH_SOLVER_DEFAULTS.items())
    p.add_argument("--arch", required=True, choices=list(ARCH_SOLVER_DEFAULTS),
                   help=f"expert architecture ({arch_help})")
    p.add_argument("--out", required=True, metavar="RUN_DIR", help="output folder of the run")
    p.add_argument("--iters", type=_positive_int, default=2000, help="training steps")
    p.add_argument("--lr", type=_positive_float, default=0.001, help="base learning rate")
    p.add_argument("--momentum", type=float, default=0.9, help="SGD momentum")
    p.add_argument("--weight-decay", type=float, default=None,
                   help="weight decay (default: the architecture's)")
    p.add_argument("--lr-step", type=_positive_int, default=None,
                   help="steps between learning-rate drops (default: the architecture's)")
    p.add_argument("--lr-gamma", type=_positive_float, default=None,
                   help="learning-rate factor at each drop (default: the architecture's)")
    p.add_argument("--first-conv-lr-mult", type=_positive_float, default=None,
                   help="learning-rate factor of the first conv layer (default: CifarNet "
                   "1/64^2, undoing its input-scaled init; GoogLeNet-xxs 1)")
    p.add_argument("--seed", type=_non_negative_int, default=0, help="random seed")
    p.add_argument("--resume", action="store_true",
                   help="continue from RUN_DIR/checkpoint.safetensors (same settings; --iters "
                   "may grow)")
    p.add_argument("--device", default="auto",
                   help="auto (CUDA if available, else CPU), cpu, cuda or cuda:N")
    p.add_argument("--scale", type=_positive_float, default=1.0,
                   help="resize factor for all images (e.g. 0.5 for faster CPU training)")
    p.add_argument("--val-every", type=_non_negative_int, default=500,
                   help="steps between validation AP evaluations (0: only at the end)")
    p.add_argument("--checkpoint-every", type=_positive_int, default=500,
                   help="steps between checkpoints (one is always written at the end)")
    p.add_argument("--log-every", type=_positive_int, default=20,
                   help="steps averaged per log.csv row")
    p.add_argument("--workers", type=_non_negative_int, default=1,
                   help="data-loading worker processes (0: load in the training process)")
    p.add_argument("--flow-method", default="auto", choices=list(FLOW_METHODS),
                   help="optical flow for --modality flow (auto: Brox with OpenCV CUDA, else "
                   "DIS)")
    p.add_argument("--max-eval-images", type=_positive_int, default=None,
                   help="evaluate on at most this many evenly spaced frames (default: all)")
    p.add_argument("--no-test-eval", action="store_true",
                   help="skip the test-split evaluation at the end")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_train_expert)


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


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Show each option's default, except where it means nothing (None, off) or the help
    text already says it."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.default is None or action.default is False or "default" in (action.help or ""):
            return action.help
        return super()._get_help_string(action)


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
        formatter_class=_HelpFormatter,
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
    _add_train_expert_parser(sub)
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
