"""``adafuse check-data`` on every kind of folder, the own-data layout, and training an expert
on converted fixtures."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from adafuse.cli import main as cli_main
from adafuse.core.errors import AdafuseError
from adafuse.data.loader import DetectionDataset
from adafuse.data.real.check import check_dataset, detect_kind
from adafuse.data.real.own_data import OwnDataOptions, convert_own
from adafuse.data.real.problems import BadInputError, ProblemLog
from real_fixtures import PERSON_MM, build_inoutdoor, build_own, build_rgbd_people

torch.set_num_threads(2)


@pytest.fixture(scope="module")
def sources(tmp_path_factory):
    root = tmp_path_factory.mktemp("sources")
    return {"inoutdoor": build_inoutdoor(root / "io").root,
            "rgbd-people": build_rgbd_people(root / "rp").root,
            "own": build_own(root / "own").root}


def _own(src, dst, **kw):
    problems = ProblemLog(skip_bad=kw.pop("skip_bad", False))
    summary = convert_own(src, dst, options=OwnDataOptions(**kw), overwrite=False,
                          problems=problems, progress=False)
    return summary, problems


def test_detect_kind(sources, tmp_path):
    for kind, path in sources.items():
        assert detect_kind(path) == kind
    _own(sources["own"], tmp_path / "conv")
    assert detect_kind(tmp_path / "conv") == "adafuse"
    with pytest.raises(AdafuseError, match="not a dataset folder"):
        detect_kind(tmp_path)


def test_check_a_synthetic_dataset(tiny_data):
    report = check_dataset(tiny_data)
    assert report.kind == "adafuse" and report.ok and report.frames == 12
    assert dict(report.sizes) == {"160x120": 12} and set(report.splits) == {"train", "val", "test"}


def test_check_raw_sources(sources):
    io = check_dataset(sources["inoutdoor"])
    assert io.ok and io.frames == 10 and io.people == 12 and io.ignored == 0
    assert dict(io.modalities) == {"rgb": 10, "depth": 10, "depth_jet": 10}
    assert dict(io.sizes) == {"96x54": 10}
    assert {s: v.frames for s, v in io.splits.items()} == {"train": 6, "val": 2, "test": 2}
    rp = check_dataset(sources["rgbd-people"])
    assert rp.ok and rp.frames == 36 and rp.people == 54 and rp.ignored == 18
    assert dict(rp.sizes) == {"60x80": 36}
    assert any("camera 0 has 12 frames, fewer than the paper's 700 train + 300 test" in r
               for r in rp.remarks)
    quick = check_dataset(sources["rgbd-people"], decode=False)
    assert quick.ok and quick.people == 54 and not quick.sizes


def test_check_summary_text(sources, tmp_path, capsys):
    out = tmp_path / "conv"
    assert cli_main(["convert", "inoutdoor", str(sources["inoutdoor"]), str(out), "--size",
                     "96x54", "--quiet"]) == 0
    capsys.readouterr()
    assert cli_main(["check-data", str(out), "--quiet", "--preview",
                     str(tmp_path / "p.png")]) == 0
    text = capsys.readouterr().out
    for line in ("adafuse dataset (InOutDoor RGB-D People", "frames: 10 in 4 sequence(s)",
                 "people: 12 boxes, 0 ignored", "modalities: rgb (10), depth (10), depth_jet "
                 "(10)", "sizes: 96x54 (10)", "train   6 frames, 6 people (0 ignored); "
                 "sequences seq0, seq1", "test    2 frames", "problems: none"):
        assert line in text, line
    preview = cv2.imread(str(tmp_path / "p.png"))
    assert preview is not None and preview.shape[1] == 640  # RGB and depth, 320 px each


def test_check_finds_problems_in_a_converted_dataset(sources, tmp_path, capsys):
    out = tmp_path / "conv"
    _own(sources["own"], out)
    data = json.loads((out / "annotations.json").read_text())
    depth_file = out / data["images"][1]["modalities"]["depth"]
    cv2.imwrite(str(depth_file), np.zeros((48, 64), np.uint8))
    rgb_file = out / data["images"][2]["modalities"]["rgb"]
    rgb_file.write_bytes(rgb_file.read_bytes()[:-20])
    data["annotations"][0]["bbox"] = [5, 5, -3, 10]
    (out / data["images"][3]["modalities"]["thermal"]).unlink()
    (out / "annotations.json").write_text(json.dumps(data))
    report = check_dataset(out)
    assert len(report.problems) == 4
    text = "\n".join(report.problems)
    assert f"{depth_file}: expected a single-channel 16-bit depth image" in text
    assert f"{rgb_file}: truncated PNG" in text
    assert "annotation 1: box has negative size (w -3, h 10)" in text
    assert "missing 'thermal' file of image" in text
    assert cli_main(["check-data", str(out), "--quiet", "--max-problems", "2"]) == 1
    printed = capsys.readouterr().out
    assert "problems: 4" in printed and "... and 2 more" in printed


def test_check_raw_source_problems(tmp_path):
    fx = build_inoutdoor(tmp_path / "io")
    (fx.root / "Images" / f"{fx.ids['seq0'][0]}.png").write_bytes(b"\x89PNG\r\n")
    listing = fx.root / "ImageSets" / "seq1.txt"
    listing.write_text(listing.read_text() + fx.ids["seq0"][1] + "\n")
    report = check_dataset(fx.root)
    assert len(report.problems) == 2 and report.frames == 9
    assert f"{listing}:4: frame {fx.ids['seq0'][1]} listed twice" in report.problems[0]


def test_own_data_conversion(sources, tmp_path):
    summary, problems = _own(sources["own"], tmp_path / "conv", depth_scale=0.5)
    assert summary.frames == {"train": 3, "val": 2, "test": 2}
    assert problems.notes["boxes of other categories than 'person' left out"] == 3
    data = json.loads((tmp_path / "conv" / "annotations.json").read_text())
    assert set(data["modalities"]) == {"rgb", "depth", "thermal"}
    first = [a for a in data["annotations"] if a["image_id"] == 1]
    # The person box as given; the crowd box clipped at x = 64 and ignored.
    assert first[0]["bbox"] == [10, 8, 12, 30] and not first[0]["ignore"]
    assert first[1]["bbox"] == [54, 20, 10, 20] and first[1]["ignore"] and first[1]["truncated"]
    assert first[0]["distance_m"] == PERSON_MM * 0.5 / 1000  # depth scale applied
    depth = cv2.imread(str(tmp_path / "conv" / data["images"][0]["modalities"]["depth"]),
                       cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and depth.max() == 3000
    thermal = cv2.imread(str(tmp_path / "conv" / data["images"][0]["modalities"]["thermal"]),
                         cv2.IMREAD_UNCHANGED)
    assert thermal.ndim == 2 and thermal.dtype == np.uint8
    ds = DetectionDataset(root=tmp_path / "conv", split="val", modality="rgb+depth")
    assert len(ds) == 2 and ds[0].boxes.shape == (2, 4)


@pytest.mark.parametrize("edit,message,frames", [
    (lambda d: d["annotations"][0].update(bbox=[1, 2, 3]), "bbox must be 4 finite numbers", 6),
    (lambda d: d["annotations"][0].update(bbox=[1, 2, 3, -4]), "box has negative size", 6),
    # An annotation of an image that does not exist: the annotation is left out.
    (lambda d: d["annotations"][0].update(image_id=99), "image_id 99 is not an image", 7),
    (lambda d: d["images"][0].update(file_name="walk_x/00000.png"), "no split", 6),
    (lambda d: d["images"][1].update(file_name="walk_a/nothing.png"),
     "no file rgb/walk_a/nothing.png, depth/walk_a/nothing.png", 6),
])
def test_own_data_bad_records(tmp_path, edit, message, frames):
    fx = build_own(tmp_path / "own")
    edit(fx.annotations)
    (fx.root / "annotations.json").write_text(json.dumps(fx.annotations))
    with pytest.raises(BadInputError, match=message):
        _own(fx.root, tmp_path / "conv")
    summary, problems = _own(fx.root, tmp_path / "conv", skip_bad=True)
    assert problems.count == 1 and sum(summary.frames.values()) == frames


def test_converted_fixtures_train_an_expert(sources, tmp_path, capsys):
    io = tmp_path / "io"
    assert cli_main(["convert", "inoutdoor", str(sources["inoutdoor"]), str(io), "--size",
                     "96x54", "--quiet"]) == 0
    # The default recipe runs on converted real data as it does on InOutDoor-Sim.
    assert cli_main(["train-expert", "--data", str(io), "--modality", "depth",
                     "--out", str(tmp_path / "run"), "--iters", "3", "--workers",
                     "0", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "test AP at IoU 0.6 after 3 steps (default recipe, cifarnet-bn-align, depth)" in out
    assert (tmp_path / "run" / "model.safetensors").is_file()
    rp = tmp_path / "rp"
    assert cli_main(["convert", "rgbd-people", str(sources["rgbd-people"]), str(rp),
                     "--train-per-camera", "7", "--val-per-camera", "2", "--test-per-camera",
                     "3", "--quiet"]) == 0
    assert cli_main(["train-expert", "--data", str(rp), "--modality", "rgb", "--recipe",
                     "paper", "--out", str(tmp_path / "run2"), "--iters", "3", "--workers",
                     "0", "--no-test-eval", "--quiet"]) == 0
    log = (tmp_path / "run2" / "log.csv").read_text().splitlines()
    assert log[1].startswith("3,")
