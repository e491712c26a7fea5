"""The Caltech toolbox's matching (`adafuse.engine.caltech`, ``--protocol caltech``): each rule
on a worked example, the miss rate it changes, a random case against a second implementation
written from the toolbox's description, and the command line."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from adafuse.cli import main as cli_main
from adafuse.engine.caltech import (
    PROTOCOLS,
    CaltechProtocol,
    caltech_matching,
    describe_protocol,
    protocol_record,
    squarify,
)
from adafuse.engine.matching import FALSE_POSITIVE, IGNORED, TRUE_POSITIVE, ImageResult
from adafuse.engine.metrics import (
    average_precision,
    evaluate_by_condition,
    match_images,
    summarize,
)


def image(dets, scores, gts, ignore):
    return ImageResult(np.array(dets, float).reshape(-1, 4), np.array(scores, float),
                       np.array(gts, float).reshape(-1, 4), np.array(ignore, bool))


def outcomes(images, iou=0.5, protocol=None):
    return caltech_matching(images, iou, protocol or CaltechProtocol()).outcome.tolist()


def test_squarify_keeps_centre_and_height():
    # 20 x 100 box centred at x = 10: 41 px wide about the same centre.
    np.testing.assert_allclose(squarify([[0, 0, 20, 100]]), [[-10.5, 0, 30.5, 100]])
    np.testing.assert_allclose(squarify([[10, 5, 30, 15]], 1.0), [[15, 5, 25, 15]])


def test_a_detection_inside_an_ignore_region_is_absorbed_not_a_false_positive():
    # A crowd region 100 x 100; the detection (50 high, squarified to 20.5 x 50) lies inside
    # it: intersection / detection area = 1 >= 0.5. Its IoU with the region is only ~0.1, so
    # adafuse's matching calls it a false positive.
    im = image([[10, 10, 30, 60]], [0.9], [[0, 0, 100, 100]], [True])
    assert outcomes([im]) == [IGNORED]
    assert match_images([im], 0.5).outcome.tolist() == [FALSE_POSITIVE]


def test_an_ignore_region_absorbs_any_number_of_detections():
    im = image([[10, 10, 30, 60], [50, 20, 70, 70], [60, 40, 80, 90]], [0.9, 0.8, 0.7],
               [[0, 0, 100, 100]], [True])
    assert outcomes([im]) == [IGNORED, IGNORED, IGNORED]
    # A detection half outside the region: intersection / area = 0.5 still absorbed, 0.4 not.
    half = image([[90, 0, 110, 50]], [0.9], [[0, 0, 100, 100]], [True])
    # squarified: centre 100, 20.5 wide -> 89.75..110.25: (100 - 89.75) / 20.5 = 0.5
    assert outcomes([half]) == [IGNORED]
    less = image([[92, 0, 112, 50]], [0.9], [[0, 0, 100, 100]], [True])
    assert outcomes([less]) == [FALSE_POSITIVE]  # (100 - 91.75) / 20.5 = 0.40


def test_squarifying_turns_a_miss_into_a_match_at_iou_05():
    # Person 20 x 100, detection 41 x 100 sharing the left edge: IoU 2000 / 4100 = 0.488 < 0.5.
    # Squarified, both are 41 wide: centres 10 and 20.5, intersection 30.5 x 100,
    # IoU 3050 / (8200 - 3050) = 0.592 >= 0.5.
    im = image([[0, 0, 41, 100]], [0.9], [[0, 0, 20, 100]], [False])
    assert match_images([im], 0.5).outcome.tolist() == [FALSE_POSITIVE]
    m = caltech_matching([im], 0.5)
    assert m.outcome.tolist() == [TRUE_POSITIVE]
    assert m.iou[0] == pytest.approx(3050 / 5150)
    # The miss rate it changes: one person found at no false positive -> every reference point
    # has miss rate 0, floored at 1e-10; unmatched, the detection is a false positive at
    # FPPI 1 and the person is missed everywhere: 1.
    assert summarize(m).lamr == pytest.approx(1e-10)
    assert average_precision([im], 0.5).lamr == 1.0
    assert average_precision([im], 0.5, protocol=CaltechProtocol()).lamr == pytest.approx(1e-10)


def test_a_regular_person_is_preferred_over_an_ignore_region_listed_first():
    # The ignore region comes first in the input and covers both detections (IoA 1); the
    # regular person (already 0.41 x its height, so squarifying leaves it) takes the first.
    # The second, a duplicate of the same person, then falls on the ignore region: absorbed,
    # not a false positive. With the region elsewhere the duplicate is a false positive.
    person = [40, 0, 60.5, 50]
    dets = [[40, 0, 60.5, 50], [41, 0, 61.5, 50]]
    im = image(dets, [0.9, 0.8], [[0, 0, 100, 100], person], [True, False])
    assert outcomes([im]) == [TRUE_POSITIVE, IGNORED]
    far = image(dets, [0.9, 0.8], [[200, 0, 300, 100], person], [True, False])
    assert outcomes([far]) == [TRUE_POSITIVE, FALSE_POSITIVE]


def test_of_equal_overlaps_the_later_person_is_taken():
    # Two identical people: the toolbox's ">=" keeps the last of equal overlaps.
    p = [0, 0, 20.5, 50]
    m = caltech_matching([image([p], [0.9], [p, p], [False, False])], 0.5)
    assert m.outcome.tolist() == [TRUE_POSITIVE]
    second = caltech_matching([image([p, p], [0.9, 0.8], [p, p], [False, False])], 0.5)
    assert second.outcome.tolist() == [TRUE_POSITIVE, TRUE_POSITIVE]


def test_the_height_range_ignores_small_people_and_drops_small_detections():
    proto = CaltechProtocol(height_range=(55, math.inf))
    small_person = [0, 0, 20.5, 50]  # 50 px < 55: ignored (not a miss)
    im = image([[0, 0, 20.5, 50], [100, 0, 120, 45], [200, 0, 216, 40]], [0.9, 0.8, 0.7],
               [small_person], [False])
    m = caltech_matching([im], 0.5, proto)
    # The first falls on the now ignored person (IoA 1): absorbed. The second is 45 px tall,
    # >= 55 / 1.25 = 44: kept, a false positive. The third, 40 px, is dropped before matching.
    assert m.outcome.tolist() == [IGNORED, FALSE_POSITIVE, IGNORED]
    assert m.num_gt.tolist() == [0] and m.num_ignored.tolist() == [1]
    everything = caltech_matching([im], 0.5)
    assert everything.outcome.tolist() == [TRUE_POSITIVE, FALSE_POSITIVE, FALSE_POSITIVE]


def test_protocol_settings_are_checked():
    for bad in ({"aspect_ratio": 0}, {"height_range": (60, 50)}, {"height_margin": 0.9}):
        with pytest.raises(ValueError):
            CaltechProtocol(**bad)


# -- a second implementation, written from the toolbox's description --------------------------

def reference_outcomes(images, thr, aspect, height_range, margin):
    """Per image: people [x, y, w, h, ignore] sorted ignored-last, detections [x, y, w, h,
    score] sorted by decreasing score; each detection scans the people in order, skipping
    matched ones, stopping at the first ignored one once it has any match, and keeping the
    last person whose overlap is >= the best so far (starting at thr)."""
    result = []
    for im in images:
        people = []
        for (x1, y1, x2, y2), ign in zip(im.gt_boxes.tolist(), im.gt_ignore.tolist(),
                                         strict=True):
            w, h = x2 - x1, y2 - y1
            if height_range and (h < height_range[0] or h > height_range[1]):
                ign = True
            if not ign:
                x1, w = x1 + w / 2 - aspect * h / 2, aspect * h
            people.append([x1, y1, w, h, bool(ign), False])
        people = [p for p in people if not p[4]] + [p for p in people if p[4]]
        dets = []
        for k, ((x1, y1, x2, y2), s) in enumerate(zip(im.det_boxes.tolist(),
                                                      im.det_scores.tolist(), strict=True)):
            h = y2 - y1
            if height_range and not (height_range[0] / margin <= h < height_range[1] * margin):
                continue
            dets.append((s, k, [x1 + (x2 - x1) / 2 - aspect * h / 2, y1, aspect * h, h]))
        out = [IGNORED] * len(im.det_scores)
        for _score, k, (dx, dy, dw, dh) in sorted(dets, key=lambda t: -t[0]):
            best, chosen, kind = thr, None, 0
            for p in people:
                gx, gy, gw, gh, ign, taken = p
                if taken:
                    continue
                if kind and ign:
                    break
                iw = min(dx + dw, gx + gw) - max(dx, gx)
                ih = min(dy + dh, gy + gh) - max(dy, gy)
                oa = 0.0
                if iw > 0 and ih > 0:
                    oa = iw * ih / (dw * dh if ign else dw * dh + gw * gh - iw * ih)
                if oa < best:
                    continue
                best, chosen, kind = oa, p, (-1 if ign else 1)
            if kind == 1:
                chosen[5] = True
            out[k] = {1: TRUE_POSITIVE, -1: IGNORED, 0: FALSE_POSITIVE}[kind]
        result.extend(out)
    return result


@pytest.mark.parametrize("seed", range(6))
def test_random_images_match_the_reference_implementation(seed):
    rng = np.random.default_rng(seed)
    images = []
    for _ in range(8):
        n_gt, n_det = int(rng.integers(0, 6)), int(rng.integers(0, 12))
        gts = []
        for _ in range(n_gt):
            x, y, h = rng.uniform(0, 60), rng.uniform(0, 40), rng.uniform(20, 90)
            gts.append([x, y, x + h * rng.uniform(0.3, 1.5), y + h])
        dets = []
        for _ in range(n_det):
            if gts and rng.random() < 0.7:  # near a person, jittered
                g = np.array(gts[int(rng.integers(len(gts)))])
                dets.append((g + rng.normal(0, 6, 4)).tolist())
            else:
                x, y, h = rng.uniform(0, 80), rng.uniform(0, 50), rng.uniform(15, 90)
                dets.append([x, y, x + 0.4 * h, y + h])
        # Scores with ties (rounded), so that rank order matters.
        scores = np.round(rng.uniform(0, 1, n_det), 1)
        images.append(image(dets, scores, gts, rng.random(n_gt) < 0.3))
    for height_range in (None, (40.0, 80.0)):
        proto = CaltechProtocol(height_range=height_range)
        for thr in (0.3, 0.5, 0.7):
            got = caltech_matching(images, thr, proto).outcome.tolist()
            assert got == reference_outcomes(images, thr, 0.41, height_range, 1.25)


# -- the command line -----------------------------------------------------------------------

@pytest.fixture
def files(tmp_path):
    gt = {"images": [{"id": 1, "width": 200, "height": 120, "file_name": "a.png"}],
          "annotations": [{"id": 1, "image_id": 1, "category_id": 1, "bbox": [0, 0, 20, 100],
                           "area": 2000, "iscrowd": 0}],
          "categories": [{"id": 1, "name": "person"}]}
    dets = [{"image_id": 1, "category_id": 1, "bbox": [0, 0, 41, 100], "score": 0.9}]
    (tmp_path / "gt.json").write_text(json.dumps(gt))
    (tmp_path / "dets.json").write_text(json.dumps(dets))
    return tmp_path / "gt.json", tmp_path / "dets.json"


def test_evaluate_protocol_caltech_on_a_results_file(files, capsys):
    gt, dets = files
    args = ["evaluate", "--gt", str(gt), "--detections", str(dets), "--iou", "0.5", "--json",
            "--no-coco"]
    assert cli_main(args) == 0
    plain = json.loads(capsys.readouterr().out)
    assert plain["protocol"] == {"protocol": "adafuse"}
    assert plain["true_positives"] == 0 and plain["lamr"] == 1.0
    assert cli_main([*args, "--protocol", "caltech", "--height-range", "55"]) == 0
    caltech = json.loads(capsys.readouterr().out)
    assert caltech["protocol"] == {"protocol": "caltech", "aspect_ratio": 0.41,
                                   "height_range": [55.0, None], "height_margin": 1.25}
    assert caltech["true_positives"] == 1 and caltech["lamr"] == pytest.approx(1e-10)
    assert cli_main([*args[:-2], "--protocol", "caltech"]) == 0
    assert "Caltech toolbox matching, boxes 0.41 x height" in capsys.readouterr().out


def test_a_height_range_without_the_caltech_protocol_is_refused(files, capsys):
    gt, dets = files
    assert cli_main(["evaluate", "--gt", str(gt), "--detections", str(dets),
                     "--height-range", "55"]) == 2
    assert "--height-range is a setting of --protocol caltech" in capsys.readouterr().err


@pytest.mark.parametrize("text, message", [("60:50", "needs 0 <= LO < HI"),
                                           ("tall", "expected LO or LO:HI")])
def test_a_bad_height_range_is_a_usage_error(files, capsys, text, message):
    gt, dets = files
    with pytest.raises(SystemExit):
        cli_main(["evaluate", "--gt", str(gt), "--detections", str(dets), "--protocol",
                  "caltech", "--height-range", text])
    assert message in capsys.readouterr().err


def test_the_cli_names_the_engines_protocols():
    from adafuse.cli import common

    assert common.PROTOCOLS == PROTOCOLS


def test_protocol_records_round_trip_through_json():
    for proto in (CaltechProtocol(), CaltechProtocol(height_range=(55, math.inf)),
                  CaltechProtocol(aspect_ratio=0.5, height_range=(30, 80), height_margin=1.5)):
        record = json.loads(json.dumps(protocol_record(proto), allow_nan=False))
        assert CaltechProtocol.from_record(record) == proto
    assert protocol_record(None) == {"protocol": "adafuse"}
    assert CaltechProtocol.from_record({"protocol": "adafuse"}) is None
    assert describe_protocol(None) == describe_protocol({"protocol": "adafuse"})
    assert describe_protocol(protocol_record(CaltechProtocol(height_range=(55, math.inf)))) \
        == "Caltech toolbox matching, boxes 0.41 x height, people 55 px tall and up"
    # Images at half size: the height range follows.
    assert CaltechProtocol(height_range=(55, math.inf)).scaled(0.5).height_range == (
        27.5, math.inf)


def test_every_subset_of_a_report_uses_the_protocol():
    squarify_case = image([[0, 0, 41, 100]], [0.9], [[0, 0, 20, 100]], [False])
    miss = image([[300, 0, 341, 100]], [0.8], [[0, 0, 20, 100]], [False])
    squarify_case.condition, miss.condition = "day", "night"
    proto = CaltechProtocol()
    table = evaluate_by_condition([squarify_case, miss], 0.5, protocol=proto)
    assert table["all"].true_positives == 1 and table["day"].true_positives == 1
    assert table["night"].true_positives == 0
    plain = evaluate_by_condition([squarify_case, miss], 0.5)
    assert plain["all"].true_positives == 0
    assert table["all"].lamr == summarize(caltech_matching([squarify_case, miss], 0.5)).lamr
