"""The ``adafuse`` command line: the only place that parses arguments.

Each subcommand is one module of this package with ``add_parser(sub)`` (its arguments) and
``run(args) -> int`` (set as the parser's ``func``); `COMMANDS` lists them in help order. A
subcommand's module docstring is its help: the first paragraph its line in ``adafuse --help``,
the rest its description (`common.add_command`).

The subcommand modules import the library (torch, the models, the engine) inside ``run`` and
``add_parser``, not at the top: ``adafuse --help`` and a mistyped option then answer in a
fraction of a second instead of after the seconds torch takes to import.
"""

from __future__ import annotations

import argparse
import shlex
import sys

from adafuse import __version__
from adafuse.core.errors import AdafuseError

from . import (
    benchmark,
    check_data,
    compare,
    convert,
    demo,
    detect,
    evaluate,
    export,
    plot,
    robustness,
    synth,
    train_expert,
    train_fusion,
)

COMMANDS = (demo, synth, train_expert, train_fusion, evaluate, benchmark, compare, robustness,
            plot, convert, check_data, detect, export)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="adafuse",
        description="Adaptive multimodal fusion for people detection: a mixture of deep "
        "experts (RGB, depth, optical flow) with a learned per-region gate.",
    )
    parser.add_argument("--version", action="version", version=f"adafuse {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for command in COMMANDS:
        command.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # Reports record the command that made them.
    args.command_line = "adafuse " + shlex.join(sys.argv[1:] if argv is None else argv)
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
