"""The log-average miss rate of pedestrian benchmarks (Caltech, KAIST, LLVIP): the miss rate at
given false-positives-per-image values (`miss_rate_at_fppi`) and its average in log space
(`log_average_miss_rate`), reported as ``lamr`` by `adafuse.engine.metrics.summarize`. The
detections' outcomes are `adafuse.engine.matching`'s.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from adafuse.engine.matching import FALSE_POSITIVE, IGNORED, TRUE_POSITIVE

__all__ = ["LAMR_FPPI", "log_average_miss_rate", "miss_rate_at_fppi"]

# The Caltech toolbox's reference FPPI points of the log-average miss rate: 10^(-2:0.25:0),
# nine values; computed as 10^(k/4) so that the ends are exactly 0.01 and 1.
LAMR_FPPI = tuple(10.0 ** (k / 4.0) for k in range(-8, 1))
# Miss rates are floored here before the logarithm (the toolbox's), so a perfect point does
# not make the average log -inf.
_LAMR_FLOOR = 1e-10


def miss_rate_at_fppi(outcome: np.ndarray, num_gt: int, num_images: int,
                      fppi: Sequence[float] = LAMR_FPPI) -> np.ndarray:
    """(F,) miss rate at each false-positives-per-image value of ``fppi``.

    ``outcome``: (D,) the detections' outcomes (`Matching`: 1 TP, 0 FP, -1 ignored, which are
    dropped) in decreasing score order. After the k-th counted detection, FPPI(k) = FP(k) /
    ``num_images`` and recall R(k) = TP(k) / ``num_gt``; the miss rate at a reference f is
    1 - R at the last point with FPPI(k) <= f, and 1 where even the first false positive is
    beyond f before any true positive (the curve starts at recall 0, FPPI -inf: the Caltech
    toolbox's ``bbGt('compRoc')``). NaN throughout without people or images.
    """
    f = np.asarray(fppi, np.float64)
    if num_gt <= 0 or num_images <= 0:
        return np.full(f.shape, math.nan)
    out = np.asarray(outcome)
    out = out[out != IGNORED]
    tp = np.concatenate(([0.0], np.cumsum(out == TRUE_POSITIVE, dtype=np.float64)))
    fp = np.concatenate(([-np.inf], np.cumsum(out == FALSE_POSITIVE, dtype=np.float64)))
    # fp is non-decreasing, so the last point at or below f is found by bisection.
    last = np.searchsorted(fp / num_images, f, side="right") - 1
    return 1.0 - tp[last] / num_gt


def log_average_miss_rate(outcome: np.ndarray, num_gt: int, num_images: int,
                          fppi: Sequence[float] = LAMR_FPPI) -> float:
    """The log-average miss rate: exp(mean(log(max(1e-10, m_i)))) over the miss rates m_i of
    `miss_rate_at_fppi` at ``fppi`` (by default `LAMR_FPPI`, 1e-2 .. 1e0), the Caltech
    toolbox's definition that KAIST and LLVIP results report (docs/evaluation.md has a worked
    example). 1.0 without any detection; NaN without people or images."""
    miss = miss_rate_at_fppi(outcome, num_gt, num_images, fppi)
    if np.isnan(miss).any():
        return math.nan
    return float(np.exp(np.mean(np.log(np.maximum(_LAMR_FLOOR, miss)))))

