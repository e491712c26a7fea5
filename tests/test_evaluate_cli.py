"""``adafuse evaluate --gt --detections``: COCO results files, their validation, the writer and
the run-folder mode's results files."""

import json
import math

import numpy as np
import pytest

from adafuse.cli import main as cli_main
from adafuse.engine.coco_io import (
    ResultsFrame,
    evaluate_results_file,
    frames_from_records,
    load_ground_truth,
    results_file_name,
    write_coco_results,
)
from adafuse.engine.matching import ImageResult
from adafuse.engine.metrics import average_precision

# (x, y, w, h) people boxes.
A, B, FAR, NEAR, C = [0, 0, 10, 20], [30, 0, 10, 20], [30, 0, 10, 20], [60, 0, 10, 20], [0, 0, 8, 8]
NOWHERE = [200, 200, 10, 20]


def _gt_file(path):
    """Test split: image 1 (dark_indoor: A counts, B ignored), 2 (outdoor: a far person at
    8 m and a near one at 3 m), 4 (outdoor, nobody); train split: image 3 (bright, one)."""
    def img(i, split, label):
        return {"id": i, "file_name": f"{i}.png", "width": 320, "height": 240, "split": split,
                "conditions": {"label": label}}

    def ann(i, image_id, bbox, ignore=False, dist=2.0):
        return {"id": i, "image_id": image_id, "category_id": 1, "bbox": bbox, "iscrowd": 0,
                "area": bbox[2] * bbox[3], "ignore": ignore, "distance_m": dist}

    path.write_text(json.dumps({
        "images": [img(1, "test", "dark_indoor"), img(2, "test", "outdoor"),
                   img(3, "train", "bright_indoor"), img(4, "test", "outdoor")],
        "annotations": [ann(1, 1, A), ann(2, 1, B, ignore=True), ann(3, 2, FAR, dist=8.0),
                        ann(4, 2, NEAR, dist=3.0), ann(5, 3, C)],
        "categories": [{"id": 1, "name": "person"}],
        "condition_labels": ["bright_indoor", "dark_indoor", "outdoor", "motion_blur"]}))
    return path


def _det(image_id, bbox, score, **extra):
    return {"image_id": image_id, "category_id": 1, "bbox": bbox, "score": score, **extra}


DETECTIONS = [
    _det(1, A, 0.9, gate_weights={"rgb": 0.8, "depth": 0.2}),  # TP
    _det(1, B, 0.85),  # on the ignored person
    _det(2, FAR, 0.8, gate_weights={"rgb": 0.4, "depth": 0.6}),  # TP
    _det(2, NOWHERE, 0.7),  # FP
    _det(4, NOWHERE, 0.6),  # FP on a frame without people
    _det(3, C, 0.95),  # train split
]


@pytest.fixture
def files(tmp_path):
    gt = _gt_file(tmp_path / "annotations.json")
    dets = tmp_path / "results.json"
    dets.write_text(json.dumps(DETECTIONS))
    return gt, dets


def _json(capsys, *args):
    rc = cli_main(["evaluate", *map(str, args), "--json"])
    out = capsys.readouterr().out
    assert rc == 0
    return json.loads(out)


def test_json_report_of_a_split_by_condition(files, capsys):
    gt, dets = files
    r = _json(capsys, "--gt", gt, "--detections", dets, "--split", "test", "--by-condition")
    # Test split: 3 people count, 1 ignored. Ranked TP .9, TP .8, FP .7, FP .6 (the .85 on
    # the ignored person leaves the curve): precision 1, 1, 2/3, 1/2; recall 1/3, 2/3, 2/3,
    # 2/3 -> all-point AP 2/3; EER at the 3rd detection: 2 TP / 3 people.
    assert (r["num_images"], r["num_gt"], r["num_ignored"]) == (3, 3, 1)
    assert (r["num_detections"], r["num_ignored_detections"]) == (4, 1)
    assert r["detections_outside_split"] == 1
    assert r["ap"] == pytest.approx(2 / 3) and r["recall"] == pytest.approx(2 / 3)
    assert r["eer"] == pytest.approx(2 / 3)
    # At score >= 0.5: 2 TP, 2 FP, 1 miss -> P 1/2, R 2/3, F1 = 2 * 2 / (4 + 2 + 1).
    assert (r["precision_at"], r["recall_at"]) == (0.5, pytest.approx(2 / 3))
    assert r["f1_at"] == pytest.approx(4 / 7)
    # 101-point: recall thresholds 0-0.33 and 0.34-0.66 at precision 1: 67 of 101 points.
    # pycocotools agrees: the ignored person is a crowd region the .85 detection falls in.
    assert r["ap_101"] == pytest.approx(67 / 101)
    assert r["coco_ap50"] == pytest.approx(67 / 101) and r["coco_ap"] == pytest.approx(67 / 101)
    assert r["mean_gate_weights"] == {"rgb": pytest.approx(0.6), "depth": pytest.approx(0.4)}
    by = r["by_condition"]
    assert list(by) == ["dark_indoor", "outdoor", "outdoor_far"]
    assert by["dark_indoor"]["ap"] == 1.0 and by["dark_indoor"]["num_ignored_detections"] == 1
    # Outdoor: TP, FP, FP with 2 people -> AP 1/2; far people only (the near one ignored): 1.
    assert by["outdoor"]["ap"] == pytest.approx(0.5) and by["outdoor"]["num_images"] == 2
    assert by["outdoor_far"]["ap"] == 1.0 and by["outdoor_far"]["num_gt"] == 1
    assert by["outdoor"]["mean_gate_weights"] == {"rgb": 0.4, "depth": 0.6}


def test_every_image_without_split_and_other_interpolations(files, capsys):
    gt, dets = files
    r = _json(capsys, "--gt", gt, "--detections", dets, "--interpolation", "11-point",
              "--no-coco", "--iou", "0.5", "--score-threshold", "0.88")
    # The train image joins: TP .95 first, 4 people. Curve TP TP TP FP FP: recall 1/4 .. 3/4
    # at precision 1 -> 11-point: 8 of 11 points (0 .. 0.7).
    assert r["num_gt"] == 4 and r["interpolation"] == "11-point" and r["iou_threshold"] == 0.5
    assert r["ap"] == r["ap_voc07"] == pytest.approx(8 / 11)
    assert r["ap_all_point"] == pytest.approx(0.75)
    assert r["coco_ap"] is None and r["coco_ap50"] is None
    # Score >= 0.88: .95 and .9 (both TP).
    assert (r["precision_at"], r["recall_at"], r["score_threshold"]) == (1.0, 0.5, 0.88)


def test_no_crossing_is_null_in_json(files, capsys):
    gt, dets = files
    dets.write_text(json.dumps(DETECTIONS[:1]))
    rc = cli_main(["evaluate", "--gt", str(gt), "--detections", str(dets), "--split", "test",
                   "--json"])
    text = capsys.readouterr().out
    assert rc == 0 and '"eer": null' in text
    assert json.loads(text)["ap"] == pytest.approx(1 / 3)


def test_table_output(files, capsys):
    gt, dets = files
    assert cli_main(["evaluate", "--gt", str(gt), "--detections", str(dets), "--split", "test",
                     "--by-condition"]) == 0
    out = capsys.readouterr().out
    rows = {line.split()[0]: line.split() for line in out.splitlines() if line.strip()}
    assert rows["all"][1:4] == ["3", "3", "1"] and rows["all"][4] == "66.7"
    assert rows["outdoor_far"][4] == "100.0"
    assert "mean gate weight" in out and "1 outside the split" in out


@pytest.mark.parametrize("entries, message", [
    ([_det(1, A, 0.9), _det(99, A, 0.5)], "entry 1: unknown image_id 99"),
    ([_det(1, [0, 0, -5, 20], 0.9)], "entry 0: bbox width -5 is negative or NaN"),
    ([_det(1, A, 0.9), _det(1, A, 0.8), {"image_id": 1, "category_id": 1, "bbox": A}],
     "entry 2: missing key 'score'"),
    ([_det(1, A, 0.9) | {"category_id": 2}], "entry 0: category_id 2 is not the person"),
    ([_det(1, A, "high")], "entry 0: score must be a finite number"),
    ([_det(1, A, 0.9, gate_weights={"rgb": "x"})], "entry 0: gate_weights must map"),
    ({"image_id": 1}, "expected a JSON list of detections"),
])
def test_bad_detections_name_the_file_and_the_entry(files, capsys, entries, message):
    gt, dets = files
    dets.write_text(json.dumps(entries))
    assert cli_main(["evaluate", "--gt", str(gt), "--detections", str(dets)]) == 2
    err = capsys.readouterr().err
    assert f"{dets}: " in err and message in err


@pytest.mark.parametrize("text, message", [
    ('[{"image_id": 1, "category_id": 1, "bbox": [0, 0, 10, 20], "score": NaN}]',
     "entry 0: score must be a finite number, got nan"),
    ('[{"image_id": 1, "category_id": 1, "bbox": [0, 0, 10, Infinity], "score": 1}]',
     "entry 0: bbox [0, 0, 10, inf] has a non-finite value"),
    ('[{"image_id": 1, "category_id": 1, "bbox": [0, 0, 10, NaN], "score": 1}]',
     "entry 0: bbox height nan is negative or NaN"),
    ('[{"image_id": 1, "category_id": 1, "bbox": [0, 0, 10, 20], "score": 0.5},\n{"image_',
     "not valid JSON (Unterminated string"),
])
def test_non_finite_values_and_malformed_json(files, capsys, text, message):
    gt, dets = files
    dets.write_text(text)
    assert cli_main(["evaluate", "--gt", str(gt), "--detections", str(dets)]) == 2
    err = capsys.readouterr().err
    assert f"{dets}: {message}" in err
    if "JSON" in message:
        assert "line 2, column 2" in err


def test_missing_and_bad_files_and_modes(files, tmp_path, capsys):
    gt, dets = files
    cases = [
        (["--gt", str(gt), "--detections", str(tmp_path / "none.json")],
         f"{tmp_path / 'none.json'}: no such detections file"),
        (["--gt", str(tmp_path / "no_gt.json"), "--detections", str(dets)],
         f"{tmp_path / 'no_gt.json'}: no such annotations file"),
        (["--gt", str(gt), "--detections", str(dets), "--split", "val"],
         "no image of split 'val'"),
        (["--gt", str(gt)], "--gt and --detections go together"),
        ([], "nothing to evaluate"),
        (["some_run", "--gt", str(gt), "--detections", str(dets)], "not both"),
        (["--gt", str(gt), "--detections", str(dets), "--data", "x", "--out", "y.json"],
         "--data, --out: not an option with --gt/--detections"),
        (["some_run", "--data", "x", "--json"], "--json: not an option with run folders"),
        (["some_run"], "run folders need --data"),
        (["--gt", str(gt), "--detections", str(dets), "--iou", "1.5"], "--iou must be in"),
    ]
    for args, message in cases:
        assert cli_main(["evaluate", *args]) == 2, args
        assert message in capsys.readouterr().err, args
    bad_gt = tmp_path / "bad_gt.json"
    bad_gt.write_text(json.dumps({"images": [{"id": 1}], "annotations": [
        {"image_id": 1, "bbox": [0, 0, 1, 1]}, {"image_id": 7, "bbox": [0, 0, 1, 1]}]}))
    assert cli_main(["evaluate", "--gt", str(bad_gt), "--detections", str(dets)]) == 2
    assert f"{bad_gt}: annotations[1]: unknown image_id 7" in capsys.readouterr().err


def test_written_results_read_back_to_the_same_figures(files, tmp_path):
    gt_path, _ = files
    gt = load_ground_truth(gt_path, "test")
    rng = np.random.default_rng(1)
    frames, images = [], []
    for image_id, im in gt.images.items():
        k = 7
        base = im.boxes[:1] if len(im.boxes) else np.array([[200.0, 200, 210, 220]])
        boxes = np.repeat(base, k, 0)
        boxes = boxes + rng.normal(0, 1.5, (k, 4))
        scores = rng.random(k).astype(np.float32)  # as detectors give them
        weights = [{"rgb": float(w), "depth": float(1 - w)} for w in rng.random(k)]
        frames.append(ResultsFrame(image_id, boxes, scores, weights))
        images.append(ImageResult(boxes, scores, im.boxes, im.ignore, im.condition,
                                  im.distances))
    out = tmp_path / "mine.results.json"
    assert write_coco_results(out, frames) == 7 * len(frames)
    entries = json.loads(out.read_text())
    assert set(entries[0]) == {"image_id", "category_id", "bbox", "score", "gate_weights"}
    with pytest.raises(ValueError, match="non-finite"):
        write_coco_results(tmp_path / "bad.json", [ResultsFrame(1, A, [math.nan])])
    report = evaluate_results_file(gt_path, out, split="test", coco=False)
    direct = average_precision(images, 0.6)
    assert report["ap"] == pytest.approx(direct.ap, abs=1e-12)
    assert report["true_positives"] == direct.true_positives
    assert report["mean_gate_weights"]["rgb"] + report["mean_gate_weights"]["depth"] == (
        pytest.approx(1.0))


def test_records_are_scaled_back_and_names_are_file_safe(tmp_path):
    rec = {"image_id": 5, "detections": [[10, 20, 30, 60, 0.9]],
           "detection_weights": [[0.25, 0.75]]}
    (f,) = frames_from_records([rec], ["rgb", "depth"], {5: (0.5, 0.25)})
    assert f.boxes.tolist() == [[20, 80, 60, 240]] and f.scores.tolist() == [0.9]
    assert f.gate_weights == [{"rgb": 0.25, "depth": 0.75}]
    (single,) = frames_from_records([rec | {"detection_weights": [[]]}], ["rgb"])
    assert single.gate_weights is None
    taken = set()
    report = tmp_path / "eval-test.json"
    names = [results_file_name(report, m, taken).name
             for m in ("expert:rgb", "mode/switching", "mode/boxes=rgb", "expert/rgb")]
    assert names == ["eval-test.expert-rgb.results.json", "eval-test.mode-switching.results.json",
                     "eval-test.mode-boxes=rgb.results.json",
                     "eval-test.expert-rgb-2.results.json"]


def test_run_folders_write_results_files_that_score_the_same(tiny_data, tmp_path, capsys):
    """An expert trained 1 step at half scale: its results file, scored against the dataset's
    annotations (full-size pixels), gives the run report's figures."""
    from adafuse.engine.train_expert import build_train_config, train_expert

    run = tmp_path / "rgb"
    train_expert(build_train_config(data=str(tiny_data), modality="rgb", arch="cifarnet",
                                    out=str(run), iters=1, val_every=0, workers=0,
                                    test_eval=False, progress=False, scale=0.5))
    out = tmp_path / "ev.json"
    assert cli_main(["evaluate", str(run), "--data", str(tiny_data), "--out", str(out),
                     "--quiet", "--device", "cpu"]) == 0
    report = json.loads(out.read_text())
    results = tmp_path / report["coco_results"]["expert:rgb"]
    assert results.name == "ev.expert-rgb.results.json"
    capsys.readouterr()
    scored = _json(capsys, "--gt", tiny_data / "annotations.json", "--detections", results,
                   "--split", "test", "--no-coco")
    expected = report["methods"]["expert:rgb"]["iou_0.6"]["all"]
    assert scored["num_detections"] == expected["num_detections"] > 0
    for key in ("ap", "recall", "true_positives", "num_gt"):
        want = expected[key]
        assert (scored[key] is None and math.isnan(want)) or scored[key] == pytest.approx(
            want, abs=1e-6), key
    # With the Caltech toolbox's matching and a height range given in the dataset's pixels
    # (the run evaluates at half size), the results file scores the same under it.
    ann = json.loads((tiny_data / "annotations.json").read_text())
    test_ids = {im["id"] for im in ann["images"] if im["split"] == "test"}
    heights = sorted(a["bbox"][3] for a in ann["annotations"]
                     if a["image_id"] in test_ids and not a.get("ignore"))
    median = heights[len(heights) // 2]  # some people below it, some at or above
    caltech = ["--protocol", "caltech", "--height-range", f"{median}"]
    out_c = tmp_path / "ev_caltech.json"
    assert cli_main(["evaluate", str(run), "--data", str(tiny_data), "--out", str(out_c),
                     "--quiet", "--device", "cpu", *caltech]) == 0
    report_c = json.loads(out_c.read_text())
    assert report_c["protocol"]["height_range"] == [float(median), None]
    capsys.readouterr()
    scored_c = _json(capsys, "--gt", tiny_data / "annotations.json", "--detections",
                     tmp_path / report_c["coco_results"]["expert:rgb"], "--split", "test",
                     "--no-coco", "--iou", "0.5", *caltech)
    expected_c = report_c["methods"]["expert:rgb"]["iou_0.5"]["all"]
    for key in ("ap", "lamr", "true_positives", "num_gt", "num_ignored"):
        want = expected_c[key]
        assert (scored_c[key] is None and math.isnan(want)) or scored_c[key] == pytest.approx(
            want, abs=1e-6), key
    assert expected_c["num_ignored"] > expected["num_ignored"]  # the range ignored some
    # A second --out run refuses to overwrite the results files too.
    out.unlink()
    out.with_suffix(".frames.json").unlink()
    assert cli_main(["evaluate", str(run), "--data", str(tiny_data), "--out", str(out),
                     "--quiet", "--device", "cpu"]) == 2
    assert f"{results}: exists; pass --overwrite" in capsys.readouterr().err
