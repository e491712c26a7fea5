"""Training stage 1: one Fast R-CNN expert on one modality, alone.

Solver (METHOD.md, the release's settings): SGD, momentum 0.9, learning rate 0.001, biases at
twice the learning rate (Fast R-CNN's ``lr_mult: 2``), CifarNet's conv1 at 1/64**2 of it (see
ARCH_SOLVER_DEFAULTS), weight decay by architecture (CifarNet
0.004, GoogLeNet-xxs 0.0002), a step schedule (CifarNet x0.1 every 60000 steps, GoogLeNet-xxs
x0.96 every 30000). A step is one batch of 2 images per process with 64 sampled regions each
(128 per batch, 25% foreground). Unlike the release, training images are augmented by default
(`adafuse.data.augment`: horizontal flips, colour jitter of camera channels only); without it
the RGB expert learned the training worlds' colours (AP 11.7 on train frames, 1.7 on test).

The loop (steps, log, validation, checkpoints, resume, DDP) is `adafuse.engine.trainer.Trainer`;
this module supplies the expert, its solver, the training set and the step (`training_step`).

Reproducibility: the model is initialised from ``seed``; the image order of each epoch is
DistributedSampler's permutation of ``(seed, epoch)``; before each step the torch generators
(dropout) and the region sampler's generator are seeded from ``(seed, step, rank)``. A run
therefore depends only on the step reached, so ``--resume`` from a checkpoint continues to the
same weights, bit for bit, as an uninterrupted run on the same machine and thread count.

Distributed: when started by ``torchrun`` (``WORLD_SIZE`` > 1) the process group is created
(gloo on CPU, NCCL on CUDA), the model wrapped in DistributedDataParallel and the training set
sharded with a DistributedSampler; only rank 0 writes logs, checkpoints and evaluations. An
already initialised process group is used as is.

Outputs in RUN_DIR: ``config.json`` (resolved config), ``log.csv`` (loss, learning rate, speed,
validation AP), ``checkpoint.safetensors`` (latest, atomic), ``model.safetensors`` (final
weights), ``test_eval.json`` (test-split AP at IoU 0.6 and 0.4 overall, per condition, per
person height and distance, and AP on training frames), ``curves.png`` (loss and validation
AP over steps), ``tb/`` (TensorBoard, if installed).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from tqdm import tqdm

from adafuse.core.errors import AdafuseError
from adafuse.core.files import read_json, tensor_digest, write_json
from adafuse.data.annotations import condition_order, load_dataset_index
from adafuse.data.augment import TrainAugmentation
from adafuse.data.flow import FlowSettings
from adafuse.data.loader import Batch, DetectionDataset, collate_samples
from adafuse.data.modalities import PIXEL_MEANS_BGR, get_modality
from adafuse.data.negatives import DEFAULT_NEGATIVE_FRACTION, NegativeMix, scan_negative_images
from adafuse.detector import RegionPipeline
from adafuse.engine.checkpoint import load_matching_weights, save_weights
from adafuse.engine.common import run_distributed
from adafuse.engine.matching import ImageResult
from adafuse.engine.metrics import APResult, evaluate_by_condition
from adafuse.engine.plots import plot_training_curves
from adafuse.engine.stages import (
    RESUMABLE_KEYS,
    LoopSettings,
    SamplingSettings,
    SolverSettings,
    adamw_groups,
    build_region_sampler,
    check_run_folder,
    check_settings,
    resolved_config,
    test_split_report,
)
from adafuse.engine.trainer import (
    StepOutput,
    Trainer,
    check_ranks_agree,
    restore_checkpoint,
)
from adafuse.models import (
    ARCHITECTURES,
    IMAGENET_SOURCES,
    FastRCNNExpert,
    build_expert,
    fast_rcnn_loss,
    format_imagenet_report,
    load_imagenet_weights,
)
from adafuse.models.losses import FastRCNNLoss
from adafuse.ops import RegionSampler, SlidingWindowProposals, geometric_heights, sample_regions
from adafuse.ops.proposals import DEFAULT_ASPECT_RATIOS, DEFAULT_STRIDE_FRACTION

__all__ = [
    "ARCH_SOLVER_DEFAULTS",
    "AUGMENTATION_OFF",
    "IMAGENET",
    "RECIPES",
    "TrainExpertConfig",
    "TrainResult",
    "build_optimizer",
    "build_proposals",
    "build_scheduler",
    "build_train_config",
    "config_from_run",
    "detect_dataset",
    "evaluate_expert",
    "train_expert",
    "training_augmentation",
    "training_step",
]

# The release's solver settings per architecture (METHOD.md, "Solvers").
# ``first_conv_lr_mult``: CifarNet's conv1 is initialised for inputs of std ~64 (mean-subtracted
# 0-255 pixels, models/cifarnet.py ``input_std``), i.e. 64x smaller weights receiving 64x larger
# gradients than for unit-scale inputs, so plain SGD would move it 64**2 times faster than the
# rest of the network (it diverges within ~10 steps at lr 0.001). Scaling its learning rate by
# 1 / 64**2 makes the update exactly that of training on unit-scale inputs.
ARCH_SOLVER_DEFAULTS: dict[str, dict[str, float]] = {
    "cifarnet": {"weight_decay": 0.004, "lr_step": 60000, "lr_gamma": 0.1,
                 "first_conv_lr_mult": 1.0 / 64.0**2},
    # Batch normalisation after conv1 makes its input scale irrelevant: no conv1 factor.
    "cifarnet-bn": {"weight_decay": 0.004, "lr_step": 60000, "lr_gamma": 0.1,
                    "first_conv_lr_mult": 1.0},
    "cifarnet-bn-align": {"weight_decay": 0.004, "lr_step": 60000, "lr_gamma": 0.1,
                          "first_conv_lr_mult": 1.0},
    "googlenet-xxs": {"weight_decay": 0.0002, "lr_step": 30000, "lr_gamma": 0.96,
                      "first_conv_lr_mult": 1.0},
    "googlenet-xxs-bn-align": {"weight_decay": 0.0002, "lr_step": 30000, "lr_gamma": 0.96,
                               "first_conv_lr_mult": 1.0},
    "googlenet-xxs-bn-align-s8": {"weight_decay": 0.0002, "lr_step": 30000, "lr_gamma": 0.96,
                                  "first_conv_lr_mult": 1.0},
    # No release setting exists for ResNet-18: GoogLeNet-xxs's, whose head it shares.
    "resnet18-align": {"weight_decay": 0.0002, "lr_step": 30000, "lr_gamma": 0.96,
                       "first_conv_lr_mult": 1.0},
}
# The named training recipes (settings the user did not give come from the recipe, then from
# the architecture's defaults above).
# - paper: the release's solver and network exactly (SGD, step schedule, CifarNet), so that
#   the paper's setting stays reproducible.
# - default: chosen by measurement for accuracy per CPU-minute (docs/results.md, "Expert
#   recipes"): a normalised CifarNet at stride 8 with RoI Align, AdamW with a linear warm-up
#   and cosine decay, 128 regions per image.
RECIPES: dict[str, dict[str, Any]] = {
    "paper": {"arch": "cifarnet", "optimizer": "sgd", "lr": 0.001, "momentum": 0.9,
              "lr_schedule": "step", "warmup_iters": 0, "regions_per_image": 64},
    "default": {"arch": "cifarnet-bn-align", "optimizer": "adamw", "lr": 0.002, "momentum": 0.9,
                "weight_decay": 0.05, "lr_schedule": "cosine", "warmup_iters": 100,
                "regions_per_image": 128, "first_conv_lr_mult": 1.0},
}
LR_SCHEDULES = ("step", "cosine")
# The init_weights value that asks for torchvision's ImageNet backbone weights.
IMAGENET = "imagenet"


@dataclass(frozen=True, kw_only=True)
class TrainExpertConfig(SolverSettings, SamplingSettings, LoopSettings):
    """The resolved settings of a stage-1 run (written to RUN_DIR/config.json and into every
    checkpoint): the expert's own below, and the solver, sampling and loop parts both stages
    share (`adafuse.engine.stages`). Build it with `build_train_config`, which fills the
    recipe's and the architecture's defaults."""

    data: str
    modality: str
    arch: str
    out: str
    # The recipe's and the architecture's settings have no default here: `build_train_config`
    # fills them from RECIPES and ARCH_SOLVER_DEFAULTS, the one place they stand (and
    # `config_from_run` reads a run made before recipes existed as the paper recipe's).
    recipe: str
    iters: int = 2000
    lr_schedule: str  # step: x lr_gamma every lr_step; cosine: to 0 at iters
    warmup_iters: int  # linear warm-up from lr / 100
    weight_decay: float
    lr_step: int
    first_conv_lr_mult: float
    scale: float = 1.0
    flow_method: str = "auto"
    # Sliding windows for an image of height H: heights from proposal_min_height * H / 480 to
    # proposal_max_height * H / 480 (the defaults of adafuse.ops tuned for 640x480, scaled).
    proposal_min_height: float = 24.0
    proposal_max_height: float = 480.0
    proposal_height_step: float = 1.5
    proposal_aspect_ratios: tuple[float, ...] = DEFAULT_ASPECT_RATIOS
    proposal_stride_fraction: tuple[float, float] = DEFAULT_STRIDE_FRACTION
    # Training augmentation (adafuse.data.augment.TrainAugmentation; 0 turns a part off).
    augment_flip: float = 0.5
    augment_hue_degrees: float = 20.0
    augment_saturation: float = 0.3
    augment_brightness: float = 0.25
    augment_contrast: float = 0.25
    # Initial weights (a safetensors file or a train-expert run folder): every tensor that
    # fits by name and shape, e.g. to fine-tune a shipped or simulation-trained expert on
    # real data; IMAGENET ("imagenet"): the backbone from torchvision's ImageNet weights
    # (adafuse.models.imagenet; a file named so is "./imagenet"). None = from scratch (seeded).
    init_weights: str | None = None
    # People-free RGB photographs (adafuse.data.negatives): a folder whose images replace
    # ``negative_fraction`` of the training frames drawn (DEFAULT_NEGATIVE_FRACTION when the
    # folder is given). None = no negatives (the fraction too, so older runs compare equal).
    negative_images: str | None = None
    negative_fraction: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def build_train_config(**settings: Any) -> TrainExpertConfig:
    """Validate settings and fill the defaults: a setting left out or None takes the recipe's
    value (``recipe``, default ``"default"``; see RECIPES), then the architecture's
    (ARCH_SOLVER_DEFAULTS). Raises AdafuseError naming the bad argument."""
    recipe = settings.get("recipe") or "default"
    if recipe not in RECIPES:
        raise AdafuseError(f"unknown --recipe {recipe!r}; choose one of {', '.join(RECIPES)}")
    settings["recipe"] = recipe
    for key, value in RECIPES[recipe].items():
        if settings.get(key) is None:
            settings[key] = value
            if key == "warmup_iters":  # a short run warms up over at most a tenth of it
                settings[key] = min(value, int(settings.get("iters", 2000)) // 10)
    arch = settings.get("arch")
    if arch not in ARCHITECTURES:
        raise AdafuseError(
            f"unknown --arch {arch!r}; choose one of {', '.join(ARCHITECTURES)}"
        )
    get_modality(str(settings.get("modality")))
    if settings.get("negative_images") is not None and settings.get("negative_fraction") is None:
        settings["negative_fraction"] = DEFAULT_NEGATIVE_FRACTION
    for key, value in ARCH_SOLVER_DEFAULTS[arch].items():
        if settings.get(key) is None:
            settings[key] = value
    settings = {k: v for k, v in settings.items() if v is not None}
    try:
        cfg = TrainExpertConfig(**settings)
    except TypeError as exc:
        raise AdafuseError(f"bad training setting: {exc}") from None
    check_settings(cfg, [
        (cfg.iters >= 1, "--iters must be >= 1"),
        (cfg.lr_schedule in LR_SCHEDULES,
         f"--lr-schedule must be one of {', '.join(LR_SCHEDULES)}"),
        (0 <= cfg.warmup_iters < cfg.iters, "--warmup-iters must be in [0, --iters)"),
        (cfg.first_conv_lr_mult > 0, "--first-conv-lr-mult must be positive"),
        (0 < cfg.scale <= 4, "--scale must be in (0, 4]"),
        (cfg.negative_fraction is None or cfg.negative_images is not None,
         "--negative-fraction needs --negative-images DIR"),
        (cfg.negative_images is None or cfg.modality == "rgb",
         f"--negative-images is for --modality rgb only: its people-free photographs are RGB, "
         f"and a {cfg.modality} expert has no people-free {cfg.modality} frames to go with them"),
        (cfg.negative_fraction is None or 0 < cfg.negative_fraction < 1,
         "--negative-fraction must be in (0, 1)"),
    ])
    try:
        training_augmentation(cfg)
    except ValueError as exc:
        raise AdafuseError(f"bad augmentation setting: {exc}") from None
    if cfg.init_weights == IMAGENET:
        _check_imagenet_init(cfg)
    return cfg


def _check_imagenet_init(cfg: TrainExpertConfig) -> None:
    """Refuse ``init_weights="imagenet"`` before any data is read where it cannot apply."""
    if cfg.arch not in IMAGENET_SOURCES:
        raise AdafuseError(
            f"--init-weights imagenet: no ImageNet mapping for --arch {cfg.arch}; there is one "
            f"for {', '.join(IMAGENET_SOURCES)} (or give a weights file, or leave "
            "--init-weights out to train from scratch)")
    channels = get_modality(cfg.modality).channels
    if channels != 3:
        raise AdafuseError(
            f"--init-weights imagenet: ImageNet weights take 3-channel colour images, and "
            f"--modality {cfg.modality} gives {channels} channels (leave --init-weights out to "
            "train from scratch)")


# The config settings that turn every part of the training augmentation off (the release's
# setting: train-expert --no-augment, benchmark --no-augment).
AUGMENTATION_OFF: dict[str, float] = {
    "augment_flip": 0.0, "augment_hue_degrees": 0.0, "augment_saturation": 0.0,
    "augment_brightness": 0.0, "augment_contrast": 0.0}


def training_augmentation(cfg: TrainExpertConfig) -> TrainAugmentation | None:
    """The config's augmentation, or None when every part is off."""
    aug = TrainAugmentation(flip_probability=cfg.augment_flip,
                            hue_degrees=cfg.augment_hue_degrees,
                            saturation=cfg.augment_saturation,
                            brightness=cfg.augment_brightness, contrast=cfg.augment_contrast)
    return aug if aug.flip_probability > 0 or aug.changes_colour else None


def build_proposals(cfg: TrainExpertConfig, image_height: int) -> SlidingWindowProposals:
    """Sliding windows for images ``image_height`` pixels high: the 640x480 defaults with the
    window heights scaled by ``image_height / 480`` (so the count stays ~10k per image)."""
    k = image_height / 480.0
    heights = geometric_heights(cfg.proposal_min_height * k, cfg.proposal_max_height * k,
                                cfg.proposal_height_step)
    return SlidingWindowProposals(heights=heights, aspect_ratios=cfg.proposal_aspect_ratios,
                                  stride_fraction=cfg.proposal_stride_fraction)


def training_step(
    model: nn.Module,
    batch: Batch,
    proposals: SlidingWindowProposals,
    sampler: RegionSampler,
    generator: torch.Generator,
    device: torch.device,
) -> tuple[FastRCNNLoss, int, int]:
    """Forward one batch and return (loss, foreground regions, regions); no backward.

    Per image, the sliding windows of its (unpadded) size plus its labelled people are labelled
    and sampled by ``sampler``; ignored people are passed as ignored boxes (neither foreground
    nor background). When the sampler mines hard negatives it scores candidate windows on the
    batch's own feature map (no gradient). ``model`` may be DDP-wrapped.
    """
    expert = getattr(model, "module", model)
    labels: list[Tensor] = []
    targets: list[Tensor] = []

    def select_regions(feature_map: Tensor) -> list[Tensor]:
        def score(i: int, b: Tensor) -> Tensor:
            return expert.score_regions(feature_map[i : i + 1], b.to(feature_map.device))

        regions = []
        for s in sample_regions(sampler, proposals, batch.boxes, batch.ignore, batch.sizes,
                                generator=generator, score_fn=score):
            regions.append(s.boxes.to(device))
            labels.append(s.labels)
            targets.append(s.regression_targets)
        return regions

    out = model(batch.images.to(device, non_blocking=True), select_regions=select_regions)
    all_labels = torch.cat(labels).to(device)
    loss = fast_rcnn_loss(out.class_logits, out.box_deltas, all_labels,
                          torch.cat(targets).to(device))
    return loss, int((all_labels > 0).sum()), int(all_labels.numel())


@torch.no_grad()
def detect_dataset(
    model: FastRCNNExpert,
    dataset: DetectionDataset,
    proposals: SlidingWindowProposals,
    device: torch.device,
    max_images: int | None = None,
    progress: bool = False,
) -> list[ImageResult]:
    """Detections (after NMS 0.3, at most 100) and ground truth of every frame of ``dataset``
    (or of ``max_images`` evenly spaced ones), in the dataset's (possibly resized) pixels."""
    n = len(dataset) if max_images is None else min(len(dataset), max_images)
    # Evenly spaced frames when capped, so every part of the sequence is represented.
    indices = np.linspace(0, len(dataset) - 1, n).round().astype(int) if n else []
    results: list[ImageResult] = []
    # The evaluation's region path (`RegionPipeline`): candidates from the window table for
    # RoI Align experts, every window otherwise.
    pipeline = RegionPipeline(experts={"expert": model}, detectors={}, singles=("expert",))
    windows: dict[tuple[int, int], Tensor] = {}
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            for i in tqdm(indices, desc="evaluate", disable=not progress, leave=False):
                s = dataset[int(i)]
                if s.size not in windows:
                    windows[s.size] = proposals(s.size).to(device)
                fmap = model.backbone(s.image[None].to(device))
                det = pipeline({"expert": fmap}, windows[s.size], s.size,
                               {"expert": True})["expert"]
                results.append(ImageResult(
                    det_boxes=det.boxes.cpu().numpy(), det_scores=det.scores.cpu().numpy(),
                    gt_boxes=s.boxes.numpy(), gt_ignore=s.ignore.numpy(),
                    condition=s.condition, gt_distances=s.distances.numpy(),
                ))
    finally:
        model.train(was_training)
    return results


def evaluate_expert(
    model: FastRCNNExpert,
    dataset: DetectionDataset,
    proposals: SlidingWindowProposals,
    device: torch.device,
    iou_threshold: float = 0.6,
    max_images: int | None = None,
    progress: bool = False,
) -> dict[str, APResult]:
    """Simple AP at ``iou_threshold`` on ``dataset`` overall, per condition and for far people
    outdoors (`adafuse.engine.metrics.evaluate_by_condition`)."""
    results = detect_dataset(model, dataset, proposals, device, max_images, progress)
    return dict(evaluate_by_condition(results, iou_threshold,
                                      conditions=condition_order(dataset.images)))


def format_ap_table(results: dict[str, APResult]) -> str:
    """One line per subset: AP, recall and counts."""
    lines = []
    for key, r in results.items():
        ap = "  n/a" if math.isnan(r.ap) else f"{100 * r.ap:5.1f}"
        rec = "  n/a" if math.isnan(r.recall) else f"{100 * r.recall:5.1f}"
        lines.append(f"  {key:15s} AP {ap}  recall {rec}  ({r.num_gt} people, "
                     f"{r.num_images} frames)")
    return "\n".join(lines)


@dataclass
class TrainResult:
    """What `train_expert` returns (on every rank)."""

    step: int
    weights_digest: str  # sha256 of the final weights (equal on all ranks under DDP)
    val_history: list[tuple[int, float]] = field(default_factory=list)
    test: dict[str, APResult] | None = None
    loss_history: list[tuple[int, float]] = field(default_factory=list)
    images_per_second: float = 0.0


def _first_conv(model: FastRCNNExpert) -> tuple[nn.Conv2d, set[int]]:
    """The backbone's first convolution (its own learning-rate factor) and its parameter ids."""
    first = next(m for m in model.backbone.modules() if isinstance(m, nn.Conv2d))
    return first, {id(p) for p in first.parameters()}


def build_optimizer(model: FastRCNNExpert, cfg: TrainExpertConfig) -> torch.optim.Optimizer:
    """SGD with the release's parameter groups (`_param_groups`), or AdamW (decoupled weight
    decay on weights; none on biases and normalisation parameters, as is usual for AdamW)."""
    if cfg.optimizer == "sgd":
        return torch.optim.SGD(_param_groups(model, cfg), lr=cfg.lr, momentum=cfg.momentum)
    first, first_ids = _first_conv(model)
    rest = [(n, p) for n, p in model.named_parameters() if id(p) not in first_ids]
    groups = [{"params": list(first.parameters()), "lr": cfg.lr * cfg.first_conv_lr_mult,
               "weight_decay": cfg.weight_decay},
              *adamw_groups(rest, cfg.weight_decay, lr=cfg.lr)]
    return torch.optim.AdamW(groups, lr=cfg.lr, betas=(cfg.momentum, 0.999))


def build_scheduler(optimizer: torch.optim.Optimizer, cfg: TrainExpertConfig
                    ) -> torch.optim.lr_scheduler.LRScheduler:
    """Learning-rate factor per step: linear warm-up over ``warmup_iters`` (from 1/100), then
    the step schedule (x lr_gamma every lr_step) or a cosine from 1 to 0 at ``iters``."""

    def factor(step: int) -> float:
        if step < cfg.warmup_iters:
            return 0.01 + 0.99 * step / cfg.warmup_iters
        if cfg.lr_schedule == "cosine":
            t = (step - cfg.warmup_iters) / max(1, cfg.iters - cfg.warmup_iters)
            return 0.5 * (1.0 + math.cos(math.pi * min(t, 1.0)))
        return cfg.lr_gamma ** (step // cfg.lr_step)

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def _param_groups(model: FastRCNNExpert, cfg: TrainExpertConfig) -> list[dict[str, Any]]:
    """SGD groups: the backbone's first conv (lr x ``first_conv_lr_mult``, see
    ARCH_SOLVER_DEFAULTS), other weights (lr), other biases (2 lr, Fast R-CNN's ``lr_mult: 2``).
    The same weight decay everywhere (the prototxts leave ``decay_mult`` at 1)."""
    first, first_ids = _first_conv(model)
    named = list(model.named_parameters())
    groups = [
        {"params": list(first.parameters()), "lr": cfg.lr * cfg.first_conv_lr_mult},
        {"params": [p for n, p in named if id(p) not in first_ids and not n.endswith("bias")],
         "lr": cfg.lr},
        {"params": [p for n, p in named if id(p) not in first_ids and n.endswith("bias")],
         "lr": 2 * cfg.lr},
    ]
    for g in groups:
        g["weight_decay"] = cfg.weight_decay
    return groups


# Training frames evaluated at the end of a run (evenly spaced) for the train-split AP.
TRAIN_EVAL_IMAGES = 100

LOG_FIELDS = ("step", "epoch", "lr", "loss", "cls_loss", "box_loss", "fg_fraction",
              "images_per_s", "val_ap")


def train_expert(cfg: TrainExpertConfig, *, resume: bool = False) -> TrainResult:
    """Run (or continue) stage-1 training of one expert; see the module docstring."""
    return run_distributed(_train, cfg, resume)


def _train(cfg: TrainExpertConfig, resume: bool, device: torch.device, rank: int,
           world: int) -> TrainResult:
    run_dir = Path(cfg.out)
    main = rank == 0
    ckpt_path = check_run_folder(run_dir, resume=resume)
    data = load_dataset_index(Path(cfg.data))
    flow = FlowSettings(method=cfg.flow_method)
    augmentation = training_augmentation(cfg)
    train_ds = DetectionDataset(root=cfg.data, split="train", modality=cfg.modality,
                                scale=cfg.scale, flow=flow, annotations=data,
                                augmentation=augmentation)
    val_ds = DetectionDataset(root=cfg.data, split="val", modality=cfg.modality,
                              scale=cfg.scale, flow=flow, annotations=data)
    test_ds = (DetectionDataset(root=cfg.data, split="test", modality=cfg.modality,
                                scale=cfg.scale, flow=flow, annotations=data)
               if cfg.test_eval else None)
    resolved = resolved_config(cfg, device=device, world=world,
                               flow_method_resolved=train_ds.flow_settings.method)
    train_set: DetectionDataset | NegativeMix = train_ds
    if cfg.negative_images is not None:  # recorded, and compared on --resume
        train_set = NegativeMix(train_ds, scan_negative_images(cfg.negative_images),
                                float(cfg.negative_fraction or 0))
        resolved.update(train_set.negatives.record())
        if main:
            print(train_set.describe())

    # Same initial weights on every rank (DDP also broadcasts rank 0's at wrap time).
    torch.manual_seed(cfg.seed)
    model = build_expert(cfg.arch, in_channels=train_ds.channels)
    if cfg.init_weights is not None and not resume:  # a resumed run reads its checkpoint
        if cfg.init_weights == IMAGENET:
            init = load_imagenet_weights(model, cfg.arch, pixel_means_bgr=PIXEL_MEANS_BGR,
                                         progress=main and cfg.progress)
            resolved["init_weights_source"] = init["source"]
            message = format_imagenet_report(init)
        else:
            init = load_matching_weights(model, cfg.init_weights)
            total = len(init["loaded"]) + len(init["kept"])
            message = (f"initialised {len(init['loaded'])} of {total} tensors from "
                       f"{init['file']}" + (f"; kept from scratch: {', '.join(init['kept'])}"
                                            if init["kept"] else ""))
        resolved["init_weights_sha256"] = init["sha256"]
        resolved["init_weights_kept"] = init["kept"]  # left at their seeded initialisation
        if main:
            print(message)
    model = model.to(device)
    optimizer = build_optimizer(model, cfg)
    scheduler = build_scheduler(optimizer, cfg)
    start = 0
    if resume:
        # A cosine schedule ends at --iters: changing it would change the weights.
        resumable = RESUMABLE_KEYS - ({"iters"} if cfg.lr_schedule == "cosine" else set())
        # "imagenet" is a name, not a path: compared as it is.
        paths = {"data", "out", "negative_images"} | (
            {"init_weights"} if cfg.init_weights != IMAGENET else set())
        # auto follows the installation, so a flow run is compared on the method it resolved
        # to: it must not go on with other flow than it began with.
        recorded = ("negative_images_sha256",) + (
            ("flow_method_resolved",) if get_modality(cfg.modality).needs_flow else ())
        settings = {**cfg.to_dict(), **{k: resolved[k] for k in recorded if k in resolved}}
        ckpt = restore_checkpoint(ckpt_path, settings=settings, resumable=resumable,
                                  path_keys=paths, model=model,
                                  optimizer=optimizer, scheduler=scheduler, what="model")
        start = ckpt.step
        resolved.update({k: ckpt.config[k] for k in ("init_weights_sha256", "init_weights_kept",
                                                      "init_weights_source")
                         if k in ckpt.config})
    if main:
        run_dir.mkdir(parents=True, exist_ok=True)
        write_json(run_dir / "config.json", resolved)

    sample_size = train_ds[0].size
    proposals = build_proposals(cfg, sample_size[0])
    region_sampler = build_region_sampler(cfg)

    def step_loss(net: nn.Module, batch: Batch, generator: torch.Generator) -> StepOutput:
        loss, n_fg, n_reg = training_step(net, batch, proposals, region_sampler, generator,
                                          device)
        return StepOutput(loss=loss.total, values={
            "cls_loss": float(loss.classification.detach()),
            "box_loss": float(loss.box_regression.detach()),
            "fg_fraction": n_fg / max(n_reg, 1)})

    def validation_ap() -> float:
        return evaluate_expert(model, val_ds, proposals, device,
                               max_images=cfg.max_eval_images)["all"].ap

    trainer = Trainer(config=cfg, model=model, optimizer=optimizer, scheduler=scheduler,
                      train_set=train_set, collate_fn=collate_samples, step_fn=step_loss,
                      evaluate=validation_ap, log_fields=LOG_FIELDS, run_config=resolved,
                      device=device, rank=rank, world=world,
                      name=f"train {cfg.arch}/{cfg.modality}",
                      train_set_name=f"{cfg.data}: the train split",
                      # negatives are drawn from the same per-image seeds
                      augment_seed=None if augmentation is None and train_set is train_ds
                      else cfg.seed,
                      # param group 0 is CifarNet's conv1 at its own rate (build_optimizer)
                      lr_group=1, bar_fields={"loss": "loss", "cls": "cls_loss",
                                              "box": "box_loss"})
    loop = trainer.run(start=start)
    step = loop.step
    result = TrainResult(step=step, weights_digest=tensor_digest(model.state_dict()),
                         val_history=loop.val_history, loss_history=loop.loss_history,
                         images_per_second=loop.images_per_second)
    check_ranks_agree(result.weights_digest, world=world, what="weights")
    if main:
        save_weights(run_dir / "model.safetensors", model.state_dict(), resolved)
        if test_ds is not None:
            dets = detect_dataset(model, test_ds, proposals, device, cfg.max_eval_images)
            by_split, result.test = test_split_report(
                dets, condition_order(test_ds.images), image_height=test_ds[0].size[0])
            report: dict[str, Any] = {"step": step, **by_split}
            # The training frames themselves (evenly spaced, not augmented): the gap to the
            # test split tells under-fitting from a failure to transfer.
            train_plain = DetectionDataset(root=cfg.data, split="train", modality=cfg.modality,
                                           scale=cfg.scale, flow=flow, annotations=data)
            train_dets = detect_dataset(model, train_plain, proposals, device,
                                        cfg.max_eval_images or TRAIN_EVAL_IMAGES)
            report["train_iou_0.6"] = evaluate_by_condition(
                train_dets, 0.6, conditions=[])["all"].as_dict()
            write_json(run_dir / "test_eval.json", report)
        plot_training_curves(run_dir / "log.csv", run_dir / "curves.png",
                             title=f"{cfg.recipe} recipe, {cfg.arch}, {cfg.modality}")
        write_json(run_dir / "summary.json", {
            "step": step, "weights_sha256": result.weights_digest, "world_size": world,
            "images_per_second": result.images_per_second,
            "val_history": result.val_history,
        })
    return result


def config_from_run(run_dir: str | Path, **overrides: Any) -> TrainExpertConfig:
    """The config saved in ``run_dir/config.json`` (e.g. to resume), with ``overrides``,
    through `build_train_config` (its defaults and checks). A run written before recipes
    existed has no ``recipe`` and was trained with the paper's."""
    saved = read_json(Path(run_dir) / "config.json", "run config")
    known = {f.name for f in fields(TrainExpertConfig)}
    settings = {"recipe": "paper", **{k: v for k, v in saved.items() if k in known}}
    return build_train_config(**{**settings, **overrides})

