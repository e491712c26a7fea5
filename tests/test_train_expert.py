import json
import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from adafuse.cli import main as cli_main
from adafuse.core.errors import AdafuseError
from adafuse.data.loader import DetectionDataset, collate_samples
from adafuse.engine.checkpoint import load_checkpoint, load_weights, save_checkpoint
from adafuse.engine.experts_io import load_expert_run
from adafuse.engine.matching import ImageResult, equal_error_rate
from adafuse.engine.metrics import average_precision, evaluate_by_condition
from adafuse.engine.train_expert import (
    build_optimizer,
    build_proposals,
    build_scheduler,
    build_train_config,
    train_expert,
    training_step,
)
from adafuse.models import build_expert
from adafuse.ops import RegionSampler

torch.set_num_threads(2)


def _cfg(data, out, **kw):
    settings = dict(data=str(data), modality="rgb", recipe="paper", arch="cifarnet",
                    out=str(out), iters=4,
                    val_every=0, checkpoint_every=2, log_every=2, workers=0, test_eval=False,
                    progress=False)
    settings.update(kw)
    return build_train_config(**settings)


def test_an_image_without_people_gives_zero_box_loss(tiny_data):
    ds = DetectionDataset(root=tiny_data, split="train", modality="rgb")
    batch = collate_samples([ds[0], ds[1]])
    batch.boxes = [torch.zeros((0, 4)), torch.zeros((0, 4))]
    batch.ignore = [torch.zeros(0, dtype=torch.bool), torch.zeros(0, dtype=torch.bool)]
    torch.manual_seed(0)
    model = build_expert("cifarnet")
    cfg = _cfg(tiny_data, "unused")
    loss, n_fg, n_reg = training_step(model, batch, build_proposals(cfg, 120), RegionSampler(),
                                      torch.Generator().manual_seed(0), torch.device("cpu"))
    assert n_fg == 0 and n_reg == 128
    assert loss.box_regression.item() == 0.0 and loss.classification.item() > 0
    loss.total.backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_loss_decreases_on_a_tiny_overfit(tiny_data, tmp_path):
    cfg = _cfg(tiny_data, tmp_path / "run", iters=60, lr=0.002, log_every=10,
               checkpoint_every=60)
    result = train_expert(cfg)
    losses = [loss for _, loss in result.loss_history]
    assert len(losses) == 6
    assert losses[-1] < 0.7 * losses[0], losses
    rows = (tmp_path / "run" / "log.csv").read_text().splitlines()
    assert rows[0].startswith("step,epoch,lr,loss")
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["weight_decay"] == 0.004 and config["momentum"] == 0.9
    assert config["lr_step"] == 60000 and config["arch"] == "cifarnet"


def test_resume_equals_uninterrupted(tiny_data, tmp_path):
    whole = train_expert(_cfg(tiny_data, tmp_path / "a", iters=6, checkpoint_every=3))
    part = train_expert(_cfg(tiny_data, tmp_path / "b", iters=3, checkpoint_every=3))
    assert part.step == 3
    # The same folders spelt differently (trailing "/.") are the same run.
    rest = train_expert(_cfg(f"{tiny_data}/.", f"{tmp_path / 'b'}/.", iters=6,
                             checkpoint_every=3), resume=True)
    assert rest.step == 6
    wa, _ = load_weights(tmp_path / "a" / "model.safetensors")
    wb, _ = load_weights(tmp_path / "b" / "model.safetensors")
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k
    assert whole.weights_digest == rest.weights_digest
    ca = load_checkpoint(tmp_path / "a" / "checkpoint.safetensors")
    cb = load_checkpoint(tmp_path / "b" / "checkpoint.safetensors")
    assert ca.step == cb.step == 6 and ca.scheduler == cb.scheduler
    for idx, entry in ca.optimizer["state"].items():
        assert torch.equal(entry["momentum_buffer"], cb.optimizer["state"][idx]["momentum_buffer"])


def test_resume_equals_uninterrupted_with_the_default_recipe(tiny_data, tmp_path):
    # AdamW moments, batch-norm running statistics and the cosine schedule all resume exactly.
    kw = dict(recipe="default", arch=None, warmup_iters=2, checkpoint_every=3)
    whole = train_expert(_cfg(tiny_data, tmp_path / "a", iters=6, **kw))
    part = _cfg(tiny_data, tmp_path / "c", iters=6, **kw)
    # Interrupt the run in its fourth step (after the checkpoint at 3), then resume it: the
    # cosine schedule ends at --iters, so a resumed run cannot simply be given more steps.
    import adafuse.engine.train_expert as te

    calls = {"n": 0}
    real_step = te.training_step

    def stop_at_four(*a, **k):
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt
        return real_step(*a, **k)

    te.training_step = stop_at_four
    try:
        with pytest.raises(KeyboardInterrupt):
            train_expert(part)
    finally:
        te.training_step = real_step
    rest = train_expert(part, resume=True)
    assert rest.step == 6 and rest.weights_digest == whole.weights_digest
    wa, _ = load_weights(tmp_path / "a" / "model.safetensors")
    wc, _ = load_weights(tmp_path / "c" / "model.safetensors")
    assert any("running_mean" in k for k in wa)
    for k in wa:
        assert torch.equal(wa[k], wc[k]), k


def test_recipe_paper_is_the_release_configuration(tiny_data):
    cfg = build_train_config(data=str(tiny_data), modality="rgb", out="x", recipe="paper")
    want = dict(arch="cifarnet", optimizer="sgd", lr=0.001, momentum=0.9, weight_decay=0.004,
                lr_schedule="step", lr_step=60000, lr_gamma=0.1, warmup_iters=0,
                first_conv_lr_mult=1 / 64**2, regions_per_image=64, images_per_batch=2,
                fg_fraction=0.25)
    assert {k: getattr(cfg, k) for k in want} == want
    model = build_expert("cifarnet")
    opt = build_optimizer(model, cfg)
    assert isinstance(opt, torch.optim.SGD)
    assert [g["lr"] for g in opt.param_groups] == [0.001 / 4096, 0.001, 0.002]
    sched = build_scheduler(opt, cfg)
    assert sched.lr_lambdas[0](59999) == 1.0 and sched.lr_lambdas[0](60000) == 0.1


def test_default_recipe_settings_and_schedule_by_hand(tiny_data):
    cfg = build_train_config(data=str(tiny_data), modality="depth", out="x", iters=1100)
    assert (cfg.recipe, cfg.arch, cfg.optimizer, cfg.lr_schedule) == (
        "default", "cifarnet-bn-align", "adamw", "cosine")
    assert (cfg.warmup_iters, cfg.regions_per_image, cfg.weight_decay) == (100, 128, 0.05)
    # A short run warms up over a tenth of it; a given value is kept.
    assert build_train_config(data=".", modality="rgb", out="x", iters=300).warmup_iters == 30
    assert build_train_config(data=".", modality="rgb", out="x", iters=300,
                              warmup_iters=0).warmup_iters == 0
    factor = build_scheduler(torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=1.0),
                             cfg).lr_lambdas[0]
    assert factor(0) == pytest.approx(0.01) and factor(50) == pytest.approx(0.505)
    assert factor(100) == pytest.approx(1.0)  # warm-up done, cosine at its start
    assert factor(600) == pytest.approx(0.5)  # half way through the cosine
    assert factor(1100) == pytest.approx(0.0, abs=1e-12)
    model = build_expert("cifarnet-bn")
    opt = build_optimizer(model, cfg)
    assert isinstance(opt, torch.optim.AdamW)
    no_decay = {id(p) for g in opt.param_groups if g["weight_decay"] == 0 for p in g["params"]}
    for name, p in model.named_parameters():
        # Decay on conv and linear weights only, not on biases or batch-norm scales.
        assert (id(p) in no_decay) == (p.ndim <= 1), name


def _ddp_worker(rank, world, init_file, cfg, out_dir):
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank,
                            world_size=world)
    try:
        result = train_expert(cfg)
        (out_dir / f"rank{rank}.txt").write_text(result.weights_digest)
    finally:
        dist.destroy_process_group()


def test_ddp_two_cpu_processes_end_with_identical_weights(tiny_data, tmp_path):
    cfg = _cfg(tiny_data, tmp_path / "run", iters=3, checkpoint_every=3, images_per_batch=1)
    mp.spawn(_ddp_worker, args=(2, str(tmp_path / "rdv"), cfg, tmp_path), nprocs=2, join=True)
    d0 = (tmp_path / "rank0.txt").read_text()
    d1 = (tmp_path / "rank1.txt").read_text()
    assert d0 == d1 and len(d0) == 64
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["weights_sha256"] == d0
    # The weights moved away from the initialisation, i.e. the ranks trained together.
    torch.manual_seed(0)
    init = build_expert("cifarnet").state_dict()
    final, _ = load_weights(tmp_path / "run" / "model.safetensors")
    assert not torch.equal(init["head.cls_score.weight"], final["head.cls_score.weight"])


def test_clear_errors(tiny_data, tmp_path):
    with pytest.raises(AdafuseError, match="unknown --arch 'vgg16'.*cifarnet, cifarnet-bn, "
                       "cifarnet-bn-align, googlenet"):
        _cfg(tiny_data, tmp_path / "r", arch="vgg16")
    with pytest.raises(AdafuseError, match="unknown --recipe 'fast'.*paper, default"):
        _cfg(tiny_data, tmp_path / "r", recipe="fast")
    with pytest.raises(AdafuseError, match="--warmup-iters must be in"):
        _cfg(tiny_data, tmp_path / "r", warmup_iters=4)
    with pytest.raises(AdafuseError, match="unknown modality 'sonar'"):
        _cfg(tiny_data, tmp_path / "r", modality="sonar")
    root = tmp_path / "rgb_only"
    shutil.copytree(tiny_data, root)
    shutil.rmtree(root / "depth")
    with pytest.raises(AdafuseError, match="missing 'depth' file"):
        train_expert(_cfg(root, tmp_path / "r", modality="depth"))
    with pytest.raises(AdafuseError, match="no checkpoint to --resume"):
        train_expert(_cfg(tiny_data, tmp_path / "fresh"), resume=True)


def test_corrupt_checkpoint_names_the_file(tiny_data, tmp_path):
    model = build_expert("cifarnet")
    opt = torch.optim.SGD(model.parameters(), lr=0.1, momentum=0.9)
    sched = torch.optim.lr_scheduler.StepLR(opt, 10)
    path = tmp_path / "ck.safetensors"
    save_checkpoint(path, model=model.state_dict(), optimizer=opt.state_dict(),
                    scheduler=sched.state_dict(), step=7, config={"a": 1})
    assert load_checkpoint(path).step == 7
    data = bytearray(path.read_bytes())
    (tmp_path / "truncated.safetensors").write_bytes(bytes(data[: len(data) // 2]))
    with pytest.raises(AdafuseError, match="truncated.safetensors: corrupt"):
        load_checkpoint(tmp_path / "truncated.safetensors")
    data[-5] ^= 0xFF
    (tmp_path / "flipped.safetensors").write_bytes(bytes(data))
    with pytest.raises(AdafuseError, match="flipped.safetensors: corrupt checkpoint"):
        load_checkpoint(tmp_path / "flipped.safetensors")
    (tmp_path / "junk.safetensors").write_text("not a checkpoint")
    with pytest.raises(AdafuseError, match="junk.safetensors"):
        load_checkpoint(tmp_path / "junk.safetensors")
    # Through the training entry point: a corrupt checkpoint in RUN_DIR with --resume.
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(tmp_path / "truncated.safetensors", run / "checkpoint.safetensors")
    with pytest.raises(AdafuseError, match="checkpoint.safetensors: corrupt"):
        train_expert(_cfg(tiny_data, run), resume=True)


def test_cli_prints_one_line_errors(tiny_data, tmp_path, capsys):
    rc = cli_main(["train-expert", "--data", str(tmp_path / "missing"), "--modality", "rgb",
                   "--arch", "cifarnet", "--out", str(tmp_path / "r"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "no such dataset folder" in err[0]


def test_cli_help_lists_the_options(capsys):
    with pytest.raises(SystemExit):
        cli_main(["train-expert", "--help"])
    out = capsys.readouterr().out
    for opt in ("--data", "--modality", "--arch", "--out", "--iters", "--lr", "--seed",
                "--resume", "--device", "--scale", "--val-every"):
        assert opt in out


def _im(det, scores, gt, ignore, cond="x", dist=None):
    return ImageResult(np.asarray(det, float).reshape(-1, 4), np.asarray(scores, float),
                       np.asarray(gt, float).reshape(-1, 4), np.asarray(ignore, bool), cond,
                       None if dist is None else np.asarray(dist, float))


def test_simple_ap_matching_rules():
    gt = [[0, 0, 10, 20], [30, 0, 40, 20]]
    perfect = _im(gt, [0.9, 0.8], gt, [False, False])
    assert average_precision([perfect]).ap == pytest.approx(1.0)
    # A duplicate detection of a matched person is a false positive (after both TPs: AP 1).
    dup = _im(gt + [[0, 0, 10, 20]], [0.9, 0.8, 0.7], gt, [False, False])
    r = average_precision([dup])
    assert (r.true_positives, r.false_positives, r.ap) == (2, 1, pytest.approx(1.0))
    # A detection of an ignored person is neither TP nor FP.
    ign = _im(gt, [0.9, 0.95], gt, [False, True])
    r = average_precision([ign])
    assert (r.num_gt, r.true_positives, r.false_positives) == (1, 1, 0)
    assert r.ap == pytest.approx(1.0)
    # IoU below 0.6 -> false positive; AP 0.5 for one of two found, ranked first.
    half = _im([[0, 0, 10, 20], [30, 0, 40, 11]], [0.9, 0.8], gt, [False, False])
    r = average_precision([half])
    assert (r.true_positives, r.false_positives) == (1, 1) and r.ap == pytest.approx(0.5)
    # FP ranked above the TP: precision 0.5 at recall 0.5.
    r = average_precision([_im([[30, 0, 40, 11], [0, 0, 10, 20]], [0.9, 0.8], gt,
                               [False, False])])
    assert r.ap == pytest.approx(0.25)
    assert np.isnan(average_precision([_im([], [], [], [])]).ap)


def test_equal_error_rate_by_hand():
    # TP TP FP TP FP FP with 4 people: recall .25 .5 .5 .75 .75 .75, precision 1 1 2/3 .75 .6
    # .5; precision - recall goes from 1/6 to 0 between the 3rd and 4th detection -> 0.75.
    prec = np.array([1, 1, 2 / 3, 0.75, 0.6, 0.5])
    rec = np.array([0.25, 0.5, 0.5, 0.75, 0.75, 0.75])
    assert equal_error_rate(prec, rec) == pytest.approx(0.75)
    # A crossing between points is interpolated: diff 0.2 -> -0.2 halfway, P = (0.6+0.4)/2.
    assert equal_error_rate(np.array([0.6, 0.4]), np.array([0.4, 0.6])) == pytest.approx(0.5)
    assert np.isnan(equal_error_rate(np.array([1.0, 0.9]), np.array([0.1, 0.2])))
    gt = [[0, 0, 10, 20], [30, 0, 40, 20]]
    r = average_precision([_im([[0, 0, 10, 20], [50, 0, 60, 20]], [0.9, 0.8], gt,
                               [False, False])])
    # precision 1, 0.5; recall 0.5, 0.5 -> they meet at the second detection: EER 0.5.
    assert r.eer == pytest.approx(0.5)


def test_ap_per_condition_and_far_people():
    a = _im([[0, 0, 10, 20]], [0.9], [[0, 0, 10, 20]], [False], "dark_indoor", [2.0])
    b = _im([], [], [[0, 0, 10, 20], [50, 0, 55, 10]], [False, False], "outdoor", [3.0, 9.0])
    res = evaluate_by_condition([a, b], conditions=["dark_indoor", "outdoor"])
    assert res["dark_indoor"].ap == pytest.approx(1.0)
    assert res["outdoor"].ap == 0.0 and res["outdoor"].num_gt == 2
    assert res["outdoor_far"].num_gt == 1
    assert res["all"].num_gt == 3


def test_init_weights_loads_what_fits_and_reports_the_rest(tmp_path):
    from adafuse.engine.checkpoint import load_matching_weights, save_weights

    torch.manual_seed(1)
    source = build_expert("cifarnet", in_channels=3)
    save_weights(tmp_path / "model.safetensors", source.state_dict(), {"arch": "cifarnet"})
    torch.manual_seed(2)
    same = build_expert("cifarnet", in_channels=3)
    report = load_matching_weights(same, tmp_path)  # a run folder: its model.safetensors
    assert report["kept"] == [] and report["mismatched"] == {}
    for name, value in source.state_dict().items():
        assert torch.equal(same.state_dict()[name], value)
    # A 6-channel (channel fusion) expert: everything but the first conv fits.
    torch.manual_seed(3)
    stacked = build_expert("cifarnet", in_channels=6)
    before = stacked.state_dict()["backbone.conv1.weight"].clone()
    report = load_matching_weights(stacked, tmp_path / "model.safetensors")
    assert report["kept"] == ["backbone.conv1.weight"]
    assert "backbone.conv1.weight" in report["mismatched"]
    assert torch.equal(stacked.state_dict()["backbone.conv1.weight"], before)
    assert torch.equal(stacked.state_dict()["head.cls_score.weight"],
                       source.state_dict()["head.cls_score.weight"])
    other = build_expert("googlenet-xxs", in_channels=3)
    with pytest.raises(AdafuseError, match="is it another architecture"):
        load_matching_weights(other, tmp_path / "model.safetensors")
    with pytest.raises(AdafuseError, match="no such weights file"):
        load_matching_weights(other, tmp_path / "missing.safetensors")


def test_training_from_init_weights_records_them(tiny_data, tmp_path):
    first = train_expert(_cfg(tiny_data, tmp_path / "a", iters=2))
    assert first.step == 2
    cfg = _cfg(tiny_data, tmp_path / "b", iters=2, modality="rgb+depth",
               init_weights=str(tmp_path / "a"))
    train_expert(cfg)
    saved = json.loads((tmp_path / "b" / "config.json").read_text())
    assert saved["init_weights"] == str(tmp_path / "a")
    assert len(saved["init_weights_sha256"]) == 64
    assert saved["init_weights_kept"] == ["backbone.conv1.weight"]
    # Resuming keeps the record without reading the file again.
    shutil.rmtree(tmp_path / "a")
    train_expert(replace(cfg, iters=3), resume=True)
    again = json.loads((tmp_path / "b" / "config.json").read_text())
    assert again["init_weights_sha256"] == saved["init_weights_sha256"]


def test_cli_no_augment_turns_every_part_off(tiny_data, tmp_path, capsys):
    out = tmp_path / "run"
    rc = cli_main(["train-expert", "--data", str(tiny_data), "--modality", "rgb", "--arch",
                   "cifarnet", "--out", str(out), "--iters", "1", "--val-every", "0",
                   "--no-test-eval", "--workers", "0", "--quiet", "--no-augment",
                   "--hue-jitter", "90"])
    assert rc == 0
    saved = json.loads((out / "config.json").read_text())
    assert {k: v for k, v in saved.items() if k.startswith("augment_")} == {
        "augment_flip": 0.0, "augment_hue_degrees": 0.0, "augment_saturation": 0.0,
        "augment_brightness": 0.0, "augment_contrast": 0.0}
    rc = cli_main(["train-expert", "--data", str(tiny_data), "--modality", "rgb", "--arch",
                   "cifarnet", "--out", str(tmp_path / "bad"), "--flip", "2"])
    assert rc != 0
    assert "flip_probability must be in [0, 1]" in capsys.readouterr().err


def test_a_roi_align_expert_trains_and_reloads_with_its_pooling(tiny_data, tmp_path):
    cfg = _cfg(tiny_data, tmp_path / "align", recipe="default", arch="cifarnet-bn-align",
               iters=2, images_per_batch=1, regions_per_image=16)
    train_expert(cfg)
    saved = json.loads((tmp_path / "align" / "config.json").read_text())
    assert saved["arch"] == "cifarnet-bn-align" and saved["optimizer"] == "adamw"
    run = load_expert_run(tmp_path / "align")
    assert run.model.head.pooling == "align"


def test_a_flow_run_does_not_resume_on_other_flow_than_it_began_with(tiny_data, tmp_path,
                                                                    monkeypatch):
    import adafuse.data.flow as flow_module

    real = flow_module.resolve_flow_method
    monkeypatch.setattr(flow_module, "resolve_flow_method",
                        lambda m: "dis" if m == "auto" else real(m))
    train_expert(_cfg(tiny_data, tmp_path / "run", modality="flow", iters=2,
                      checkpoint_every=2))
    monkeypatch.setattr(flow_module, "resolve_flow_method", real)  # auto: farneback again
    with pytest.raises(AdafuseError, match="flow_method_resolved: 'dis' -> 'farneback'"):
        train_expert(_cfg(tiny_data, tmp_path / "run", modality="flow", iters=4,
                          checkpoint_every=2), resume=True)
