"""``adafuse convert rgbd-people`` on fixtures in the release's format (tests/real_fixtures.py):
disparity PGMs with swapped bytes, landscape images, track annotation files."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from adafuse.cli import main as cli_main
from adafuse.core.errors import AdafuseError
from adafuse.data.loader import DetectionDataset
from adafuse.data.real.problems import BadInputError, ProblemLog
from adafuse.data.real.rgbd_people import (
    RGBDPeopleOptions,
    convert_rgbd_people,
    random_splits,
    scan_rgbd_people,
)
from real_fixtures import PERSON_BGR, build_rgbd_people

SMALL = dict(train_per_camera=7, val_per_camera=2, test_per_camera=3)


def _convert(src, dst, *, skip_bad=False, overwrite=False, **kw):
    problems = ProblemLog(skip_bad=skip_bad)
    opts = RGBDPeopleOptions(**{**SMALL, **kw})
    summary = convert_rgbd_people(src, dst, options=opts, overwrite=overwrite,
                                  problems=problems, progress=False)
    return summary, problems


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    root = tmp_path_factory.mktemp("rgbd")
    fx = build_rgbd_people(root / "src")
    summary, _ = _convert(fx.root, root / "out")
    data = json.loads((root / "out" / "annotations.json").read_text())
    return fx, root / "out", summary, data


def _image(data, name):
    return next(im for im in data["images"] if im["source_id"] == name)


def test_depth_is_millimetres_from_swapped_disparity(converted):
    fx, out, _, data = converted
    img = _image(data, "seq0_0001_0")
    depth = cv2.imread(str(out / img["modalities"]["depth"]), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and depth.shape == (80, 60)  # rotated upright (cw)
    stored = np.rot90(depth, k=1)  # undo the clockwise turn: back to the stored 80x60
    assert stored.shape == (60, 80)
    # Background d = 1000 -> 4244 mm; rows 0-2 d = 0 and rows 3-5 d = 2047: no reading.
    assert (stored[:6] == 0).all()
    assert stored[59, 0] == 4244
    # The person (track 1 at x 4..40, y 20..34 in RGB; depth 2 px to the right): d = 900.
    assert stored[25, 10] == 1938


def test_boxes_rotated_clipped_and_visibility_ignores(converted):
    fx, out, _, data = converted
    img = _image(data, "seq0_0001_0")
    anns = sorted((a for a in data["annotations"] if a["image_id"] == img["id"]),
                  key=lambda a: a["track_id"])
    assert img["width"] == 60 and img["height"] == 80
    # Track 1: RGB box x 4, y 20, w 36, h 14 in the stored 80x60 image; clockwise the point
    # (x, y) goes to (60 - y, x): edges (26, 4) - (40, 40).
    assert anns[0]["bbox"] == [26, 4, 14, 36] and not anns[0]["ignore"]
    assert anns[0]["bbox_depth"] == [26, 6, 14, 36]  # the depth box, 2 px further along x
    assert anns[0]["distance_m"] == pytest.approx(1.938)
    # Track 2: x 60, y 30, w 30, h 12 reaches past x = 80: clipped to w 20, then rotated;
    # visibility 0 -> ignored (no reward, no penalty).
    assert anns[1]["bbox"] == [18, 60, 12, 20] and anns[1]["ignore"] and anns[1]["truncated"]
    # The box lies on the painted person in the rotated colour image.
    rgb = cv2.imread(str(out / img["modalities"]["rgb"]), cv2.IMREAD_COLOR)
    x, y, w, h = (int(v) for v in anns[0]["bbox"])
    assert (rgb[y: y + h, x: x + w] == PERSON_BGR).all()
    assert not (rgb[y - 1, x: x + w] == PERSON_BGR).all(axis=-1).all()


def test_rotation_counter_clockwise_and_none(tmp_path):
    fx = build_rgbd_people(tmp_path / "src", frames_per_camera=10)
    for rotate, box in (("ccw", [20, 40, 14, 36]), ("none", [4, 20, 36, 14])):
        _convert(fx.root, tmp_path / rotate, rotate=rotate)
        data = json.loads((tmp_path / rotate / "annotations.json").read_text())
        img = _image(data, "seq0_0001_0")
        first = min((a for a in data["annotations"] if a["image_id"] == img["id"]),
                    key=lambda a: a["track_id"])
        assert first["bbox"] == box
        rgb = cv2.imread(str(tmp_path / rotate / img["modalities"]["rgb"]), cv2.IMREAD_COLOR)
        x, y, w, h = box
        assert (rgb[y: y + h, x: x + w] == PERSON_BGR).all()


def test_splits_per_camera_by_seed(converted, tmp_path):
    fx, out, summary, data = converted
    per = {}
    for im in data["images"]:
        per.setdefault(im["camera"], []).append(im["split"])
    for splits in per.values():
        assert sorted(splits).count("train") == 5 and splits.count("val") == 2
        assert splits.count("test") == 3 and splits.count("unused") == 2
    frames, _ = scan_rgbd_people(fx.root, problems=ProblemLog(skip_bad=False))
    a = random_splits(frames, seed=0, train=7, val=2, test=3)
    assert a == random_splits(frames, seed=0, train=7, val=2, test=3)
    assert a == {im["source_id"]: im["split"] for im in data["images"]}
    others = [random_splits(frames, seed=s, train=7, val=2, test=3) for s in range(1, 5)]
    assert all(o != a for o in others) and len({tuple(sorted(o.items())) for o in others}) == 4
    # Validation frames are carved out of the training draw: the same seed with val 0 puts
    # them back into train, everything else unchanged.
    b = random_splits(frames, seed=0, train=7, val=0, test=3)
    assert {n for n, s in a.items() if s in ("train", "val")} == {
        n for n, s in b.items() if s == "train"}
    with pytest.raises(AdafuseError, match="camera 0 has 12 frames, fewer than"):
        random_splits(frames, seed=0, train=700, val=100, test=300)


def test_the_loader_reads_it(converted):
    _, out, _, _ = converted
    ds = DetectionDataset(root=out, split="train", modality="rgb+depth")
    assert len(ds) == 15 and ds[0].image.shape == (6, 80, 60)
    test = DetectionDataset(root=out, split="test", modality="depth")
    assert any(test[i].ignore.any() for i in range(len(test)))


def _bad_cases():
    def truncated_ppm(fx):
        path = fx.root / "rgb" / "seq0_0002_1.ppm"
        path.write_bytes(path.read_bytes()[:100])
        return rf"{path}: unreadable or truncated image"

    def depth_8bit(fx):
        path = fx.root / "depth" / "seq0_0003_1.pgm"
        path.write_bytes(b"P5\n80 60\n255\n" + bytes(80 * 60))
        return rf"{path}: expected a single-channel 16-bit depth image, got 8-bit 1-channel 80x60"

    def depth_wrong_size(fx):
        path = fx.root / "depth" / "seq0_0004_2.pgm"
        path.write_bytes(b"P5\n60 80\n65535\n" + bytes(2 * 80 * 60))
        return rf"{path}: depth is 60x80 but the colour image seq0_0004_2.ppm is 80x60"

    def too_few_numbers(fx):
        path = fx.root / "track_annotations" / "track_1.txt"
        lines = path.read_text().splitlines()
        lines[4] = " ".join(lines[4].split()[:8])
        path.write_text("\n".join(lines) + "\n")
        return rf"{path}:5: expected 11 fields .*got 8"

    def negative_size(fx):
        path = fx.root / "track_annotations" / "track_2.txt"
        lines = path.read_text().splitlines()
        parts = lines[2].split()
        parts[8] = "-30"
        lines[2] = " ".join(parts)
        path.write_text("\n".join(lines) + "\n")
        return rf"{path}:3: RGB box has negative size \(w -30, h 12\)"

    def annotation_of_missing_image(fx):
        path = fx.root / "track_annotations" / "track_1.txt"
        path.write_text(path.read_text() + "seq0_0099_0 1.0 1 1 5 5 1 1 5 5 1\n")
        return rf"{path}:39: image seq0_0099_0 has no rgb/seq0_0099_0.ppm"

    return [truncated_ppm, depth_8bit, depth_wrong_size, too_few_numbers, negative_size,
            annotation_of_missing_image]


@pytest.mark.parametrize("corrupt", _bad_cases(), ids=lambda f: f.__name__)
def test_each_bad_input_is_an_error_or_with_skip_bad_a_counted_warning(tmp_path, corrupt):
    fx = build_rgbd_people(tmp_path / "src")
    message = corrupt(fx)
    with pytest.raises(BadInputError, match="^" + message):
        _convert(fx.root, tmp_path / "out")
    assert not (tmp_path / "out").exists()
    summary, problems = _convert(fx.root, tmp_path / "out", skip_bad=True)
    assert problems.count == 1 and summary.skipped == 1
    assert message.split(":")[0] in problems.messages[0]


def test_cli(tmp_path, capsys):
    fx = build_rgbd_people(tmp_path / "src", frames_per_camera=10)
    out = tmp_path / "out"
    argv = ["convert", "rgbd-people", str(fx.root), str(out), "--train-per-camera", "6",
            "--val-per-camera", "2", "--test-per-camera", "3", "--split-seed", "3", "--quiet"]
    assert cli_main(argv) == 0
    assert "train : 12 frames" in capsys.readouterr().out
    config = json.loads((out / "convert_config.json").read_text())
    assert config["options"]["split_seed"] == 3 and config["options"]["rotate"] == "cw"
    assert cli_main(argv) == 2
    assert "pass --overwrite" in capsys.readouterr().err
    # The folder above the dataset: the error points at the one inside.
    assert cli_main(["convert", "rgbd-people", str(fx.root.parent), str(tmp_path / "o2")]) == 2
    assert f"did you mean {fx.root}?" in capsys.readouterr().err
