"""What both training stages share around `adafuse.engine.trainer.Trainer`: the settings
parts of their configs, the validation of those parts, the region sampler they build, the
parameter groups of AdamW, the run folder checks, the resolved config written beside the
outputs and the test-split report.

A stage's config (`TrainExpertConfig`, `TrainFusionConfig`) is a flat dataclass made of these
parts (it inherits their fields), so that config.json and checkpoints keep one flat object and
a part's fields, defaults and checks stand once:

- `SolverSettings`: optimizer, learning rate, momentum, weight decay, step schedule;
- `SamplingSettings`: images per step, regions per image, foreground share, hard negatives;
- `LoopSettings`: seed, device and the periodic work (validation, checkpoints, log rows,
  loader workers, the final test-split evaluation, the progress bar).
"""

from __future__ import annotations

import platform
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import torch
from torch import nn

from adafuse.core.errors import AdafuseError
from adafuse.engine.matching import ImageResult
from adafuse.engine.metrics import APResult, evaluate_by_condition, evaluate_by_size
from adafuse.engine.trainer import CHECKPOINT_NAME
from adafuse.ops import RegionSampler

__all__ = ["OPTIMIZERS", "RESUMABLE_KEYS", "TEST_IOUS", "LoopSettings", "SamplingSettings",
           "SolverSettings", "adamw_groups", "build_region_sampler", "check_run_folder",
           "check_settings", "resolved_config", "test_split_report"]

OPTIMIZERS = ("sgd", "adamw")
# IoU 0.6 is the paper's criterion; 0.4 is reported for comparison with older work.
TEST_IOUS = (0.6, 0.4)


@dataclass(frozen=True, kw_only=True)
class SolverSettings:
    """The optimizer and its step schedule (x ``lr_gamma`` every ``lr_step`` steps). Each
    stage sets its own defaults for ``weight_decay`` and ``lr_step``."""

    optimizer: str = "sgd"
    lr: float = 0.001
    momentum: float = 0.9  # SGD momentum, AdamW's beta1
    weight_decay: float
    lr_step: int
    lr_gamma: float = 0.1


@dataclass(frozen=True, kw_only=True)
class SamplingSettings:
    """Regions per training step (`adafuse.ops.RegionSampler`): ``images_per_batch`` images
    per process, ``regions_per_image`` each, at most ``fg_fraction`` foreground; of the
    background, ``hard_negative_fraction`` are the highest-scoring among
    ``hard_negative_pool`` random background windows, the rest uniform. Uniform draws alone
    are nearly all small, easy windows, and the trained model's false positives were
    background at the smallest scale."""

    images_per_batch: int = 2
    regions_per_image: int = 64
    fg_fraction: float = 0.25
    hard_negative_fraction: float = 0.5
    hard_negative_pool: int = 512


@dataclass(frozen=True, kw_only=True)
class LoopSettings:
    """The seed, the device and the periodic work of the training loop; all but the seed
    may change on ``--resume`` (`RESUMABLE_KEYS`)."""

    seed: int = 0
    device: str = "auto"
    val_every: int = 500
    checkpoint_every: int = 500
    log_every: int = 20
    workers: int = 1
    test_eval: bool = True
    max_eval_images: int | None = None
    progress: bool = True


# Settings that may change between a run and its --resume (they do not change the weights):
# the stage's length and the loop's periodic work.
RESUMABLE_KEYS = frozenset({"iters"} | {f.name for f in fields(LoopSettings)} - {"seed"})


def _part_checks(cfg: Any) -> list[tuple[bool, str]]:
    checks: list[tuple[bool, str]] = []
    if isinstance(cfg, SolverSettings):
        checks += [
            (cfg.optimizer in OPTIMIZERS,
             f"--optimizer must be one of {', '.join(OPTIMIZERS)}, got {cfg.optimizer!r}"),
            (cfg.lr > 0, "--lr must be positive"),
            (0 <= cfg.momentum < 1, "--momentum must be in [0, 1)"),
            (cfg.weight_decay >= 0, "--weight-decay must be >= 0"),
            (cfg.lr_step >= 1, "--lr-step must be >= 1"),
            (0 < cfg.lr_gamma <= 1, "--lr-gamma must be in (0, 1]"),
        ]
    if isinstance(cfg, SamplingSettings):
        checks += [
            (cfg.images_per_batch >= 1, "--images-per-batch must be >= 1"),
            (cfg.regions_per_image >= 1, "--regions-per-image must be >= 1"),
            (0 <= cfg.hard_negative_fraction <= 1,
             "--hard-negative-fraction must be in [0, 1]"),
            (cfg.hard_negative_pool >= 1, "--hard-negative-pool must be >= 1"),
        ]
    if isinstance(cfg, LoopSettings):
        checks += [
            (cfg.val_every >= 0, "--val-every must be >= 0 (0 = only at the end)"),
            (cfg.checkpoint_every >= 1, "--checkpoint-every must be >= 1"),
            (cfg.workers >= 0, "--workers must be >= 0"),
        ]
    return checks


def check_settings(cfg: Any, stage_checks: Iterable[tuple[bool, str]]) -> None:
    """Raise `AdafuseError` with the message of the first failed check: ``stage_checks``
    (the stage's own settings) first, then those of the parts ``cfg`` is made of."""
    for ok, message in [*stage_checks, *_part_checks(cfg)]:
        if not ok:
            raise AdafuseError(message)


def build_region_sampler(cfg: SamplingSettings) -> RegionSampler:
    return RegionSampler(regions_per_image=cfg.regions_per_image, fg_fraction=cfg.fg_fraction,
                         hard_negative_fraction=cfg.hard_negative_fraction,
                         hard_negative_pool=cfg.hard_negative_pool)


def adamw_groups(named_params: Iterable[tuple[str, nn.Parameter]], weight_decay: float,
                 **extra: Any) -> list[dict[str, Any]]:
    """AdamW's two groups: decoupled weight decay on weights (matrices and kernels), none on
    biases and normalisation parameters (1-D), as is usual for AdamW; ``extra`` (e.g. ``lr``)
    goes into both."""
    params = [p for _, p in named_params]
    return [{"params": [p for p in params if p.ndim > 1], "weight_decay": weight_decay, **extra},
            {"params": [p for p in params if p.ndim <= 1], "weight_decay": 0.0, **extra}]


def check_run_folder(run_dir: Path, *, resume: bool) -> Path:
    """The checkpoint path of the run in ``run_dir``: it must exist to ``resume``, and a
    fresh run refuses a folder that already holds one (a checkpoint or final weights), so
    nothing is overwritten unasked."""
    ckpt_path = run_dir / CHECKPOINT_NAME
    if resume and not ckpt_path.is_file():
        raise AdafuseError(f"{ckpt_path}: no checkpoint to --resume from")
    if not resume and (ckpt_path.is_file() or (run_dir / "model.safetensors").is_file()):
        raise AdafuseError(f"{run_dir}: already holds a run; pass --resume to continue it or "
                           "choose another --out")
    return ckpt_path


def resolved_config(cfg: Any, *, device: torch.device, world: int, **extra: Any
                    ) -> dict[str, Any]:
    """The config as written to RUN_DIR/config.json and into every checkpoint: the settings,
    what the stage resolved (``extra``), the device, the process count and the versions."""
    return {**asdict(cfg), **extra, "world_size": world, "device_resolved": str(device),
            "torch": torch.__version__, "python": platform.python_version()}


def test_split_report(results: Sequence[ImageResult], conditions: Sequence[str], *,
                      image_height: int | None = None
                      ) -> tuple[dict[str, Any], dict[str, APResult]]:
    """AP on the test split at each of `TEST_IOUS`, overall and per condition
    (``iou_<t>``), and with ``image_height`` per person height and distance
    (``by_size_iou_<t>``); returns the report and the IoU 0.6 results."""
    report: dict[str, Any] = {}
    at_06: dict[str, APResult] = {}
    for iou in TEST_IOUS:
        res = dict(evaluate_by_condition(results, iou, conditions=conditions))
        report[f"iou_{iou}"] = {k: v.as_dict() for k, v in res.items()}
        if image_height is not None:
            report[f"by_size_iou_{iou}"] = {
                k: v.as_dict() for k, v in evaluate_by_size(results, image_height, iou).items()}
        if iou == 0.6:
            at_06 = res
    return report, at_06
