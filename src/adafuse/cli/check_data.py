"""validate a dataset folder (adafuse format, InOutDoor, RGB-D People, KAIST, LLVIP, own data) and
print a summary

Validate a dataset folder and print frames, people, ignored people, modalities, image sizes,
splits and every problem found (file and line). Checks a converted or synthetic dataset, or a
source folder before conversion (read with the converter's default settings, nothing written).
Exit status 0: no problems, 1: problems found, 2: the folder cannot be checked.
"""

from __future__ import annotations

import argparse

from .common import add_bag_options, add_command, positive_int


def add_parser(sub: argparse._SubParsersAction) -> None:
    from adafuse.data.real.check import KINDS

    p = add_command(sub, "check-data", __doc__)
    p.add_argument("dir", metavar="DIR",
                   help="the dataset folder, or a bag (.bag, .db3, .mcap, ROS 2 bag folder)")
    p.add_argument("--kind", default="auto", choices=list(KINDS),
                   help="what DIR holds (auto: recognise it from its files)")
    p.add_argument("--quick", action="store_true",
                   help="check files exist and annotations parse, without decoding images")
    p.add_argument("--max-problems", type=positive_int, default=20,
                   help="problems listed (all are counted)")
    p.add_argument("--preview", default=None, metavar="PNG",
                   help="also write a few frames with their boxes to this PNG (adafuse-format "
                   "datasets): to check rotation and box alignment by eye")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_bag_options(p, info=False)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from adafuse.core.errors import AdafuseError
    from adafuse.data.real.bags import check_bag, is_bag
    from adafuse.data.real.check import check_dataset, write_preview

    if is_bag(args.dir):  # a robot recording: topics, rates, pairing (docs/deployment.md)
        bag_report = check_bag(args.dir, rgb_topic=args.rgb_topic, depth_topic=args.depth_topic,
                               tolerance_s=args.pair_tolerance, progress=not args.quiet)
        print(bag_report.format(max_problems=args.max_problems))
        return 0 if bag_report.ok else 1
    report = check_dataset(args.dir, kind=args.kind, decode=not args.quick,
                           progress=not args.quiet)
    print(report.format(max_problems=args.max_problems))
    if args.preview:
        if report.kind != "adafuse":
            raise AdafuseError(f"--preview needs an adafuse-format dataset; {args.dir} is a "
                               f"{report.kind} source folder (convert it first)")
        print(f"preview: {write_preview(args.dir, args.preview)}")
    return 0 if report.ok else 1
