"""Colour and depth messages paired by their header stamps (the capture time, not the time the
recorder logged them): the globally nearest pairs first, each message in at most one pair, a
pair only within ``tolerance`` (default 1/60 s, half a frame at 30 Hz). A message without a
partner is a frame with the other sensor missing. Frames are ordered by stamp (the colour
stamp where there is one). Each topic's stamps must not decrease in the order the bag holds
the messages: a recording whose stamps jump back is refused by `open_recording` (one line
naming the file, the topic and the message).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["DEFAULT_TOLERANCE_S", "Pairing", "pair_stamps"]

DEFAULT_TOLERANCE_S = 1.0 / 60.0


@dataclass
class Pairing:
    """Messages of two topics paired by stamp.

    Attributes:
        pairs: (rgb index or None, depth index or None) per frame, in stamp order (the colour
            stamp where the frame has one); indices count each topic's messages from 0.
        offsets_ns: depth stamp - rgb stamp of each pair (ns).
        nearest_ns: the smallest |depth stamp - rgb stamp| over all messages (None where a
            topic has no messages): what the tolerance would have to be for one pair.
    """

    pairs: list[tuple[int | None, int | None]]
    offsets_ns: np.ndarray
    nearest_ns: int | None

    @property
    def paired(self) -> int:
        return int(len(self.offsets_ns))

    def only(self, which: int) -> int:
        """Frames that have only the rgb (0) or only the depth (1) message."""
        return sum(p[which] is not None and p[1 - which] is None for p in self.pairs)


def pair_stamps(rgb: np.ndarray, depth: np.ndarray, *, tolerance_ns: int) -> Pairing:
    """Pair two non-decreasing (N,) and (M,) int64 stamp arrays (ns): candidates are each
    message's two neighbours in the other topic; the nearest candidates are taken first, each
    message in one pair at most, none further apart than ``tolerance_ns``."""
    rgb, depth = np.asarray(rgb, np.int64), np.asarray(depth, np.int64)
    candidates: set[tuple[int, int]] = set()
    nearest: int | None = None
    for a, b, flip in ((rgb, depth, False), (depth, rgb, True)):
        if not len(a) or not len(b):
            continue
        pos = np.searchsorted(b, a)
        for off in (-1, 0):
            j = np.clip(pos + off, 0, len(b) - 1)
            dist = np.abs(b[j] - a)
            nearest = int(dist.min()) if nearest is None else min(nearest, int(dist.min()))
            for i in np.flatnonzero(dist <= tolerance_ns):
                candidates.add((int(j[i]), int(i)) if flip else (int(i), int(j[i])))
    taken_r: set[int] = set()
    taken_d: set[int] = set()
    chosen: dict[int, int] = {}
    for i, j in sorted(candidates, key=lambda ij: (abs(int(depth[ij[1]] - rgb[ij[0]])), ij)):
        if i not in taken_r and j not in taken_d:
            taken_r.add(i)
            taken_d.add(j)
            chosen[i] = j
    frames: list[tuple[int, int | None, int | None]] = [
        (int(rgb[i]), i, chosen.get(i)) for i in range(len(rgb))]
    frames += [(int(depth[j]), None, j) for j in range(len(depth)) if j not in taken_d]
    frames.sort(key=lambda f: (f[0], f[1] is None))
    offsets = np.array([depth[j] - rgb[i] for i, j in sorted(chosen.items())], np.int64)
    return Pairing(pairs=[(i, j) for _, i, j in frames], offsets_ns=offsets, nearest_ns=nearest)
