"""AP of every method of a benchmark folder under RGB and depth corruptions and missing sensors (P,
mPC, rPC)

Run every trained method of an `adafuse benchmark` folder (single experts, channel fusion,
average, late, MoDE and its gate used hard as switching) on the test split, clean and under each
corruption at each severity: RGB noise, blur, weather, digital, low light and camera motion
blur; depth noise, holes, range truncation, flying pixels, quantization and sunlight dropout
(flow is recomputed from the corrupted RGB); a sensor missing on every frame or on random
stretches. Writes OUT/robustness.md (per method P, mPC, rPC; per corruption AP at each
severity), robustness.json, robustness.csv and robustness.png (AP against severity). Finished
cells are kept in OUT/cells and not recomputed by a rerun. Frames per cell are subsampled to fit
--budget-minutes unless --max-images fixes them. docs/robustness.md lists the corruptions and
their parameters.
"""

from __future__ import annotations

import argparse

from .common import (
    add_command,
    add_protocol_options,
    non_negative_int,
    positive_int,
    protocol_from_args,
)


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "robustness", __doc__)
    p.add_argument("--bench", metavar="DIR", help="benchmark folder holding benchmark.json")
    p.add_argument("--out", metavar="DIR", help="output folder (resumes what it holds)")
    p.add_argument("--corruptions", nargs="+", metavar="NAME", default=None,
                   help="corruptions or keywords: default, quick, all, rgb, depth, sensors "
                   "(missing_<sensor> and dropout_<sensor>), a name of --list, "
                   "missing_<sensor or modality>, dropout_<sensor or modality> "
                   "(default: default; with --quick: quick)")
    p.add_argument("--severities", default=None, metavar="LIST",
                   help="severities, e.g. 1-5 or 1,3,5 (default: 1-5; with --quick: 1,3,5)")
    p.add_argument("--quick", action="store_true",
                   help="a representative subset (low light, motion blur, JPEG, depth noise, "
                   "edge holes, range truncation, each sensor missing) at severities 1,3,5 in "
                   "a 4-minute budget")
    p.add_argument("--max-images", type=positive_int, default=None,
                   help="evenly spaced test frames per cell (default: fit --budget-minutes)")
    p.add_argument("--budget-minutes", type=float, default=None,
                   help="choose the frames per cell so that the whole run takes about this "
                   "long, from a timing probe (default 30, with --quick 4; 0 = every frame)")
    p.add_argument("--seed", type=non_negative_int, default=0,
                   help="seed of the corruptions and dropout stretches")
    p.add_argument("--no-switching", action="store_true",
                   help="do not also report each MoDE run's gate used hard")
    p.add_argument("--jobs", type=positive_int, default=1,
                   help="cells evaluated at once, each in its own process with a share of the "
                        "CPU threads (on a CPU, as many as cores finish the grid sooner; "
                        "the figures do not change) (default: 1)")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    p.add_argument("--list", action="store_true",
                   help="list the corruptions with their parameters per severity and exit")
    add_protocol_options(p)
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def _list() -> int:
    from adafuse.data.corruptions import CORRUPTIONS, DEFAULT_CORRUPTIONS, QUICK_CORRUPTIONS
    from adafuse.engine.robustness_plan import DROPOUT_FRACTIONS

    for name, c in CORRUPTIONS.items():
        sets = [s for s, names in (("default", DEFAULT_CORRUPTIONS),
                                   ("quick", QUICK_CORRUPTIONS)) if name in names]
        print(f"{name:17s} {c.source:5s} {c.family:8s} {', '.join(map(str, c.params))}"
              f"  [{c.meaning}]" + (f"  ({', '.join(sets)})" if sets else ""))
    print(f"{'missing_<x>':17s} sensor or modality x absent on every test frame")
    print(f"{'dropout_<x>':17s} x absent on random stretches: "
          f"{', '.join(f'{f:g}' for f in DROPOUT_FRACTIONS)} of each sequence")
    return 0


def run(args: argparse.Namespace) -> int:
    from adafuse.core.errors import AdafuseError
    from adafuse.engine.robustness import QUICK_BUDGET_MINUTES, QUICK_SEVERITIES, run_robustness
    from adafuse.engine.robustness_plan import parse_severities
    from adafuse.engine.robustness_report import rank_by_mall

    if args.list:
        return _list()
    if not args.bench or not args.out:
        raise AdafuseError("--bench and --out are required (or --list)")
    corruptions = args.corruptions or (["quick"] if args.quick else ["default"])
    if args.severities is not None:
        severities = parse_severities(args.severities)
    else:
        severities = QUICK_SEVERITIES if args.quick else (1, 2, 3, 4, 5)
    budget = args.budget_minutes
    if budget is None:
        budget = QUICK_BUDGET_MINUTES if args.quick else 30.0
    if budget < 0:
        raise AdafuseError(f"--budget-minutes must be >= 0, got {budget}")
    res = run_robustness(bench=args.bench, out=args.out, corruptions=corruptions,
                         severities=severities, max_images=args.max_images,
                         budget_minutes=budget, seed=args.seed, device=args.device,
                         progress=not args.quiet, variants=not args.no_switching,
                         protocol=protocol_from_args(args), jobs=args.jobs)
    width = max((len(k) for k in res.summary), default=6) + 2
    print("method".ljust(width) + f"{'P':>7s}{'mPC':>7s}{'rPC':>7s}{'mAll':>7s}")
    for label in rank_by_mall({k: s["metrics"] for k, s in res.summary.items()}):
        m = res.summary[label]["metrics"]
        print(label.ljust(width) + "".join(
            f"{'n/a' if v is None or v != v else f'{100 * v:.1f}':>7s}"
            for v in (m.get("P"), m.get("mPC"), m.get("rPC"), m.get("mAll"))))
    frames = (f"all {res.test_frames}" if res.max_images is None
              else f"{res.max_images} of {res.test_frames}")
    print(f"(ranked by mAll; {frames} test frames per cell; {len(res.computed)} cells computed, "
          f"{len(res.reused)} reused; see {res.out / 'robustness.md'})")
    return 0
