"""``adafuse demo``: dataset, every method, evaluation and report in one command."""

from __future__ import annotations

import argparse

from .common import HelpFormatter, non_negative_int, positive_int


def add_parser(sub: argparse._SubParsersAction) -> None:
    from adafuse.engine.demo import DEMO_SIZES

    sizes = "; ".join(f"{k}: {s.frames} frames of {sum(s.worlds)} worlds at "
                      f"{s.width}x{s.height}, experts {s.expert_iters} steps, fusions "
                      f"{s.fusion_iters}, {s.test_images} test frames evaluated"
                      for k, s in DEMO_SIZES.items())
    p = sub.add_parser(
        "demo",
        help="build a small InOutDoor-Sim, train every expert and fusion, evaluate, and "
        "write a report (about 7 minutes on 2 CPU cores; --quick about 3)",
        description="The paper's experiment end to end on a small InOutDoor-Sim: generate "
        "the dataset into OUT/inoutdoor-sim, run `adafuse benchmark` with one seed into "
        "OUT/benchmark (RGB, depth and flow CifarNet experts; for RGB-D and RGB-D-OF "
        "average, channel fusion, switching, late fusion and MoDE), and write "
        f"OUT/benchmark/index.html with the tables and figures. Sizes: {sizes}. Running it "
        "again reuses what is already there.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("--out", default=None,
                   help="output folder (default: demo, or demo-quick with --quick)")
    p.add_argument("--quick", action="store_true", help="the smaller, faster variant")
    p.add_argument("--seed", type=non_negative_int, default=0,
                   help="seed of the generated dataset")
    p.add_argument("--jobs", type=positive_int, default=2, help="runs trained at once")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from adafuse.engine.demo import run_demo

    out = args.out or ("demo-quick" if args.quick else "demo")
    done = run_demo(out, quick=args.quick, jobs=args.jobs, seed=args.seed,
                    device=args.device, progress=not args.quiet,
                    command=args.command_line)
    secs = done["seconds"]
    print(f"demo finished in {secs['total'] / 60:.1f} min (dataset {secs['dataset']:.0f} s, "
          f"training {secs['train']:.0f} s, evaluation {secs['evaluate']:.0f} s)")
    return 0
