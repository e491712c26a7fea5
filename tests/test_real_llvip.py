"""``adafuse convert llvip`` on fixtures in the release's format (tests/thermal_fixtures.py)."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from adafuse.cli import main as cli_main
from adafuse.core.errors import AdafuseError
from adafuse.data.real.llvip import LLVIPOptions, convert_llvip, parse_voc_xml
from adafuse.data.real.problems import BadInputError, ProblemLog
from thermal_fixtures import PERSON_WARM, build_llvip, voc_xml


def _convert(src, dst, *, skip_bad=False, **kw):
    problems = ProblemLog(skip_bad=skip_bad)
    summary = convert_llvip(src, dst, options=LLVIPOptions(**{"val_block": 2, **kw}),
                            overwrite=False, problems=problems, progress=False)
    return summary, problems


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    return build_llvip(tmp_path_factory.mktemp("llvip") / "src")


@pytest.fixture(scope="module")
def converted(source, tmp_path_factory):
    out = tmp_path_factory.mktemp("llvip-out") / "data"
    summary, problems = _convert(source, out)
    return out, json.loads((out / "annotations.json").read_text()), summary, problems


def _people(data, source_id):
    image = next(im for im in data["images"] if im["source_id"] == source_id)
    return image, [a for a in data["annotations"] if a["image_id"] == image["id"]]


def test_published_split_and_seeded_val_blocks(converted):
    _, data, summary, _ = converted
    # 5 train names in blocks of 2: [010001, 010002], [010003, 010004], [010005];
    # max(1, round(0.1 * 3)) = 1 block, the first of default_rng(0).permutation(3) = [2, 0, 1].
    assert summary.frames == {"train": 4, "val": 1, "test": 2}
    split = {im["source_id"]: im["split"] for im in data["images"]}
    assert split["train/010005"] == "val" and split["train/010004"] == "train"
    assert data["splits"] == {"train": ["train0000", "train0001"], "val": ["train0002"],
                              "test": ["test0000"]}
    assert {im["conditions"]["label"] for im in data["images"]} == {"night"}


def test_another_seed_draws_another_block(source, tmp_path):
    _convert(source, tmp_path / "out", val_seed=1)  # default_rng(1).permutation(3)[0] = 0
    data = json.loads((tmp_path / "out/annotations.json").read_text())
    assert sorted(im["source_id"] for im in data["images"] if im["split"] == "val") == [
        "train/010001", "train/010002"]


def test_boxes_difficult_clipping_and_other_classes(converted):
    _, data, summary, problems = converted
    _, people = _people(data, "train/010001")
    assert [(a["bbox"], a["ignore"]) for a in people] == [
        ([100.0, 200.0, 80.0, 200.0], False), ([500.0, 300.0, 60.0, 120.0], True)]
    _, people = _people(data, "train/010002")
    assert people == []
    _, people = _people(data, "train/010003")  # xmax 1300 clipped to the 1280 edge
    assert people[0]["bbox"] == [1200.0, 600.0, 80.0, 300.0] and people[0]["truncated"]
    assert problems.notes["boxes clipped at the image border"] == 1
    assert summary.notes["objects of other classes left out"] == 1


def test_thermal_pixels_under_the_boxes(converted, source):
    out, data, _, _ = converted
    image, people = _people(data, "test/190001")
    thermal = cv2.imread(str(out / image["modalities"]["thermal"]), cv2.IMREAD_UNCHANGED)
    assert thermal.shape == (1024, 1280) and thermal.dtype == np.uint8
    x, y, w, h = (int(v) for v in people[0]["bbox"])
    assert abs(float(thermal[y + 5:y + h - 5, x + 5:x + w - 5].mean()) - PERSON_WARM) < 3


def test_resize_scales_boxes(source, tmp_path):
    _convert(source, tmp_path / "out", size=(640, 512))
    data = json.loads((tmp_path / "out/annotations.json").read_text())
    image, people = _people(data, "train/010001")
    assert (image["width"], image["height"]) == (640, 512)
    assert people[0]["bbox"] == [50.0, 100.0, 40.0, 100.0]


@pytest.mark.parametrize("text, message", [
    ("<annotation><object></annotation>", "not valid XML"),
    (voc_xml("x", [], size=None), "no <size>"),
    (voc_xml("x", [("person", 10, 20, 10, 40, 0)]), "object 1: box has zero size"),
    (voc_xml("x", [("person", 10, 20, 30, 40, 0)]).replace("<xmin>10<", "<xmin>ten<"),
     "object 1: <xmin> is not a number"),
    (voc_xml("x", [("person", 10, 20, 30, 40, 2)]), "<difficult> must be 0 or 1"),
])
def test_bad_xml_names_the_file(tmp_path, text, message):
    path = tmp_path / "x.xml"
    path.write_text(text)
    with pytest.raises(BadInputError, match=message) as err:
        parse_voc_xml(path)
    assert str(err.value).startswith(f"{path}")
    if message == "not valid XML":
        assert str(err.value).startswith(f"{path}:1: ")


def _copy(source, tmp_path):
    src = tmp_path / "src"
    shutil.copytree(source, src)
    return src


def test_missing_infrared_partner_and_skip_bad(source, tmp_path):
    src = _copy(source, tmp_path)
    (src / "infrared/train/010004.jpg").unlink()
    with pytest.raises(BadInputError, match=r"010004\.jpg: no infrared partner: "
                       r"infrared/train/010004\.jpg is missing"):
        _convert(src, tmp_path / "out")
    summary, _ = _convert(src, tmp_path / "out", skip_bad=True)
    assert sum(summary.frames.values()) == 6 and summary.skipped == 1


def test_size_mismatch_and_missing_size(source, tmp_path):
    src = _copy(source, tmp_path)
    (src / "Annotations/190002.xml").write_text(
        voc_xml("190002", [("person", 10, 20, 90, 240, 0)], size=(640, 512)))
    with pytest.raises(BadInputError, match=r"190002\.xml: <size> says 640x512 but the image"):
        _convert(src, tmp_path / "out")
    (src / "Annotations/190002.xml").write_text(voc_xml("190002", [], size=None))
    with pytest.raises(BadInputError, match=r"190002\.xml: no <size>"):
        _convert(src, tmp_path / "out")


def test_empty_split_is_an_error(source, tmp_path):
    src = _copy(source, tmp_path)
    for f in (src / "visible/test").iterdir():
        f.unlink()
    with pytest.raises(AdafuseError, match="no frames in split 'test'"):
        _convert(src, tmp_path / "out")


def test_cli_convert_and_check(source, tmp_path, capsys):
    out = tmp_path / "data"
    assert cli_main(["convert", "llvip", str(source), str(out), "--val-block", "2",
                     "--quiet"]) == 0
    assert "wrote 7 frames, 7 people boxes (1 ignored)" in capsys.readouterr().out
    # The source with the default 100-frame blocks has one train block: no val split.
    assert cli_main(["check-data", str(source), "--quiet"]) == 1
    printed = capsys.readouterr().out
    assert "llvip dataset" in printed and "no frames in split 'val'" in printed
    assert cli_main(["check-data", str(out), "--quiet"]) == 0
