"""the paper's experiment on InOutDoor-Sim: MoDE and every baseline on the shipped experts (or
everything from scratch), evaluated, with a report

By default: generate InOutDoor-Sim's default preset (the shipped models' data) into
OUT/inoutdoor-sim, take the shipped RGB, depth and RGB-D channel-fusion experts as they are,
train stage 2 here (MoDE and late fusion on the val split; average and switching need no
training), evaluate every method on the test split and write OUT/benchmark/index.html with the
tables and figures. With --from-scratch: a smaller InOutDoor-Sim and every expert (RGB, depth,
flow), channel fusion and fusion for RGB-D and RGB-D-OF trained here with short schedules.
Running it again reuses
what is already there.
"""

from __future__ import annotations

import argparse

from .common import add_command, non_negative_int, positive_int


def _describe(size) -> str:
    data = (f"{size.frames or 'the default preset'}"
            + (" frames" if size.frames else "")
            + (f" at {size.size[0]}x{size.size[1]}" if size.size else ""))
    what = (f"stage 2 {size.fusion_iters} steps on the shipped "
            + ", ".join(name for _, name in size.shipped) if size.shipped else
            f"experts {size.expert_iters} steps, fusions {size.fusion_iters}")
    test = f"{size.test_images} test frames" if size.test_images else "all test frames"
    return f"{data}, {what}, {test}"


def add_parser(sub: argparse._SubParsersAction) -> None:
    from adafuse.engine.demo import DEMO_SIZES

    sizes = "; ".join(f"{k}: {_describe(s)}" for k, s in DEMO_SIZES.items())
    p = add_command(sub, "demo", __doc__)
    # The variants are read from the engine's table, so that the help cannot drift from it.
    p.description = p.description.replace("Running it again",
                                          f"Variants: {sizes}. Running it again")
    p.add_argument("--out", default=None,
                   help="output folder (default: demo, demo-quick, demo-scratch or "
                   "demo-scratch-quick)")
    p.add_argument("--quick", action="store_true", help="the smaller, faster variant")
    p.add_argument("--from-scratch", action="store_true",
                   help="train every expert here instead of using the shipped ones")
    p.add_argument("--seed", type=non_negative_int, default=0,
                   help="seed of the generated dataset (the shipped experts were trained on "
                   "seed 0's training split; another seed tests them on other worlds)")
    p.add_argument("--jobs", type=positive_int, default=2, help="runs trained at once")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from adafuse.deploy.zoo import write_expert_run
    from adafuse.engine.demo import demo_size, run_demo

    size = demo_size(quick=args.quick, from_scratch=args.from_scratch)
    out = Path(args.out or ("demo" + ("-scratch" if args.from_scratch else "")
                            + ("-quick" if args.quick else "")))
    given = [(modality, str(write_expert_run(name, out / "shipped" / name)))
             for modality, name in size.shipped]
    done = run_demo(out, size=size, given_experts=given, jobs=args.jobs, seed=args.seed,
                    device=args.device, progress=not args.quiet, command=args.command_line)
    secs = done["seconds"]
    print(f"demo finished in {secs['total'] / 60:.1f} min (dataset {secs['dataset']:.0f} s, "
          f"training {secs['train']:.0f} s, evaluation {secs['evaluate']:.0f} s)")
    return 0
