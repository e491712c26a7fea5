"""The evaluation protocol (adafuse.engine.metrics) on hand-computed cases."""

import json
import math

import numpy as np
import pytest

from adafuse.engine.matching import ImageResult, equal_error_rate, interpolated_ap, match_detections
from adafuse.engine.metrics import (
    APResult,
    average_precision,
    coco_ap_per_threshold,
    evaluate_by_condition,
    evaluate_by_size,
)

A, B, C, D = [0, 0, 10, 20], [30, 0, 40, 20], [60, 0, 70, 20], [90, 0, 100, 20]
NOWHERE = [200, 200, 210, 220]  # overlaps nobody


def _im(det, scores, gt, ignore=None, cond="x", dist=None):
    ignore = [False] * len(gt) if ignore is None else ignore
    return ImageResult(np.asarray(det, float).reshape(-1, 4), np.asarray(scores, float),
                       np.asarray(gt, float).reshape(-1, 4), np.asarray(ignore, bool), cond,
                       None if dist is None else np.asarray(dist, float))


def _shift(box, dx):
    return [box[0] + dx, box[1], box[2] + dx, box[3]]


def test_perfect_detections():
    r = average_precision([_im([A, B], [0.9, 0.8], [A, B])])
    assert (r.ap, r.ap_voc07, r.ap_101, r.recall, r.eer) == (1.0, 1.0, 1.0, 1.0, 1.0)
    assert (r.precision_at, r.recall_at, r.f1_at, r.mean_iou_tp) == (1.0, 1.0, 1.0, 1.0)
    assert (r.true_positives, r.false_positives, r.num_gt, r.num_images) == (2, 0, 2, 1)


def test_all_wrong_detections():
    r = average_precision([_im([NOWHERE, _shift(NOWHERE, 20), _shift(A, 6)], [0.9, 0.8, 0.7],
                               [A, B])])
    # The shifted box overlaps A by 4/16 of the union: IoU 0.25 < 0.6, a false positive.
    assert (r.true_positives, r.false_positives) == (0, 3)
    assert r.ap == r.ap_voc07 == r.ap_101 == r.recall == 0.0
    # Precision and recall are 0 along the whole curve: they are equal, at 0.
    assert r.eer == 0.0
    assert (r.precision_at, r.recall_at, r.f1_at) == (0.0, 0.0, 0.0)
    assert math.isnan(r.mean_iou_tp)


def test_a_detection_of_an_ignored_person_is_neither_reward_nor_penalty():
    # B is ignored: its detection (the highest score) leaves the curve; A is found; one FP.
    r = average_precision([_im([B, A, NOWHERE], [0.9, 0.8, 0.7], [A, B], [False, True])])
    assert (r.num_gt, r.num_ignored, r.true_positives, r.false_positives,
            r.num_ignored_detections, r.num_detections) == (1, 1, 1, 1, 1, 2)
    # Curve TP, FP: precision 1, 1/2 at recall 1 -> AP 1; P = R = 1 at the first point.
    assert (r.ap, r.recall, r.eer) == (1.0, 1.0, 1.0)
    # Missing the ignored person costs nothing.
    assert average_precision([_im([A], [0.8], [A, B], [False, True])]).ap == 1.0
    # A detection on both an ignored and a free person takes the free one.
    m = match_detections([_im([[0, 0, 10, 20]], [0.9], [A, A], [True, False])])
    assert m.outcome.tolist() == [1]


def test_a_frame_without_people_counts_its_detections_as_false_positives():
    with_person = _im([A], [0.9], [A])
    empty = _im([A], [0.95], [])
    r = average_precision([with_person, empty])
    # Curve FP (0.95), TP (0.9): precision 0, 1/2; recall 0, 1 -> AP = 1 * 1/2.
    assert (r.num_images, r.num_gt, r.true_positives, r.false_positives) == (2, 1, 1, 1)
    assert r.ap == pytest.approx(0.5)
    # Break-even at the 1st detection (num_gt = 1): no TP there -> 0.
    assert r.eer == 0.0
    assert math.isnan(average_precision([empty]).ap)  # no people at all: undefined
    assert average_precision([empty]).as_json()["ap"] is None


def test_ties_in_score_keep_the_input_order():
    # Same score: the first detection (A shifted by 2 px: an 8 x 20 overlap of a 12 x 20
    # union, IoU 2/3) takes A although the second one matches it exactly.
    shifted = _shift(A, 2)
    m = match_detections([_im([shifted, A], [0.5, 0.5], [A])])
    assert m.outcome.tolist() == [1, 0]
    assert m.iou[0] == pytest.approx(8 / 12)
    # Across images, equal scores rank in image order: FP first -> AP 1/2, TP first -> 1.
    fp_image, tp_image = _im([NOWHERE], [0.5], []), _im([B], [0.5], [B])
    assert average_precision([fp_image, tp_image]).ap == pytest.approx(0.5)
    assert average_precision([tp_image, fp_image]).ap == pytest.approx(1.0)


def test_matching_is_greedy_by_score():
    # The first detection takes its best person (a at IoU 0.82 rather than b at 0.67),
    # leaving the second, which overlaps only a at >= 0.6, without one.
    a, b = [0, 0, 10, 10], [3.0, 0, 13.0, 10]
    det1 = [1, 0, 11, 10]  # IoU with a: 9/11 = 0.818, with b: 8/12 = 0.667
    det2 = [-1, 0, 9, 10]  # IoU with a: 9/11, with b: 6/14
    m = match_detections([_im([det1, det2], [0.9, 0.8], [a, b])], iou_threshold=0.6)
    assert m.outcome.tolist() == [1, 0]


def test_eer_interpolates_between_the_points_around_the_crossing():
    # A curve sampled at thresholds: precision - recall = 0.8, 0.2, -0.3. The sign changes
    # between the 2nd and 3rd points, t = 0.2 / (0.2 + 0.3) = 0.4 of the way:
    # precision 0.8 + 0.4 (0.5 - 0.8) = 0.68, recall 0.6 + 0.4 (0.8 - 0.6) = 0.68.
    assert equal_error_rate(np.array([1.0, 0.8, 0.5]),
                            np.array([0.2, 0.6, 0.8])) == pytest.approx(0.68)
    # A per-detection curve meets the line exactly at the num_gt-th detection: TP FP TP FP
    # with 3 people -> 2 TP in the first 3: EER 2/3.
    gt = [A, B, C]
    r = average_precision([_im([A, NOWHERE, B, _shift(NOWHERE, 30)], [0.9, 0.8, 0.7, 0.6], gt)])
    assert r.eer == pytest.approx(2 / 3)


def test_eer_is_null_when_precision_never_falls_to_recall():
    r = average_precision([_im([A], [0.9], [A, B])])  # precision 1, recall 1/2, then nothing
    assert math.isnan(r.eer)
    assert json.loads(json.dumps(r.as_json(), allow_nan=False))["eer"] is None
    assert math.isnan(equal_error_rate(np.array([1.0, 0.9]), np.array([0.1, 0.2])))
    assert math.isnan(equal_error_rate(np.zeros(0), np.zeros(0)))


def test_all_point_and_11_point_ap_of_a_known_curve():
    # 4 people, ranked TP FP TP FP TP (the 4th person missed):
    #   precision 1, 1/2, 2/3, 1/2, 3/5; recall 1/4, 1/4, 1/2, 1/2, 3/4
    #   envelope  1, 2/3, 2/3, 3/5, 3/5
    # all-point: 1/4 (1 + 2/3 + 3/5) = 0.566667
    # 11-point: recall 0, .1, .2 -> 1; .3, .4, .5 -> 2/3; .6, .7 -> 3/5; .8, .9, 1 -> 0
    #   (3 + 2 + 1.2) / 11 = 0.563636
    gt = [A, B, C, D]
    det = [A, NOWHERE, B, _shift(NOWHERE, 30), C]
    im = _im(det, [0.9, 0.8, 0.7, 0.6, 0.4], gt)
    r = average_precision([im])
    assert r.ap == r.ap_all_point == pytest.approx((1 + 2 / 3 + 3 / 5) / 4)
    assert r.ap_voc07 == pytest.approx(6.2 / 11)
    assert r.eer == pytest.approx(0.5)  # 2 TP among the first 4
    # At score >= 0.5: TP FP TP FP -> precision 1/2, recall 1/2, F1 1/2.
    assert (r.precision_at, r.recall_at, r.f1_at) == (0.5, 0.5, 0.5)
    assert average_precision([im], interpolation="11-point").ap == pytest.approx(6.2 / 11)
    # At score >= 0.95 nothing is kept: precision undefined, recall and F1 0.
    r = average_precision([im], score_threshold=0.95)
    assert math.isnan(r.precision_at) and (r.recall_at, r.f1_at) == (0.0, 0.0)


def test_11_point_counts_a_recall_of_exactly_three_tenths():
    # 10 people, the first 3 detections right, then only misses: envelope 1 up to recall 0.3
    # -> 4 of the 11 points (0, .1, .2, .3); np.arange's 0.30000000000000004 would give 3.
    gt = [_shift(A, 20 * k) for k in range(10)]
    im = _im(gt[:3], [0.9, 0.8, 0.7], gt)
    assert average_precision([im]).ap_voc07 == pytest.approx(4 / 11)
    assert interpolated_ap(np.array([1.0]), np.array([0.3]), "11-point") == pytest.approx(4 / 11)


def _random_images(rng, n_images, ignored_fraction=0.0):
    images = []
    for _ in range(n_images):
        m = int(rng.integers(0, 5))
        xy = rng.uniform(0, 300, (m, 2))
        gt = np.concatenate([xy, xy + rng.uniform(15, 60, (m, 2))], 1)
        k = int(rng.integers(0, 30))
        src = gt[rng.integers(0, m, k)] if m else rng.uniform(0, 300, (k, 4))
        det = src + rng.normal(0, 4, (k, 4))
        det[:, 2:] = np.maximum(det[:, 2:], det[:, :2] + 2)
        images.append(_im(det, rng.random(k).round(2), gt, rng.random(m) < ignored_fraction))
    return images


def test_101_point_ap_equals_pycocotools_ap50_where_the_definitions_coincide():
    # No ignored people, at most 100 detections per image: COCO's rules are ours. Scores
    # rounded to 2 digits so that ties occur (both rank them in image, then input order).
    images = _random_images(np.random.default_rng(0), 60)
    for iou in (0.5, 0.6):
        ours = average_precision(images, iou, interpolation="101-point")
        (coco,) = coco_ap_per_threshold(images, [iou])
        assert ours.ap == ours.ap_101 == pytest.approx(coco, abs=1e-12)
    r = average_precision(images, 0.5, coco=True)
    assert r.coco_ap50 == pytest.approx(r.ap_101, abs=1e-12)
    assert 0 < r.coco_ap < r.coco_ap50  # 0.50:0.95 is stricter


def test_pycocotools_treats_ignored_people_as_crowds():
    # A small detection inside a large ignored box: IoU 0.01 (ours: a false positive), but
    # intersection over the detection's area 1 (COCO's crowd rule: ignored).
    big = [0, 0, 100, 100]
    im = _im([[10, 10, 20, 20], A], [0.95, 0.9], [big, A], [True, False])
    r = average_precision([im], 0.5, coco=True)
    assert (r.false_positives, r.ap_101) == (1, pytest.approx(0.5))
    assert r.coco_ap50 == pytest.approx(1.0)


def test_by_condition_reports_every_label_and_far_people():
    a = _im([A], [0.9], [A], [False], "dark_indoor", [2.0])
    b = _im([B], [0.8], [A, B], [False, False], "outdoor", [3.0, 9.0])
    res = evaluate_by_condition([a, b], conditions=["dark_indoor", "outdoor", "motion_blur"])
    assert list(res) == ["all", "dark_indoor", "outdoor", "motion_blur", "outdoor_far"]
    assert res["dark_indoor"].ap == 1.0 and res["outdoor"].ap == pytest.approx(0.5)
    assert res["outdoor_far"].num_gt == 1 and res["outdoor_far"].num_ignored == 1
    assert res["outdoor_far"].ap == 1.0  # the far person (9 m) is the one found
    assert res["motion_blur"].num_images == 0 and math.isnan(res["motion_blur"].ap)
    # A condition's figures are those of its images evaluated alone.
    assert res["outdoor"] == average_precision([b])
    assert res["all"].num_gt == 3


def test_by_size_bins_people_by_height_and_distance():
    # Image height 100: bins 10-20, 20-40 and >= 40 px. Three people, 15, 30 and 60 px tall,
    # at 2, 6 and 12 m; detections: the 30 px person exactly, a 15 px false positive
    # elsewhere, and a 60 px box at IoU 0.5 with the 60 px person (a miss at IoU 0.6).
    small, mid, tall = [0, 0, 10, 15], [20, 0, 30, 30], [40, 0, 60, 60]
    fp_small = [80, 0, 90, 15]
    tall_off = [40, 20, 60, 80]  # overlaps rows 20-60 of 0-60 (and 60-80): IoU 40/80 = 0.5
    im = _im([mid, fp_small, tall_off], [0.9, 0.8, 0.7], [small, mid, tall],
             dist=[2.0, 6.0, 12.0])
    res = evaluate_by_size([im], image_height=100)
    assert list(res) == ["height_48-96", "height_96-192", "height_192+", "distance_0-4m",
                         "distance_4-8m", "distance_8m+"]
    # 10-20 px: the small person missed; of the detections only the 15 px one is in
    # [10 / 1.25, 20 * 1.25) = [8, 25): one false positive, AP 0.
    assert res["height_48-96"].num_gt == 1 and res["height_48-96"].ap == 0.0
    assert res["height_48-96"].false_positives == 1
    # 20-40 px: the 30 px person found first: AP 1 (the 60 px box is outside [16, 50)).
    assert res["height_96-192"].ap == 1.0 and res["height_96-192"].false_positives == 0
    # >= 40 px: only the 60 px box is kept and misses at 0.6: AP 0, recall 0.
    assert res["height_192+"].ap == 0.0 and res["height_192+"].num_detections == 1
    # Distance bins keep every detection: 4-8 m holds the 30 px person, found first, then
    # two false positives: AP 1; the others: 0.
    assert res["distance_4-8m"].ap == 1.0 and res["distance_4-8m"].false_positives == 2
    assert res["distance_0-4m"].ap == 0.0 and res["distance_8m+"].ap == 0.0
    # At IoU 0.5 the 60 px box finds the tall person.
    assert evaluate_by_size([im], image_height=100, iou_threshold=0.5)["height_192+"].ap == 1


def test_results_survive_a_json_round_trip_into_apresult():
    r = average_precision([_im([A], [0.9], [A, B])])
    assert APResult(**json.loads(json.dumps(r.as_dict()))) == r  # NaN fields compare equal
    old = {"ap": 0.5, "recall": 0.5, "num_gt": 2, "num_detections": 1, "true_positives": 1,
           "false_positives": 0, "num_images": 1, "eer": float("nan")}
    assert APResult(**old).interpolation == "all-point"  # tables written before the fields
