"""InOutDoor-Sim end to end: determinism, the on-disk format, splits, conditions, CLI errors."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from pycocotools.coco import COCO

from adafuse.cli import main
from adafuse.core.errors import AdafuseError
from adafuse.data.annotations import load_annotations
from adafuse.data.synth.dataset import SynthConfig, generate_dataset
from adafuse.data.synth.frames import CONDITIONS, GroundTruthPolicy
from synth_fixtures import file_digests


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "tiny"
    generate_dataset(out, SynthConfig.resolve(preset="tiny", seed=0), workers=1, progress=False)
    return out


def test_same_seed_gives_identical_bytes_also_in_parallel(tiny, tmp_path):
    again = tmp_path / "again"
    generate_dataset(again, SynthConfig.resolve(preset="tiny", seed=0), workers=2, progress=False)
    assert file_digests(tiny) == file_digests(again)


def test_different_seed_gives_different_data(tiny, tmp_path):
    other = tmp_path / "other"
    generate_dataset(other, SynthConfig.resolve(preset="tiny", seed=1), workers=1,
                     progress=False, contact_sheet=False)
    a, b = file_digests(tiny), file_digests(other)
    assert a["annotations.json"] != b["annotations.json"]
    differing = [k for k in b if k.startswith("rgb/") and a[k] != b[k]]
    assert len(differing) == len([k for k in b if k.startswith("rgb/")])


def test_layout_and_pycocotools_loads(tiny):
    assert (tiny / "contact_sheet.png").is_file()
    cfg = json.loads((tiny / "synth_config.json").read_text())
    assert cfg["preset"] == "tiny" and cfg["seed"] == 0
    coco = COCO(str(tiny / "annotations.json"))
    data = json.loads((tiny / "annotations.json").read_text())
    assert len(coco.getImgIds()) == sum(cfg["frames"]) == len(data["images"])
    assert coco.loadCats(coco.getCatIds())[0]["name"] == "person"
    for img in data["images"]:
        assert set(img["modalities"]) == {"rgb", "depth"}
        assert img["conditions"]["label"] in CONDITIONS
        for rel in img["modalities"].values():
            assert (tiny / rel).is_file()


def test_images_have_the_documented_types(tiny):
    data = json.loads((tiny / "annotations.json").read_text())
    img = data["images"][0]
    rgb = cv2.imread(str(tiny / img["modalities"]["rgb"]), cv2.IMREAD_UNCHANGED)
    depth = cv2.imread(str(tiny / img["modalities"]["depth"]), cv2.IMREAD_UNCHANGED)
    assert rgb.shape == (img["height"], img["width"], 3) and rgb.dtype == np.uint8
    assert depth.shape == (img["height"], img["width"]) and depth.dtype == np.uint16
    valid = depth[depth > 0]
    # Millimetres within the sensor's range; some pixels always lack a reading (sky, far).
    assert valid.min() >= 500 and valid.max() <= 8000
    assert (depth == 0).any()


def test_boxes_inside_image_and_flags_consistent(tiny):
    data = json.loads((tiny / "annotations.json").read_text())
    size = {i["id"]: (i["width"], i["height"]) for i in data["images"]}
    assert data["annotations"], "the tiny preset should contain people"
    for a in data["annotations"]:
        x, y, w, h = a["bbox"]
        width, height = size[a["image_id"]]
        assert w > 0 and h > 0 and x >= 0 and y >= 0 and x + w <= width and y + h <= height
        assert a["area"] == w * h and a["iscrowd"] == 0
        assert 0 < a["visible_fraction"] <= 1.0
        if a["visible_fraction"] < data["ignore_policy"]["min_visible_fraction"]:
            assert a["ignore"]
    assert any(a["ignore"] for a in data["annotations"])
    assert any(not a["ignore"] for a in data["annotations"])


def test_every_split_has_every_condition_and_both_times_of_day(tiny):
    data = json.loads((tiny / "annotations.json").read_text())
    split_of_seq: dict[str, set[str]] = {}
    for img in data["images"]:
        split_of_seq.setdefault(img["sequence"], set()).add(img["split"])
    assert all(len(s) == 1 for s in split_of_seq.values())
    assert {next(iter(s)) for s in split_of_seq.values()} == {"train", "val", "test"}
    assert data["splits"] == {"train": ["train00", "train01"], "val": ["val00", "val01"],
                              "test": ["test00", "test01"]}
    for split in ("train", "val", "test"):
        images = [i for i in data["images"] if i["split"] == split]
        assert {i["conditions"]["label"] for i in images} == set(CONDITIONS), split
        assert {i["conditions"]["time_of_day"] for i in images} == {"midday", "dusk"}, split


def test_counting_policy_at_its_thresholds(tiny):
    policy = GroundTruthPolicy()
    assert (policy.min_visible_fraction, policy.min_height_frac) == (0.65, 0.10)
    assert not policy.ignores(0.65, 48, 480)  # both at the threshold: counted
    assert policy.ignores(0.6499, 48, 480)
    assert policy.ignores(0.65, 47.9, 480)
    assert not policy.ignores(1.0, 12, 120)
    data = json.loads((tiny / "annotations.json").read_text())
    assert data["ignore_policy"]["min_height_frac"] == 0.10
    for a in data["annotations"]:
        assert a["ignore"] == policy.ignores(a["visible_fraction"], a["bbox"][3], 120)


def test_val_and_test_worlds_do_not_depend_on_the_number_of_training_worlds():
    few = SynthConfig.resolve(preset="default", worlds=(2, 4, 4)).specs()
    many = SynthConfig.resolve(preset="default").specs()
    assert [s.name for s in many[:16]] == [f"train{k:02d}" for k in range(16)]
    assert few[:2] == many[:2] and few[2:] == many[16:]
    with pytest.raises(AdafuseError, match="three counts"):
        SynthConfig.resolve(preset="tiny", worlds=(2, 0, 1))


def test_a_dataset_of_the_old_format_asks_to_be_regenerated(tiny, tmp_path):
    data = json.loads((tiny / "annotations.json").read_text())
    data["info"]["version"] = 1
    (tmp_path / "annotations.json").write_text(json.dumps(data))
    with pytest.raises(AdafuseError, match="format version 1.*Regenerate"):
        load_annotations(tmp_path / "annotations.json")


def test_frames_option_keeps_the_route(tmp_path):
    cfg = SynthConfig.resolve(preset="default", frames=40)
    assert sum(cfg.frames) == 40
    default = SynthConfig.resolve(preset="default")
    # Same duration per sequence: fewer frames are spaced further apart.
    for n, step, n0, step0 in zip(cfg.frames, cfg.frame_steps, default.frames,
                                  default.frame_steps, strict=True):
        assert abs(n * step - n0 * step0) <= step


@pytest.mark.parametrize(
    "args, message",
    [
        (["--frames", "-3"], "must be a positive integer"),
        (["--frames", "2"], "at least 24"),
        (["--worlds", "2,2"], "must look like 16,4,4"),
        (["--preset", "huge"], "invalid choice"),
        (["--size", "640by480"], "must look like 640x480"),
        (["--seed", "-1"], "must be >= 0"),
    ],
)
def test_bad_arguments_give_one_line_errors(tmp_path, capsys, args, message):
    with pytest.raises(SystemExit) as exc_info:
        code = main(["synth", "--out", str(tmp_path / "x"), *args])
        raise SystemExit(code)
    assert exc_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert message in err[-1]
    assert "Traceback" not in "\n".join(err)


def test_non_empty_output_needs_overwrite_and_foreign_folders_are_kept(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("precious")
    assert main(["synth", "--out", str(out), "--preset", "tiny", "--quiet"]) == 2
    assert "not empty" in capsys.readouterr().err
    assert main(["synth", "--out", str(out), "--preset", "tiny", "--quiet", "--overwrite"]) == 2
    assert "refusing" in capsys.readouterr().err
    assert (out / "notes.txt").read_text() == "precious"


def test_missing_parent_folders_are_created(tmp_path):
    out = tmp_path / "new" / "deeper" / "ds"
    generate_dataset(out, SynthConfig.resolve(preset="tiny", frames=6), progress=False,
                     contact_sheet=False)
    assert (out / "annotations.json").is_file()


def test_unwritable_output_location(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    with pytest.raises(AdafuseError, match="cannot create the folder"):
        generate_dataset(blocker / "child", SynthConfig.resolve(preset="tiny"), progress=False)
    with pytest.raises(AdafuseError, match="not a folder"):
        generate_dataset(blocker, SynthConfig.resolve(preset="tiny"), progress=False)
