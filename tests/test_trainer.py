"""The training loop alone (`adafuse.engine.trainer`), on a toy regression with dropout."""

import csv
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from torch import nn
from torch.utils.data import Dataset, default_collate

from adafuse.core.errors import AdafuseError
from adafuse.engine.checkpoint import load_checkpoint
from adafuse.engine.trainer import (
    CHECKPOINT_NAME,
    StepOutput,
    Trainer,
    TrainerResult,
    restore_checkpoint,
)

FIELDS = ("step", "epoch", "lr", "loss", "noise", "extra", "images_per_s", "val_ap")


def _config(out: Path, **changes) -> SimpleNamespace:
    """The settings `Trainer` reads (`LoopConfig`)."""
    settings = dict(out=str(out), iters=6, seed=0, images_per_batch=2, log_every=2,
                    val_every=3, checkpoint_every=2, workers=0, progress=False)
    return SimpleNamespace(**{**settings, **changes})


class _Points(Dataset):
    """8 points (x, y = 3 x + 1)."""

    def __len__(self) -> int:
        return 8

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.tensor([float(i) / 8])
        return x, 3 * x + 1


def _build(cfg: SimpleNamespace):
    torch.manual_seed(cfg.seed)
    model = nn.Sequential(nn.Linear(1, 8), nn.Dropout(0.5), nn.Linear(8, 1))
    opt = torch.optim.SGD(model.parameters(), lr=0.1, momentum=0.9)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=2, gamma=0.5)
    return model, opt, sched


def _trainer(cfg: SimpleNamespace, model, opt, sched, calls: dict, loss_at=None) -> Trainer:
    def step_loss(net, batch, generator):
        calls["steps"] += 1
        x, y = batch
        # the generator is the step's own: a draw from it is a function of (seed, step, rank)
        noise = float(torch.rand(1, generator=generator))
        loss = nn.functional.mse_loss(net(x), y)
        if loss_at is not None:
            loss = loss_at(calls["steps"], loss)
        return StepOutput(loss=loss, values={"noise": noise})

    def evaluate() -> float:
        calls["evals"] += 1
        model.eval()  # the loop must put it back in train mode (dropout) for the next step
        return 0.5

    def extra() -> dict:
        calls["extras"] += 1
        return {"extra": "x"}

    return Trainer(config=cfg, model=model, optimizer=opt, scheduler=sched, train_set=_Points(),
                   collate_fn=default_collate, step_fn=step_loss, evaluate=evaluate,
                   log_fields=FIELDS, run_config={"toy": True}, device=torch.device("cpu"),
                   rank=0, world=1, name="toy", train_set_name="toy points", log_extra=extra)


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _run(cfg: SimpleNamespace, start: int = 0, **kw) -> tuple[TrainerResult, nn.Module, dict]:
    Path(cfg.out).mkdir(exist_ok=True)  # the stage makes the run folder
    model, opt, sched = _build(cfg)
    if start:
        ckpt = restore_checkpoint(Path(cfg.out) / CHECKPOINT_NAME, settings={"toy": True},
                                  resumable=set(), path_keys=set(), model=model,
                                  optimizer=opt, scheduler=sched, what="toy")
        assert ckpt.step == start
    calls = {"steps": 0, "evals": 0, "extras": 0}
    return _trainer(cfg, model, opt, sched, calls, **kw).run(start=start), model, calls


def test_logs_validates_and_checkpoints_on_schedule(tmp_path):
    cfg = _config(tmp_path, iters=7)
    result, _, calls = _run(cfg)
    rows = _rows(tmp_path / "log.csv")
    assert [r["step"] for r in rows] == ["2", "3", "4", "6", "6", "7", "7"]
    loss_rows = [r for r in rows if r["loss"]]
    assert [r["step"] for r in loss_rows] == ["2", "4", "6", "7"]
    assert all(r["extra"] == "x" and float(r["images_per_s"]) > 0 for r in loss_rows)
    assert [r["epoch"] for r in loss_rows] == ["0", "1", "1", "1"]  # 4 steps an epoch
    assert [float(r["lr"]) for r in loss_rows] == [0.05, 0.025, 0.0125, 0.0125]
    assert [r["val_ap"] for r in rows if not r["loss"]] == ["0.5", "0.5", "0.5"]
    assert result.step == 7 and [s for s, _ in result.loss_history] == [2, 4, 6, 7]
    assert result.val_history == [(3, 0.5), (6, 0.5), (7, 0.5)]
    assert calls == {"steps": 7, "evals": 3, "extras": 4}
    ckpt = load_checkpoint(tmp_path / CHECKPOINT_NAME)
    assert ckpt.step == 7 and ckpt.config == {"toy": True}


def test_resume_equals_uninterrupted(tmp_path):
    whole, w_model, _ = _run(_config(tmp_path / "a"))
    part_cfg = _config(tmp_path / "b")

    def stop_at_five(n, loss):
        if n == 5:
            raise KeyboardInterrupt
        return loss

    with pytest.raises(KeyboardInterrupt):
        _run(part_cfg, loss_at=stop_at_five)
    assert load_checkpoint(tmp_path / "b" / CHECKPOINT_NAME).step == 4
    rest, r_model, calls = _run(part_cfg, start=4)
    assert calls["steps"] == 2 and rest.step == 6
    for (k, a), b in zip(w_model.state_dict().items(), r_model.state_dict().values(),
                         strict=True):
        assert torch.equal(a, b), k
    assert rest.loss_history == [(s, v) for s, v in whole.loss_history if s > 4]
    # the log keeps the rows up to the checkpoint and redoes the rest
    rows_a, rows_b = (_rows(tmp_path / run / "log.csv") for run in ("a", "b"))
    assert [(r["step"], r["loss"], r["noise"]) for r in rows_a] == [
        (r["step"], r["loss"], r["noise"]) for r in rows_b]


def test_a_non_finite_loss_stops_with_the_step(tmp_path):
    with pytest.raises(AdafuseError, match="diverged at step 3 \\(loss nan\\)"):
        _run(_config(tmp_path), loss_at=lambda n, loss: loss * float("nan")
             if n == 3 else loss)


def test_a_training_set_smaller_than_a_batch_is_an_error(tmp_path):
    with pytest.raises(AdafuseError, match="toy points has 8 images, fewer than 9 per batch"):
        _run(_config(tmp_path, images_per_batch=9))
