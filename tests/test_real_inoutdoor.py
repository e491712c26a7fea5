"""``adafuse convert inoutdoor`` on fixtures in the release's format (tests/real_fixtures.py)."""

from __future__ import annotations

import json
import os

import cv2
import numpy as np
import pytest

from adafuse.cli import main as cli_main
from adafuse.core.errors import AdafuseError
from adafuse.data.loader import DetectionDataset
from adafuse.data.real.inoutdoor import InOutDoorOptions, convert_inoutdoor
from adafuse.data.real.problems import BadInputError, ProblemLog
from real_fixtures import PERSON_MM, build_inoutdoor


def _convert(src, dst, *, skip_bad=False, overwrite=False, **kw):
    problems = ProblemLog(skip_bad=skip_bad)
    opts = InOutDoorOptions(size=kw.pop("size", (96, 54)), **kw)
    summary = convert_inoutdoor(src, dst, options=opts, overwrite=overwrite, problems=problems,
                                progress=False)
    return summary, problems


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    root = tmp_path_factory.mktemp("inoutdoor")
    fx = build_inoutdoor(root / "src")
    summary, _ = _convert(fx.root, root / "out")
    return fx, root / "out", summary


def test_layout_splits_and_modalities(converted):
    fx, out, summary = converted
    data = json.loads((out / "annotations.json").read_text())
    assert data["splits"] == {"train": ["seq0", "seq1"], "val": ["seq2"], "test": ["seq3"]}
    assert set(data["modalities"]) == {"rgb", "depth", "depth_jet"}
    assert summary.frames == {"train": 6, "val": 2, "test": 2}
    assert (out / "convert_config.json").is_file()
    img = data["images"][0]
    assert img["source_id"] == fx.ids["seq0"][0] and img["sequence"] == "seq0"
    assert img["frame_index"] == 0 and img["timestamp"] == pytest.approx(1454064096.10)
    assert img["modalities"]["depth"] == "depth/seq0/000000.png"
    rgb = cv2.imread(str(out / img["modalities"]["rgb"]), cv2.IMREAD_UNCHANGED)
    depth = cv2.imread(str(out / img["modalities"]["depth"]), cv2.IMREAD_UNCHANGED)
    assert rgb.shape == (54, 96, 3) and rgb.dtype == np.uint8
    assert depth.shape == (54, 96) and depth.dtype == np.uint16
    src_depth = cv2.imread(str(fx.root / "Depth" / f"{img['source_id']}.png"),
                           cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(depth, src_depth)  # millimetres, unchanged at scale 1


def test_boxes_scaled_from_1920x1080_and_frames_without_people(converted):
    fx, out, _ = converted
    data = json.loads((out / "annotations.json").read_text())
    by_source = {im["source_id"]: im["id"] for im in data["images"]}
    first = fx.ids["seq0"][0]  # boxes (200, 200, 500, 900) and (1300, 100, 1500, 600)
    anns = [a for a in data["annotations"] if a["image_id"] == by_source[first]]
    # / 20: (10, 10, 25, 45) -> [10, 10, 15, 35]; (65, 5, 75, 30) -> [65, 5, 10, 25]
    assert [a["bbox"] for a in anns] == [[10, 10, 15, 35], [65, 5, 10, 25]]
    assert all(not a["ignore"] and a["distance_m"] == PERSON_MM / 1000 for a in anns)
    empty = fx.ids["seq0"][2]  # no `object` key
    assert not [a for a in data["annotations"] if a["image_id"] == by_source[empty]]


def test_boxes_at_the_release_resolution(tmp_path):
    fx = build_inoutdoor(tmp_path / "src", frames_per_seq=(1, 1, 1, 1), depth_jet=False)
    _convert(fx.root, tmp_path / "out", size=(960, 540))
    data = json.loads((tmp_path / "out" / "annotations.json").read_text())
    # (200, 200, 500, 900) at 1920x1080 -> (100, 100, 250, 450) at 960x540.
    assert data["annotations"][0]["bbox"] == [100, 100, 150, 350]
    assert data["images"][0]["width"] == 960 and "depth_jet" not in data["modalities"]


def test_the_loader_reads_every_split(converted):
    _, out, _ = converted
    for split, n in (("train", 6), ("val", 2), ("test", 2)):
        ds = DetectionDataset(root=out, split=split, modality="rgb+depth")
        assert len(ds) == n
    s = DetectionDataset(root=out, split="train", modality="depth")[0]
    assert s.image.shape == (3, 54, 96)
    assert s.boxes.tolist() == [[10, 10, 25, 45], [65, 5, 75, 30]]


def test_val_and_test_sequences_are_options(tmp_path):
    fx = build_inoutdoor(tmp_path / "src", frames_per_seq=(1, 1, 1, 1), depth_jet=False)
    _convert(fx.root, tmp_path / "out", test_seq="seq0", val_seq="seq1")
    data = json.loads((tmp_path / "out" / "annotations.json").read_text())
    assert data["splits"] == {"train": ["seq2", "seq3"], "val": ["seq1"], "test": ["seq0"]}
    with pytest.raises(AdafuseError, match="--val-seq 'seq9' is not a sequence"):
        _convert(fx.root, tmp_path / "out2", val_seq="seq9")


def _truncate(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _bad_cases():
    def truncated_png(fx):
        path = fx.root / "Images" / f"{fx.ids['seq0'][0]}.png"
        _truncate(path)
        return rf"{path}: truncated PNG"

    def depth_8bit(fx):
        path = fx.root / "Depth" / f"{fx.ids['seq0'][1]}.png"
        cv2.imwrite(str(path), np.zeros((54, 96), np.uint8))
        return rf"{path}: expected a single-channel 16-bit depth image, got 8-bit 1-channel"

    def depth_wrong_size(fx):
        path = fx.root / "Depth" / f"{fx.ids['seq1'][0]}.png"
        cv2.imwrite(str(path), np.zeros((50, 90), np.uint16))
        return rf"{path}: depth is 90x50 but the image {fx.ids['seq1'][0]}.png is 96x54"

    def yaml_missing_field(fx):
        path = fx.root / "Annotations" / f"{fx.ids['seq1'][1]}.yml"
        path.write_text(path.read_text().replace("            xmin: 520\n", ""))
        return rf"{path}:16: object 1: bndbox has no 'xmin'"

    def negative_box(fx):
        path = fx.root / "Annotations" / f"{fx.ids['seq2'][0]}.yml"
        path.write_text(path.read_text().replace("xmax: 820", "xmax: 100"))
        return rf"{path}:16: object 1: box has negative size \(width -420, height 700\)"

    def id_without_images(fx):
        listing = fx.root / "ImageSets" / "seq3.txt"
        listing.write_text(listing.read_text() + "seq_1454069999.99\n")
        return (rf"{listing}:3: frame seq_1454069999.99 is listed but Images/seq_1454069999.99"
                r".png, Depth/.*are missing")

    return [truncated_png, depth_8bit, depth_wrong_size, yaml_missing_field, negative_box,
            id_without_images]


@pytest.mark.parametrize("corrupt", _bad_cases(), ids=lambda f: f.__name__)
def test_each_bad_input_is_an_error_or_with_skip_bad_a_counted_warning(tmp_path, corrupt):
    fx = build_inoutdoor(tmp_path / "src")
    message = corrupt(fx)
    with pytest.raises(BadInputError, match="^" + message):
        _convert(fx.root, tmp_path / "out")
    assert not (tmp_path / "out").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out.partial")]
    warnings = []
    problems = ProblemLog(skip_bad=True, warn=warnings.append)
    summary = convert_inoutdoor(fx.root, tmp_path / "out", options=InOutDoorOptions(
        size=(96, 54)), overwrite=False, problems=problems, progress=False)
    assert problems.count == 1 and summary.skipped == 1 and len(warnings) == 1
    # The bad frame left out, the rest written (an id without files adds no frame).
    assert sum(summary.frames.values()) == (10 if corrupt.__name__ == "id_without_images" else 9)


def test_cli_error_warning_and_count(tmp_path, capsys):
    fx = build_inoutdoor(tmp_path / "src")
    _truncate(fx.root / "Images" / f"{fx.ids['seq0'][0]}.png")
    argv = ["convert", "inoutdoor", str(fx.root), str(tmp_path / "out"), "--size", "96x54",
            "--quiet"]
    assert cli_main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("adafuse convert: error: ") and "truncated PNG" in err
    assert len(err.strip().splitlines()) == 1
    assert cli_main([*argv, "--skip-bad"]) == 0
    captured = capsys.readouterr()
    assert "adafuse convert: warning: " in captured.err and "truncated PNG" in captured.err
    assert "skipped 1 bad input item(s)" in captured.out


def test_never_overwrites_without_overwrite(tmp_path, capsys):
    fx = build_inoutdoor(tmp_path / "src", frames_per_seq=(1, 1, 1, 1))
    out = tmp_path / "out"
    _convert(fx.root, out)
    stamp = (out / "annotations.json").stat().st_mtime_ns
    with pytest.raises(AdafuseError, match="is not empty; pass --overwrite"):
        _convert(fx.root, out)
    assert (out / "annotations.json").stat().st_mtime_ns == stamp
    _convert(fx.root, out, overwrite=True, size=(48, 27))
    assert json.loads((out / "annotations.json").read_text())["images"][0]["width"] == 48
    # A folder that is not a converted dataset is never replaced, even with --overwrite.
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    argv = ["convert", "inoutdoor", str(fx.root), str(other), "--overwrite", "--quiet"]
    assert cli_main(argv) == 2
    assert "refusing to replace it even with --overwrite" in capsys.readouterr().err
    assert (other / "notes.txt").read_text() == "keep me"
    assert os.listdir(other) == ["notes.txt"]
    # Nor may the output contain the source.
    with pytest.raises(AdafuseError, match="is or contains the source folder"):
        _convert(fx.root, tmp_path, overwrite=True)
