"""Pieces of the training loop (`adafuse.engine.trainer`) and of both stages around it: device
and process-group setup, seeded step batches, the per-step seeds, the CSV/TensorBoard log, the
resume settings check, atomic JSON files."""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DistributedSampler

from adafuse.core.device import resolve_device

__all__ = ["ADDED_SETTINGS", "CsvLog", "StepBatches", "augment_seed", "run_distributed",
           "setup_distributed", "step_seed"]


def step_seed(seed: int, step: int, rank: int) -> int:
    """A seed for (run seed, step, rank): equal inputs give equal seeds, any change a new
    one."""
    return int(np.random.SeedSequence([seed, step, rank]).generate_state(1, np.uint64)[0] >> 1)


class StepBatches:
    """Index batches for steps ``start, start + 1, ...`` (infinite): step s takes batch
    ``s mod steps_per_epoch`` of epoch ``s // steps_per_epoch``'s DistributedSampler order.

    With ``augment_seed`` each entry is ``(index, seed)`` instead, the seed a function of
    (augment_seed, step, index) that `adafuse.data.loader.DetectionDataset` draws its training
    augmentation from: the same step always sees the same augmented images."""

    def __init__(self, sampler: DistributedSampler, batch_size: int, start: int,
                 augment_seed: int | None = None) -> None:
        self.sampler = sampler
        self.batch_size = batch_size
        self.start = start
        self.augment_seed = augment_seed
        self.steps_per_epoch = len(sampler) // batch_size

    def __iter__(self) -> Iterator[list[int] | list[tuple[int, int]]]:
        epoch, offset = divmod(self.start, self.steps_per_epoch)
        while True:
            self.sampler.set_epoch(epoch)
            order = list(self.sampler)
            for b in range(offset, self.steps_per_epoch):
                batch = order[b * self.batch_size : (b + 1) * self.batch_size]
                if self.augment_seed is None:
                    yield batch
                else:
                    step = epoch * self.steps_per_epoch + b
                    yield [(i, augment_seed(self.augment_seed, step, i)) for i in batch]
            epoch, offset = epoch + 1, 0


def augment_seed(seed: int, step: int, index: int) -> int:
    """The augmentation seed of dataset image ``index`` at ``step`` of a run seeded ``seed``
    (a different stream from `step_seed`'s)."""
    return int(np.random.SeedSequence([seed, step, index, 1]).generate_state(1, np.uint64)[0]
               >> 1)


def setup_distributed(device: torch.device) -> tuple[int, int, bool]:
    """(rank, world size, whether this call created the process group)."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size(), False
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1:
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
        return dist.get_rank(), dist.get_world_size(), True
    return 0, 1, False


class CsvLog:
    """CSV (and TensorBoard, if installed) log on rank 0."""

    def __init__(self, run_dir: Path, start: int, enabled: bool, fields: Sequence[str]) -> None:
        self.FIELDS = list(fields)
        self.enabled = enabled
        self.path = run_dir / "log.csv"
        self.tb = None
        if not enabled:
            return
        rows: list[dict[str, str]] = []
        if start > 0 and self.path.is_file():
            # Rows past the checkpoint were written by the interrupted run and are redone now.
            with open(self.path, newline="") as fh:
                rows = [r for r in csv.DictReader(fh) if int(r["step"]) <= start]
        with open(self.path, "w", newline="") as fh:
            w = csv.DictWriter(fh, self.FIELDS)
            w.writeheader()
            w.writerows(rows)
        try:
            from torch.utils.tensorboard import SummaryWriter
        except Exception:  # tensorboard not installed: the CSV is the log
            SummaryWriter = None  # noqa: N806
        if SummaryWriter is not None:
            self.tb = SummaryWriter(str(run_dir / "tb"), purge_step=start + 1)

    def write(self, row: dict[str, Any]) -> None:
        if not self.enabled:
            return
        with open(self.path, "a", newline="") as fh:
            csv.DictWriter(fh, self.FIELDS).writerow({k: row.get(k, "") for k in self.FIELDS})
        if self.tb is not None:
            for k, v in row.items():
                if k != "step" and isinstance(v, float) and not math.isnan(v):
                    self.tb.add_scalar(k, v, row["step"])

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


# Settings added after run folders were first written, with the value that a run written
# without them had: such a run compares equal to one with that value (`settings_diff`'s
# ``defaults``).
ADDED_SETTINGS: dict[str, Any] = {"expert_cache": False}


def run_distributed(train: Any, cfg: Any, resume: bool) -> Any:
    """Call ``train(cfg, resume, device, rank, world)`` with the device of ``cfg.device`` (the
    local rank's GPU under torchrun) and the process group set up, and torn down again if
    this call created it."""
    device = resolve_device(cfg.device, int(os.environ.get("LOCAL_RANK", "0")))
    rank, world, created_group = setup_distributed(device)
    try:
        return train(cfg, resume, device, rank, world)
    finally:
        if created_group:
            dist.destroy_process_group()
