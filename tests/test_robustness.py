"""The robustness benchmark (adafuse.engine.robustness, `adafuse robustness`) on a tiny bench."""

import csv
import json
import math
import shutil

import cv2
import numpy as np
import pytest

from adafuse.cli import main as cli_main
from adafuse.core.errors import AdafuseError
from adafuse.engine.evaluate import SensorDrop, evaluate_runs
from adafuse.engine.robustness import choose_frames, run_robustness
from adafuse.engine.robustness_plan import (
    DROPOUT_FRACTIONS,
    BenchGroup,
    Cell,
    dropout_stretches,
    load_bench,
    parse_severities,
    plan_cells,
    resolve_corruptions,
    sensor_drops,
)
from adafuse.engine.robustness_report import (
    combine_reports,
    mean_over_all_cells,
    rank_by_mall,
    robustness_metrics,
)
from adafuse.engine.train_expert import build_train_config, train_expert
from adafuse.engine.train_fusion import build_fusion_config, train_fusion
from benchmark_scripts import load_benchmark_script


def test_metrics_on_hand_numbers():
    m = robustness_metrics(0.5, {"a": {1: 0.4, 2: 0.2}, "b": {1: 0.3, 2: 0.3, 3: 0.3}})
    assert m["P"] == 0.5
    assert m["mPC"] == pytest.approx(0.3)  # mean of the per-corruption means 0.3 and 0.3
    assert m["rPC"] == pytest.approx(0.6)
    # Each corruption weighs the same, whatever its number of severities.
    m = robustness_metrics(0.8, {"a": {1: 0.6}, "b": {1: 0.2, 2: 0.0, 3: 0.1, 4: 0.1}})
    assert m["mPC"] == pytest.approx((0.6 + 0.1) / 2)
    assert m["rPC"] == pytest.approx(0.35 / 0.8)
    # Undefined APs are left out; no clean AP, no rPC.
    m = robustness_metrics(0.4, {"a": {1: float("nan"), 2: 0.2}})
    assert m["mPC"] == pytest.approx(0.2) and m["rPC"] == pytest.approx(0.5)
    m = robustness_metrics(0.0, {"a": {1: 0.0}})
    assert m["mPC"] == 0.0 and math.isnan(m["rPC"])


def test_the_mean_over_corruptions_and_missing_sensors_together():
    corrupted = {"a": {1: 0.4, 2: 0.2}, "b": {1: 0.3}}
    # A late fusion that detects nothing with depth gone, and the same with RGB on stretches.
    metrics = {"P": 0.5, "mPC": 0.3, "missing_depth": 0.0, "mean_dropout_rgb": 0.25}
    # (0.3 + 0.3 + 0.0 + 0.25) / 4: each corruption and each missing-sensor entry once.
    assert mean_over_all_cells(corrupted, metrics) == pytest.approx(0.2125)
    # Without missing-sensor cells it is mPC; undefined entries are left out.
    assert mean_over_all_cells(corrupted, {"P": 0.5}) == pytest.approx(0.3)
    assert mean_over_all_cells({"a": {1: float("nan")}}, {"missing_rgb": 0.6}) == \
        pytest.approx(0.6)


def test_rank_by_mall():
    metrics = {"late": {"mAll": 0.48}, "none": {"P": 0.7}, "mode": {"mAll": 0.53},
               "nan": {"mAll": float("nan")}, "rgb": {"mAll": 0.33}}
    assert rank_by_mall(metrics) == ["mode", "late", "rgb", "none", "nan"]


def _report(metrics_by_method, corruptions=("fog",), frames=10):
    return {"meta": {"corruptions": list(corruptions), "severities": [1, 3], "frames": frames,
                     "test_frames": 10},
            "methods": {m: {"metrics": v} for m, v in metrics_by_method.items()}}


def test_combine_reports_over_datasets(tmp_path, capsys):
    a = _report({"mode-rgbd": {"P": 0.6, "mAll": 0.5}, "late-rgbd": {"P": 0.7, "mAll": 0.3},
                 "only-here": {"P": 0.1}})
    b = _report({"mode-rgbd": {"P": 0.8, "mAll": 0.7}, "late-rgbd": {"P": 0.5, "mAll": None}})
    out = combine_reports({"a": a, "b": b})
    assert list(out) == ["mode-rgbd", "late-rgbd"]  # in every report only
    assert out["mode-rgbd"]["mean"]["P"] == pytest.approx(0.7)
    assert out["mode-rgbd"]["std"]["P"] == pytest.approx(0.1)  # population std of 0.6, 0.8
    assert out["late-rgbd"]["mean"]["mAll"] == pytest.approx(0.3)  # the undefined one left out
    assert out["late-rgbd"]["per_report"]["b"]["P"] == 0.5
    with pytest.raises(AdafuseError, match="b: another grid than a"):
        combine_reports({"a": a, "b": _report({"mode-rgbd": {"P": 1}}, corruptions=("snow",))})
    with pytest.raises(AdafuseError, match="c: another grid"):
        combine_reports({"a": a, "c": _report({"mode-rgbd": {"P": 1}}, frames=4)})
    with pytest.raises(AdafuseError, match="x: not a robustness.json"):
        combine_reports({"a": a, "x": {"methods": {}}})

    script = load_benchmark_script("robustness_datasets")
    for name, report in (("a", a), ("b", b)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "robustness.json").write_text(json.dumps(report))
    assert script.main([str(tmp_path / "a"), str(tmp_path / "b")]) == 0
    text = capsys.readouterr().out
    assert "| mode-rgbd | 70.0 ± 10.0 | 60.0 ± 10.0 |" in text  # P, mAll
    assert "| late-rgbd | 20.0 | n/a | n/a |" in text  # MoDE minus late: 0.5 - 0.3, undefined
    assert text.index("| mode-rgbd | 70.0") < text.index("| late-rgbd | 60.0")  # by mAll
    with pytest.raises(SystemExit, match="no robustness.json"):
        script.main([str(tmp_path / "a"), str(tmp_path / "missing")])


def test_robustness_datasets_per_corruption(tmp_path, capsys):
    def report(mode_fog3, weight_fog3, mode_offset):
        ap = {"clean": 0.6, "fog@1": 0.5, "fog@3": mode_fog3, "missing_rgb": 0.4}
        mode = {"metrics": {"mAll": 0.5 + mode_offset},
                "ap": {k: v + mode_offset for k, v in ap.items()},
                "mean_weights": {"clean": {"depth": 0.4, "rgb": 0.6},
                                 "fog@1": {"depth": 0.5, "rgb": 0.5},
                                 "fog@3": {"depth": weight_fog3, "rgb": 1 - weight_fog3}}}
        late = {"metrics": {"mAll": 0.3},
                "ap": {"clean": 0.7, "fog@1": 0.6, "fog@3": 0.2, "missing_rgb": 0.0}}
        out = _report({}, corruptions=("fog", "missing_rgb"))
        out["methods"] = {"late-rgbd": late, "mode-rgbd": mode}
        return out

    for name, r in (("a", report(0.3, 0.7, 0.0)), ("b", report(0.3, 0.9, 0.2))):
        (tmp_path / name).mkdir()
        (tmp_path / name / "robustness.json").write_text(json.dumps(r))
    script = load_benchmark_script("robustness_datasets")
    assert script.main([str(tmp_path / "a"), str(tmp_path / "b"), "--per-corruption"]) == 0
    text = capsys.readouterr().out
    assert "| corruption | mode-rgbd | late-rgbd | w_depth | w_rgb |" in text  # ranked by mAll
    # MoDE's fog: (0.5 + 0.3) / 2 on a, (0.7 + 0.5) / 2 on b;
    # its depth weight (0.5 + 0.7) / 2 and (0.5 + 0.9) / 2
    assert "| fog | 50.0 | 40.0 | 0.65 | 0.35 |" in text
    assert "| clean | 70.0 | 70.0 | 0.40 | 0.60 |" in text
    assert "| missing_rgb | 50.0 | 0.0 | n/a | n/a |" in text  # no gate weights where one is left


def test_parse_severities():
    assert parse_severities("1-5") == (1, 2, 3, 4, 5)
    assert parse_severities("5,1,3") == (1, 3, 5)
    assert parse_severities("2") == (2,)
    for bad in ("0-3", "x", "6", ""):
        with pytest.raises(AdafuseError, match="--severities"):
            parse_severities(bad)


def test_dropout_stretches_and_sensor_drops():
    for fraction in DROPOUT_FRACTIONS:
        spans = dropout_stretches(fraction, count=3, rng=np.random.default_rng(1))
        assert len(spans) == 3
        assert sum(b - a for a, b in spans) == pytest.approx(fraction)
        flat = [x for span in spans for x in span]
        assert flat == sorted(flat) and flat[0] >= 0 and flat[-1] <= 1
    mods = ["rgb", "depth", "flow", "rgb+depth"]
    # A missing sensor removes every modality that reads it: flow comes from the camera.
    assert sensor_drops(Cell("missing_depth"), mods, seed=0) == [
        SensorDrop("depth", 0.0, 1.0), SensorDrop("rgb+depth", 0.0, 1.0)]
    assert {d.modality for d in sensor_drops(Cell("missing_rgb"), mods, seed=0)} == {
        "rgb", "flow", "rgb+depth"}
    assert {d.modality for d in sensor_drops(Cell("missing_flow"), mods, seed=0)} == {"flow"}
    a = sensor_drops(Cell("dropout_depth", 4), mods, seed=0)
    assert a == sensor_drops(Cell("dropout_depth", 4), mods, seed=0)  # deterministic
    assert a != sensor_drops(Cell("dropout_depth", 4), mods, seed=1)
    assert sum(d.end - d.start for d in a if d.modality == "depth") == pytest.approx(
        DROPOUT_FRACTIONS[3])
    assert sensor_drops(Cell("fog", 2), mods, seed=0) == []


def test_plan_and_resolve():
    g = BenchGroup(seed=0, arch="cifarnet", runs=(), modalities=("rgb", "depth"))
    assert g.sensors == ("rgb", "depth")
    names = resolve_corruptions(["fog", "sensors", "fog"], [g])
    assert names == ["fog", "missing_rgb", "dropout_rgb", "missing_depth", "dropout_depth"]
    cells = plan_cells(names, (1, 3), g)
    assert [c.key for c in cells] == ["clean", "fog@1", "fog@3", "missing_rgb", "dropout_rgb@1",
                                      "dropout_rgb@3", "missing_depth", "dropout_depth@1",
                                      "dropout_depth@3"]
    assert len(resolve_corruptions(["default"], [g])) == 15 + 4
    with pytest.raises(AdafuseError, match="unknown 'snow'"):
        resolve_corruptions(["snow"], [g])
    with pytest.raises(AdafuseError, match="no run of the benchmark uses 'flow'"):
        resolve_corruptions(["missing_flow"], [g])


def test_choose_frames():
    # 2 groups: 10 cells at 2 s per frame and 10 at 1 s: 30 s per frame per cell set.
    assert choose_frames(budget_s=300, cells_per_group=[10, 10], seconds_per_frame=[2, 1],
                         available=200) == 10
    assert choose_frames(budget_s=1e6, cells_per_group=[10], seconds_per_frame=[1],
                         available=200) == 200
    assert choose_frames(budget_s=1, cells_per_group=[10], seconds_per_frame=[1],
                         available=200) == 2


@pytest.fixture(scope="module")
def bench(tiny_data, tmp_path_factory):
    """A benchmark folder as `adafuse benchmark` writes it: rgb and depth CifarNet experts
    (2 steps each), MoDE, late and average fusion of them, one group."""
    root = tmp_path_factory.mktemp("bench")
    data = root / "data"
    shutil.copytree(tiny_data, data)
    base = root / "runs" / "seed0" / "cifarnet"
    for mod in ("rgb", "depth"):
        train_expert(build_train_config(data=str(data), modality=mod, arch="cifarnet",
                                        out=str(base / mod), iters=2, val_every=0, workers=0,
                                        test_eval=False, progress=False))
    for method in ("mode", "late", "average"):
        train_fusion(build_fusion_config(
            data=str(data), method=method, experts=[str(base / "rgb"), str(base / "depth")],
            out=str(base / f"{method}-rgbd"), iters=2, val_every=0, checkpoint_every=2,
            workers=0, test_eval=False, progress=False))
    runs = [f"runs/seed0/cifarnet/{n}" for n in ("rgb", "depth", "mode-rgbd", "late-rgbd",
                                                  "average-rgbd")]
    (root / "benchmark.json").write_text(json.dumps(
        {"data": str(data), "groups": [{"seed": 0, "arch": "cifarnet", "runs": runs}]}))
    return root


CORR = ["fog", "holes_edges", "missing_depth", "dropout_depth"]


def test_run_writes_reports_and_resumes(bench, tmp_path):
    out = tmp_path / "rob"
    logs = []
    res = run_robustness(bench=bench, out=out, corruptions=CORR, severities=(1,),
                         max_images=1, progress=False, log=logs.append)
    # clean, fog@1, holes_edges@1, missing_depth, dropout_depth@1
    assert len(res.computed) == 5 and not res.reused
    assert {p.name for p in res.files} == {"robustness.md", "robustness.json", "robustness.csv",
                                           "robustness.png"}
    methods = ["mode-rgbd", "mode-rgbd/switching", "late-rgbd", "average-rgbd", "expert:rgb",
               "expert:depth"]
    assert list(res.summary) == methods
    md = (out / "robustness.md").read_text()
    assert "| method | P | mPC | rPC |" in md and "1 of 4 frames per cell" in md
    summary_rows = md.split("## Summary")[1].split("## AP per")[0].splitlines()[4:-1]
    assert len(summary_rows) == len(methods)
    assert [r.split(" | ")[0][2:] for r in summary_rows] == rank_by_mall(
        {k: s["metrics"] for k, s in res.summary.items()})
    for name in (*methods, "### fog", "### holes_edges", "### dropout_depth"):
        assert name in md
    report = json.loads((out / "robustness.json").read_text())
    assert set(report["methods"]) == set(methods)
    for s in report["methods"].values():
        assert {"P", "mPC", "rPC", "mPC_rgb", "mPC_depth", "missing_depth",
                "mean_dropout_depth"} <= set(s["metrics"])
    with open(out / "robustness.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 5 * len(methods)
    png = cv2.imread(str(out / "robustness.png"))
    assert png is not None and png.shape[0] > 200 and png.shape[1] > 400

    # A missing sensor reaches the fusion as missing: late fusion and the depth expert get no
    # input, MoDE and average renormalise over the sensors present.
    cell = json.loads((out / "cells" / "seed0-cifarnet" / "missing_depth.json").read_text())
    m = cell["methods"]
    assert m["late-rgbd"]["frames_without_input"] == cell["frames"] == 1
    assert m["expert:depth"]["frames_without_input"] == 1
    assert m["mode-rgbd"]["frames_without_input"] == 0

    # Resume: nothing is recomputed; more severities add only their cells.
    again = run_robustness(bench=bench, out=out, corruptions=CORR, severities=(1,),
                           max_images=1, progress=False, log=logs.append)
    assert not again.computed and len(again.reused) == 5
    more = run_robustness(bench=bench, out=out, corruptions=["fog"],
                          severities=(1, 2), max_images=1, progress=False, log=logs.append)
    assert more.computed == ["seed0-cifarnet/fog@2"]

    # The command line reuses the same cells.
    assert cli_main(["robustness", "--bench", str(bench), "--out", str(out), "--corruptions",
                     *CORR, "--severities", "1", "--max-images", "1", "--quiet"]) == 0


def test_jobs_give_the_same_cells(bench, tmp_path):
    # Cells evaluated in two worker processes: the same figures as in this process, every
    # cell written once; a rerun with other --jobs reuses them (jobs is not in the digest).
    kw = {"bench": bench, "corruptions": ["fog", "missing_depth"], "severities": (1,),
          "max_images": 2, "progress": False, "log": lambda _m: None}
    one = run_robustness(out=tmp_path / "one", jobs=1, **kw)
    two = run_robustness(out=tmp_path / "two", jobs=2, **kw)
    assert sorted(two.computed) == sorted(one.computed) and len(one.computed) == 3
    for name in ("clean", "fog@1", "missing_depth"):
        a, b = (json.loads((tmp_path / d / "cells" / "seed0-cifarnet" / f"{name}.json")
                           .read_text()) for d in ("one", "two"))
        assert a["methods"] == b["methods"] and a["digest"] == b["digest"]
    # (compared as text: a NaN rPC, of a method at P = 0, is not equal to itself)
    assert json.dumps(one.summary, sort_keys=True) == json.dumps(two.summary, sort_keys=True)
    again = run_robustness(out=tmp_path / "two", jobs=1, **kw)
    assert not again.computed and len(again.reused) == 3


def test_missing_sensor_is_missing_not_zeros(bench):
    data, groups = load_bench(bench)
    runs = [r for r in groups[0].runs if r.name in ("rgb", "depth", "mode-rgbd", "average-rgbd")]
    drops = sensor_drops(Cell("missing_depth"), groups[0].modalities, seed=0)
    _, frames = evaluate_runs(runs, data=data, drops=drops, progress=False, variants=False)
    rgb = [f["detections"] for f in frames["expert:rgb"]]
    for name in ("mode-rgbd", "average-rgbd"):
        # With depth missing the fusion is the RGB expert alone, exactly.
        assert [f["detections"] for f in frames[name]] == rgb
        assert all(f["frame_weights"]["depth"] == 0.0 for f in frames[name])
        assert all(f["present"] == {"rgb": True, "depth": False} for f in frames[name])

    # A black depth image instead (a plain-function hook) is an input the gate weighs.
    def zeros(source, raw, image_id):
        return np.zeros_like(raw) if source == "depth" else raw

    _, frames = evaluate_runs(runs, data=data, progress=False, variants=False, corruption=zeros)
    assert all(f["frame_weights"]["depth"] > 0 for f in frames["mode-rgbd"])


def test_bench_errors(tmp_path):
    with pytest.raises(AdafuseError, match="no benchmark.json"):
        load_bench(tmp_path)
    (tmp_path / "benchmark.json").write_text(json.dumps({"data": "x", "groups": []}))
    with pytest.raises(AdafuseError, match="non-empty 'groups'"):
        load_bench(tmp_path)
    (tmp_path / "benchmark.json").write_text(json.dumps(
        {"data": "x", "groups": [{"seed": 0, "arch": "cifarnet", "runs": ["runs/nope"]}]}))
    with pytest.raises(AdafuseError, match="has no config.json"):
        load_bench(tmp_path)
    assert cli_main(["robustness", "--list"]) == 0
