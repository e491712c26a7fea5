"""``adafuse convert kaist`` on fixtures in the release's format (tests/thermal_fixtures.py)."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from adafuse.cli import main as cli_main
from adafuse.core.errors import AdafuseError
from adafuse.data.real.check import check_dataset
from adafuse.data.real.kaist import KaistOptions, convert_kaist, parse_bbgt, scan_kaist
from adafuse.data.real.problems import BadInputError, ProblemLog
from thermal_fixtures import BACKGROUND_WARM, PERSON_WARM, bbgt_text, build_kaist


def _convert(src, dst, *, skip_bad=False, **kw):
    problems = ProblemLog(skip_bad=skip_bad)
    summary = convert_kaist(src, dst, options=KaistOptions(**kw), overwrite=False,
                            problems=problems, progress=False)
    return summary, problems


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    return build_kaist(tmp_path_factory.mktemp("kaist") / "src")


@pytest.fixture(scope="module")
def converted(source, tmp_path_factory):
    out = tmp_path_factory.mktemp("kaist-out") / "data"
    summary, _ = _convert(source.root, out, test_every=20)
    data = json.loads((out / "annotations.json").read_text())
    return out, data, summary


def _people(data, source_id):
    image = next(im for im in data["images"] if im["source_id"] == source_id)
    return image, [a for a in data["annotations"] if a["image_id"] == image["id"]]


def test_splits_counts_and_conditions(converted):
    out, data, summary = converted
    # train: set00/V000 (2 frames) + set03/V000 (2); val: the last day and the last night
    # training videos; test: frames 19 and 39 of set06/V000 and 19 of set09/V000.
    assert summary.frames == {"train": 4, "val": 2, "test": 3}
    assert data["splits"] == {"train": ["set00_V000", "set03_V000"],
                              "val": ["set00_V001", "set03_V001"],
                              "test": ["set06_V000", "set09_V000"]}
    assert sorted(im["source_id"] for im in data["images"] if im["split"] == "test") == [
        "set06/V000/I00019", "set06/V000/I00039", "set09/V000/I00019"]
    labels = {im["source_id"]: im["conditions"]["label"] for im in data["images"]}
    assert labels["set00/V000/I00000"] == "day" and labels["set06/V000/I00039"] == "day"
    assert labels["set03/V001/I00000"] == "night" and labels["set09/V000/I00019"] == "night"
    assert data["condition_labels"] == ["day", "night"]
    assert set(data["modalities"]) == {"rgb", "thermal"}
    assert summary.people == {"train": 10, "val": 3, "test": 3}
    assert summary.ignored == {"train": 6, "val": 2, "test": 0}


def test_reasonable_protocol_ignore_flags(converted):
    _, data, _ = converted
    _, people = _people(data, "set00/V000/I00000")
    got = [(a["label"], a["occlusion"], a["bbox"][3], a["ignore"]) for a in people]
    assert got == [("person", "none", 80.0, False), ("person", "none", 50.0, True),
                   ("person", "partial", 90.0, False), ("person", "heavy", 90.0, True),
                   ("people", "none", 100.0, True), ("person?", "none", 60.0, True),
                   ("cyclist", "none", 70.0, True)]
    assert [a["source"] for a in people][:2] == ["I00000.txt:2", "I00000.txt:3"]
    _, people = _people(data, "set03/V000/I00000")  # the annotation's own ignore flag
    assert [(a["ignore_flag"], a["ignore"]) for a in people] == [(True, True), (False, False)]
    _, people = _people(data, "set00/V000/I00001")
    assert people == []  # a frame without people


def test_boxes_by_hand_and_clipping(converted):
    _, data, _ = converted
    _, people = _people(data, "set00/V000/I00000")
    assert people[0]["bbox"] == [100.0, 100.0, 40.0, 80.0]  # x y w h as annotated: edges
    _, people = _people(data, "set00/V001/I00000")
    # 2 px from the left edge: inside the image but within the 5 px border: ignored.
    assert people[0]["bbox"] == [2.0, 200.0, 40.0, 90.0] and people[0]["ignore"]
    # (620, 400) + (40, 130) reaches past 640x512: clipped to (620, 400)-(640, 512).
    assert people[1]["bbox"] == [620.0, 400.0, 20.0, 112.0]
    assert people[1]["truncated"] and people[1]["ignore"]


def test_images_rgb_and_thermal(converted, source):
    out, data, _ = converted
    image, people = _people(data, "set06/V000/I00019")
    assert (image["width"], image["height"]) == (640, 512)
    thermal = cv2.imread(str(out / image["modalities"]["thermal"]), cv2.IMREAD_UNCHANGED)
    assert thermal.shape == (512, 640) and thermal.dtype == np.uint8
    jpg = cv2.imread(str(source.root / "images/set06/V000/lwir/I00019.jpg"))
    np.testing.assert_array_equal(thermal, cv2.cvtColor(jpg, cv2.COLOR_BGR2GRAY))
    x, y, w, h = (int(v) for v in people[0]["bbox"])
    inside = thermal[y + 5:y + h - 5, x + 5:x + w - 5]
    assert abs(float(inside.mean()) - PERSON_WARM) < 3
    assert abs(float(thermal[:50, 400:].mean()) - BACKGROUND_WARM) < 3
    rgb = cv2.imread(str(out / image["modalities"]["rgb"]), cv2.IMREAD_UNCHANGED)
    assert rgb.shape == (512, 640, 3)


def test_every_frame_and_sampling_rule(source):
    frames = scan_kaist(source.root, options=KaistOptions(), problems=ProblemLog(skip_bad=False))
    assert len(frames) == 2 + 1 + 2 + 1 + 40 + 20
    frames = scan_kaist(source.root, options=KaistOptions(test_every=20, train_every=2),
                        problems=ProblemLog(skip_bad=False))
    # frame n kept where (n + 1) % every == 0: 1 of each two-frame training video, none of
    # the one-frame ones (frame 0).
    assert [f.name for f in frames] == ["set00/V000/I00001", "set03/V000/I00001",
                                        "set06/V000/I00019", "set06/V000/I00039",
                                        "set09/V000/I00019"]


def test_replacement_annotations_flat_layout(source, tmp_path):
    ann = tmp_path / "sanitized"
    ann.mkdir()
    for name in source.frames:  # a replacement set that lacks set00/V000/I00001
        if name != "set00/V000/I00001":
            shutil.copy(source.root / "annotations" / f"{name}.txt",
                        ann / f"{name.replace('/', '_')}.txt")
    (ann / "set06_V000_I00019.txt").write_text(bbgt_text([("person", 10, 20, 30, 60, 0, 0)]))
    summary, problems = _convert(source.root, tmp_path / "out", test_every=20, annotations=ann)
    assert summary.frames == {"train": 3, "val": 2, "test": 3}
    assert problems.notes["frames without a replacement annotation left out"] == 1
    data = json.loads((tmp_path / "out/annotations.json").read_text())
    _, people = _people(data, "set06/V000/I00019")
    assert [a["bbox"] for a in people] == [[10.0, 20.0, 30.0, 60.0]]


@pytest.mark.parametrize("text, line, message", [
    ("% bbGt version=2\nperson 1 2 3 4 0 0 0 0 0\n", 1, "bbGt version=2"),
    ("person 1 2 3 4 0 0 0 0 0 0 0\n", 1, "expected the header"),
    ("% bbGt version=3\nperson 10 20 30 60 0 0 0 0 0 0\n", 2, "expected 12 fields"),
    ("% bbGt version=3\n\nperson 10 20 x 60 0 0 0 0 0 0 0\n", 3, "w is not a number"),
    ("% bbGt version=3\ndog 10 20 30 60 0 0 0 0 0 0 0\n", 2, "unknown label 'dog'"),
    ("% bbGt version=3\nperson 10 20 30 60 3 0 0 0 0 0 0\n", 2, "occlusion must be"),
    ("% bbGt version=3\nperson 10 20 0 60 0 0 0 0 0 0 0\n", 2, "zero size"),
    ("% bbGt version=3\nperson 10 20 30 60 0 0 0 0 0 2 0\n", 2, "ignore flag"),
])
def test_bad_annotation_lines_name_file_and_line(tmp_path, text, line, message):
    path = tmp_path / "I00000.txt"
    path.write_text(text)
    with pytest.raises(BadInputError, match=message) as err:
        parse_bbgt(path)
    assert str(err.value).startswith(f"{path}:{line}: ")


def test_header_only_is_a_frame_without_people(tmp_path):
    path = tmp_path / "I00000.txt"
    path.write_text("% bbGt version=3\n")
    assert parse_bbgt(path) == []


def _copy(source, tmp_path):
    src = tmp_path / "src"
    shutil.copytree(source.root, src)
    return src


def test_missing_lwir_partner_and_skip_bad(source, tmp_path):
    src = _copy(source, tmp_path)
    (src / "images/set00/V000/lwir/I00000.jpg").unlink()
    with pytest.raises(BadInputError, match=r"I00000\.jpg: no lwir partner: "
                       r"images/set00/V000/lwir/I00000\.jpg is missing"):
        _convert(src, tmp_path / "out", test_every=20)
    assert not (tmp_path / "out").exists()
    summary, problems = _convert(src, tmp_path / "out", test_every=20, skip_bad=True)
    assert summary.frames["train"] == 3 and summary.skipped == 1 and problems.count == 1


def test_bad_annotation_stops_or_is_skipped(source, tmp_path):
    src = _copy(source, tmp_path)
    bad_file = src / "annotations/set03/V000/I00001.txt"
    bad_file.write_text("% bbGt version=3\nperson 300 200 45\n")
    with pytest.raises(BadInputError, match=rf"{bad_file}:2: expected 12 fields"):
        _convert(src, tmp_path / "out", test_every=20)
    summary, _ = _convert(src, tmp_path / "out", test_every=20, skip_bad=True)
    assert summary.frames["train"] == 3 and summary.skipped == 1


def test_empty_split_is_an_error(source, tmp_path):
    src = _copy(source, tmp_path)
    shutil.rmtree(src / "images/set06")
    shutil.rmtree(src / "images/set09")
    with pytest.raises(AdafuseError, match="no frames in split 'test'"):
        _convert(src, tmp_path / "out")
    with pytest.raises(AdafuseError, match="--val-videos set05/V000: not a training video"):
        _convert(source.root, tmp_path / "out2", val_videos=("set05/V000",))


def test_cli_convert_and_check(source, tmp_path, capsys):
    out = tmp_path / "data"
    assert cli_main(["convert", "kaist", str(source.root), str(out), "--test-every", "20",
                     "--val-videos", "set00/V001,set03/V001", "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "wrote 9 frames, 16 people boxes (8 ignored)" in printed
    assert cli_main(["check-data", str(source.root), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "kaist dataset" in printed and "conditions: day 43 frames, night 23 frames" in printed
    preview = tmp_path / "preview.png"
    assert cli_main(["check-data", str(out), "--quiet", "--preview", str(preview)]) == 0
    img = cv2.imread(str(preview))
    assert img.shape[1] == 640  # visible and thermal thumbnails (320 wide) side by side


def test_check_data_reports_bad_input_of_the_source(source, tmp_path):
    src = _copy(source, tmp_path)
    (src / "annotations/set00/V000/I00001.txt").write_text("% bbGt version=1\n")
    report = check_dataset(src, decode=False)
    assert report.kind == "kaist" and not report.ok
    assert any("I00001.txt:1: bbGt version=1" in p for p in report.problems)
