"""AP of expert and fusion runs on a split (sensors may be missing), or of a COCO results file

Two modes. (1) RUN_DIR... --data DIR: evaluate train-expert and train-fusion runs together on
one split: every expert runs once per frame and every fusion method reuses its outputs. Prints
AP at IoU 0.6 (and writes 0.4 too) overall, per condition and for far people outdoors; with
--out also writes the report, per-frame detections with gate weights, and each method's
detections in the COCO results format. --drop-sensor simulates an unplugged sensor for a stretch
of every sequence: MoDE and average renormalise over the sensors present, late fusion and that
sensor's expert then detect nothing. (2) --gt annotations.json --detections results.json: score
a COCO results file (a list of {image_id, category_id, bbox [x, y, w, h], score}, optionally
gate_weights {modality: weight}) with the same protocol: AP, AP VOC07, AP 101-point, recall,
EER, precision/recall/F1 at a score threshold, and pycocotools' COCO AP and AP50
(docs/evaluation.md). In both modes --protocol caltech matches by the Caltech pedestrian
toolbox's rules (squarified boxes, ignore regions by intersection over the detection, an
optional evaluated height range), the computation behind published KAIST and LLVIP miss rates.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from .common import (
    add_command,
    add_protocol_options,
    positive_float,
    positive_int,
    protocol_from_args,
)

# Options of one mode only, with the value that means "not given".
_RUN_OPTIONS = {"data": None, "drop_sensor": [], "out": None, "overwrite": False,
                "max_images": None, "no_variants": False, "device": "auto"}
_FILE_OPTIONS = {"iou": None, "json": False, "score_threshold": None, "by_condition": False,
                 "interpolation": None, "no_coco": False}
_INTERPOLATIONS = ("all-point", "11-point", "101-point")  # adafuse.engine.matching's


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "evaluate", __doc__)
    p.add_argument("runs", nargs="*", metavar="RUN_DIR", help="train-expert or train-fusion "
                   "run folders (one expert per modality); mode 1")
    runs = p.add_argument_group("run folders (mode 1)")
    runs.add_argument("--data", default=None, help="dataset folder holding annotations.json")
    p.add_argument("--split", default=None,
                   help="split to evaluate (default: test for run folders, every image of "
                   "--gt)")
    runs.add_argument("--drop-sensor", action="append", default=[], metavar="MOD[:START-END]",
                      help="sensor missing on frames in [START, END) of every sequence "
                      "(fractions, e.g. depth:0.4-0.7; MOD alone = all frames); repeatable")
    runs.add_argument("--out", default=None, metavar="FILE.json",
                      help="write the report here, per-frame records to FILE.frames.json and "
                      "each method's detections (in the annotations' pixels) to "
                      "FILE.<method>.results.json, the method's ':' and '/' as '-' (e.g. "
                      "FILE.expert-rgb.results.json, FILE.mode-switching.results.json; the "
                      "report's coco_results lists them), ready for --gt/--detections; "
                      "never overwrites without --overwrite")
    runs.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    runs.add_argument("--max-images", type=positive_int, default=None,
                      help="at most this many evenly spaced frames (default: all; the results "
                      "files then cover only those frames)")
    runs.add_argument("--no-variants", action="store_true",
                      help="do not also report each MoDE run's gate used hard (switching) and "
                      "with the other box source")
    runs.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    files = p.add_argument_group("a results file (mode 2)")
    files.add_argument("--gt", default=None, metavar="ANNOTATIONS.json",
                       help="ground truth: a dataset's annotations.json")
    files.add_argument("--detections", default=None, metavar="RESULTS.json",
                       help="detections in the COCO results format")
    files.add_argument("--iou", type=positive_float, default=None,
                       help="IoU threshold of a match (default 0.6, as the paper)")
    files.add_argument("--score-threshold", type=float, default=None,
                       help="score at which precision_at, recall_at and f1_at (and the mean "
                       "gate weights) are taken (default 0.5)")
    files.add_argument("--interpolation", choices=_INTERPOLATIONS, default=None,
                       help="the AP reported as 'ap': all-point (VOC 2010+, the default), "
                       "11-point (VOC 2007) or 101-point (COCO); all three are in the --json "
                       "output anyway")
    files.add_argument("--by-condition", action="store_true",
                       help="also every condition label and far people outdoors")
    files.add_argument("--json", action="store_true",
                       help="print one JSON object (undefined values as null) instead of a "
                       "table")
    files.add_argument("--no-coco", action="store_true",
                       help="skip pycocotools' coco_ap and coco_ap50 (null; faster)")
    add_protocol_options(p.add_argument_group("matching protocol (both modes)"))
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _given(args: argparse.Namespace, options: dict) -> list[str]:
    return ["--" + k.replace("_", "-") for k, unset in options.items()
            if getattr(args, k) != unset]


def run(args: argparse.Namespace) -> int:
    from adafuse.core.errors import AdafuseError

    file_mode = args.gt is not None or args.detections is not None
    if file_mode and args.runs:
        raise AdafuseError("give run folders (RUN_DIR... --data DIR) or --gt and --detections, "
                           "not both")
    if not file_mode and not args.runs:
        raise AdafuseError("nothing to evaluate: give run folders (RUN_DIR... --data DIR) or "
                           "--gt ANNOTATIONS.json --detections RESULTS.json")
    wrong = _given(args, _RUN_OPTIONS if file_mode else _FILE_OPTIONS)
    if wrong:
        mode = "--gt/--detections" if file_mode else "run folders"
        raise AdafuseError(f"{', '.join(wrong)}: not an option with {mode} (see --help)")
    return _run_files(args) if file_mode else _run_folders(args)


def _run_files(args: argparse.Namespace) -> int:
    from adafuse.core.errors import AdafuseError
    from adafuse.engine.coco_io import evaluate_results_file, format_results_report

    if args.gt is None or args.detections is None:
        raise AdafuseError("--gt and --detections go together")
    iou = 0.6 if args.iou is None else args.iou
    if iou > 1:
        raise AdafuseError(f"--iou must be in (0, 1], got {iou}")
    report = evaluate_results_file(
        args.gt, args.detections, split=args.split, iou_threshold=iou,
        score_threshold=0.5 if args.score_threshold is None else args.score_threshold,
        interpolation=args.interpolation or "all-point", by_condition=args.by_condition,
        coco=not args.no_coco, protocol=protocol_from_args(args))
    if args.json:
        print(json.dumps(report, indent=2, allow_nan=False))
    else:
        print(format_results_report(report))
    return 0


def _run_scale(run_dir: Path) -> float:
    """The image scale of a run (a fusion run's: its first expert's); evaluate_runs has
    already checked the configs and that all runs share the scale."""
    cfg = json.loads((run_dir / "config.json").read_text())
    if "experts" in cfg:
        cfg = json.loads((Path(cfg["experts"][0]) / "config.json").read_text())
    return float(cfg.get("scale", 1.0))


def _run_folders(args: argparse.Namespace) -> int:
    from adafuse.core.errors import AdafuseError
    from adafuse.core.files import write_json
    from adafuse.data.annotations import load_dataset_index
    from adafuse.engine.coco_io import (
        frames_from_records,
        image_scales,
        results_file_glob,
        results_file_name,
        write_coco_results,
    )
    from adafuse.engine.evaluate import (
        evaluate_runs,
        format_lamr_report,
        format_report,
        parse_sensor_drop,
    )

    if args.data is None:
        raise AdafuseError("run folders need --data DIR (the dataset they are evaluated on)")
    split = args.split or "test"
    out = Path(args.out) if args.out else None
    frames_out = out.with_suffix(".frames.json") if out else None
    if out and not args.overwrite:
        for path in (out, frames_out):
            if path.exists():
                raise AdafuseError(f"{path}: exists; pass --overwrite to replace it")
        stale = sorted(out.parent.glob(results_file_glob(out)))
        if stale:
            raise AdafuseError(f"{stale[0]}: exists; pass --overwrite to replace it")
    drops = [parse_sensor_drop(t) for t in args.drop_sensor]
    report, frames = evaluate_runs(args.runs, data=args.data, split=split, drops=drops,
                                   device=args.device, max_images=args.max_images,
                                   progress=not args.quiet, variants=not args.no_variants,
                                   protocol=protocol_from_args(args))
    print(format_report(report, 0.6))
    print()
    print(format_lamr_report(report))
    for name, entry in report["methods"].items():
        if entry.get("frames_without_input"):
            print(f"  {name}: no input on {entry['frames_without_input']} frames "
                  f"({entry['why_no_input']})")
        for cond, w in entry.get("mean_frame_weights_by_condition", {}).items():
            print(f"  {name} mean weight {cond:15s} "
                  + "  ".join(f"{m} {v:.2f}" for m, v in w.items()))
    if out:
        out.parent.mkdir(parents=True, exist_ok=True)
        # Detections back in the annotations' pixels, so --gt DIR/annotations.json reads them.
        scales = image_scales(load_dataset_index(Path(args.data)),
                              _run_scale(Path(args.runs[0])))
        taken: set[str] = set()
        report["coco_results"] = {}
        for name, records in frames.items():
            path = results_file_name(out, name, taken)
            write_coco_results(path, frames_from_records(
                records, report["methods"][name]["modalities"], scales))
            report["coco_results"][name] = path.name
        write_json(out, report)
        write_json(frames_out, frames)
        print(f"wrote {out}, {frames_out} and {len(frames)} COCO results files "
              f"({results_file_glob(out)})")
    return 0
