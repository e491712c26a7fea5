"""The first pass over a bag's image topics: the headers only (stamps, the recorder's times,
encodings, frame ids, sizes), one `TopicIndex` a topic. The images themselves are decoded
later, frame by frame (`adafuse.data.real.bags.recording`); a compressed topic's first message
is decoded here for its size, which its header does not hold.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from tqdm import tqdm

from adafuse.core.errors import AdafuseError
from adafuse.data.real.bags.decoding import (
    decode_color,
    decode_depth,
    encoding_of,
    sensor_of_encoding,
)
from adafuse.data.real.bags.reading import Bag, stamp_ns

__all__ = ["TopicIndex", "index_topics"]


@dataclass
class TopicIndex:
    """What the first pass learns of one image topic (message order of the bag).

    Attributes:
        stamps: (N,) int64 header stamps, ns; log_times: (N,) int64 recorder times, ns.
        encodings, frame_ids, sizes ("WxH"; raw images, and a compressed topic's first
            message): counts over the messages.
        out_of_order: (message index, stamp, previous stamp) where a stamp decreased.
    """

    topic: str
    msgtype: str
    stamps: list[int] = field(default_factory=list)
    log_times: list[int] = field(default_factory=list)
    encodings: Counter = field(default_factory=Counter)
    frame_ids: Counter = field(default_factory=Counter)
    sizes: Counter = field(default_factory=Counter)
    out_of_order: list[tuple[int, int, int]] = field(default_factory=list)


def index_topics(bag: Bag, topics: list[str], *, progress: bool, first_size: bool = True
                 ) -> dict[str, TopicIndex]:
    """One pass over the messages of ``topics`` (headers only): a `TopicIndex` each."""
    index = {t: TopicIndex(topic=t, msgtype=bag.topics[t].msgtype) for t in topics}
    total = sum(bag.topics[t].count for t in topics)
    bar = tqdm(total=total, desc="index bag", unit="msg", disable=not progress,
               mininterval=0.5)
    try:
        for topic, log_ns, msg in bag.messages(topics):
            ix = index[topic]
            stamp = stamp_ns(msg)
            if ix.stamps and stamp < ix.stamps[-1]:
                ix.out_of_order.append((len(ix.stamps), stamp, ix.stamps[-1]))
            ix.stamps.append(stamp)
            ix.log_times.append(log_ns)
            ix.encodings[encoding_of(msg)] += 1
            ix.frame_ids[str(msg.header.frame_id)] += 1
            if not hasattr(msg, "format"):
                ix.sizes[f"{msg.width}x{msg.height}"] += 1
            elif first_size and not ix.sizes:
                img = _try_decode(msg, bag, topic, len(ix.stamps) - 1)
                if img is not None:
                    ix.sizes[f"{img.shape[1]}x{img.shape[0]}"] += 1
            bar.update()
    finally:
        bar.close()
    return index


def _try_decode(msg: Any, bag: Bag, topic: str, k: int) -> np.ndarray | None:
    where = f"{bag.path}: {topic} message {k}"
    try:
        sensor = sensor_of_encoding(msg)
        return decode_depth(msg, where=where) if sensor == "depth" else \
            decode_color(msg, where=where)
    except AdafuseError:
        return None
