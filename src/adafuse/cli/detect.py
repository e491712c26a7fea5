"""detect people with a shipped or trained model; COCO results, frames, video

Run a model over the frames of a dataset folder (annotations.json; one split) or a plain folder
(DIR/rgb/NAME.png and DIR/depth/NAME.png, 16-bit millimetres, paired by name; a missing file is
a missing sensor). A sensor file that is missing, unreadable, truncated, of the wrong bit depth
or size is that sensor missing on that frame (a warning, the reason in frames.json; --strict
stops instead). Writes results.json (COCO results with the gate weights of every detection),
frames.json, annotated frames and an MP4 (GIF where MP4 cannot be written) into --out; the JSON
files hold the frames done even after Ctrl-C, and --resume continues such a run. Models: a
shipped model name (e.g. mode-rgbd-cifarnet), a shipped model folder, or a train-expert /
train-fusion run folder.
"""

from __future__ import annotations

import argparse

from .common import add_bag_options, add_command, positive_float, positive_int


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "detect", __doc__)
    p.add_argument("--model", required=True, metavar="NAME_OR_PATH",
                   help="shipped model name or model / run folder")
    p.add_argument("--input", required=True, metavar="DIR",
                   help="dataset folder (with annotations.json), folder with rgb/ and depth/, "
                   "or a bag (.bag, .db3, .mcap, ROS 2 bag folder)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="output folder (default: detections/<input name>-<model name>); never "
                   "overwritten without --overwrite")
    p.add_argument("--split", default="test", help="dataset split (dataset inputs only)")
    bag = p.add_argument_group(
        "robot recordings", "--input may be a ROS 1 .bag, a ROS 2 bag folder or its .db3 / "
        ".mcap file: colour and depth messages paired by header stamp (docs/deployment.md, "
        "'From a robot recording')")
    add_bag_options(bag)
    bag.add_argument("--out-bag", default=None, metavar="DIR",
                     help="also write the detections and gate weights as a ROS 2 bag folder "
                     "(vision_msgs/Detection2DArray on /adafuse/detections, stamped as the "
                     "input)")
    bag.add_argument("--out-bag-storage", choices=("mcap", "sqlite3"), default="mcap",
                     help="storage of --out-bag")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --out that holds an earlier detect output")
    p.add_argument("--resume", action="store_true",
                   help="continue the (interrupted) output in --out after its last frame; "
                   "refused if it was made with other settings or another model")
    p.add_argument("--strict", action="store_true",
                   help="stop at the first missing, unreadable, truncated or wrong-sized "
                   "sensor file instead of running that frame without the sensor")
    p.add_argument("--max-frames", type=positive_int, default=None,
                   help="only the first N frames (default: all)")
    p.add_argument("--score-threshold", type=float, default=0.05,
                   help="keep detections above this fused score")
    p.add_argument("--draw-threshold", type=float, default=0.3,
                   help="draw detections scoring at least this (results.json has all)")
    p.add_argument("--fps", type=positive_float, default=10.0, help="video frame rate")
    p.add_argument("--video-format", choices=("mp4", "gif"), default="mp4",
                   help="mp4 (falls back to gif where OpenCV cannot write it) or gif")
    p.add_argument("--no-frames", action="store_true", help="do not write annotated frames")
    p.add_argument("--no-video", action="store_true", help="do not write a video")
    p.add_argument("--reference", action="store_true",
                   help="use the evaluation's region path (torchvision roi_pool on every "
                   "window) instead of the fast one; same detections, slower")
    p.add_argument("--threads", type=positive_int, default=None,
                   help="torch CPU threads (default: torch's choice)")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    import torch

    from adafuse.core.errors import AdafuseError
    from adafuse.deploy.detector import Detector
    from adafuse.deploy.run import Terminated, detect_to_folder
    from adafuse.deploy.sources import open_source

    if args.threads:
        torch.set_num_threads(args.threads)
    detector = Detector.load(args.model, device=args.device,
                             score_threshold=args.score_threshold, fast=not args.reference,
                             color_order="bgr")
    from adafuse.data.real.bags import is_bag

    recording = None
    if args.out_bag and Path(args.out_bag).exists():
        raise AdafuseError(f"{args.out_bag}: exists; the output bag is never overwritten")
    if is_bag(args.input):
        from adafuse.deploy.bags import open_bag_source

        source, recording = open_bag_source(
            args.input, rgb_topic=args.rgb_topic, depth_topic=args.depth_topic,
            tolerance_s=args.pair_tolerance, rgb_info_topic=args.rgb_info_topic,
            depth_info_topic=args.depth_info_topic, progress=not args.quiet,
            warn=lambda m: print(f"warning: {m}", file=sys.stderr))
        p = recording.pairing
        print(f"{source.root}: {len(source)} frames from "
              + ", ".join(f"{s} {t}" for s, t in recording.topics.items() if t)
              + f"; {p.paired} paired within {args.pair_tolerance * 1e3:.1f} ms, "
              f"{p.only(0)} rgb-only, {p.only(1)} depth-only")
        for note in recording.notes:
            print(f"note: {note}")
    elif args.out_bag or args.rgb_topic or args.depth_topic:
        raise AdafuseError(f"{args.input}: --rgb-topic, --depth-topic and --out-bag need a "
                           "bag --input (.bag, .db3, .mcap or a ROS 2 bag folder)")
    else:
        source = open_source(args.input, args.split)
    out = Path(args.out) if args.out else (
        Path("detections") / f"{Path(args.input).resolve().name}-{detector.name}")
    missing = [s for s in detector.sensors if s not in source.sensors]
    if missing:
        print(f"note: {source.root} has no {', '.join(missing)} images; "
              + ("the model renormalises over the sensors present" if detector.model.method
                 in ("mode", "switching", "average") else "this model cannot run without them"))
    try:
        summary = detect_to_folder(detector, source, out, overwrite=args.overwrite,
                                   resume=args.resume, strict=args.strict,
                                   max_frames=args.max_frames,
                                   draw_threshold=args.draw_threshold,
                                   write_frames=not args.no_frames,
                                   write_video=not args.no_video,
                                   video_format=args.video_format, fps=args.fps,
                                   progress=not args.quiet)
    except KeyboardInterrupt as exc:
        # The frames done are saved: say so, and how to go on.
        what = "terminated" if isinstance(exc, Terminated) else "interrupted"
        print(f"adafuse detect: {what}; {out}/results.json and frames.json hold the frames "
              "done; rerun with --resume to continue", file=sys.stderr)
        return 143 if isinstance(exc, Terminated) else 130
    finally:
        if recording is not None:
            recording.bag.close()
    if args.out_bag:
        from adafuse.deploy.bags import write_detections_bag

        n = write_detections_bag(args.out_bag, detect_out=out, storage=args.out_bag_storage)
        print(f"wrote {args.out_bag}: {n} frames of detections and gate weights "
              f"({args.out_bag_storage})")
    stages = "  ".join(f"{k} {1000 * v:.1f}" for k, v in summary.mean_timings.items())
    resumed = f" ({summary.resumed_from} done before)" if summary.resumed_from else ""
    print(f"{summary.frames} frames{resumed}, {summary.detections} detections, "
          f"{summary.frames_per_second:.1f} frames/s with reading and drawing; mean ms per "
          f"frame: {stages}")
    if summary.sensor_problems:
        print(f"{summary.sensor_problems} frames with a missing sensor file"
              + (f" ({summary.bad_files} of them with a bad one: unreadable, truncated, wrong "
                 "bit depth or size)" if summary.bad_files else "")
              + " ran without that sensor; reasons in frames.json (missing_sensors)")
    if summary.skipped:
        print(f"{summary.skipped} frames without detections: the model could not run there "
              "(reasons in frames.json, no_detections_because)")
    videos = ", ".join(str(v) for v in summary.videos)
    print(f"wrote {out}/results.json, frames.json, run.json"
          + (f", annotated frames in {out}/frames" if not args.no_frames else "")
          + (f", {videos}" if videos else ""))
    return 0
