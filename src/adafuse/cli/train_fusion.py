"""training stage 2: fuse trained experts (MoDE gate, late fusion, average, switching)

Train the fusion of M >= 2 trained experts on the val split (or --train-split), the experts
frozen: mode (the mixture of deep experts: a gating network weighs each expert per region, loss
-log sum_i g_i p_i), switching (the same gate used hard: the argmax expert alone), late (a
classifier on the concatenated region features) or average (no training). Dropout after every
expert layer (0.1 after ReLUs, 0.5 in FC layers) during training only. Logs to RUN_DIR/log.csv,
checkpoints atomically, and finally writes the test split's AP (test_eval.json) and per-frame
detections with gate weights (test_frames.json). Runs under torchrun like train-expert.
"""

from __future__ import annotations

import argparse

from .common import add_command, add_run_options, positive_float, positive_int


def add_parser(sub: argparse._SubParsersAction) -> None:
    from adafuse.detector import FUSION_METHODS
    from adafuse.engine.stages import OPTIMIZERS
    from adafuse.engine.train_fusion import TRAIN_SPLITS
    from adafuse.fusion import GATE_INPUTS

    p = add_command(sub, "train-fusion", __doc__)
    p.add_argument("--method", required=True, choices=FUSION_METHODS, help="fusion method")
    p.add_argument("--experts", required=True, nargs="+", metavar="RUN_DIR",
                   help="train-expert run folders, one per modality, same architecture")
    p.add_argument("--data", required=True, help="dataset folder holding annotations.json")
    p.add_argument("--out", required=True, metavar="RUN_DIR", help="output folder of the run")
    p.add_argument("--iters", type=positive_int, default=2500,
                   help="training steps (the paper: 2500-10000; average: none)")
    p.add_argument("--optimizer", default="sgd", choices=OPTIMIZERS,
                   help="sgd (the paper's) or adamw (decoupled weight decay, none on biases)")
    p.add_argument("--lr", type=positive_float, default=0.001, help="learning rate")
    p.add_argument("--momentum", type=float, default=0.9,
                   help="SGD momentum (AdamW: beta1)")
    p.add_argument("--weight-decay", type=float, default=0.0005, help="weight decay")
    p.add_argument("--lr-step", type=positive_int, default=100000,
                   help="steps between learning-rate drops")
    p.add_argument("--lr-gamma", type=positive_float, default=0.1,
                   help="learning-rate factor at each drop")
    p.add_argument("--relu-dropout", type=float, default=0.1,
                   help="stage-2 dropout after every expert ReLU")
    p.add_argument("--fc-dropout", type=float, default=0.5,
                   help="stage-2 dropout in the experts' fully connected layers")
    p.add_argument("--sensor-dropout", type=float, default=0.0,
                   help="probability per training image that one random sensor is marked "
                   "missing (beyond the paper)")
    p.add_argument("--train-split", default="val", choices=TRAIN_SPLITS,
                   help="frames stage 2 trains on: val (the paper's; the experts never saw "
                   "them) or train+val / train (more worlds)")
    p.add_argument("--gate-input", default="regions", choices=GATE_INPUTS,
                   help="what the gate (mode, switching) reads: regions (the paper's gate: "
                   "each expert's pooled region maps) or regions+frame (also each expert's "
                   "frame context, the mean of its whole feature map: how dark or blurred the "
                   "frame looks to it; CifarNet experts) or regions+scores (also each "
                   "expert's person log-odds of the region; CifarNet experts)")
    p.add_argument("--box-source", default="gated",
                   help="boxes of the fused detector: 'gated' (the mean of the experts' "
                   "regressed boxes weighted by the fusion's weights), 'posterior' (weighted by "
                   "each expert's share of the fused person probability) or a modality name "
                   "(that expert's boxes, as the authors' release does with rgb)")
    p.add_argument("--expert-cache", action="store_true",
                   help="run the frozen experts' backbones once per training frame and train "
                   "from their maps, cached in memory (about 5x faster steps), instead of on "
                   "every step's frames as the release does; stage-2 dropout then acts on the "
                   "backbones' output maps only, not after each of their ReLUs, which changes "
                   "what is learned (docs/results.md, 'The region pipeline')")
    p.add_argument("--hard-negative-fraction", type=float, default=0.5,
                   help="fraction of background regions chosen as the highest-scoring (mean "
                   "of the experts) of a random pool")
    add_run_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from adafuse.engine.metrics import APResult
    from adafuse.engine.train_expert import format_ap_table
    from adafuse.engine.train_fusion import build_fusion_config, train_fusion

    cfg = build_fusion_config(
        data=args.data, method=args.method, experts=args.experts, out=args.out,
        iters=args.iters, optimizer=args.optimizer, lr=args.lr, momentum=args.momentum,
        weight_decay=args.weight_decay,
        lr_step=args.lr_step, lr_gamma=args.lr_gamma, relu_dropout=args.relu_dropout,
        fc_dropout=args.fc_dropout, sensor_dropout=args.sensor_dropout,
        train_split=args.train_split, gate_input=args.gate_input, box_source=args.box_source,
        hard_negative_fraction=args.hard_negative_fraction,
        expert_cache=args.expert_cache, seed=args.seed, device=args.device,
        val_every=args.val_every,
        checkpoint_every=args.checkpoint_every, log_every=args.log_every, workers=args.workers,
        test_eval=not args.no_test_eval, max_eval_images=args.max_eval_images,
        progress=not args.quiet,
    )
    result = train_fusion(cfg, resume=args.resume)
    if result.test is not None:
        table = {k: APResult(**v) for k, v in result.test["iou_0.6"].items()}
        print(f"test AP at IoU 0.6 after {result.step} steps ({args.method}):")
        print(format_ap_table(table))
        weights = result.test.get("mean_frame_weights_by_condition", {})
        for cond, w in weights.items():
            print(f"  mean gate weight {cond:15s} "
                  + "  ".join(f"{m} {v:.2f}" for m, v in w.items()))
    print(f"outputs in {args.out}: config.json, model.safetensors"
          + (", log.csv, checkpoint.safetensors" if cfg.iters else "")
          + (", test_eval.json, test_frames.json" if result.test is not None else ""))
    return 0
