"""generate InOutDoor-Sim, the synthetic changing-conditions RGB-D people dataset

Generate InOutDoor-Sim: RGB-D sequences of a robot driving from bright and dark corridors into a
street at midday or dusk, with shaking (motion blur), each sequence in a world of its own,
rendered with physically motivated camera and depth sensor models. Every split (train, val,
test) has every condition and both times of day. Writes PNG frames, a COCO annotations.json and
a contact sheet. The same seed gives byte-identical output.

--preset hallway imitates RGB-D People instead: three fixed, vertically mounted sensors
(portrait images, one sequence each) in a university hallway, people walking past, crossing
and standing, the lamps switched on or off in the evening, a cloud passing the sun by day.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from .common import add_command, non_negative_int, positive_int


def add_parser(sub: argparse._SubParsersAction) -> None:
    from adafuse.data.synth.sequences import PRESETS

    synth = add_command(sub, "synth", __doc__)
    synth.add_argument("--out", required=True, help="output folder (must be empty or absent)")
    presets = ", ".join(
        f"{k} ({sum(p.frames_per_sequence())} frames in {'+'.join(map(str, p.sequences))} "
        f"train+val+test worlds, {p.width}x{p.height})" for k, p in PRESETS.items())
    synth.add_argument("--preset", default="default", choices=list(PRESETS), metavar="PRESET",
                       help=f"dataset size: {presets}")
    synth.add_argument("--seed", type=non_negative_int, default=0, help="random seed")
    synth.add_argument("--frames", type=positive_int, default=None,
                       help="total frames, split over the sequences like the preset")
    synth.add_argument("--worlds", default=None, metavar="TRAIN,VAL,TEST",
                       help="worlds per split, e.g. 16,4,4 (default: the preset's), one "
                       "sequence each (hallway: three, one per sensor). The val and test worlds "
                       "do not depend on the train count.")
    synth.add_argument("--size", default=None, metavar="WxH",
                       help="image size, e.g. 320x240 (default: the preset's; hallway: "
                       "portrait, e.g. 240x320)")
    synth.add_argument("--workers", type=positive_int, default=None,
                       help="processes rendering sequences in parallel (default: CPU count)")
    synth.add_argument("--domain-randomisation", action="store_true",
                       help="randomise the worlds: procedural textures on walls, floors, "
                       "facades, ground and clothes, the light's colour temperature and "
                       "intensity, distractors (posts, signs, bins, trees, window frames, vans, "
                       "tripods, coat racks, railings), varied builds and bags; off by "
                       "default (the presets keep their bytes); route presets only")
    synth.add_argument("--texture-dir", default=None, metavar="DIR",
                       help="with --domain-randomisation: also use the images in DIR "
                       "(people-free photographs) as textures")
    synth.add_argument("--overwrite", action="store_true",
                       help="replace an existing InOutDoor-Sim dataset in --out")
    synth.add_argument("--no-contact-sheet", action="store_true",
                       help="skip writing contact_sheet.png")
    synth.add_argument("--quiet", action="store_true", help="no progress bar")
    synth.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from adafuse.data.annotations import load_annotations
    from adafuse.data.synth.dataset import (
        SynthConfig,
        generate_dataset,
        parse_size,
        parse_worlds,
        summarize,
    )

    size = parse_size(args.size) if args.size else None
    worlds = parse_worlds(args.worlds) if args.worlds else None
    cfg = SynthConfig.resolve(preset=args.preset, seed=args.seed, frames=args.frames, size=size,
                              worlds=worlds, domain_randomisation=args.domain_randomisation,
                              texture_dir=args.texture_dir)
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
