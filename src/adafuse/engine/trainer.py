"""The one training loop of both stages (after minGPT's ``Trainer``): it knows nothing of the
model, only that a step function turns a batch into a loss.

A stage (`adafuse.engine.train_expert`, `adafuse.engine.train_fusion`) builds its trainable
module, optimizer, scheduler and training set, continues a checkpoint with
`restore_checkpoint` when resuming, and hands `Trainer` a ``step_fn`` (batch -> loss and
log values) and an ``evaluate`` function (-> validation AP). `Trainer.run` then, per step:

1. takes the step's batch (`StepBatches`: batch ``s mod steps_per_epoch`` of epoch
   ``s // steps_per_epoch``'s seeded DistributedSampler order);
2. seeds the torch generators (dropout) from ``(seed, step, rank)`` and passes the step function
   a generator seeded one further (the region sampler's), so that a step depends only on the
   step reached and ``--resume`` continues to the same weights, bit for bit;
3. backward, optimizer step, scheduler step; a non-finite loss is an `AdafuseError`;
4. every ``log_every`` steps and at the end a ``log.csv`` row (`CsvLog`: means over the steps
   since the previous row) and the tqdm bar's figures;
5. every ``val_every`` steps and at the end the stage's ``evaluate`` (rank 0 only);
6. every ``checkpoint_every`` steps and at the end an atomic checkpoint (weights, optimizer,
   scheduler, step, RNG states, the resolved run config; rank 0 only).

Under DistributedDataParallel (``world`` > 1) the module is wrapped here, every rank trains on
its shard of the training set and only rank 0 writes.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset, DistributedSampler
from tqdm.auto import tqdm

from adafuse.core.errors import AdafuseError
from adafuse.core.settings import check_resume
from adafuse.engine.checkpoint import (
    Checkpoint,
    load_checkpoint,
    restore_rng_state,
    save_checkpoint,
)
from adafuse.engine.common import ADDED_SETTINGS, CsvLog, StepBatches, step_seed

__all__ = ["CHECKPOINT_NAME", "LoopConfig", "StepOutput", "Trainer", "TrainerResult",
           "check_ranks_agree", "restore_checkpoint"]

CHECKPOINT_NAME = "checkpoint.safetensors"


class LoopConfig(Protocol):
    """The run settings the loop reads (`TrainExpertConfig` and `TrainFusionConfig` have
    them all)."""

    out: str  # the run folder: log.csv and the checkpoint go there
    iters: int  # train until this step
    seed: int  # the image order and the per-step seeds
    images_per_batch: int  # per process
    log_every: int
    val_every: int  # 0: validate only at the end
    checkpoint_every: int
    workers: int  # DataLoader worker processes
    progress: bool  # a progress bar (rank 0)


@dataclass
class StepOutput:
    """What a stage's step function returns for one batch."""

    loss: Tensor  # scalar: backpropagated, logged as "loss"
    # This step's other log values, each logged as its mean over the steps since the previous
    # row; the same keys every step, each one of the stage's log fields.
    values: dict[str, float] = field(default_factory=dict)


# (module to train, possibly DDP-wrapped; the collated batch; the region sampler's generator).
StepFunction = Callable[[nn.Module, Any, torch.Generator], StepOutput]


@dataclass
class TrainerResult:
    """What `Trainer.run` returns (on every rank)."""

    step: int  # the step reached
    loss_history: list[tuple[int, float]] = field(default_factory=list)  # (step, mean loss)
    val_history: list[tuple[int, float]] = field(default_factory=list)  # (step, val AP); rank 0
    images_per_second: float = 0.0  # over all ranks, validation and checkpoints included


@dataclass(kw_only=True)
class Trainer:
    """Trains ``model`` from step ``start`` to ``config.iters`` (see the module docstring).

    Attributes:
        config: the run settings (`LoopConfig`).
        model: the trainable module, on ``device`` and not DDP-wrapped; its ``state_dict`` is
            what checkpoints hold.
        optimizer, scheduler: over ``model``'s parameters; the scheduler steps once a step.
        train_set: indexed by `StepBatches` (``(index, seed)`` pairs with ``augment_seed``).
        collate_fn: a list of samples -> the batch the step function takes.
        step_fn: ``step_fn(net, batch, generator) -> StepOutput``, the forward pass only; ``net``
            is ``model`` or its DDP wrapper, already in train mode.
        evaluate: ``evaluate() -> validation AP`` of the model as it is (rank 0 only).
        log_fields: the CSV columns; the loop fills ``step``, ``epoch``, ``lr``, ``loss``,
            ``images_per_s`` and ``val_ap``, the step's values and ``log_extra`` the rest.
        run_config: the resolved run config saved in every checkpoint.
        device, rank, world: this process's device, its rank and the number of processes.
        name: the progress bar's label.
        train_set_name: how the error for a training set smaller than a batch names it.
        augment_seed: the run seed when the training set augments (`StepBatches`), else None.
        lr_group: the optimizer parameter group whose learning rate is logged.
        bar_fields: the progress bar's figures, label -> log field (means of the last row).
        log_extra: called once a log row, fields the stage adds to it.
    """

    config: LoopConfig
    model: nn.Module
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    train_set: Dataset
    collate_fn: Callable[[list[Any]], Any]
    step_fn: StepFunction
    evaluate: Callable[[], float]
    log_fields: Sequence[str]
    run_config: dict[str, Any]
    device: torch.device
    rank: int
    world: int
    name: str
    train_set_name: str
    augment_seed: int | None = None
    lr_group: int = 0
    bar_fields: Mapping[str, str] = field(default_factory=lambda: {"loss": "loss"})
    log_extra: Callable[[], dict[str, Any]] | None = None

    def _loader(self, start: int) -> tuple[DataLoader, StepBatches]:
        cfg = self.config
        sampler = DistributedSampler(self.train_set, num_replicas=self.world, rank=self.rank,
                                     shuffle=True, seed=cfg.seed, drop_last=True)
        if len(sampler) < cfg.images_per_batch:
            raise AdafuseError(
                f"{self.train_set_name} has {len(self.train_set)} images, fewer than "
                f"{cfg.images_per_batch} per batch x {self.world} processes"
            )
        batches = StepBatches(sampler, cfg.images_per_batch, start,
                              augment_seed=self.augment_seed)
        loader = DataLoader(self.train_set, batch_sampler=batches, collate_fn=self.collate_fn,
                            num_workers=cfg.workers, pin_memory=self.device.type == "cuda")
        return loader, batches

    def run(self, *, start: int) -> TrainerResult:
        """Train from step ``start`` (0, or a restored checkpoint's) to ``config.iters``."""
        cfg = self.config
        main = self.rank == 0
        run_dir = Path(cfg.out)
        loader, batches = self._loader(start)
        net: nn.Module = self.model
        if self.world > 1:
            net = nn.parallel.DistributedDataParallel(
                self.model, device_ids=[self.device.index] if self.device.type == "cuda" else None
            )
        log = CsvLog(run_dir, start, enabled=main, fields=self.log_fields)
        result = TrainerResult(step=start)
        bar = tqdm(total=cfg.iters, initial=start, desc=self.name,
                   disable=not (main and cfg.progress), dynamic_ncols=True)
        # One (loss, *values) row per step since the last log row.
        window: list[tuple[float, ...]] = []
        value_names: list[str] = []
        t_start = t_window = time.perf_counter()
        it = iter(loader)
        step = start
        try:
            while step < cfg.iters:
                batch = next(it)
                seed = step_seed(cfg.seed, step, self.rank)
                torch.manual_seed(seed)
                generator = torch.Generator().manual_seed(seed + 1)
                net.train()  # evaluation may have left it in eval mode
                out = self.step_fn(net, batch, generator)
                self.optimizer.zero_grad(set_to_none=True)
                out.loss.backward()
                self.optimizer.step()
                self.scheduler.step()
                step += 1
                loss = float(out.loss.detach())
                if not math.isfinite(loss):
                    raise AdafuseError(f"training diverged at step {step} (loss {loss}); "
                                       "lower --lr")
                window.append((loss, *out.values.values()))
                value_names = list(out.values)
                bar.update(1)
                if step % cfg.log_every == 0 or step == cfg.iters:
                    now = time.perf_counter()
                    row = self._log_row(step, window, value_names, batches.steps_per_epoch,
                                        seconds=now - t_window)
                    bar.set_postfix({k: f"{row[f]:.3f}" for k, f in self.bar_fields.items()})
                    result.loss_history.append((step, row["loss"]))
                    log.write(row)
                    window, t_window = [], now
                validate = cfg.val_every > 0 and step % cfg.val_every == 0
                if main and (validate or step == cfg.iters):
                    ap = self.evaluate()
                    result.val_history.append((step, ap))
                    log.write({"step": step, "val_ap": ap})
                    bar.write(f"step {step}: val AP@0.6 {100 * ap:.1f}")
                if main and (step % cfg.checkpoint_every == 0 or step == cfg.iters):
                    self._checkpoint(run_dir / CHECKPOINT_NAME, step)
        finally:
            bar.close()
            log.close()
            del it  # stops the loader's worker processes
        elapsed = time.perf_counter() - t_start
        images = (step - start) * cfg.images_per_batch * self.world
        result.images_per_second = images / elapsed if elapsed > 0 else 0.0
        result.step = step
        return result

    def _log_row(self, step: int, window: list[tuple[float, ...]], value_names: list[str],
                 steps_per_epoch: int, *, seconds: float) -> dict[str, Any]:
        """A log row: the means of ``window``'s columns (loss, then ``value_names``), the
        learning rate, the speed of the ``seconds`` since the previous row, ``log_extra``."""
        mean = np.mean(np.asarray(window), axis=0)
        images = len(window) * self.config.images_per_batch * self.world
        row: dict[str, Any] = {
            "step": step, "epoch": step // steps_per_epoch,
            "lr": self.optimizer.param_groups[self.lr_group]["lr"], "loss": float(mean[0]),
            **{k: float(v) for k, v in zip(value_names, mean[1:], strict=True)},
            "images_per_s": images / max(seconds, 1e-9),
        }
        if self.log_extra is not None:
            row.update(self.log_extra())
        return row

    def _checkpoint(self, path: Path, step: int) -> None:
        save_checkpoint(path, model=self.model.state_dict(),
                        optimizer=self.optimizer.state_dict(),
                        scheduler=self.scheduler.state_dict(), step=step,
                        config=self.run_config)


def restore_checkpoint(
    path: Path,
    *,
    settings: dict[str, Any],
    resumable: set[str],
    path_keys: set[str],
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    what: str,
) -> Checkpoint:
    """Continue the checkpoint at ``path``: refuse it if its settings differ from
    ``settings`` other than in ``resumable`` (`check_resume`, ``path_keys`` compared as
    resolved paths), then load its weights, optimizer, scheduler and RNG states. Returns the
    `Checkpoint` (its ``step`` is where `Trainer.run` starts); AdafuseError naming the file
    when it does not fit this ``what`` (e.g. "model")."""
    ckpt = load_checkpoint(path)
    check_resume(ckpt.config, settings, resumable=resumable, path_keys=path_keys, path=path,
                 defaults=ADDED_SETTINGS)
    try:
        model.load_state_dict(ckpt.model)
        optimizer.load_state_dict(ckpt.optimizer)
    except (RuntimeError, ValueError, KeyError, AttributeError) as exc:
        raise AdafuseError(f"{path}: does not fit this {what} ({exc})") from None
    scheduler.load_state_dict(ckpt.scheduler)
    restore_rng_state(ckpt.rng)
    return ckpt


def check_ranks_agree(digest: str, *, world: int, what: str) -> None:
    """Under DDP (``world`` > 1, every rank calls it): RuntimeError unless every rank ended
    with the same ``digest`` of its ``what`` (e.g. "weights")."""
    if world == 1:
        return
    digests: list[Any] = [None] * world
    dist.all_gather_object(digests, digest)
    if len(set(digests)) != 1:
        raise RuntimeError(f"DDP ranks ended with different {what}: {digests}")
