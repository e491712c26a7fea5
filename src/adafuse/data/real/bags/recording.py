"""An RGB-D recording: `open_recording` chooses and checks the colour and depth topics, indexes
and pairs them and sets up depth registration; `Recording` holds the frames (`FrameRef`) and
decodes them one at a time.

Streaming: one pass over the two topics reads only the headers (stamps, encodings, sizes,
frame ids); the images are decoded during a second pass, frame by frame (`Recording.read`);
only the messages read ahead of the frame being processed are held (the recorder's log order
and the stamp order differ by a few messages), never the bag.

Errors (`AdafuseError`, one line naming the file and the topic): a bag that does not exist,
is of an unknown format or cannot be read (truncated), a topic that is not in the bag (the
message lists the image topics there are), an unsupported encoding, stamps out of order, and
no pair within the tolerance (with the nearest distance found).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from adafuse.core.errors import AdafuseError
from adafuse.data.real.bags.decoding import decode_color, decode_depth, encoding_problem
from adafuse.data.real.bags.indexing import TopicIndex, index_topics
from adafuse.data.real.bags.pairing import DEFAULT_TOLERANCE_S, Pairing, pair_stamps
from adafuse.data.real.bags.reading import CAMERA_INFO, Bag, choose_topics, seconds
from adafuse.data.real.bags.registration import CameraModel, DepthRegistration, check_registered

__all__ = ["FrameRef", "Recording", "open_recording"]


@dataclass(frozen=True)
class FrameRef:
    """One frame of a recording: which message of each topic it holds.

    Attributes:
        index: 0-based position in the recording's frames (stamp order).
        messages: sensor -> the message's index in its topic (only sensors it has).
        stamps_ns: sensor -> header stamp; log_ns: sensor -> the recorder's time.
    """

    index: int
    messages: dict[str, int]
    stamps_ns: dict[str, int]
    log_ns: dict[str, int]

    @property
    def stamp_ns(self) -> int:
        """The frame's stamp: the colour message's, else the depth message's."""
        return self.stamps_ns.get("rgb", self.stamps_ns.get("depth", 0))

    def record(self) -> dict[str, Any]:
        """The bag fields of a frame's JSON record."""
        rec: dict[str, Any] = {"stamp_ns": self.stamp_ns,
                               "stamps_ns": dict(self.stamps_ns),
                               "bag_time_ns": self.log_ns.get("rgb", self.log_ns.get("depth")),
                               "messages": dict(self.messages)}
        if len(self.stamps_ns) == 2:
            rec["pair_offset_ms"] = round(
                (self.stamps_ns["depth"] - self.stamps_ns["rgb"]) / 1e6, 3)
        return rec


class _Stream:
    """The second pass: messages handed out by (topic, index) in the order frames ask for them;
    messages read ahead are held until asked for, others are skipped; asking for an earlier
    message starts the pass again (a resumed run draws its first frames again)."""

    def __init__(self, bag: Bag, topics: list[str], wanted: dict[str, set[int]]) -> None:
        self.bag, self.topics, self.wanted = bag, topics, wanted
        self._restart()

    def _restart(self) -> None:
        self.it = self.bag.raw_messages(self.topics)
        self.next_index = dict.fromkeys(self.topics, 0)
        self.held: dict[tuple[str, int], tuple[bytes, str]] = {}

    def get(self, topic: str, index: int) -> Any:
        key = (topic, index)
        if key not in self.held and index < self.next_index[topic]:
            self._restart()
        while key not in self.held:
            try:
                t, _, raw, msgtype = next(self.it)
            except StopIteration:
                raise AdafuseError(f"{self.bag.path}: {topic}: message {index} not found on "
                                   "the second pass (did the bag change?)") from None
            k = self.next_index[t]
            self.next_index[t] = k + 1
            if k in self.wanted[t]:
                self.held[(t, k)] = (bytes(raw), msgtype)
        raw, msgtype = self.held.pop(key)
        return self.bag.deserialize(raw, msgtype, topic)


class Recording:
    """An RGB-D recording opened by `open_recording`: the chosen topics, their index, the
    pairing and the frames; `read` decodes one frame. Use as a context manager (closes the
    bag)."""

    def __init__(self, *, bag: Bag, topics: dict[str, str | None],
                 index: dict[str, TopicIndex], pairing: Pairing, tolerance_ns: int,
                 registration: DepthRegistration | None, notes: list[str]) -> None:
        self.bag, self.path = bag, bag.path
        self.topics, self.index, self.pairing = topics, index, pairing
        self.tolerance_ns, self.registration, self.notes = tolerance_ns, registration, notes
        names = {s: t for s, t in topics.items() if t is not None}
        self.frames: list[FrameRef] = []
        for k, pair in enumerate(pairing.pairs):
            msgs = {s: i for s, i in zip(("rgb", "depth"), pair, strict=True) if i is not None}
            self.frames.append(FrameRef(
                index=k, messages=msgs,
                stamps_ns={s: index[names[s]].stamps[i] for s, i in msgs.items()},
                log_ns={s: index[names[s]].log_times[i] for s, i in msgs.items()}))
        wanted = {t: set() for t in names.values()}
        for f in self.frames:
            for s, i in f.messages.items():
                wanted[names[s]].add(i)
        self._stream = _Stream(bag, list(names.values()), wanted)
        self.frame_ids = {s: index[t].frame_ids.most_common(1)[0][0] if index[t].frame_ids
                          else "" for s, t in names.items()}

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.bag.close()

    @property
    def sensors(self) -> tuple[str, ...]:
        return tuple(s for s in ("rgb", "depth") if self.topics.get(s) is not None)

    def where(self, sensor: str, index: int) -> str:
        return f"{self.path}: {self.topics[sensor]} message {index}"

    def read(self, frame: FrameRef) -> tuple[dict[str, np.ndarray | None], dict[str, str]]:
        """The frame's images ({"rgb": (H, W, 3) uint8 BGR, "depth": (H, W) uint16 mm}, None
        where the frame has no message) and, per sensor, why a message could not be decoded
        (its image is None then)."""
        images: dict[str, np.ndarray | None] = dict.fromkeys(self.sensors)
        problems: dict[str, str] = {}
        for sensor, i in frame.messages.items():
            where = self.where(sensor, i)
            try:
                msg = self._stream.get(self.topics[sensor], i)
                if sensor == "rgb":
                    images[sensor] = decode_color(msg, where=where)
                else:
                    depth = decode_depth(msg, where=where)
                    images[sensor] = depth if self.registration is None else \
                        self.registration(depth)
            except AdafuseError as exc:
                problems[sensor] = str(exc)
        return images, problems


def _info_camera(bag: Bag, topic: str, role: str) -> CameraModel:
    bag.require(topic, (CAMERA_INFO,), role)
    msg = bag.first(topic)
    if msg is None:
        raise AdafuseError(f"{bag.path}: {topic}: no camera_info message")
    return CameraModel.from_info(msg, where=f"{bag.path}: {topic}")


def open_recording(path: str | Path, *, rgb_topic: str | None = None,
                   depth_topic: str | None = None,
                   tolerance_s: float = DEFAULT_TOLERANCE_S,
                   rgb_info_topic: str | None = None, depth_info_topic: str | None = None,
                   progress: bool = True,
                   warn: Callable[[str], None] | None = None) -> Recording:
    """Open a bag as an RGB-D recording (module docstring; `pairing` and `registration` say
    how those steps work): choose and check the topics, index them, check encodings and stamp
    order, pair, and set up depth registration.

    Args:
        rgb_topic, depth_topic: the image topics (None: chosen where unambiguous).
        tolerance_s: the largest |depth stamp - colour stamp| of a pair, seconds.
        rgb_info_topic, depth_info_topic: camera_info topics; both given: depth is
            reprojected into the colour camera.
        warn: called once with each warning (a frame_id mismatch without info topics).

    Raises AdafuseError (module docstring); the bag is closed then.
    """
    if not tolerance_s > 0:
        raise AdafuseError(f"the pairing tolerance must be positive, got {tolerance_s} s")
    if (rgb_info_topic is None) != (depth_info_topic is None):
        raise AdafuseError("--rgb-info-topic and --depth-info-topic go together (both "
                           "cameras' calibrations are needed to reproject depth)")
    bag = Bag(path=path)
    try:
        rgb, depth = choose_topics(bag, rgb_topic=rgb_topic, depth_topic=depth_topic)
        topics = {"rgb": rgb, "depth": depth}
        names = [t for t in (rgb, depth) if t is not None]
        if rgb == depth:
            raise AdafuseError(f"{bag.path}: {rgb} given as both the colour and the depth "
                               "topic")
        index = index_topics(bag, names, progress=progress)
        _check_index(bag, topics, index)
        tolerance_ns = int(round(tolerance_s * 1e9))
        pairing = pair_stamps(np.array(index[rgb].stamps if rgb else [], np.int64),
                              np.array(index[depth].stamps if depth else [], np.int64),
                              tolerance_ns=tolerance_ns)
        if rgb and depth and not pairing.paired:
            near = ("" if pairing.nearest_ns is None
                    else f" (the nearest are {pairing.nearest_ns / 1e6:.1f} ms apart)")
            raise AdafuseError(f"{bag.path}: no {rgb} message has a {depth} message within "
                               f"{tolerance_s * 1e3:.1f} ms{near}; pass a larger "
                               "--pair-tolerance, or check the topics")
        notes: list[str] = []
        registration = None
        if rgb_info_topic is not None and depth_info_topic is not None and rgb and depth:
            registration = DepthRegistration(
                depth=_info_camera(bag, depth_info_topic, "depth camera_info topic"),
                color=_info_camera(bag, rgb_info_topic, "colour camera_info topic"))
            notes.append(f"depth reprojected into the colour camera ({depth_info_topic} -> "
                         f"{rgb_info_topic}; optical centres taken to coincide)")
        elif rgb and depth:
            check_registered(bag, topics, index, warn)
        return Recording(bag=bag, topics=topics, index=index, pairing=pairing,
                         tolerance_ns=tolerance_ns, registration=registration, notes=notes)
    except BaseException:
        bag.close()
        raise


def _check_index(bag: Bag, topics: dict[str, str | None], index: dict[str, TopicIndex]
                 ) -> None:
    for sensor, topic in topics.items():
        if topic is None:
            continue
        ix = index[topic]
        if not ix.stamps:
            raise AdafuseError(f"{bag.path}: {topic}: no messages")
        if ix.out_of_order:
            k, stamp, prev = ix.out_of_order[0]
            raise AdafuseError(f"{bag.path}: {topic}: header stamps out of order at message {k} "
                               f"({seconds(stamp)} after {seconds(prev)}; "
                               f"{len(ix.out_of_order)} such message(s))")
        for enc in ix.encodings:
            problem = encoding_problem(enc, sensor)
            if problem:
                raise AdafuseError(f"{bag.path}: {topic}: {problem}")
