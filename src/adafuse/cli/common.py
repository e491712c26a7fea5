"""Argument types and the help formatter shared by the ``adafuse`` subcommands."""

from __future__ import annotations

import argparse
import math

__all__ = ["PROTOCOLS", "HelpFormatter", "add_bag_options", "add_command", "add_protocol_options",
           "protocol_from_args", "add_run_options", "non_negative_int",
           "positive_float", "positive_int"]


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {value}")
    return value


def _integer(text: str, minimum: int, rule: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < minimum:
        raise argparse.ArgumentTypeError(f"{rule}, got {value}")
    return value


def positive_int(text: str) -> int:
    return _integer(text, 1, "must be a positive integer")


def non_negative_int(text: str) -> int:
    return _integer(text, 0, "must be >= 0")


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Show each option's default, except where it means nothing (None, off) or the help
    text already says it."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.default is None or action.default is False or "default" in (action.help or ""):
            return action.help
        return super()._get_help_string(action)


def add_command(sub: argparse._SubParsersAction, name: str, doc: str | None
                ) -> argparse.ArgumentParser:
    """The subcommand ``name`` documented by its module's docstring ``doc``: the first
    paragraph is its line in ``adafuse --help``, the rest its ``--help`` description."""
    summary, _, description = (doc or "").strip().partition("\n\n")
    # argparse %-formats an action's help (not a description): a literal % is written %%.
    return sub.add_parser(name, help=" ".join(summary.split()).replace("%", "%%"),
                          description=" ".join(description.split()) or None,
                          formatter_class=HelpFormatter)


def add_run_options(p: argparse.ArgumentParser) -> None:
    """The options both training stages share: seed, resume, device, the periodic work
    (validation, checkpoints, log rows), data workers, evaluation size, progress."""
    p.add_argument("--seed", type=non_negative_int, default=0, help="random seed")
    p.add_argument("--resume", action="store_true",
                   help="continue from RUN_DIR/checkpoint.safetensors (same settings; --iters "
                   "may grow)")
    p.add_argument("--device", default="auto",
                   help="auto (CUDA if available, else CPU), cpu, cuda or cuda:N")
    p.add_argument("--val-every", type=non_negative_int, default=500,
                   help="steps between AP evaluations on the val split (0: only at the end)")
    p.add_argument("--checkpoint-every", type=positive_int, default=500,
                   help="steps between checkpoints (one is always written at the end)")
    p.add_argument("--log-every", type=positive_int, default=20,
                   help="steps averaged per log.csv row")
    p.add_argument("--workers", type=non_negative_int, default=1,
                   help="data-loading worker processes (0: load in the training process)")
    p.add_argument("--max-eval-images", type=positive_int, default=None,
                   help="evaluate on at most this many evenly spaced frames (default: all)")
    p.add_argument("--no-test-eval", action="store_true",
                   help="skip the test-split evaluation at the end")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def add_bag_options(p: argparse.ArgumentParser | argparse._ArgumentGroup, *,
                    info: bool = True) -> None:
    """The options that read a robot recording (a ROS bag): its colour and depth topics, the
    pairing tolerance and (``info``) the camera_info topics that reproject depth."""
    p.add_argument("--rgb-topic", default=None, metavar="TOPIC",
                   help="colour image topic (default: the only one, else an error listing the "
                   "bag's image topics)")
    p.add_argument("--depth-topic", default=None, metavar="TOPIC",
                   help="depth image topic (16UC1 mm, 32FC1 m, compressedDepth; default: the "
                   "only one)")
    p.add_argument("--pair-tolerance", type=positive_float, default=1 / 60, metavar="S",
                   help="largest |depth stamp - colour stamp| of a pair, seconds")
    if info:
        p.add_argument("--rgb-info-topic", default=None, metavar="TOPIC",
                       help="colour camera_info; with --depth-info-topic, depth is "
                       "reprojected into the colour camera")
        p.add_argument("--depth-info-topic", default=None, metavar="TOPIC",
                       help="depth camera_info (see --rgb-info-topic)")


# adafuse.engine.caltech.PROTOCOLS (not imported here: --help stays free of the library).
PROTOCOLS = ("adafuse", "caltech")


def _height_range(text: str) -> tuple[float, float]:
    lo_text, _, hi_text = text.partition(":")
    try:
        lo, hi = float(lo_text), float(hi_text) if hi_text else math.inf
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LO or LO:HI pixels, got {text!r}") from None
    if not 0 <= lo < hi:
        raise argparse.ArgumentTypeError(f"needs 0 <= LO < HI, got {text!r}")
    return lo, hi


def add_protocol_options(p: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """``--protocol`` and ``--height-range``: the matching behind every AP and miss rate
    (`protocol_from_args` reads them)."""
    p.add_argument("--protocol", choices=PROTOCOLS, default="adafuse",
                   help="adafuse: the paper's matching (IoU with every person, ignored people "
                   "by IoU); caltech: the Caltech / KAIST toolbox's (docs/evaluation.md)")
    p.add_argument("--height-range", type=_height_range, default=None, metavar="LO[:HI]",
                   help="with --protocol caltech: people outside LO..HI px tall are ignored "
                   "and detections outside LO/1.25..HI*1.25 dropped (KAIST's reasonable "
                   "setting: 55; default: every height)")


def protocol_from_args(args: argparse.Namespace):
    """The `adafuse.engine.caltech.CaltechProtocol` of ``--protocol caltech``, or None for
    adafuse's matching."""
    from adafuse.core.errors import AdafuseError
    from adafuse.engine.caltech import CaltechProtocol

    if args.protocol != "caltech":
        if args.height_range is not None:
            raise AdafuseError("--height-range is a setting of --protocol caltech")
        return None
    return CaltechProtocol(height_range=args.height_range)
