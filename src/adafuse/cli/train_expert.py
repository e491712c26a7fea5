"""training stage 1: train one Fast R-CNN expert (CifarNet, CifarNet-BN, GoogLeNet-xxs or
ResNet-18) on one modality

Train one expert alone on the train split with a named recipe (--recipe default: CifarNet-BN,
AdamW, warm-up and cosine decay; --recipe paper: the release's CifarNet, SGD and step schedule),
dense sliding-window proposals, 2 images per batch. Logs to RUN_DIR/log.csv, validates on the
val split, checkpoints atomically to RUN_DIR/checkpoint.safetensors and finally prints the test
split's AP at IoU 0.6, overall and per condition. Runs unchanged under torchrun
--nproc_per_node=N (DistributedDataParallel).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from .common import add_command, add_run_options, positive_float, positive_int


def add_parser(sub: argparse._SubParsersAction) -> None:
    from adafuse.data.flow import FLOW_METHODS
    from adafuse.data.modalities import MODALITIES
    from adafuse.data.negatives import DEFAULT_NEGATIVE_FRACTION
    from adafuse.engine.stages import OPTIMIZERS
    from adafuse.engine.train_expert import ARCH_SOLVER_DEFAULTS, LR_SCHEDULES, RECIPES
    from adafuse.models import IMAGENET_SOURCES

    p = add_command(sub, "train-expert", __doc__)
    p.add_argument("--data", required=True, help="dataset folder holding annotations.json")
    p.add_argument("--modality", required=True, choices=list(MODALITIES),
                   help="input modality")
    recipe_help = "; ".join(
        f"{name}: {r['arch']}, {r['optimizer']} lr {r['lr']}, {r['lr_schedule']} schedule"
        f"{', warm-up ' + str(r['warmup_iters']) if r['warmup_iters'] else ''}, "
        f"{r['regions_per_image']} regions per image" for name, r in RECIPES.items())
    p.add_argument("--recipe", default="default", choices=list(RECIPES),
                   help=f"training recipe; the options below override it ({recipe_help}). "
                   "paper = the release's solver and network exactly")
    p.add_argument("--arch", default=None, choices=list(ARCH_SOLVER_DEFAULTS),
                   help="expert architecture (default: the recipe's)")
    p.add_argument("--out", required=True, metavar="RUN_DIR", help="output folder of the run")
    p.add_argument("--iters", type=positive_int, default=2000, help="training steps")
    p.add_argument("--optimizer", default=None, choices=list(OPTIMIZERS),
                   help="default: the recipe's")
    p.add_argument("--lr", type=positive_float, default=None,
                   help="base learning rate (default: the recipe's)")
    p.add_argument("--momentum", type=float, default=None,
                   help="SGD momentum or AdamW's beta1 (default: the recipe's, 0.9)")
    p.add_argument("--lr-schedule", default=None, choices=list(LR_SCHEDULES),
                   help="step (x --lr-gamma every --lr-step) or cosine (to 0 at --iters); "
                   "default: the recipe's")
    p.add_argument("--warmup-iters", type=int, default=None,
                   help="linear learning-rate warm-up steps (default: the recipe's)")
    p.add_argument("--regions-per-image", type=positive_int, default=None,
                   help="sampled regions per image and step, 25%% people (default: the "
                   "recipe's)")
    p.add_argument("--weight-decay", type=float, default=None,
                   help="weight decay (default: the recipe's, else the architecture's)")
    p.add_argument("--lr-step", type=positive_int, default=None,
                   help="steps between learning-rate drops (default: the architecture's)")
    p.add_argument("--lr-gamma", type=positive_float, default=None,
                   help="learning-rate factor at each drop (default: the architecture's)")
    p.add_argument("--first-conv-lr-mult", type=positive_float, default=None,
                   help="learning-rate factor of the first conv layer (default: CifarNet "
                   "1/64^2, undoing its input-scaled init; GoogLeNet-xxs 1)")
    p.add_argument("--hard-negative-fraction", type=float, default=0.5,
                   help="fraction of background regions chosen as the highest-scoring of a "
                   "random pool (0: uniform background sampling, as in the release)")
    p.add_argument("--hard-negative-pool", type=positive_int, default=512,
                   help="random background windows per image scored to find hard negatives")
    p.add_argument("--init-weights", metavar="FILE_OR_RUN|imagenet", default=None,
                   help="start from these weights instead of from scratch: a .safetensors "
                   "file or a train-expert run folder; every tensor that fits by name and "
                   "shape is loaded (e.g. fine-tune a shipped or simulation-trained expert on "
                   "your data); the file's sha256 goes into config.json. 'imagenet': the "
                   "backbone from torchvision's ImageNet weights (read from its cache, "
                   "$TORCH_HOME/hub/checkpoints, or downloaded there), for --arch "
                   f"{' and '.join(IMAGENET_SOURCES)} on 3-channel input; an error, not "
                   "training from scratch, where they cannot be had")
    neg = p.add_argument_group(
        "negatives", "people-free photographs as extra background frames (--modality rgb only)")
    neg.add_argument("--negative-images", metavar="DIR", default=None,
                     help="a folder of people-free RGB photographs (the images directly in it, "
                     "not its subfolders; each must be readable by OpenCV): drawn in place of "
                     "training frames, cropped at the frame's aspect ratio, resized to its "
                     "size and augmented like it; every region of them is background. Their "
                     "names and sha256 go into config.json; default: none")
    neg.add_argument("--negative-fraction", type=float, default=None, metavar="F",
                     help="fraction of the training frames drawn that negatives replace "
                     f"(default {DEFAULT_NEGATIVE_FRACTION} with --negative-images)")
    aug = p.add_argument_group(
        "augmentation", "training images only; colour jitter touches camera channels (RGB), "
        "never jet depth or flow, whose colours are measurements; flips negate flow's "
        "horizontal component")
    aug.add_argument("--flip", type=float, default=0.5, metavar="P",
                     help="probability of a horizontal flip")
    aug.add_argument("--hue-jitter", type=float, default=20.0, metavar="DEG",
                     help="hue shifted by up to +-DEG degrees")
    aug.add_argument("--saturation-jitter", type=float, default=0.3, metavar="F",
                     help="saturation scaled by a factor in [1-F, 1+F]")
    aug.add_argument("--brightness-jitter", type=float, default=0.25, metavar="F",
                     help="brightness scaled by a factor in [1-F, 1+F]")
    aug.add_argument("--contrast-jitter", type=float, default=0.25, metavar="F",
                     help="contrast scaled by a factor in [1-F, 1+F]")
    aug.add_argument("--no-augment", action="store_true",
                     help="train on the images as they are (the release's setting)")
    p.add_argument("--scale", type=positive_float, default=1.0,
                   help="resize factor for all images (e.g. 0.5 for faster CPU training)")
    p.add_argument("--flow-method", default="auto", choices=list(FLOW_METHODS),
                   help="optical flow for --modality flow (auto: Brox with OpenCV CUDA, else "
                   "Farneback)")
    add_run_options(p)
    p.set_defaults(func=run)



def run(args: argparse.Namespace) -> int:
    from adafuse.engine.metrics import APResult
    from adafuse.engine.train_expert import (
        AUGMENTATION_OFF,
        build_train_config,
        format_ap_table,
        train_expert,
    )

    cfg = build_train_config(
        data=args.data, modality=args.modality, arch=args.arch, out=args.out, iters=args.iters,
        recipe=args.recipe, optimizer=args.optimizer, lr_schedule=args.lr_schedule,
        warmup_iters=args.warmup_iters, regions_per_image=args.regions_per_image,
        lr=args.lr, momentum=args.momentum, weight_decay=args.weight_decay,
        lr_step=args.lr_step, lr_gamma=args.lr_gamma, first_conv_lr_mult=args.first_conv_lr_mult,
        seed=args.seed, device=args.device, scale=args.scale, val_every=args.val_every,
        checkpoint_every=args.checkpoint_every, log_every=args.log_every, workers=args.workers,
        flow_method=args.flow_method, hard_negative_fraction=args.hard_negative_fraction,
        hard_negative_pool=args.hard_negative_pool,
        init_weights=args.init_weights, negative_images=args.negative_images,
        negative_fraction=args.negative_fraction,
        **(AUGMENTATION_OFF if args.no_augment else dict(
            augment_flip=args.flip, augment_hue_degrees=args.hue_jitter,
            augment_saturation=args.saturation_jitter,
            augment_brightness=args.brightness_jitter, augment_contrast=args.contrast_jitter)),
        test_eval=not args.no_test_eval,
        max_eval_images=args.max_eval_images, progress=not args.quiet,
    )
    result = train_expert(cfg, resume=args.resume)
    if result.test is not None:
        print(f"test AP at IoU 0.6 after {result.step} steps ({cfg.recipe} recipe, {cfg.arch}, "
              f"{cfg.modality}):")
        print(format_ap_table(result.test))
        report = json.loads((Path(args.out) / "test_eval.json").read_text())
        print("by person height (px at 480 rows) and distance:")
        print(format_ap_table({k: APResult(**v) for k, v in report["by_size_iou_0.6"].items()}))
        train = APResult(**report["train_iou_0.6"])
        print(f"training frames: AP {100 * train.ap:.1f}, recall {100 * train.recall:.1f} "
              f"({train.num_images} frames)")
    print(f"outputs in {args.out}: config.json, log.csv, curves.png, checkpoint.safetensors, "
          f"model.safetensors{', test_eval.json' if result.test is not None else ''}")
    return 0
