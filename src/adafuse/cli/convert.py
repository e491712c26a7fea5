"""convert a real dataset (InOutDoor, RGB-D People, KAIST, LLVIP, your own) into the project's
dataset format

Convert a downloaded real dataset into the format adafuse synth writes (annotations.json, rgb/,
depth/ PNGs), so that training and evaluation run on it unchanged. The dataset is written to a
hidden folder beside DST and renamed at the end. See docs/datasets.md.
"""

from __future__ import annotations

import argparse
import sys

from .common import (
    HelpFormatter,
    add_bag_options,
    add_command,
    non_negative_int,
    positive_float,
    positive_int,
)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("src", metavar="SRC", help="the downloaded dataset folder")
    p.add_argument("dst", metavar="DST", help="output folder (must be empty or absent)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace DST if it holds a dataset converted before")
    p.add_argument("--skip-bad", action="store_true",
                   help="warn about each malformed file or line and leave its frame out, "
                   "instead of stopping at the first")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "convert", __doc__)
    kinds = p.add_subparsers(dest="dataset", metavar="DATASET", required=True)

    io = kinds.add_parser(
        "inoutdoor", formatter_class=HelpFormatter,
        help="InOutDoor RGB-D People (Images/, Depth/, DepthJet/, Annotations/*.yml, "
        "ImageSets/seq*.txt)",
        description="Convert InOutDoor RGB-D People. Images are resized to --size, boxes "
        "(given at --annotation-size) scaled with them and clipped; splits by sequence.")
    _common(io)
    io.add_argument("--size", default="960x540", metavar="WxH",
                    help="output image size (the release used 960x540)")
    io.add_argument("--annotation-size", default="1920x1080", metavar="WxH",
                    help="image size the annotation coordinates refer to")
    io.add_argument("--test-seq", default="seq3", help="sequence of the test split")
    io.add_argument("--val-seq", default="seq2",
                    help="sequence of the validation split (training stage 2)")
    io.add_argument("--folders", default="auto", choices=["auto", "full", "qhd"],
                    help="read Images/, Depth/, DepthJet/ (full) or ImagesQhd/, DepthQhd/, "
                    "DepthJetQhd/ (qhd); auto: full where Images/ exists")
    io.add_argument("--no-depth-jet", action="store_true",
                    help="do not convert DepthJet/ (the release's own jet colouring)")
    io.add_argument("--depth-scale", type=positive_float, default=1.0,
                    help="millimetres per raw depth unit")
    io.set_defaults(func=run)

    rp = kinds.add_parser(
        "rgbd-people", formatter_class=HelpFormatter,
        help="RGB-D People, Unihall (rgb/*.ppm, depth/*.pgm, track_annotations/*.txt)",
        description="Convert RGB-D People (the folder holding rgb/, depth/, "
        "track_annotations/, e.g. mensa_seq0_1.1). Disparity becomes millimetres, boxes are "
        "clipped, people not fully visible are ignored, frames are split at random per "
        "camera (the paper's protocol; run with --split-seed 0..4 for its 5 splits).")
    _common(rp)
    rp.add_argument("--rotate", default="cw", choices=["cw", "ccw", "none"],
                    help="turn images and boxes by 90 degrees so that people stand upright "
                    "(check with adafuse check-data DST --preview preview.png)")
    rp.add_argument("--boxes", default="rgb", choices=["rgb", "depth"],
                    help="which annotated box becomes the training box (both are kept)")
    rp.add_argument("--no-swap-bytes", action="store_true",
                    help="take the PGM values as they are (the release's are byte-swapped)")
    rp.add_argument("--split-seed", type=non_negative_int, default=0,
                    help="seed of the random train/test split")
    rp.add_argument("--train-per-camera", type=positive_int, default=700,
                    help="training frames per camera (validation frames included)")
    rp.add_argument("--val-per-camera", type=non_negative_int, default=100,
                    help="of the training frames, frames per camera that form the validation "
                    "split (training stage 2)")
    rp.add_argument("--test-per-camera", type=positive_int, default=300,
                    help="test frames per camera")
    rp.set_defaults(func=run)

    ka = kinds.add_parser(
        "kaist", formatter_class=HelpFormatter,
        help="KAIST Multispectral Pedestrian (images/setXX/VYYY/{visible,lwir}/*.jpg, "
        "annotations/setXX/VYYY/*.txt in bbGt version 3)",
        description="Convert KAIST Multispectral Pedestrian: colour as rgb, LWIR as thermal, "
        "sets 00-05 train and 06-11 test, day/night per frame, the reasonable protocol "
        "(person, >= 55 px tall, occlusion none or partial; everything else ignored).")
    _common(ka)
    ka.add_argument("--annotations", default=None, metavar="DIR",
                    help="read the annotations from DIR instead of SRC/annotations (the same "
                    "bbGt format, setXX/VYYY/IZZZZZ.txt or setXX_VYYY_IZZZZZ.txt: the "
                    "sanitized or improved annotations); frames without a file there are left "
                    "out")
    ka.add_argument("--test-every", type=positive_int, default=1, metavar="N",
                    help="keep test frames n with (n + 1) %% N == 0; 20: the standard "
                    "2,252-frame test subset")
    ka.add_argument("--train-every", type=positive_int, default=1, metavar="N",
                    help="the same for the training sets (2: the common train-all-02)")
    ka.add_argument("--val-videos", default=None, metavar="setXX/VYYY,...",
                    help="training videos forming the validation split (default: the last "
                    "video of the last day and of the last night training set)")
    ka.add_argument("--min-height", type=positive_float, default=55.0,
                    help="reasonable protocol: smallest counted box height in pixels")
    ka.add_argument("--border", type=float, default=5.0,
                    help="reasonable protocol: counted boxes lie this many pixels inside the "
                    "image")
    ka.set_defaults(func=run)

    lv = kinds.add_parser(
        "llvip", formatter_class=HelpFormatter,
        help="LLVIP (visible/{train,test}/*.jpg, infrared/{train,test}/*.jpg, "
        "Annotations/*.xml)",
        description="Convert LLVIP: colour as rgb, infrared as thermal, the release's "
        "train/test split and a validation split of seeded blocks of consecutive train "
        "frames.")
    _common(lv)
    lv.add_argument("--val-fraction", type=positive_float, default=0.1,
                    help="fraction of the train blocks forming the validation split")
    lv.add_argument("--val-block", type=positive_int, default=100, metavar="N",
                    help="consecutive train frames (by name) per block")
    lv.add_argument("--val-seed", type=non_negative_int, default=0,
                    help="seed of the validation block draw")
    lv.add_argument("--size", default=None, metavar="WxH",
                    help="resize images (and boxes) to this size (default: as released, "
                    "1280x1024)")
    lv.set_defaults(func=run)

    own = kinds.add_parser(
        "own", aliases=["coco"], formatter_class=HelpFormatter,
        help="your own recordings: COCO annotations.json, rgb/, depth/, other modality "
        "folders, splits.json",
        description="Convert your own recordings laid out as docs/datasets.md describes "
        "(COCO boxes, one folder per modality, splits by sequence).")
    _common(own)
    own.add_argument("--category", default="person",
                     help="name of the people category in annotations.json")
    own.add_argument("--depth-scale", type=positive_float, default=1.0,
                     help="millimetres per stored depth unit")
    own.add_argument("--modalities", default=None, metavar="A,B",
                     help="modality folders to read besides rgb (default: every folder that "
                     "holds the first image's file)")
    own.set_defaults(func=run)

    bag = kinds.add_parser(
        "bag", formatter_class=HelpFormatter,
        help="a robot recording (ROS 1 .bag, ROS 2 bag folder, .db3 or .mcap) into the "
        "own-data layout, ready for annotation",
        description="Write a bag's colour and depth frames, paired by header stamp, into the "
        "own-data layout (rgb/<seq>/, depth/<seq>/ in millimetres, annotations.json with the "
        "frames and their bag stamps but no boxes yet, splits.json): label people with any "
        "COCO tool, then adafuse convert own. Frames without both sensors are left out. "
        "Written to a hidden folder beside DST and renamed at the end.")
    bag.add_argument("src", metavar="RECORDING", help="the bag")
    bag.add_argument("dst", metavar="DST", help="output folder (must be empty or absent)")
    add_bag_options(bag)
    bag.add_argument("--every", type=positive_int, default=1, metavar="N",
                     help="write every N-th frame")
    bag.add_argument("--sequence", default=None,
                     help="sequence name of the frames (default: the bag's name)")
    bag.add_argument("--split", default="train", help="the split splits.json gives them")
    bag.add_argument("--overwrite", action="store_true",
                     help="replace DST if it holds a dataset converted before")
    bag.add_argument("--quiet", action="store_true", help="no progress bar")
    bag.set_defaults(func=_run_bag)


def _warn(message: str) -> None:
    from tqdm import tqdm

    tqdm.write(f"adafuse convert: warning: {message}", file=sys.stderr)


def _run_bag(args: argparse.Namespace) -> int:
    from adafuse.data.real.bags import convert_bag

    summary = convert_bag(args.src, args.dst, rgb_topic=args.rgb_topic,
                          depth_topic=args.depth_topic, tolerance_s=args.pair_tolerance,
                          rgb_info_topic=args.rgb_info_topic,
                          depth_info_topic=args.depth_info_topic, every=args.every,
                          sequence=args.sequence, split=args.split, overwrite=args.overwrite,
                          progress=not args.quiet, warn=_warn)
    print(summary.format())
    return 0


def run(args: argparse.Namespace) -> int:
    from adafuse.data.real.geometry import parse_size
    from adafuse.data.real.problems import ProblemLog

    problems = ProblemLog(skip_bad=args.skip_bad, warn=_warn)
    progress = not args.quiet
    if args.dataset == "inoutdoor":
        from adafuse.data.real.inoutdoor import InOutDoorOptions, convert_inoutdoor

        options = InOutDoorOptions(
            size=parse_size(args.size, "--size"),
            annotation_size=parse_size(args.annotation_size, "--annotation-size"),
            test_seq=args.test_seq, val_seq=args.val_seq, folders=args.folders,
            depth_jet=not args.no_depth_jet, depth_scale=args.depth_scale)
        summary = convert_inoutdoor(args.src, args.dst, options=options,
                                    overwrite=args.overwrite, problems=problems,
                                    progress=progress)
    elif args.dataset == "rgbd-people":
        from adafuse.data.real.rgbd_people import RGBDPeopleOptions, convert_rgbd_people

        options = RGBDPeopleOptions(
            rotate=args.rotate, boxes=args.boxes, swap_bytes=not args.no_swap_bytes,
            split_seed=args.split_seed, train_per_camera=args.train_per_camera,
            val_per_camera=args.val_per_camera, test_per_camera=args.test_per_camera)
        summary = convert_rgbd_people(args.src, args.dst, options=options,
                                      overwrite=args.overwrite, problems=problems,
                                      progress=progress)
    elif args.dataset == "kaist":
        from adafuse.data.real.kaist import KaistOptions, convert_kaist

        videos = None if args.val_videos is None else tuple(
            v.strip() for v in args.val_videos.split(",") if v.strip())
        options = KaistOptions(
            annotations=args.annotations, test_every=args.test_every,
            train_every=args.train_every, val_videos=videos, min_height=args.min_height,
            border=args.border)
        summary = convert_kaist(args.src, args.dst, options=options, overwrite=args.overwrite,
                                problems=problems, progress=progress)
    elif args.dataset == "llvip":
        from adafuse.data.real.llvip import LLVIPOptions, convert_llvip

        options = LLVIPOptions(
            val_fraction=args.val_fraction, val_block=args.val_block, val_seed=args.val_seed,
            size=None if args.size is None else parse_size(args.size, "--size"))
        summary = convert_llvip(args.src, args.dst, options=options, overwrite=args.overwrite,
                                problems=problems, progress=progress)
    else:
        from adafuse.data.real.own_data import OwnDataOptions, convert_own

        mods = None if args.modalities is None else tuple(
            m.strip() for m in args.modalities.split(",") if m.strip())
        options = OwnDataOptions(category=args.category, depth_scale=args.depth_scale,
                                 modalities=mods)
        summary = convert_own(args.src, args.dst, options=options, overwrite=args.overwrite,
                              problems=problems, progress=progress)
    print(summary.format())
    return 0
