"""``adafuse check-data`` on a bag: `check_bag` summarises a recording (topics, types, counts,
rates, each image topic's encodings, sizes and frame ids, the pairing) and collects its
problems without stopping at them; `BagCheck` holds and formats what it found.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from adafuse.core.errors import AdafuseError
from adafuse.data.real.bags.decoding import encoding_problem
from adafuse.data.real.bags.indexing import TopicIndex, index_topics
from adafuse.data.real.bags.pairing import DEFAULT_TOLERANCE_S, Pairing, pair_stamps
from adafuse.data.real.bags.reading import Bag, TopicInfo, choose_topics, seconds
from adafuse.data.real.bags.registration import check_registered

__all__ = ["BagCheck", "check_bag"]


@dataclass
class BagCheck:
    """What `check_bag` found: every topic, the image topics' index, the pairing and the
    problems (one line each, naming the file and topic)."""

    path: Path
    storage: str
    duration_s: float
    topics: list[TopicInfo]
    index: dict[str, TopicIndex]
    chosen: dict[str, str | None]
    tolerance_s: float
    pairing: Pairing | None
    problems: list[str]
    notes: list[str]

    @property
    def ok(self) -> bool:
        return not self.problems

    def format(self, max_problems: int = 20) -> str:
        lines = [f"{self.path}: {self.storage}, {self.duration_s:.2f} s, "
                 f"{len(self.topics)} topic(s)"]
        lines.append("  topics:")
        for t in self.topics:
            lines.append(f"    {t.topic}  {t.msgtype}  {t.count} msgs"
                         + (f"  {t.count / self.duration_s:.1f} Hz on average"
                            if self.duration_s > 0 else ""))
        for topic, ix in self.index.items():
            # The median stamp period: dropped messages and jitter do not move it.
            dt = np.diff(np.sort(np.array(ix.stamps, np.int64)))
            rate = (f"{1e9 / np.median(dt):.1f} Hz by stamp (median period)"
                    if len(dt) and np.median(dt) > 0 else "rate n/a")
            role = next((s for s, t in self.chosen.items() if t == topic), None)
            lines.append(f"  {topic}" + (f" [{role}]" if role else "") + f": {rate}; "
                         + "encodings " + ", ".join(f"{e} ({n})" for e, n in ix.encodings.items())
                         + "; sizes " + (", ".join(f"{s} ({n})" for s, n in ix.sizes.items())
                                         or "n/a")
                         + "; frame_id " + ", ".join(repr(f) for f in ix.frame_ids))
        if self.pairing is not None:
            p = self.pairing
            off = np.abs(p.offsets_ns) / 1e6
            stats = (f"; |offset| median {np.median(off):.2f} ms, max {off.max():.2f} ms"
                     if len(off) else "")
            lines.append(f"  pairing (tolerance {self.tolerance_s * 1e3:.1f} ms): {p.paired} "
                         f"pairs, {p.only(0)} rgb without depth, {p.only(1)} depth without "
                         f"rgb{stats}")
        for note in self.notes:
            lines.append(f"  note: {note}")
        if self.problems:
            lines.append(f"  problems: {len(self.problems)}")
            lines += [f"    {m}" for m in self.problems[:max_problems]]
            if len(self.problems) > max_problems:
                lines.append(f"    ... and {len(self.problems) - max_problems} more")
        else:
            lines.append("  problems: none")
        return "\n".join(lines)


def check_bag(path: str | Path, *, rgb_topic: str | None = None,
              depth_topic: str | None = None, tolerance_s: float = DEFAULT_TOLERANCE_S,
              progress: bool = True) -> BagCheck:
    """Summarise a bag and collect its problems without stopping at them: topics, types,
    counts, rates, each image topic's encodings, sizes and frame ids, the pairing of the
    colour and depth topics (chosen as `open_recording` does, where it can), stamps out of
    order, unsupported encodings, unpaired messages. AdafuseError only where the bag cannot be
    read at all (or a given topic is not in it)."""
    problems: list[str] = []
    notes: list[str] = []
    with Bag(path=path) as bag:
        image_topics = [t.topic for t in bag.image_topics() if t.count]
        try:
            rgb, depth = choose_topics(bag, rgb_topic=rgb_topic, depth_topic=depth_topic)
        except AdafuseError as exc:
            if rgb_topic is not None or depth_topic is not None:
                raise
            problems.append(str(exc))
            rgb = depth = None
        chosen = {"rgb": rgb, "depth": depth}
        index = index_topics(bag, image_topics, progress=progress)
        for sensor, topic in chosen.items():
            if topic is None:
                continue
            ix = index[topic]
            for k, stamp, prev in ix.out_of_order[:3]:
                problems.append(f"{bag.path}: {topic}: header stamps out of order at message "
                                f"{k} ({seconds(stamp)} after {seconds(prev)})")
            for enc in ix.encodings:
                problem = encoding_problem(enc, sensor)
                if problem:
                    problems.append(f"{bag.path}: {topic}: {problem}")
            gaps = _dropped(np.array(ix.stamps, np.int64))
            if gaps:
                notes.append(f"{topic}: {gaps} gap(s) longer than 1.5 frame periods (dropped "
                             "messages?)")
        pairing = None
        if rgb and depth:
            pairing = pair_stamps(np.sort(np.array(index[rgb].stamps, np.int64)),
                                  np.sort(np.array(index[depth].stamps, np.int64)),
                                  tolerance_ns=int(round(tolerance_s * 1e9)))
            if not pairing.paired:
                near = ("" if pairing.nearest_ns is None
                        else f" (nearest {pairing.nearest_ns / 1e6:.1f} ms)")
                problems.append(f"{bag.path}: no {rgb} message has a {depth} message within "
                                f"{tolerance_s * 1e3:.1f} ms{near}")
            _check_registered_problems(bag, chosen, index, problems, notes)
        elif rgb or depth:
            notes.append(f"only a {'colour' if rgb else 'depth'} topic: frames run without "
                         f"{'depth' if rgb else 'colour'}")
        storage = {".bag": "ROS 1 bag", ".mcap": "ROS 2 bag (mcap)",
                   ".db3": "ROS 2 bag (sqlite3)"}.get(bag.path.suffix.lower(), "ROS 2 bag")
        duration = bag.reader.duration / 1e9 if bag.reader.message_count else 0.0
        return BagCheck(path=bag.path, storage=storage, duration_s=duration,
                        topics=sorted(bag.topics.values(), key=lambda t: t.topic),
                        index=index, chosen=chosen, tolerance_s=tolerance_s,
                        pairing=pairing, problems=problems, notes=notes)


def _dropped(stamps: np.ndarray) -> int:
    if len(stamps) < 3:
        return 0
    dt = np.diff(np.sort(stamps))
    period = np.median(dt)
    return int(np.sum(dt > 1.5 * period)) if period > 0 else 0


def _check_registered_problems(bag: Bag, chosen: dict[str, str | None],
                               index: dict[str, TopicIndex], problems: list[str],
                               notes: list[str]) -> None:
    try:
        check_registered(bag, chosen, index, notes.append)
    except AdafuseError as exc:
        problems.append(str(exc))
