"""train (or reuse) every expert and fusion, evaluate all on the test split, write the paper's
tables and figures

For each seed and architecture: one expert per modality; for RGB-D and RGB-D-OF (the prefixes of
--modalities) channel fusion, MoDE, late fusion and average, and switching (the MoDE gate used
hard). Runs train in parallel processes (--jobs); a run folder holding a finished run with the
same settings is reused, one with a checkpoint is resumed. Then one evaluation pass per seed and
architecture on the test split, and OUT/results.md (Table III: AP/recall and EER at IoU 0.6 and
0.4; AP per condition; MoDE's gate weights), results.json, results.csv, figures/
(precision-recall curves, gate timeline, qualitative frames) and index.html.
"""

from __future__ import annotations

import argparse

from .common import (
    add_command,
    add_protocol_options,
    non_negative_int,
    positive_float,
    positive_int,
    protocol_from_args,
)


def comma_list(text: str) -> tuple[str, ...]:
    items = tuple(t.strip() for t in text.split(",") if t.strip())
    if not items:
        raise argparse.ArgumentTypeError(f"expected a comma-separated list, got {text!r}")
    return items


def given_expert(text: str) -> tuple[str, str]:
    modality, sep, run = text.partition("=")
    if not sep or not modality.strip() or not run.strip():
        raise argparse.ArgumentTypeError(f"expected MODALITY=RUN_DIR, got {text!r}")
    return modality.strip(), run.strip()


def add_parser(sub: argparse._SubParsersAction) -> None:
    from adafuse.data.flow import FLOW_METHODS
    from adafuse.engine.train_expert import ARCH_SOLVER_DEFAULTS

    p = add_command(sub, "benchmark", __doc__)
    p.add_argument("--data", required=True, help="dataset folder holding annotations.json")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="benchmark folder (runs/, eval/, the report)")
    p.add_argument("--seeds", type=positive_int, default=1,
                   help="training seeds per method (the table shows mean ± std)")
    p.add_argument("--recipe", default="default", choices=("default", "paper"),
                   help="the experts' training recipe (train-expert --recipe)")
    p.add_argument("--archs", type=comma_list, default=None,
                   help="expert architectures, comma separated, each its own table rows ("
                   + ", ".join(ARCH_SOLVER_DEFAULTS) + "; default: the recipe's)")
    p.add_argument("--modalities", type=comma_list, default=("rgb", "depth", "flow"),
                   help="single modalities, comma separated; fusion sets are the prefixes "
                   "with two or more members")
    p.add_argument("--expert-iters", type=positive_int, default=2000,
                   help="training steps of each expert")
    p.add_argument("--fusion-iters", type=positive_int, default=1500,
                   help="stage-2 steps of MoDE and late fusion")
    p.add_argument("--expert-lr", type=positive_float, default=None,
                   help="experts' base learning rate (default: the recipe's)")
    p.add_argument("--fusion-optimizer", choices=("sgd", "adamw"), default=None,
                   help="stage-2 optimizer of MoDE and late fusion (train-fusion --optimizer; "
                   "default: each its measured best, adamw for MoDE, sgd (the paper's) for "
                   "late fusion, whose classifier overfits the val frames with adamw)")
    p.add_argument("--expert-cache", action="store_true",
                   help="stage 2 of MoDE and late fusion from the experts' maps cached once "
                   "per frame (train-fusion --expert-cache: about 5x faster steps; stage-2 "
                   "dropout then acts on the backbones' output maps only)")
    p.add_argument("--fusion-lr", type=positive_float, default=None,
                   help="stage-2 learning rate (default: 0.001 with adamw; 0.005 with sgd, "
                   "which suits 1500 steps (the paper: 0.001 for 2500-10000))")
    p.add_argument("--scale", type=positive_float, default=1.0,
                   help="resize factor of all images (e.g. 0.5 for faster CPU training)")
    p.add_argument("--no-channel-fusion", action="store_true",
                   help="skip the channel (early) fusion experts")
    p.add_argument("--no-augment", action="store_true",
                   help="train the experts without flips and colour jitter (the release's "
                   "setting; train-expert --no-augment)")
    p.add_argument("--flow-method", default="auto", choices=list(FLOW_METHODS),
                   help="optical flow of the flow experts (train-expert --flow-method; auto: "
                   "Brox where OpenCV has CUDA, else Farneback)")
    p.add_argument("--expert", type=given_expert, action="append", default=[],
                   metavar="MODALITY=RUN_DIR",
                   help="use this finished train-expert run as the MODALITY expert instead "
                   "of training one (repeatable; rgb+depth names the channel fusion); e.g. "
                   "your own experts, to compare fusions on them")
    p.add_argument("--jobs", type=positive_int, default=2,
                   help="runs trained at once (the CPU threads are shared between them)")
    p.add_argument("--threads", type=positive_int, default=None,
                   help="CPU threads (torch and OpenCV) of each training job and of the "
                   "evaluation (default: the machine's cores divided by --jobs for training, "
                   "all of them for the evaluation, which runs alone after it; on a machine "
                   "busy with other work, fewer threads run faster)")
    p.add_argument("--max-test-images", type=non_negative_int, default=0,
                   help="evaluate on at most this many evenly spaced test frames (0: all)")
    add_protocol_options(p)
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from adafuse.engine.bench_report import report_benchmark
    from adafuse.engine.benchmark import BenchmarkConfig, run_benchmark
    from adafuse.engine.caltech import protocol_record
    from adafuse.engine.train_expert import RECIPES

    protocol = protocol_from_args(args)
    cfg = BenchmarkConfig(
        data=args.data, out=args.out, seeds=args.seeds, recipe=args.recipe,
        archs=args.archs or (RECIPES[args.recipe]["arch"],),
        modalities=args.modalities, expert_iters=args.expert_iters,
        fusion_iters=args.fusion_iters, expert_lr=args.expert_lr,
        fusion_lr=args.fusion_lr, fusion_optimizer=args.fusion_optimizer,
        expert_cache=args.expert_cache,
        scale=args.scale, jobs=args.jobs, threads=args.threads,
        channel_fusion=not args.no_channel_fusion,
        augment=not args.no_augment, flow_method=args.flow_method,
        max_test_images=args.max_test_images or None,
        given_experts=tuple(args.expert), device=args.device,
        protocol=None if protocol is None else protocol_record(protocol),
        progress=not args.quiet)
    result = run_benchmark(cfg)
    report_benchmark(result, command=args.command_line)
    return 0
