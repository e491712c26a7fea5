"""Opening a bag: `Bag` wraps rosbags' reader (the topics, the messages in the bag's order,
every reading error turned into one `AdafuseError` naming the file); `is_bag` tells a bag from
a dataset folder; `choose_topics` picks the colour and depth topics where they are not given.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from adafuse.core.errors import AdafuseError
from adafuse.data.real.bags.decoding import sensor_of_encoding

__all__ = ["BAG_SUFFIXES", "CAMERA_INFO", "COMPRESSED", "IMAGE", "IMAGE_TYPES", "Bag",
           "TopicInfo", "choose_topics", "is_bag", "seconds", "stamp_ns"]

BAG_SUFFIXES = (".bag", ".db3", ".mcap")
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
IMAGE_TYPES = (IMAGE, COMPRESSED)


def is_bag(path: str | Path) -> bool:
    """Whether ``path`` names a bag: a ``.bag``, ``.db3`` or ``.mcap`` file (existing or not),
    or a folder holding a ROS 2 ``metadata.yaml``."""
    p = Path(path)
    return p.suffix.lower() in BAG_SUFFIXES or (p / "metadata.yaml").is_file()


def _default_typestore() -> Any:
    # Message definitions are embedded in ROS 1 bags, mcap files and recent sqlite3 bags; an
    # older sqlite3 bag has none and is read with the standard ROS 2 (Humble) messages.
    # rosbags (a dependency, not an extra) is imported only where a bag is opened: its 0.2 s
    # of imports stay out of the commands that read no bag.
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def stamp_ns(msg: Any) -> int:
    """A message's ``header.stamp`` in nanoseconds."""
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def seconds(ns: int) -> str:
    """A stamp in nanoseconds as seconds for a message (``1.000000 s``)."""
    return f"{ns / 1e9:.6f} s"


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a bag: name, message type, message count."""

    topic: str
    msgtype: str
    count: int

    def describe(self) -> str:
        return f"{self.topic} ({self.msgtype}, {self.count} messages)"


class Bag:
    """An open bag (use as a context manager): its topics and messages, every reading error
    turned into an `AdafuseError` naming the file.

    Args:
        path: a ROS 1 ``.bag`` file, a ROS 2 bag folder (``metadata.yaml``), or a ROS 2
            ``.db3`` or ``.mcap`` file.
    """

    def __init__(self, *, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise AdafuseError(f"{self.path}: no such bag (a ROS 1 .bag file, a ROS 2 bag "
                               "folder, or its .db3 or .mcap file)")
        if not is_bag(self.path):
            raise AdafuseError(f"{self.path}: not a bag: a ROS 1 .bag file, a ROS 2 bag folder "
                               "(with metadata.yaml) or a .db3 or .mcap file")
        from rosbags.highlevel import AnyReader  # imported here: see _default_typestore

        try:
            self.reader = AnyReader([self.path], default_typestore=_default_typestore())
            self.reader.open()
        except Exception as exc:  # rosbags, sqlite, lz4 and struct errors alike
            raise AdafuseError(f"{self.path}: cannot read the bag ({_why(exc)}); is it "
                               "truncated, or not a bag?") from None
        self.topics: dict[str, TopicInfo] = {}
        for con in self.reader.connections:
            old = self.topics.get(con.topic)
            self.topics[con.topic] = TopicInfo(
                topic=con.topic, msgtype=con.msgtype,
                count=con.msgcount + (old.count if old is not None else 0))

    def __enter__(self) -> Bag:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if getattr(self, "reader", None) is not None:
            self.reader.close()
            self.reader = None

    def image_topics(self) -> list[TopicInfo]:
        return [t for t in self.topics.values() if t.msgtype in IMAGE_TYPES]

    def listing(self) -> str:
        """The image topics (or, where there are none, every topic) for an error message."""
        shown = self.image_topics() or list(self.topics.values())
        what = "image topics" if self.image_topics() else "topics (none of them images)"
        return f"its {what}: " + ("; ".join(t.describe() for t in shown) or "none")

    def require(self, topic: str, types: tuple[str, ...], role: str) -> TopicInfo:
        """The topic's info; AdafuseError naming the bag and listing its topics if it is not
        there or not of one of ``types``."""
        info = self.topics.get(topic)
        if info is None:
            raise AdafuseError(f"{self.path}: no topic {topic!r} ({role}); {self.listing()}")
        if info.msgtype not in types:
            raise AdafuseError(f"{self.path}: {topic}: {info.msgtype} messages, the {role} "
                               f"must be {' or '.join(types)}; {self.listing()}")
        return info

    def messages(self, topics: Iterable[str]) -> Iterator[tuple[str, int, Any]]:
        """(topic, log time ns, deserialized message) of ``topics`` in the bag's order."""
        for topic, log_ns, raw, msgtype in self.raw_messages(topics):
            yield topic, log_ns, self.deserialize(raw, msgtype, topic)

    def raw_messages(self, topics: Iterable[str]) -> Iterator[tuple[str, int, bytes, str]]:
        """(topic, log time ns, serialized bytes, message type) of ``topics`` in bag order."""
        wanted = set(topics)
        cons = [c for c in self.reader.connections if c.topic in wanted]
        it = self.reader.messages(connections=cons)
        while True:
            try:
                con, log_ns, raw = next(it)
            except StopIteration:
                return
            except Exception as exc:
                raise AdafuseError(f"{self.path}: cannot read the bag's messages of "
                                   f"{', '.join(sorted(wanted))} ({_why(exc)}); is the bag "
                                   "truncated?") from None
            yield con.topic, int(log_ns), raw, con.msgtype

    def deserialize(self, raw: bytes, msgtype: str, topic: str) -> Any:
        try:
            return self.reader.deserialize(raw, msgtype)
        except Exception as exc:
            raise AdafuseError(f"{self.path}: {topic}: a {msgtype} message cannot be decoded "
                               f"({_why(exc)})") from None

    def first(self, topic: str) -> Any | None:
        """The topic's first message, or None where it has none."""
        for _, _, msg in self.messages([topic]):
            return msg
        return None


def _why(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) < 200 else text[:197] + "..."


def choose_topics(bag: Bag, *, rgb_topic: str | None, depth_topic: str | None
                  ) -> tuple[str | None, str | None]:
    """The colour and depth topics: the given ones (checked to be in the bag and image
    topics), else the only image topic whose first message is of that sensor's encodings.
    AdafuseError listing the image topics where the choice is ambiguous or impossible."""
    if rgb_topic is not None:
        bag.require(rgb_topic, IMAGE_TYPES, "colour topic")
    if depth_topic is not None:
        bag.require(depth_topic, IMAGE_TYPES, "depth topic")
    if rgb_topic is not None and depth_topic is not None:
        return rgb_topic, depth_topic
    by_sensor: dict[str, list[str]] = {"rgb": [], "depth": []}
    for info in bag.image_topics():
        if info.topic in (rgb_topic, depth_topic) or not info.count:
            continue
        first = bag.first(info.topic)
        sensor = sensor_of_encoding(first) if first is not None else None
        if sensor is not None:
            by_sensor[sensor].append(info.topic)
    chosen = {"rgb": rgb_topic, "depth": depth_topic}
    for sensor, option in (("rgb", "--rgb-topic"), ("depth", "--depth-topic")):
        if chosen[sensor] is not None:
            continue
        found = by_sensor[sensor]
        if len(found) > 1:
            raise AdafuseError(f"{bag.path}: {len(found)} {sensor} topics ({', '.join(found)}); "
                               f"choose one with {option}; {bag.listing()}")
        chosen[sensor] = found[0] if found else None
    if chosen["rgb"] is None and chosen["depth"] is None:
        raise AdafuseError(f"{bag.path}: no colour or depth image topic found; "
                           f"{bag.listing()}")
    return chosen["rgb"], chosen["depth"]
