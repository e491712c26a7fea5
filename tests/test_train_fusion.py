"""Training stage 2 and `adafuse evaluate` on the tiny dataset."""

import json
import shutil

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from adafuse.cli import main as cli_main
from adafuse.core.errors import AdafuseError
from adafuse.engine.checkpoint import load_weights
from adafuse.engine.evaluate import evaluate_runs, parse_sensor_drop
from adafuse.engine.train_expert import build_train_config, train_expert
from adafuse.engine.train_fusion import (
    build_fusion_config,
    build_fusion_optimizer,
    train_fusion,
)


@pytest.fixture(scope="module")
def experts(tiny_data, tmp_path_factory):
    """rgb, depth and flow CifarNet experts trained 2 steps each (a writable data copy, since
    flow writes its cache into the dataset folder)."""
    root = tmp_path_factory.mktemp("fusion")
    data = root / "data"
    shutil.copytree(tiny_data, data)
    runs = {}
    for mod in ("rgb", "depth", "flow"):
        cfg = build_train_config(data=str(data), modality=mod, arch="cifarnet",
                                 out=str(root / mod), iters=2, val_every=0, workers=0,
                                 test_eval=False, progress=False, flow_method="farneback")
        train_expert(cfg)
        runs[mod] = str(root / mod)
    return data, runs


def _cfg(data, runs, out, **kw):
    settings = dict(data=str(data), method="mode", experts=[runs["rgb"], runs["depth"]],
                    out=str(out), iters=4, val_every=0, checkpoint_every=2, workers=0,
                    test_eval=False, progress=False, log_every=2)
    settings.update(kw)
    return build_fusion_config(**settings)


def test_experts_stay_bit_identical_and_the_gate_learns(experts, tmp_path):
    data, runs = experts
    before = {m: load_weights(f"{runs[m]}/model.safetensors")[0] for m in ("rgb", "depth")}
    res = train_fusion(_cfg(data, runs, tmp_path / "mode", iters=6))
    assert res.expert_digests_after == res.expert_digests_before
    for m in ("rgb", "depth"):
        after = load_weights(f"{runs[m]}/model.safetensors")[0]
        assert all(torch.equal(before[m][k], after[k]) for k in before[m])
    head, cfg = load_weights(tmp_path / "mode" / "model.safetensors")
    assert cfg["modalities"] == ["rgb", "depth"] and cfg["method"] == "mode"
    assert len(cfg["expert_weights_sha256"]) == 2
    rows = (tmp_path / "mode" / "log.csv").read_text().splitlines()[1:]
    assert [r.split(",")[0] for r in rows] == ["2", "4", "6", "6"]  # 3 loss rows, 1 val AP


@pytest.mark.parametrize("gate_input", ["regions+frame", "regions+scores"])
def test_a_gate_with_more_inputs_trains_and_evaluates_from_its_config(experts, tmp_path,
                                                                      gate_input):
    data, runs = experts
    res = train_fusion(_cfg(data, runs, tmp_path / "ctx", gate_input=gate_input))
    assert res.step == 4
    cfg = json.loads((tmp_path / "ctx" / "config.json").read_text())
    assert cfg["gate_input"] == gate_input
    report, _ = evaluate_runs([tmp_path / "ctx"], data=data, split="test", device="cpu",
                              progress=False)
    assert report["methods"]["ctx"]["frames_without_input"] == 0
    with pytest.raises(AdafuseError, match="--gate-input"):
        _cfg(data, runs, tmp_path / "x", method="late", gate_input="regions+frame")
    with pytest.raises(AdafuseError, match="--gate-input"):
        _cfg(data, runs, tmp_path / "x", gate_input="everything")


def test_the_stage_2_optimizer_is_the_configs(experts, tmp_path):
    data, runs = experts
    head = torch.nn.Sequential(torch.nn.Linear(4, 3), torch.nn.ReLU(), torch.nn.Linear(3, 2))
    sgd = build_fusion_optimizer(head, _cfg(data, runs, tmp_path / "a"))
    assert isinstance(sgd, torch.optim.SGD) and sgd.defaults["weight_decay"] == 0.0005
    adamw = build_fusion_optimizer(head, _cfg(data, runs, tmp_path / "b", optimizer="adamw",
                                              weight_decay=0.05, momentum=0.8))
    assert isinstance(adamw, torch.optim.AdamW) and adamw.defaults["betas"] == (0.8, 0.999)
    # Decay on the weights, none on the biases.
    assert [(len(g["params"]), g["weight_decay"]) for g in adamw.param_groups] == [(2, 0.05),
                                                                                   (2, 0.0)]
    res = train_fusion(_cfg(data, runs, tmp_path / "c", optimizer="adamw"))
    assert res.step == 4
    assert json.loads((tmp_path / "c" / "config.json").read_text())["optimizer"] == "adamw"
    with pytest.raises(AdafuseError, match="--optimizer"):
        _cfg(data, runs, tmp_path / "d", optimizer="adam")


def test_resume_equals_uninterrupted(experts, tmp_path):
    data, runs = experts
    whole = train_fusion(_cfg(data, runs, tmp_path / "a", iters=4))
    train_fusion(_cfg(data, runs, tmp_path / "b", iters=2))
    rest = train_fusion(_cfg(data, runs, tmp_path / "b", iters=4), resume=True)
    assert rest.head_digest == whole.head_digest
    with pytest.raises(AdafuseError, match="already holds a run"):
        train_fusion(_cfg(data, runs, tmp_path / "a", iters=4))
    with pytest.raises(AdafuseError, match="different settings"):
        train_fusion(_cfg(data, runs, tmp_path / "b", iters=6, lr=0.01), resume=True)


def test_three_experts_late_fusion_and_average(experts, tmp_path):
    data, runs = experts
    three = [runs["rgb"], runs["depth"], runs["flow"]]
    res = train_fusion(_cfg(data, runs, tmp_path / "m3", experts=three, test_eval=True,
                            sensor_dropout=0.5))
    assert set(res.test["mean_frame_weights_by_condition"]["all"]) == {"rgb", "depth", "flow"}
    frames = json.loads((tmp_path / "m3" / "test_frames.json").read_text())
    for f in frames:
        ws = f["frame_weights"]
        assert sum(ws.values()) == pytest.approx(1.0, abs=1e-4)
        assert all(len(w) == 3 for w in f["detection_weights"])
    late = train_fusion(_cfg(data, runs, tmp_path / "late", method="late"))
    assert late.head_digest
    avg = train_fusion(_cfg(data, runs, tmp_path / "avg", method="average", iters=None))
    assert avg.step == 0 and not (tmp_path / "avg" / "log.csv").exists()


def test_evaluate_shares_experts_and_handles_a_missing_sensor(experts, tmp_path):
    data, runs = experts
    train_fusion(_cfg(data, runs, tmp_path / "mode"))
    train_fusion(_cfg(data, runs, tmp_path / "late", method="late"))
    dirs = [runs["rgb"], runs["depth"], tmp_path / "mode", tmp_path / "late"]
    report, frames = evaluate_runs(dirs, data=data, split="test", device="cpu", progress=False,
                                   drops=[parse_sensor_drop("depth")])
    methods = report["methods"]
    assert set(methods) == {"mode", "mode/switching", "mode/boxes=rgb", "late", "expert:rgb",
                            "expert:depth"}
    n = report["frames"]
    # Without depth: late fusion and the depth expert have no input on any frame, and MoDE
    # (two experts) reduces to the RGB expert: same detections, weight 1 on RGB.
    assert methods["late"]["frames_without_input"] == n
    assert methods["expert:depth"]["frames_without_input"] == n
    for f_mode, f_rgb in zip(frames["mode"], frames["expert:rgb"], strict=True):
        assert f_mode["frame_weights"] == {"rgb": 1.0, "depth": 0.0}
        a, b = np.array(f_mode["detections"]), np.array(f_rgb["detections"])
        assert a.shape == b.shape and np.allclose(a, b, atol=1e-4)
    assert methods["mode"]["iou_0.6"]["all"] == methods["expert:rgb"]["iou_0.6"]["all"]


def _ddp_worker(rank, world, init_file, cfg, out_dir):
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank,
                            world_size=world)
    try:
        result = train_fusion(cfg)
        (out_dir / f"rank{rank}.txt").write_text(result.head_digest)
    finally:
        dist.destroy_process_group()


def test_ddp_two_cpu_processes_end_with_identical_gates(experts, tmp_path):
    data, runs = experts
    cfg = _cfg(data, runs, tmp_path / "run", iters=2, images_per_batch=1)
    mp.spawn(_ddp_worker, args=(2, str(tmp_path / "rdv"), cfg, tmp_path), nprocs=2, join=True)
    d0, d1 = ((tmp_path / f"rank{r}.txt").read_text() for r in (0, 1))
    assert d0 == d1 and len(d0) == 64
    assert json.loads((tmp_path / "run" / "config.json").read_text())["world_size"] == 2


@pytest.mark.parametrize("split", ["val", "train+val"])
def test_stage_2_trains_on_the_frames_of_its_train_split(experts, tmp_path, monkeypatch, split):
    import adafuse.engine.train_fusion as tf

    data, runs = experts
    images = json.loads((data / "annotations.json").read_text())["images"]
    split_of = {im["id"]: im["split"] for im in images}
    seen: list[int] = []
    step = tf.fusion_training_step

    def recording(detector, head, batch, *args, **kwargs):
        seen.extend(batch.image_ids)
        return step(detector, head, batch, *args, **kwargs)

    monkeypatch.setattr(tf, "fusion_training_step", recording)
    n_val = sum(s == "val" for s in split_of.values())
    n_train = sum(s == "train" for s in split_of.values())
    iters = (n_val + n_train) // 2  # an epoch of train+val at 2 images per step
    train_fusion(_cfg(data, runs, tmp_path / "run", iters=iters, train_split=split))
    assert json.loads((tmp_path / "run" / "config.json").read_text())["train_split"] == split
    splits = {split_of[i] for i in seen}
    assert splits == ({"val"} if split == "val" else {"train", "val"})
    with pytest.raises(AdafuseError, match="--train-split must be one of"):
        _cfg(data, runs, tmp_path / "x", train_split="test")


def test_clear_errors(experts, tmp_path, capsys):
    data, runs = experts
    with pytest.raises(AdafuseError, match="at least 2 expert runs"):
        build_fusion_config(data=str(data), method="mode", experts=[runs["rgb"]],
                            out=str(tmp_path / "x"))
    with pytest.raises(AdafuseError, match="repeat a modality"):
        train_fusion(_cfg(data, runs, tmp_path / "x", experts=[runs["rgb"], runs["rgb"]]))
    with pytest.raises(AdafuseError, match="model.safetensors: missing"):
        train_fusion(_cfg(data, runs, tmp_path / "x", experts=[runs["rgb"], str(tmp_path)]))
    with pytest.raises(AdafuseError, match="START-END"):
        parse_sensor_drop("depth:later")
    rc = cli_main(["train-fusion", "--method", "mode", "--experts", runs["rgb"], "--data",
                   str(data), "--out", str(tmp_path / "y")])
    assert rc == 2
    assert "adafuse train-fusion: error: --experts needs at least 2" in capsys.readouterr().err
    out = tmp_path / "ev.json"
    out.write_text("{}")
    rc = cli_main(["evaluate", runs["rgb"], "--data", str(data), "--out", str(out), "--quiet"])
    assert rc == 2 and "exists; pass --overwrite" in capsys.readouterr().err
    assert out.read_text() == "{}"


def test_plot_gate_timeline(experts, tmp_path, capsys):
    data, runs = experts
    train_fusion(_cfg(data, runs, tmp_path / "mode", test_eval=True))
    frames = tmp_path / "mode" / "test_frames.json"
    png = tmp_path / "timeline.png"
    assert cli_main(["plot", str(frames), "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert cli_main(["plot", str(frames), "--out", str(png)]) == 2  # no silent overwrite
    assert "exists; pass --overwrite" in capsys.readouterr().err
    no_weights = tmp_path / "expert_frames.json"
    no_weights.write_text(json.dumps([{"sequence": "s", "frame_index": 0, "frame_weights": {}}]))
    assert cli_main(["plot", str(no_weights), "--out", str(tmp_path / "x.png")]) == 2
    assert "no gate weights" in capsys.readouterr().err
    for kind in ("pr", "frames"):
        png = tmp_path / f"{kind}.png"
        assert cli_main(["plot", str(frames), "--kind", kind, "--out", str(png)]) == 2
        assert "needs --data" in capsys.readouterr().err
        assert cli_main(["plot", str(frames), "--kind", kind, "--data", str(data),
                         "--out", str(png)]) == 0
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_pruned_one_pass_detections_equal_the_detectors_own(experts, tmp_path):
    from adafuse.data.multimodal import MultiModalDataset
    from adafuse.engine.experts_io import load_expert_run, shared_proposals
    from adafuse.engine.fused_eval import detect_all
    from adafuse.engine.train_fusion import build_fused_detector

    data, runs = experts
    loaded = [load_expert_run(runs[m]) for m in ("rgb", "depth")]
    det = build_fused_detector("mode", loaded).eval()
    ds = MultiModalDataset(root=data, split="test", modalities=["rgb", "depth"])
    props = shared_proposals(loaded, ds[0].size[0])
    # A high threshold so that pruning drops regions; detections must not change.
    res = detect_all(ds, props, fused={"mode": det}, device=torch.device("cpu"),
                     score_threshold=0.45)["mode"]
    for i, frame in enumerate(res.frames):
        s = ds[i]
        ref = det.detect([x[None] for x in s.images], [props(s.size)], image_sizes=[s.size],
                         score_threshold=0.45)[0]
        assert np.allclose(frame.result.det_scores, ref.scores.numpy(), atol=1e-6)
        assert np.allclose(frame.result.det_boxes, ref.boxes.numpy(), atol=1e-4)


def test_frozen_experts_keep_their_batch_norm_statistics_in_train_mode():
    from adafuse.detector.fused import FusedDetector, build_fusion_head
    from adafuse.models import build_expert

    torch.manual_seed(0)
    experts = [build_expert("cifarnet-bn") for _ in range(2)]
    det = FusedDetector(experts=experts, modalities=("rgb", "depth"), method="mode",
                        fusion_head=build_fusion_head("mode", "cifarnet-bn", 2, 64, 6))
    det.freeze_experts()
    for e in experts:
        e.set_dropout(relu_p=0.1)
    before = {k: v.clone() for k, v in det.state_dict().items()}
    det.train()
    assert det.training and det.fusion_head.training
    bns = [m for m in det.experts.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    assert len(bns) == 6 and not any(m.training for m in bns)
    drops = [m for m in det.experts.modules() if isinstance(m, torch.nn.Dropout)]
    assert all(m.training for m in drops)  # stage 2's dropout on the experts stays on
    images = [torch.randn(2, 3, 64, 80) * 50 for _ in range(2)]
    boxes = [torch.tensor([[4.0, 4.0, 40.0, 60.0]])] * 2
    det.expert_outputs(images, boxes)
    after = det.state_dict()
    for k in before:
        if k.startswith("experts."):
            assert torch.equal(before[k], after[k]), k


@pytest.mark.parametrize("method", ["mode", "late"])
def test_cached_stage_2_equals_running_the_experts_every_step(experts, tmp_path, method):
    # Without dropout inside the backbones the cached maps are what the backbones give on
    # every step, so both ways train the same head (up to float rounding: the cache runs
    # the backbones one frame at a time, training two at a time).
    data, runs = experts
    heads, losses = {}, {}
    for cache in (True, False):
        out = tmp_path / f"{method}-{cache}"
        res = train_fusion(_cfg(data, runs, out, method=method, relu_dropout=0.0,
                                expert_cache=cache))
        heads[cache] = load_weights(out / "model.safetensors")[0]
        losses[cache] = [loss for _, loss in res.loss_history]
        assert json.loads((out / "config.json").read_text())["expert_cache"] is cache
    assert len(losses[True]) == 2
    np.testing.assert_allclose(losses[True], losses[False], rtol=1e-5)
    for k in heads[True]:
        torch.testing.assert_close(heads[True][k], heads[False][k], rtol=1e-4, atol=1e-6)


def test_a_run_folder_of_the_previous_version_evaluates_to_the_same_numbers(experts, tmp_path):
    # Run folders written before the expert cache existed have no ``expert_cache`` key.
    data, runs = experts
    train_fusion(_cfg(data, runs, tmp_path / "mode"))
    before, _ = evaluate_runs([runs["rgb"], runs["depth"], tmp_path / "mode"], data=data,
                              split="test", device="cpu", progress=False)
    config = tmp_path / "mode" / "config.json"
    saved = json.loads(config.read_text())
    del saved["expert_cache"]
    config.write_text(json.dumps(saved))
    after, _ = evaluate_runs([runs["rgb"], runs["depth"], tmp_path / "mode"], data=data,
                             split="test", device="cpu", progress=False)
    assert after["methods"] == before["methods"]


def test_a_run_written_before_the_expert_cache_setting_compares_as_uncached():
    from adafuse.core.settings import settings_diff
    from adafuse.engine.common import ADDED_SETTINGS

    old = {"method": "mode", "lr": 0.001}  # a config.json of the previous version
    same = settings_diff(old, {"method": "mode", "lr": 0.001, "expert_cache": False},
                         defaults=ADDED_SETTINGS)
    other = settings_diff(old, {"method": "mode", "lr": 0.001, "expert_cache": True},
                          defaults=ADDED_SETTINGS)
    assert same == [] and other == ["expert_cache"]
