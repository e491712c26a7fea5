"""`adafuse benchmark`: the plan, run reuse, the tables (mean ± std by hand) and one tiny run
end to end."""

from __future__ import annotations

import json
import math

import cv2
import pytest
import torch

from adafuse.core.device import cpu_threads
from adafuse.core.errors import AdafuseError
from adafuse.engine import benchmark as benchmark_module
from adafuse.engine.bench_report import condition_table, format_table, main_table, table_rows
from adafuse.engine.benchmark import (
    BenchmarkConfig,
    _planned_config,
    _run_state,
    fusion_sets,
    plan_jobs,
    run_benchmark,
    set_name,
)


def test_fusion_sets_are_the_prefixes_and_names_follow_the_paper():
    assert fusion_sets(("rgb", "depth", "flow")) == [("rgb", "depth"), ("rgb", "depth", "flow")]
    assert fusion_sets(("depth", "flow")) == [("depth", "flow")]
    assert fusion_sets(("rgb",)) == []
    assert set_name(("rgb", "depth", "flow")) == "RGB-D-OF"
    assert set_name(("depth", "flow")) == "D-OF"


def test_plan_of_one_seed_and_arch(tmp_path):
    cfg = BenchmarkConfig(data=str(tmp_path), out=str(tmp_path / "b"), expert_iters=7,
                          fusion_iters=3)
    jobs, groups = plan_jobs(cfg)
    names = [j.name.split("/")[-1] for j in jobs]
    assert names == ["rgb", "depth", "flow", "channel-rgbd", "mode-rgbd", "late-rgbd",
                     "average-rgbd", "channel-rgbdof", "mode-rgbdof", "late-rgbdof",
                     "average-rgbdof"]
    by_name = {j.name.split("/")[-1]: j for j in jobs}
    assert by_name["channel-rgbdof"].settings["modality"] == "rgb+depth+flow"
    # The default recipe's architecture; every expert job names its recipe.
    assert by_name["mode-rgbdof"].needs == ("seed0/cifarnet-bn-align/rgb",
                                            "seed0/cifarnet-bn-align/depth",
                                            "seed0/cifarnet-bn-align/flow")
    assert {j.settings["recipe"] for j in jobs if j.kind == "expert"} == {"default"}
    assert by_name["average-rgbd"].iters == 0 and by_name["late-rgbd"].iters == 3
    assert by_name["rgb"].iters == 7
    assert len(groups) == 1 and len(groups[0]["runs"]) == 11
    two = plan_jobs(BenchmarkConfig(data=str(tmp_path), out=str(tmp_path / "b"), seeds=2,
                                    modalities=("rgb", "depth"), channel_fusion=False))[0]
    assert len(two) == 2 * 5
    assert {j.settings["seed"] for j in two} == {0, 1}
    # Stage 2's optimizer reaches both trained fusions, and train-fusion accepts it.
    from adafuse.engine.train_fusion import build_fusion_config

    adamw = plan_jobs(BenchmarkConfig(data=str(tmp_path), out=str(tmp_path / "b"),
                                      modalities=("rgb", "depth"), fusion_optimizer="adamw",
                                      fusion_lr=0.001))[0]
    fusion = [j for j in adamw if j.kind == "fusion" and j.iters]
    assert [j.name.split("/")[-1] for j in fusion] == ["mode-rgbd", "late-rgbd"]
    for job in fusion:
        built = build_fusion_config(**job.settings)
        assert (built.optimizer, built.lr) == ("adamw", 0.001)


def test_plan_without_augmentation_turns_every_part_off(tmp_path):
    from adafuse.engine.train_expert import build_train_config, training_augmentation

    for augment in (True, False):
        jobs = plan_jobs(BenchmarkConfig(data=str(tmp_path), out=str(tmp_path / "b"),
                                         modalities=("rgb", "depth"), augment=augment))[0]
        for job in (j for j in jobs if j.kind == "expert"):
            cfg = build_train_config(**job.settings)
            assert (training_augmentation(cfg) is None) is (not augment)


def test_plan_gives_the_flow_method_to_the_flow_experts_only(tmp_path):
    from adafuse.engine.train_expert import build_train_config

    def methods(flow_method):
        jobs = plan_jobs(BenchmarkConfig(data=str(tmp_path), out=str(tmp_path / "b"),
                                         modalities=("rgb", "depth", "flow"),
                                         flow_method=flow_method))[0]
        return {j.name.split("/")[-1]: build_train_config(**j.settings).flow_method
                for j in jobs if j.kind == "expert"}

    assert methods("farneback") == {"rgb": "auto", "depth": "auto", "flow": "farneback",
                                    "channel-rgbd": "auto", "channel-rgbdof": "farneback"}
    # The RGB and depth experts plan the same settings either way, so one benchmark's can be
    # given to another that tries a different flow method.
    dis = plan_jobs(BenchmarkConfig(data=str(tmp_path), out=str(tmp_path / "b"),
                                    flow_method="dis"))[0]
    farneback = plan_jobs(BenchmarkConfig(data=str(tmp_path), out=str(tmp_path / "b"),
                                          flow_method="farneback"))[0]
    same = {j.name for j in dis} & {j.name for j in farneback}
    assert {j.name: j.settings for j in dis if j.name.endswith(("/rgb", "/depth"))} == {
        j.name: j.settings for j in farneback if j.name.endswith(("/rgb", "/depth"))}
    assert len(same) == len(dis)


def test_plan_rejects_a_stacked_or_unknown_modality(tmp_path):
    for bad in (("rgb+depth", "flow"), ("rgb", "sonar"), ("rgb", "rgb")):
        with pytest.raises(AdafuseError, match="modalities"):
            plan_jobs(BenchmarkConfig(data=str(tmp_path), out=str(tmp_path), modalities=bad))


def test_plan_rejects_an_unknown_architecture_and_plans_each_known_one(tmp_path):
    with pytest.raises(AdafuseError, match="unknown architecture 'googlenet'.*googlenet-xxs"):
        plan_jobs(BenchmarkConfig(data=str(tmp_path), out=str(tmp_path), archs=("googlenet",)))
    archs = ("cifarnet-bn-align", "googlenet-xxs-bn-align")
    jobs, groups = plan_jobs(BenchmarkConfig(data=str(tmp_path), out=str(tmp_path / "b"),
                                             modalities=("rgb", "depth"), archs=archs))
    assert len(groups) == 2
    for arch in archs:
        assert {j.settings["arch"] for j in jobs if j.kind == "expert" and arch in j.name} == {arch}


def test_run_state_reuses_same_settings_and_refuses_others(tiny_data, tmp_path):
    cfg = BenchmarkConfig(data=str(tiny_data), out=str(tmp_path / "b"), expert_iters=5)
    job = plan_jobs(cfg)[0][0]
    planned = _planned_config(job)
    assert _run_state(job, planned) == "new"
    job.run_dir.mkdir(parents=True)
    (job.run_dir / "config.json").write_text(json.dumps({**planned, "progress": True,
                                                         "device_resolved": "cpu"}))
    assert _run_state(job, planned) == "new"  # no weights, no checkpoint yet
    (job.run_dir / "checkpoint.safetensors").write_bytes(b"x")
    assert _run_state(job, planned) == "resume"
    (job.run_dir / "model.safetensors").write_bytes(b"x")
    (job.run_dir / "summary.json").write_text(json.dumps({"step": 5}))
    assert _run_state(job, planned) == "done"
    (job.run_dir / "config.json").write_text(json.dumps({**planned, "lr": 0.5}))
    with pytest.raises(AdafuseError, match="other settings.*lr"):
        _run_state(job, planned)


def test_run_state_keeps_a_finished_average_when_the_solver_changes(tiny_data, tmp_path):
    # average trains nothing: its optimizer and lr say nothing about the finished run, but
    # which experts it averages and its box rule do.
    cfg = BenchmarkConfig(data=str(tiny_data), out=str(tmp_path / "b"), expert_iters=5)
    jobs = plan_jobs(cfg)[0]
    average = next(j for j in jobs if j.name.endswith("/average-rgbd"))
    planned = _planned_config(average)
    average.run_dir.mkdir(parents=True)
    (average.run_dir / "model.safetensors").write_bytes(b"x")
    (average.run_dir / "summary.json").write_text(json.dumps({"step": 0}))
    (average.run_dir / "config.json").write_text(json.dumps({**planned, "optimizer": "adamw",
                                                             "lr": 0.123}))
    assert _run_state(average, planned) == "done"
    (average.run_dir / "config.json").write_text(json.dumps({**planned, "box_source": "rgb"}))
    with pytest.raises(AdafuseError, match="other settings.*box_source"):
        _run_state(average, planned)
    mode = next(j for j in jobs if j.name.endswith("/mode-rgbd"))
    planned = _planned_config(mode)
    mode.run_dir.mkdir(parents=True)
    (mode.run_dir / "config.json").write_text(json.dumps({**planned, "lr": 0.123}))
    with pytest.raises(AdafuseError, match="other settings.*lr"):
        _run_state(mode, planned)


def _report(ap: float, recall: float, dark: float) -> dict:
    def res(a, r):
        return {"ap": a, "recall": r, "eer": None}
    return {"frames": 10, "methods": {
        "expert:rgb": {"iou_0.6": {"all": res(ap, recall), "dark_indoor": res(dark, 0.5)},
                       "iou_0.4": {"all": res(ap + 0.1, recall), "dark_indoor": res(dark, 0.5)}},
        "mode-rgbd": {"iou_0.6": {"all": res(0.5, 0.6), "dark_indoor": res(0.4, 0.5)},
                      "iou_0.4": {"all": res(0.6, 0.7), "dark_indoor": res(0.4, 0.5)},
                      "mean_frame_weights_by_condition": {"dark_indoor": {"rgb": 0.3,
                                                                          "depth": 0.7}}}}}


def test_tables_give_mean_and_sample_std_over_seeds():
    reports = {"seed0/cifarnet": _report(0.10, 0.30, 0.0),
               "seed1/cifarnet": _report(0.20, 0.50, 0.1)}
    rows = table_rows(reports, ("rgb", "depth"), ("cifarnet",))
    assert [(r.input, r.method) for r in rows] == [("RGB", "expert"), ("RGB-D", "MoDE")]
    mean, std = rows[0].stat(0.6, "all", "ap")
    # (0.10 + 0.20) / 2 = 0.15; sample std = sqrt(2 * 0.05^2 / 1) = 0.0707
    assert mean == pytest.approx(0.15) and std == pytest.approx(0.070710678)
    assert math.isnan(rows[0].stat(0.6, "all", "eer")[0])
    head, body = main_table(rows)
    assert body[0][3] == "15.0 ± 7.1 / 40.0 ± 14.1" and body[0][4] == "n/a"
    assert body[0][5].startswith("25.0 ± 7.1")
    assert body[1][3] == "50.0 ± 0.0 / 60.0 ± 0.0"
    head, body = condition_table(rows)
    assert head[3:] == ["all", "dark_indoor"] and body[0][4] == "5.0 ± 7.1"
    assert "MoDE" in format_table(head, body)


def test_tiny_benchmark_end_to_end_and_reuse(tiny_data, tmp_path, monkeypatch):
    cfg = BenchmarkConfig(data=str(tiny_data), out=str(tmp_path / "bench"),
                          modalities=("rgb", "depth"), channel_fusion=False, expert_iters=2,
                          fusion_iters=2, jobs=2, threads=1, val_images=2, max_test_images=2,
                          progress=False)
    logs: list[str] = []
    evaluate_groups, seen = benchmark_module._evaluate_groups, []

    def evaluate_counting_threads(*args, **kwargs):
        seen.append((torch.get_num_threads(), cv2.getNumThreads()))
        return evaluate_groups(*args, **kwargs)

    monkeypatch.setattr(benchmark_module, "_evaluate_groups", evaluate_counting_threads)
    with cpu_threads(3):  # neither 1 nor, on most machines, what it was
        first = run_benchmark(cfg, log=logs.append)
        # The evaluation ran on --threads (torch and OpenCV), and both are restored after it.
        assert seen == [(1, 1)]
        assert (torch.get_num_threads(), cv2.getNumThreads()) == (3, 3)
    assert len(first.trained) == 5 and not first.reused
    report = first.reports["seed0/cifarnet-bn-align"]
    assert {"expert:rgb", "expert:depth", "mode-rgbd", "mode-rgbd/switching", "late-rgbd",
            "average-rgbd"} <= set(report["methods"])
    bench = json.loads((tmp_path / "bench" / "benchmark.json").read_text())
    assert bench["groups"][0]["runs"][0] == "runs/seed0/cifarnet-bn-align/rgb"
    train_log = tmp_path / "bench" / "runs/seed0/cifarnet-bn-align/rgb/train.log"
    assert train_log.read_text().startswith("benchmark job: 1 CPU thread\n")
    logs.clear()
    again = run_benchmark(cfg, log=logs.append)
    assert again.trained == [] and len(again.reused) == 5
    assert any("reusing the evaluation" in line for line in logs)
    # The same numbers, read back from the saved evaluation (NaN != NaN, so compare text).
    assert json.dumps(again.reports["seed0/cifarnet-bn-align"]["methods"], sort_keys=True) == \
        json.dumps(report["methods"], sort_keys=True)


def _fake_expert_run(folder, modality: str, arch: str = "cifarnet-bn-align") -> str:
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps({"modality": modality, "arch": arch}))
    (folder / "model.safetensors").write_bytes(b"x")
    return str(folder)


def test_plan_with_given_experts_trains_only_the_rest(tmp_path):
    rgb = _fake_expert_run(tmp_path / "mine-rgb", "rgb")
    channel = _fake_expert_run(tmp_path / "mine-rgbd", "rgb+depth")
    cfg = BenchmarkConfig(data=str(tmp_path), out=str(tmp_path / "b"),
                          modalities=("rgb", "depth"),
                          given_experts=(("rgb", rgb), ("rgb+depth", channel)))
    jobs, groups = plan_jobs(cfg)
    by_name = {j.name.split("/")[-1]: j for j in jobs}
    assert list(by_name) == ["depth", "mode-rgbd", "late-rgbd", "average-rgbd"]
    # The given run is used by path and is nothing to wait for; the depth expert is.
    assert by_name["mode-rgbd"].settings["experts"][0] == rgb
    assert by_name["mode-rgbd"].needs == ("seed0/cifarnet-bn-align/depth",)
    assert groups[0]["runs"][:3] == [rgb, "runs/seed0/cifarnet-bn-align/depth", channel]


@pytest.mark.parametrize("problem", ["modality", "unfinished", "seeds", "arch"])
def test_plan_refuses_bad_given_experts(tmp_path, problem):
    run = _fake_expert_run(tmp_path / "run", "depth" if problem == "modality" else "rgb")
    if problem == "unfinished":
        (tmp_path / "run" / "model.safetensors").unlink()
    cfg = BenchmarkConfig(data=str(tmp_path), out=str(tmp_path / "b"),
                          seeds=2 if problem == "seeds" else 1, given_experts=(("rgb", run),),
                          archs=("googlenet-xxs",) if problem == "arch" else ("cifarnet-bn-align",))
    match = {"modality": "an expert on 'depth', given as the rgb expert",
             "unfinished": "not a finished train-expert run", "seeds": "--seeds 1",
             "arch": "pass --archs cifarnet-bn-align"}[problem]
    with pytest.raises(AdafuseError, match=match):
        plan_jobs(cfg)


def test_demo_plans_at_quick_size(tmp_path):
    from adafuse.engine.demo import demo_benchmark_config, demo_size

    shipped = demo_size(quick=True, from_scratch=False)
    given = [(m, _fake_expert_run(tmp_path / name, m, "cifarnet-bn-align"))
             for m, name in shipped.shipped]
    cfg = demo_benchmark_config(tmp_path / "demo", tmp_path, shipped, given_experts=given)
    # The benchmark groups by the shipped experts' architecture, whichever it is.
    assert cfg.archs == ("cifarnet-bn-align",)
    jobs, groups = plan_jobs(cfg)
    # Stage 2 only, on the shipped experts: MoDE, late fusion and average (switching is the
    # MoDE gate used hard), then all six methods evaluated together.
    assert [j.name.split("/")[-1] for j in jobs] == ["mode-rgbd", "late-rgbd", "average-rgbd"]
    assert {j.kind for j in jobs} == {"fusion"} and len(groups[0]["runs"]) == 6
    assert cfg.scale == 0.5 and cfg.max_test_images == shipped.test_images
    # The benchmark's stage 2: each trained fusion with its own measured-best optimizer.
    assert {j.name.split("/")[-1]: (j.settings["optimizer"], j.settings["lr"]) for j in jobs
            if j.iters} == {"mode-rgbd": ("adamw", 0.001), "late-rgbd": ("sgd", 0.005)}
    with pytest.raises(AdafuseError, match="exactly the experts"):
        demo_benchmark_config(tmp_path / "demo", tmp_path, shipped, given_experts=given[:2])
    mixed = [*given[:2], (given[2][0], _fake_expert_run(tmp_path / "max", given[2][0],
                                                        "cifarnet-bn"))]
    with pytest.raises(AdafuseError, match="share one architecture.*cifarnet-bn"):
        demo_benchmark_config(tmp_path / "demo", tmp_path, shipped, given_experts=mixed)
    scratch = demo_size(quick=True, from_scratch=True)
    jobs = plan_jobs(demo_benchmark_config(tmp_path / "s", tmp_path, scratch))[0]
    assert len(jobs) == 11 and jobs[0].iters == scratch.expert_iters


def test_demo_dataset_is_reused_and_never_replaced(tmp_path):
    from adafuse.engine.demo import DemoSize, _dataset

    size = DemoSize(frames=8, worlds=(2, 2, 2), size=(160, 120), expert_iters=1,
                    fusion_iters=1, fusion_lr=0.001, val_images=1, test_images=1)
    logs: list[str] = []
    data = _dataset(tmp_path, size, 0, False, logs.append)
    assert (data / "annotations.json").is_file() and logs[-1].startswith("generating")
    stamp = (data / "annotations.json").stat().st_mtime_ns
    assert _dataset(tmp_path, size, 0, False, logs.append) == data
    assert logs[-1].startswith("reusing") and (data / "annotations.json").stat().st_mtime_ns \
        == stamp
    with pytest.raises(AdafuseError, match="other settings.*seed"):
        _dataset(tmp_path, size, 1, False, logs.append)


def test_qualitative_frames_pick_the_most_people_per_condition():
    from adafuse.engine.plots import pick_frames_per_condition

    frames = [{"image_id": 1, "condition": "outdoor"}, {"image_id": 2, "condition": "outdoor"},
              {"image_id": 3, "condition": "dark_indoor"}, {"image_id": 4,
                                                            "condition": "dark_indoor"}]
    ann = [{"image_id": 2}, {"image_id": 2}, {"image_id": 1}, {"image_id": 1, "ignore": 1},
           {"image_id": 1, "ignore": 1}, {"image_id": 4}]
    # Ignored people do not count (1 has one, 2 has two); dark: 4 has one, 3 none.
    assert pick_frames_per_condition(frames, ann) == {"dark_indoor": 4, "outdoor": 2}
    ties = [{"image_id": 7, "condition": "motion_blur"}, {"image_id": 8,
                                                          "condition": "motion_blur"}]
    assert pick_frames_per_condition(ties, []) == {"motion_blur": 7}
