"""The log-average miss rate (adafuse.engine.metrics) on hand-computed curves: the worked example
of docs/evaluation.md, "Log-average miss rate"."""

from __future__ import annotations

import math

import numpy as np
import pytest

from adafuse.engine.evaluate import format_lamr_report
from adafuse.engine.matching import ImageResult
from adafuse.engine.metrics import average_precision, evaluate_by_condition
from adafuse.engine.miss_rate import LAMR_FPPI, log_average_miss_rate, miss_rate_at_fppi

TP, FP, IGN = 1, 0, -1


def test_reference_points():
    assert len(LAMR_FPPI) == 9
    assert LAMR_FPPI[0] == 0.01 and LAMR_FPPI[-1] == 1.0 and LAMR_FPPI[4] == 0.1
    np.testing.assert_allclose(np.diff(np.log10(LAMR_FPPI)), 0.25)


def test_worked_example_by_hand():
    # 10 images, 4 people; ranked detections TP TP FP (ignored) TP FP FP FP FP: the ignored
    # detection leaves the curve. FPPI = FP / 10 and recall after each counted detection:
    # (0, 1/4), (0, 2/4), (0.1, 2/4), (0.1, 3/4), (0.2, 3/4), ..., (0.5, 3/4).
    # f = 0.01, 0.018, 0.032, 0.056: last point with FPPI <= f has recall 2/4: miss 0.5.
    # f = 0.1, 0.18, 0.32, 0.56, 1: recall 3/4: miss 0.25.
    outcome = np.array([TP, TP, FP, IGN, TP, FP, FP, FP, FP])
    miss = miss_rate_at_fppi(outcome, num_gt=4, num_images=10)
    np.testing.assert_allclose(miss, [0.5] * 4 + [0.25] * 5)
    # exp(mean(log m)) = exp((4 ln 0.5 + 5 ln 0.25) / 9) = 2^(-14/9) = 0.3402
    lamr = log_average_miss_rate(outcome, num_gt=4, num_images=10)
    assert lamr == pytest.approx(2 ** (-14 / 9)) and round(lamr, 4) == 0.3402


def test_edge_cases():
    assert log_average_miss_rate(np.array([], int), 3, 5) == 1.0  # no detection: all missed
    assert math.isnan(log_average_miss_rate(np.array([FP]), 0, 5))  # no people
    # Every person found before any false positive: miss 0 everywhere, floored at 1e-10.
    assert log_average_miss_rate(np.array([TP, TP, FP]), 2, 1) == pytest.approx(1e-10)
    # A false positive on the first image of one: FPPI 1 at once, nothing found below it.
    np.testing.assert_allclose(miss_rate_at_fppi(np.array([FP, TP]), 1, 1)[:8], 1.0)
    assert miss_rate_at_fppi(np.array([FP, TP]), 1, 1)[8] == 0.0


def _frames():
    """The worked example as matched frames: 10 images, one person each in images 0-3, the
    detections' scores in the ranked order above (image 4 has an ignored person)."""
    box = [0, 0, 10, 20]
    miss_box = [50, 50, 60, 70]
    images = []
    for i in range(10):
        gt = [box] if i < 4 else ([box] if i == 4 else [])
        ignore = [i == 4] if gt else []
        images.append(dict(det=[], scores=[], gt=gt, ignore=ignore,
                           cond="day" if i < 5 else "night"))
    ranked = [(0, box), (1, box), (5, miss_box), (4, box), (2, box), (6, miss_box),
              (7, miss_box), (8, miss_box), (9, miss_box)]
    for rank, (i, b) in enumerate(ranked):
        images[i]["det"].append(b)
        images[i]["scores"].append(1.0 - 0.1 * rank)
    return [ImageResult(np.asarray(im["det"], float).reshape(-1, 4),
                        np.asarray(im["scores"], float),
                        np.asarray(im["gt"], float).reshape(-1, 4),
                        np.asarray(im["ignore"], bool), im["cond"]) for im in images]


def test_lamr_in_every_result_and_by_condition():
    r = average_precision(_frames(), 0.5)
    assert r.lamr == pytest.approx(2 ** (-14 / 9))
    assert r.as_json()["lamr"] == pytest.approx(2 ** (-14 / 9))
    table = evaluate_by_condition(_frames(), 0.5, conditions=["day", "night"])
    # day: images 0-4, 4 people, 3 found, no false positives: miss 0.25 everywhere.
    assert table["day"].lamr == pytest.approx(0.25)
    assert math.isnan(table["night"].lamr)  # no people at night
    report = {"methods": {"m": {"iou_0.5": {k: v.as_json() for k, v in table.items()}}}}
    text = format_lamr_report(report)
    assert "log-average miss rate at IoU 0.5" in text
    assert text.splitlines()[-1].split() == ["m", "34.0", "25.0", "n/a"]
