"""export a model to ONNX (--out FILE.onnx) or to a shipped-model folder

Export a shipped model or a train-expert / train-fusion run. With --out FILE.onnx: one ONNX
graph of the backbones, region heads and fusion (inputs: one encoded image per modality, the
region boxes and which sensors are present; outputs: per-region scores, boxes and gate weights;
the sliding windows and NMS stay outside, described in FILE.onnx.json). Needs pip install
'adafuse[export]'. With --out DIR: the self-contained shipped-model format (model.json,
safetensors weights, model card) that --model and adafuse.Detector.load accept, without the run
folders' absolute paths.
"""

from __future__ import annotations

import argparse

from .common import add_command, positive_int


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "export", __doc__)
    p.add_argument("--model", required=True, metavar="NAME_OR_PATH",
                   help="shipped model name or model / run folder")
    p.add_argument("--out", required=True, metavar="FILE.onnx|DIR",
                   help="an .onnx file, or a folder for the shipped-model format")
    p.add_argument("--name", default=None, help="model name in a shipped folder (default: "
                   "the folder's name)")
    p.add_argument("--height", type=positive_int, default=480,
                   help="frame height the ONNX graph is traced at (its H, W stay dynamic)")
    p.add_argument("--width", type=positive_int, default=640, help="frame width for tracing")
    p.add_argument("--opset", type=positive_int, default=None,
                   help="ONNX opset (default: adafuse.deploy.export.DEFAULT_OPSET)")
    p.add_argument("--check", action="store_true",
                   help="run the ONNX file with onnxruntime on a random frame and print the "
                   "largest difference from PyTorch")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from adafuse.deploy.export import DEFAULT_OPSET, export_onnx, onnxruntime_check
    from adafuse.deploy.zoo import load_model, save_model

    model = load_model(args.model)
    out = Path(args.out)
    if out.suffix.lower() != ".onnx":
        save_model(model, out, name=args.name or out.name, overwrite=args.overwrite)
        print(f"wrote {out} ({', '.join(sorted(p.name for p in out.iterdir()))})")
        return 0
    export_onnx(model, out, height=args.height, width=args.width,
                opset=args.opset or DEFAULT_OPSET, overwrite=args.overwrite)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB) and {out.name}.json")
    if args.check:
        diffs = onnxruntime_check(model, out, height=args.height, width=args.width)
        print("onnxruntime vs PyTorch, max abs difference: "
              + ", ".join(f"{k} {v:.2e}" for k, v in diffs.items()))
    return 0
