"""benchmarks/real_images.py and its data: the hand-drawn annotations are valid COCO that match
the stored images, and the check's scoring gives hand-checkable results on a made-up image."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from benchmark_scripts import load_benchmark_script

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "benchmarks" / "data" / "real_images"


ri = load_benchmark_script("real_images")


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# ---------------------------------------------------------------------------------------------
# The stored data


def test_annotations_are_valid_coco_and_match_the_images():
    ann = json.loads((DATA / "annotations.json").read_text())
    sources = {s["file"]: s for s in json.loads((DATA / "sources.json").read_text())}
    assert [c["name"] for c in ann["categories"]] == ["person"]
    person = ann["categories"][0]["id"]
    ids = [im["id"] for im in ann["images"]]
    assert len(set(ids)) == len(ids)
    assert sorted(im["file_name"] for im in ann["images"]) == sorted(sources)
    sizes = {}
    for im in ann["images"]:
        path = DATA / im["file_name"]
        assert _sha256(path) == sources[im["file_name"]]["sha256"], im["file_name"]
        pixels = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        assert pixels.shape[:2] == (im["height"], im["width"]), im["file_name"]
        assert im["split"] in ("people", "people_free")
        assert im["modalities"] == {"rgb": im["file_name"]}
        sizes[im["id"]] = (im["width"], im["height"])
    ann_ids = [a["id"] for a in ann["annotations"]]
    assert len(set(ann_ids)) == len(ann_ids)
    per_image = dict.fromkeys(ids, 0)
    for a in ann["annotations"]:
        assert a["image_id"] in sizes and a["category_id"] == person and a["iscrowd"] == 0
        x, y, w, h = a["bbox"]
        width, height = sizes[a["image_id"]]
        assert w > 0 and h > 0 and x >= 0 and y >= 0 and x + w <= width and y + h <= height, a
        assert a["area"] == pytest.approx(w * h)
        assert 0 < a["visible_fraction"] <= 1
        # The stored flag is the project's reasonable rule applied to the stored fields.
        assert a["ignore"] == (not ri.counts(h, a["visible_fraction"], height, "reasonable"))
        per_image[a["image_id"]] += 1
    for im in ann["images"]:
        assert (per_image[im["id"]] > 0) == (im["split"] == "people"), im["file_name"]


def test_sources_record_where_each_image_comes_from():
    for s in json.loads((DATA / "sources.json").read_text()):
        assert s["package"] and s["member"] and s["license"] and s["provenance"], s["file"]
        assert len(s["member_sha256"]) == 64
        if s["stored"] == "as shipped":
            assert s["sha256"] == s["member_sha256"], s["file"]


def test_matplotlibs_photograph_is_the_installed_one():
    """matplotlib is installed with adafuse: its sample photograph is the stored file."""
    import matplotlib

    installed = Path(matplotlib.get_data_path()) / "sample_data" / "grace_hopper.jpg"
    if not installed.is_file():
        pytest.skip("this matplotlib has no sample_data/grace_hopper.jpg")
    rec = next(s for s in json.loads((DATA / "sources.json").read_text())
               if s["member"].endswith("grace_hopper.jpg"))
    assert _sha256(installed) == rec["member_sha256"] == _sha256(DATA / rec["file"])


def test_load_images_reads_the_stored_check():
    images = ri.load_images(DATA)
    people = [im for im in images if im.split == ri.PEOPLE]
    assert len(people) >= 1 and len(images) > len(people)
    assert all(len(im.boxes) == len(im.visible) for im in images)


# ---------------------------------------------------------------------------------------------
# A made-up check


COUNTED = [40, 20, 20, 80]  # x, y, w, h in a 160 x 120 image: 67% of its height, all visible
HIDDEN = [100, 30, 20, 60]  # 30% visible: ignored by the reasonable rule


def _write_check(root: Path) -> Path:
    (root / "images").mkdir(parents=True)
    rng = np.random.default_rng(0)
    records, images = [], []
    for i, (name, split) in enumerate([("street", "people"), ("wall", "people_free")], 1):
        file = f"images/{name}.png"
        cv2.imwrite(str(root / file), rng.integers(0, 255, (120, 160, 3), dtype=np.uint8))
        records.append({"file": file, "sha256": _sha256(root / file)})
        images.append({"id": i, "file_name": file, "width": 160, "height": 120, "split": split,
                       "modalities": {"rgb": file}})
    anns = [{"id": 1, "image_id": 1, "category_id": 1, "bbox": COUNTED, "iscrowd": 0,
             "ignore": False, "visible_fraction": 1.0},
            {"id": 2, "image_id": 1, "category_id": 1, "bbox": HIDDEN, "iscrowd": 0,
             "ignore": True, "visible_fraction": 0.3}]
    (root / "annotations.json").write_text(json.dumps(
        {"images": images, "annotations": anns, "categories": [{"id": 1, "name": "person"}]}))
    (root / "sources.json").write_text(json.dumps(records))
    return root


def _stub(boxes_xywh: list[list[float]], scores: list[float]):
    """A detector that returns the given boxes (in the 160 x 120 image's pixels) scaled to the
    image it is handed, on frames 4x the made-up size (the check resizes to 480 rows), and
    nothing on other frames."""
    seen = []

    def detect(bgr):
        seen.append(bgr.shape)
        if bgr.shape[:2] != (480, 640) or len(seen) > 1:
            return np.zeros((0, 4)), np.zeros(0)
        b = np.array(boxes_xywh, np.float64).reshape(-1, 4)
        xyxy = np.concatenate([b[:, :2], b[:, :2] + b[:, 2:]], axis=1) * 4.0
        return xyxy, np.array(scores, np.float64)

    return detect, seen


def test_the_true_box_scores_ap_1_and_a_shifted_box_ap_0(tmp_path):
    images = ri.load_images(_write_check(tmp_path))
    detect, seen = _stub([COUNTED], [0.9])
    report = ri.run(images, {"truth": detect}, top=5)
    assert seen == [(480, 640, 3), (480, 640, 3)]  # both images, at the models' 480 rows
    m = report["measurements"]["truth"]["reasonable"]
    assert (m["ap"], m["recall"], m["people"], m["ignored"]) == (1.0, 1.0, 1, 1)
    assert (m["true_positives"], m["false_positives"], m["top_false_positives"]) == (1, 0, [])

    shifted = [COUNTED[0] + COUNTED[2], *COUNTED[1:]]  # one box width to the right: IoU 0
    detect, _ = _stub([shifted], [0.8])
    m = ri.run(images, {"shifted": detect}, top=5)["measurements"]["shifted"]["reasonable"]
    assert (m["ap"], m["recall"], m["true_positives"], m["false_positives"]) == (0.0, 0.0, 0, 1)
    fp = m["top_false_positives"]
    assert fp == [{"image": "street", "bbox": [60.0, 20.0, 20.0, 80.0], "score": 0.8,
                   "iou": 0.0}]


def test_an_ignored_person_is_no_miss_and_counts_under_any_visibility(tmp_path):
    images = ri.load_images(_write_check(tmp_path))
    detect, _ = _stub([HIDDEN, COUNTED], [0.9, 0.6])
    report = ri.run(images, {"d": detect}, top=5)
    reasonable, anyvis = (report["measurements"]["d"][r] for r in ri.RULES)
    # Reasonable: the hidden person's detection is neither a hit nor a false positive.
    assert (reasonable["true_positives"], reasonable["false_positives"]) == (1, 0)
    assert reasonable["ap"] == 1.0
    assert (anyvis["people"], anyvis["true_positives"], anyvis["ap"]) == (2, 2, 1.0)


def test_people_free_scores_are_listed_in_decreasing_order(tmp_path):
    images = ri.load_images(_write_check(tmp_path))
    calls = []

    def detect(bgr):
        calls.append(1)
        if len(calls) == 2:  # the people-free image
            return np.array([[0, 0, 40, 80], [50, 0, 90, 80], [0, 0, 10, 10]], float), \
                np.array([0.2, 0.95, 0.5])
        return np.zeros((0, 4)), np.zeros(0)

    report = ri.run(images, {"d": detect}, top=2)
    assert report["people_free"]["d"] == {"wall": [0.95, 0.5]}
    assert "people-free photographs with a top-2 false positive above 0.9: 1 of 1 (wall)" \
        in ri.format_report(report)


def test_a_missing_or_changed_file_is_named(tmp_path):
    root = _write_check(tmp_path)
    (root / "images" / "wall.png").write_bytes(b"not the image")
    with pytest.raises(SystemExit, match="wall.png: sha256 differs"):
        ri.load_images(root)
    (root / "images" / "wall.png").unlink()
    with pytest.raises(SystemExit, match="wall.png: missing"):
        ri.load_images(root)
    (root / "sources.json").unlink()
    with pytest.raises(SystemExit, match="sources.json: missing"):
        ri.load_images(root)


def test_counting_rules():
    assert ri.counts(48, 0.65, 480, "reasonable")
    assert not ri.counts(47.9, 1.0, 480, "reasonable")
    assert not ri.counts(200, 0.6, 480, "reasonable")
    assert ri.counts(200, 0.1, 480, "any-visibility")
    assert not ri.counts(40, 1.0, 480, "any-visibility")
