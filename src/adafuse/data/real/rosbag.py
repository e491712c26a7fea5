"""Robot recordings: ROS 1 ``.bag`` files and ROS 2 bags (a bag folder, or its ``.db3`` or
``.mcap`` file) of an RGB-D camera, read with ``rosbags`` (no ROS installation needed).

What is read:

* the colour topic: ``sensor_msgs/msg/Image`` in ``rgb8``, ``bgr8``, ``rgba8``, ``bgra8`` or
  ``mono8`` (rows of ``step`` bytes, padding dropped), or ``sensor_msgs/msg/CompressedImage``
  (JPEG or PNG, decoded by OpenCV); every frame becomes (H, W, 3) uint8 BGR, OpenCV's order;
* the depth topic: ``Image`` in ``16UC1`` (or ``mono16``: millimetres, 0 = no reading) or
  ``32FC1`` (metres; NaN, infinities, values <= 0 and beyond 65.535 m = no reading), or a
  ``CompressedImage`` of ROS's ``compressed_depth_image_transport`` (``compressedDepth``: a
  12-byte header, then a 16-bit PNG of millimetres for 16UC1 or of quantised inverse depth
  for 32FC1, ``depth = A / (q - B)``, q = 0 no reading); every frame becomes (H, W) uint16
  millimetres, 0 = no reading, as the dataset's depth PNGs.

Pairing: messages are paired by their header stamps (the capture time, not the time the
recorder logged them): the globally nearest pairs first, each message in at most one pair, a
pair only within ``tolerance`` (default 1/60 s, half a frame at 30 Hz). A message without a
partner is a frame with the other sensor missing. Frames are ordered by stamp (the colour
stamp where there is one). Each topic's stamps must not decrease in the order the bag holds
the messages: a recording whose stamps jump back is refused (one line naming the file, the
topic and the message).

Streaming: one pass over the two topics reads only the headers (stamps, encodings, sizes,
frame ids); the images are decoded during a second pass, frame by frame (`Recording.read`);
only the messages read ahead of the frame being processed are held (the recorder's log order
and the stamp order differ by a few messages), never the bag.

Registration: depth is taken to be registered to the colour camera (the same pixels, as the
RGB-D drivers' ``aligned_depth_to_color`` / ``depth_registered`` topics are). Where the two
topics' ``frame_id`` differ, `open_recording` warns once; given both ``camera_info`` topics it
reprojects depth into the colour camera (`DepthRegistration`: pinhole cameras with their
plumb-bob distortion; the two optical centres are taken to coincide, since camera_info does not
hold the transform between the cameras).

Errors (`AdafuseError`, one line naming the file and the topic): a bag that does not exist,
is of an unknown format or cannot be read (truncated), a topic that is not in the bag (the
message lists the image topics there are), an unsupported encoding, stamps out of order, and
no pair within the tolerance (with the nearest distance found).
"""

from __future__ import annotations

import json
import os
import shutil
import struct
import tempfile
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from adafuse.core.errors import AdafuseError
from adafuse.data.real.problems import quiet_opencv
from adafuse.data.real.writer import CONFIG_NAME, check_output

__all__ = [
    "BAG_SUFFIXES",
    "COLOR_ENCODINGS",
    "DEFAULT_TOLERANCE_S",
    "DEPTH_ENCODINGS",
    "Bag",
    "BagCheck",
    "BagConvertSummary",
    "CameraModel",
    "DepthRegistration",
    "FrameRef",
    "Pairing",
    "Recording",
    "check_bag",
    "convert_bag",
    "decode_color",
    "decode_depth",
    "is_bag",
    "open_recording",
    "pair_stamps",
]

BAG_SUFFIXES = (".bag", ".db3", ".mcap")
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
IMAGE_TYPES = (IMAGE, COMPRESSED)
# encoding -> (channels, OpenCV conversion to BGR or None)
COLOR_ENCODINGS: dict[str, tuple[int, int | None]] = {
    "rgb8": (3, cv2.COLOR_RGB2BGR), "bgr8": (3, None), "rgba8": (4, cv2.COLOR_RGBA2BGR),
    "bgra8": (4, cv2.COLOR_BGRA2BGR), "mono8": (1, cv2.COLOR_GRAY2BGR)}
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
DEFAULT_TOLERANCE_S = 1.0 / 60.0
_COMPRESSED_DEPTH_HEADER = 12  # int32 format, float32 depthQuantA, float32 depthQuantB
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def is_bag(path: str | Path) -> bool:
    """Whether ``path`` names a bag: a ``.bag``, ``.db3`` or ``.mcap`` file (existing or not),
    or a folder holding a ROS 2 ``metadata.yaml``."""
    p = Path(path)
    return p.suffix.lower() in BAG_SUFFIXES or (p / "metadata.yaml").is_file()


def _default_typestore() -> Any:
    # Message definitions are embedded in ROS 1 bags, mcap files and recent sqlite3 bags; an
    # older sqlite3 bag has none and is read with the standard ROS 2 (Humble) messages.
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def stamp_ns(msg: Any) -> int:
    """A message's ``header.stamp`` in nanoseconds."""
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def _seconds(ns: int) -> str:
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
        from rosbags.highlevel import AnyReader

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


# -- image decoding --------------------------------------------------------------------------


def _compressed_kind(fmt: str) -> str:
    """``depth``, ``color`` or ``unsupported`` from a CompressedImage's ``format``."""
    f = fmt.lower()
    if "compresseddepth" in f:
        return "depth" if "rvl" not in f else "unsupported"
    if any(k in f for k in ("jpeg", "jpg", "png")) or not f.strip():
        return "color"
    return "unsupported"


def encoding_of(msg: Any) -> str:
    """The encoding an image message declares: ``Image.encoding`` or ``CompressedImage.format``
    (prefixed ``compressed: ``)."""
    return f"compressed: {msg.format}" if hasattr(msg, "format") else str(msg.encoding)


def sensor_of_encoding(msg: Any) -> str | None:
    """``rgb`` or ``depth`` for an encoding this module decodes as that sensor, else None."""
    if hasattr(msg, "format"):
        kind = _compressed_kind(str(msg.format))
        return {"color": "rgb", "depth": "depth"}.get(kind)
    if msg.encoding in COLOR_ENCODINGS:
        return "rgb"
    if msg.encoding in DEPTH_ENCODINGS:
        return "depth"
    return None


def _pixels(msg: Any, dtype: np.dtype, channels: int, where: str) -> np.ndarray:
    """(H, W[, C]) view of a raw Image's data: rows of ``step`` bytes, padding dropped."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    row = w * channels * dtype.itemsize
    data = np.asarray(msg.data, np.uint8)
    if step < row or data.size < step * h:
        raise AdafuseError(f"{where}: {w}x{h} {msg.encoding} needs {row} bytes a row and "
                           f"{step * h} in all, the message has step {step} and {data.size} "
                           "bytes")
    rows = data[:step * h].reshape(h, step)[:, :row]
    order = ">" if msg.is_bigendian else "<"
    img = np.ascontiguousarray(rows).view(dtype.newbyteorder(order))
    img = img.reshape((h, w, channels) if channels > 1 else (h, w))
    return img.astype(dtype.newbyteorder("="), copy=False)


def decode_color(msg: Any, *, where: str) -> np.ndarray:
    """(H, W, 3) uint8 BGR from a colour Image or CompressedImage message; AdafuseError
    naming ``where`` (bag, topic, message) for an unsupported encoding or undecodable data."""
    if hasattr(msg, "format"):
        if _compressed_kind(str(msg.format)) != "color":
            raise AdafuseError(f"{where}: unsupported compressed colour format "
                               f"{msg.format!r} (JPEG or PNG)")
        with quiet_opencv():
            img = cv2.imdecode(np.asarray(msg.data, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise AdafuseError(f"{where}: the compressed image ({msg.format}) cannot be "
                               "decoded")
        return img
    if msg.encoding not in COLOR_ENCODINGS:
        raise AdafuseError(f"{where}: unsupported colour encoding {msg.encoding!r} (supported: "
                           f"{', '.join(COLOR_ENCODINGS)})")
    channels, conversion = COLOR_ENCODINGS[msg.encoding]
    img = _pixels(msg, np.dtype(np.uint8), channels, where)
    return np.ascontiguousarray(img) if conversion is None else cv2.cvtColor(img, conversion)


def metres_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """(H, W) float metres -> uint16 millimetres; NaN, infinities, <= 0 and values beyond
    65.535 m (what 16 bits of millimetres hold) become 0, no reading."""
    mm = np.asarray(depth_m, np.float64) * 1000.0
    valid = np.isfinite(mm) & (mm > 0) & (mm <= 65535.0)
    return np.where(valid, np.rint(np.where(valid, mm, 0.0)), 0).astype(np.uint16)


def decode_depth(msg: Any, *, where: str) -> np.ndarray:
    """(H, W) uint16 millimetres (0 = no reading) from a depth Image (16UC1 / mono16 mm,
    32FC1 m) or a compressedDepth CompressedImage; AdafuseError naming ``where``."""
    if hasattr(msg, "format"):
        return _decode_compressed_depth(msg, where)
    if msg.encoding in ("16UC1", "mono16"):
        return np.ascontiguousarray(_pixels(msg, np.dtype(np.uint16), 1, where))
    if msg.encoding == "32FC1":
        return metres_to_mm(_pixels(msg, np.dtype(np.float32), 1, where))
    raise AdafuseError(f"{where}: unsupported depth encoding {msg.encoding!r} (supported: "
                       f"{', '.join(DEPTH_ENCODINGS)}, compressedDepth PNG)")


def _decode_compressed_depth(msg: Any, where: str) -> np.ndarray:
    fmt = str(msg.format)
    if _compressed_kind(fmt) != "depth":
        raise AdafuseError(f"{where}: unsupported compressed depth format {fmt!r} "
                           "(compressedDepth PNG of 16UC1 or 32FC1)")
    data = np.asarray(msg.data, np.uint8).tobytes()
    start = data.find(_PNG_SIGNATURE)
    if start < 0:
        raise AdafuseError(f"{where}: compressedDepth message without a PNG ({fmt})")
    with quiet_opencv():
        q = cv2.imdecode(np.frombuffer(data[start:], np.uint8), cv2.IMREAD_UNCHANGED)
    if q is None or q.ndim != 2 or q.dtype != np.uint16:
        raise AdafuseError(f"{where}: the compressedDepth PNG cannot be decoded as 16-bit "
                           "single-channel")
    if fmt.split(";")[0].strip().upper() != "32FC1":
        return q  # 16UC1: the PNG holds the millimetres themselves
    if start < _COMPRESSED_DEPTH_HEADER:
        raise AdafuseError(f"{where}: 32FC1 compressedDepth without its quantisation header")
    _, quant_a, quant_b = struct.unpack("<iff", data[start - _COMPRESSED_DEPTH_HEADER:start])
    with np.errstate(divide="ignore", invalid="ignore"):
        metres = np.where(q > 0, quant_a / (q.astype(np.float64) - quant_b), np.nan)
    return metres_to_mm(metres)


# -- registration ------------------------------------------------------------------------------


@dataclass(frozen=True)
class CameraModel:
    """A pinhole camera from ``sensor_msgs/CameraInfo``.

    Attributes:
        matrix: (3, 3) float64 K (fx 0 cx; 0 fy cy; 0 0 1), pixels.
        distortion: (N,) float64 plumb-bob coefficients (k1, k2, p1, p2, k3), empty = none.
        size: (W, H) pixels; frame_id: the optical frame.
    """

    matrix: np.ndarray
    distortion: np.ndarray
    size: tuple[int, int]
    frame_id: str

    @classmethod
    def from_info(cls, msg: Any, *, where: str) -> CameraModel:
        # ROS 2 spells the calibration k, d; ROS 1 K, D.
        k = np.asarray(getattr(msg, "k", getattr(msg, "K", None)), np.float64).reshape(3, 3)
        if k[0, 0] <= 0 or k[1, 1] <= 0:
            raise AdafuseError(f"{where}: camera_info has no calibration (K = {k.ravel()})")
        d = np.asarray(getattr(msg, "d", getattr(msg, "D", ())), np.float64).ravel()
        model = str(msg.distortion_model)
        if d.size and np.any(d) and model not in ("plumb_bob", "rational_polynomial"):
            raise AdafuseError(f"{where}: unsupported distortion model {model!r} (plumb_bob, "
                               "rational_polynomial)")
        return cls(matrix=k, distortion=d, size=(int(msg.width), int(msg.height)),
                   frame_id=str(msg.header.frame_id))


class DepthRegistration:
    """Reprojects depth images of one camera into another (the colour camera).

    The model: each depth pixel (u, v) with a reading z is the point z * r(u, v), where r is
    its ray through the depth camera (K_d, undistorted with D_d: ``cv2.undistortPoints``);
    the point is moved into the colour camera by ``rotation`` and ``translation`` (metres;
    identity and zero by default: the two optical centres coincide) and projected with K_c
    and D_c (``cv2.projectPoints``). Where several points land on one colour pixel the nearest
    is kept (a z-buffer); colour pixels no point lands on have no reading (0). Depth keeps
    its unit (millimetres), the distance along the colour camera's axis.

    Args:
        depth: the depth camera; color: the colour camera (its size is the output's).
        rotation: (3, 3) depth-to-colour rotation; translation: (3,) metres.
    """

    def __init__(self, *, depth: CameraModel, color: CameraModel,
                 rotation: np.ndarray | None = None,
                 translation: np.ndarray | None = None) -> None:
        self.depth, self.color = depth, color
        self.rotation = np.eye(3) if rotation is None else np.asarray(rotation, np.float64)
        self.translation = (np.zeros(3) if translation is None
                            else np.asarray(translation, np.float64).reshape(3))
        w, h = depth.size
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
        normalized = cv2.undistortPoints(pts, depth.matrix, depth.distortion).reshape(-1, 2)
        self._rays = np.concatenate([normalized, np.ones((normalized.shape[0], 1))], axis=1)

    def __call__(self, depth_mm: np.ndarray) -> np.ndarray:
        """(H_d, W_d) uint16 mm in the depth camera -> (H_c, W_c) uint16 mm in the colour
        camera (0 = no reading)."""
        w, h = self.depth.size
        if depth_mm.shape != (h, w):
            raise AdafuseError(f"depth image is {depth_mm.shape[1]}x{depth_mm.shape[0]}, its "
                               f"camera_info says {w}x{h}")
        z = depth_mm.ravel().astype(np.float64)
        keep = z > 0
        points = self._rays[keep] * z[keep, None] / 1000.0  # metres, depth camera
        points = points @ self.rotation.T + self.translation
        front = points[:, 2] > 1e-6
        points = points[front]
        cw, ch = self.color.size
        out = np.zeros((ch, cw), np.uint16)
        if not len(points):
            return out
        pix, _ = cv2.projectPoints(points.reshape(-1, 1, 3), np.zeros(3), np.zeros(3),
                                   self.color.matrix, self.color.distortion)
        uv = np.rint(pix.reshape(-1, 2)).astype(np.int64)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < cw) & (uv[:, 1] >= 0) & (uv[:, 1] < ch)
        flat = uv[inside, 1] * cw + uv[inside, 0]
        mm = np.clip(np.rint(points[inside, 2] * 1000.0), 1, 65535)
        best = np.full(ch * cw, np.inf)
        np.minimum.at(best, flat, mm)  # the z-buffer: the nearest point wins
        hit = np.isfinite(best)
        out.ravel()[hit] = best[hit].astype(np.uint16)
        return out


# -- pairing -------------------------------------------------------------------------------------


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


# -- the recording -------------------------------------------------------------------------------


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


def _index(bag: Bag, topics: list[str], *, progress: bool, first_size: bool = True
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
    """Open a bag as an RGB-D recording (module docstring): choose and check the topics,
    index them, check encodings and stamp order, pair, and set up depth registration.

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
        index = _index(bag, names, progress=progress)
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
            _check_registered(bag, topics, index, warn)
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
                               f"({_seconds(stamp)} after {_seconds(prev)}; "
                               f"{len(ix.out_of_order)} such message(s))")
        for enc in ix.encodings:
            problem = _encoding_problem(enc, sensor)
            if problem:
                raise AdafuseError(f"{bag.path}: {topic}: {problem}")


def _encoding_problem(encoding: str, sensor: str) -> str | None:
    """Why a topic's encoding cannot be read as ``sensor``, or None."""
    if encoding.startswith("compressed: "):
        kind = _compressed_kind(encoding[len("compressed: "):])
        if kind == ("color" if sensor == "rgb" else "depth"):
            return None
        return (f"unsupported {'colour' if sensor == 'rgb' else 'depth'} format "
                f"{encoding[len('compressed: '):]!r} (" + (
                    "JPEG or PNG" if sensor == "rgb" else "compressedDepth PNG") + ")")
    supported = tuple(COLOR_ENCODINGS) if sensor == "rgb" else DEPTH_ENCODINGS
    if encoding in supported:
        return None
    return (f"unsupported {'colour' if sensor == 'rgb' else 'depth'} encoding {encoding!r} "
            f"(supported: {', '.join(supported)})")


def _check_registered(bag: Bag, topics: dict[str, str | None], index: dict[str, TopicIndex],
                      warn: Callable[[str], None] | None) -> None:
    rgb, depth = topics["rgb"], topics["depth"]
    assert rgb is not None and depth is not None
    sizes = {s: index[t].sizes.most_common(1)[0][0] if index[t].sizes else None
             for s, t in topics.items() if t is not None}
    if sizes["rgb"] and sizes["depth"] and sizes["rgb"] != sizes["depth"]:
        raise AdafuseError(f"{bag.path}: {depth} is {sizes['depth']}, {rgb} {sizes['rgb']}: "
                           "depth is not registered to the colour camera; pass "
                           "--rgb-info-topic and --depth-info-topic to reproject it, or "
                           "record the driver's registered depth topic")
    ids = {s: index[t].frame_ids.most_common(1)[0][0] for s, t in topics.items()
           if t is not None and index[t].frame_ids}
    if warn is not None and ids.get("rgb") != ids.get("depth"):
        warn(f"{bag.path}: {depth} (frame_id {ids.get('depth')!r}) and {rgb} (frame_id "
             f"{ids.get('rgb')!r}) differ: depth is taken to be registered to the colour "
             "camera pixel for pixel; pass --rgb-info-topic and --depth-info-topic to "
             "reproject it")


# -- check-data ------------------------------------------------------------------------------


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
        index = _index(bag, image_topics, progress=progress)
        for sensor, topic in chosen.items():
            if topic is None:
                continue
            ix = index[topic]
            for k, stamp, prev in ix.out_of_order[:3]:
                problems.append(f"{bag.path}: {topic}: header stamps out of order at message "
                                f"{k} ({_seconds(stamp)} after {_seconds(prev)})")
            for enc in ix.encodings:
                problem = _encoding_problem(enc, sensor)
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
        _check_registered(bag, chosen, index, notes.append)
    except AdafuseError as exc:
        problems.append(str(exc))


# -- convert to the own-data layout ----------------------------------------------------------


@dataclass
class BagConvertSummary:
    """What `convert_bag` wrote."""

    out: Path
    frames: int
    left_out: Counter
    topics: dict[str, str | None]
    size: str | None

    def format(self) -> str:
        lines = [f"wrote {self.frames} frames ({self.size or 'no images'}) to {self.out}: "
                 "rgb/, depth/ (16-bit mm), annotations.json (no boxes yet), splits.json"]
        lines.append("  topics: " + ", ".join(f"{s} {t}" for s, t in self.topics.items() if t))
        for why, n in sorted(self.left_out.items()):
            lines.append(f"  left out: {n} frame(s) {why}")
        return "\n".join(lines)


def convert_bag(src: str | Path, dst: str | Path, *, rgb_topic: str | None = None,
                depth_topic: str | None = None, tolerance_s: float = DEFAULT_TOLERANCE_S,
                rgb_info_topic: str | None = None, depth_info_topic: str | None = None,
                every: int = 1, sequence: str | None = None, split: str = "train",
                overwrite: bool = False, progress: bool = True,
                warn: Callable[[str], None] | None = None) -> BagConvertSummary:
    """Write a recording's frames into the own-data layout (docs/datasets.md, "Your own
    data"), ready for an annotation tool and then ``adafuse convert own``::

        DST/rgb/<seq>/<frame>.png     8-bit colour
        DST/depth/<seq>/<frame>.png   16-bit millimetres, 0 = no reading
        DST/annotations.json          COCO: images with the bag stamps, no annotations yet
        DST/splits.json               {split: [seq]}
        DST/convert_config.json       the bag, topics and options

    Every ``every``-th frame that has both sensors (where the recording has both) is written;
    ``<frame>`` is its index among the recording's frames, six digits, so that the gaps show.
    Image records keep ``frame_index``, ``timestamp`` (s), ``stamp_ns``, ``stamps_ns`` and
    ``bag_time_ns`` and ``previous_image_id`` (the previous frame written). Written into a
    hidden folder beside DST and renamed at the end: an error leaves nothing in DST.
    """
    src, dst = Path(src), Path(dst)
    if every < 1:
        raise AdafuseError(f"--every must be at least 1, got {every}")
    check_output(dst, overwrite=overwrite, sources=(src,) if src.is_dir() else ())
    seq = sequence or (src.stem if src.suffix else src.name)
    left_out: Counter = Counter()
    with open_recording(src, rgb_topic=rgb_topic, depth_topic=depth_topic,
                        tolerance_s=tolerance_s, rgb_info_topic=rgb_info_topic,
                        depth_info_topic=depth_info_topic, progress=progress,
                        warn=warn) as rec:
        staging = Path(tempfile.mkdtemp(prefix=f".{dst.name}.partial-",
                                        dir=dst.resolve().parent))
        try:
            images = _write_frames(rec, staging, seq, every=every, left_out=left_out,
                                   progress=progress)
            if not images:
                raise AdafuseError(f"{src}: no frame to write ({dict(left_out) or 'none'})")
            data = {
                "info": {"description": f"frames of {src.name}, no boxes yet",
                         "source": str(src.resolve()), "topics": rec.topics,
                         "pair_tolerance_s": tolerance_s},
                "licenses": [], "images": images, "annotations": [],
                "categories": [{"id": 1, "name": "person", "supercategory": "person"}]}
            (staging / "annotations.json").write_text(json.dumps(data, indent=1) + "\n")
            (staging / "splits.json").write_text(json.dumps({split: [seq]}) + "\n")
            (staging / CONFIG_NAME).write_text(json.dumps({
                "converter": "adafuse.convert.bag", "source": str(src.resolve()),
                "options": {"topics": rec.topics, "every": every, "split": split,
                            "pair_tolerance_s": tolerance_s,
                            "info_topics": [rgb_info_topic, depth_info_topic]}}, indent=2)
                + "\n")
            _swap_in(staging, dst, overwrite=overwrite)
        finally:
            if staging.exists():
                shutil.rmtree(staging, ignore_errors=True)
        first = images[0]
        return BagConvertSummary(out=dst, frames=len(images), left_out=left_out,
                                 topics=rec.topics, size=f"{first['width']}x{first['height']}")


def _write_frames(rec: Recording, staging: Path, seq: str, *, every: int, left_out: Counter,
                  progress: bool) -> list[dict[str, Any]]:
    images: list[dict[str, Any]] = []
    candidates = [f for f in rec.frames if set(f.messages) == set(rec.sensors)]
    if len(candidates) < len(rec.frames):
        left_out["without a partner message (a dropped message)"] += \
            len(rec.frames) - len(candidates)
    chosen = candidates[::every]
    if len(chosen) < len(candidates):
        left_out[f"skipped by --every {every}"] += len(candidates) - len(chosen)
    for frame in tqdm(chosen, desc="convert bag", unit="frame", disable=not progress):
        got, problems = rec.read(frame)
        if problems:
            raise AdafuseError(next(iter(problems.values())))
        rel = f"{seq}/{frame.index:06d}.png"
        h = w = None
        for sensor, img in got.items():
            assert img is not None
            path = staging / sensor / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            if not cv2.imwrite(str(path), img, [cv2.IMWRITE_PNG_COMPRESSION, 3]):
                raise AdafuseError(f"{path}: cannot write the image")
            h, w = img.shape[:2]
        record = {"id": len(images) + 1, "file_name": rel, "width": int(w), "height": int(h),
                  "frame_index": frame.index, "timestamp": frame.stamp_ns / 1e9,
                  "previous_image_id": images[-1]["id"] if images else None,
                  **frame.record()}
        images.append(record)
    return images


def _swap_in(staging: Path, dst: Path, *, overwrite: bool) -> None:
    """Move the finished ``staging`` folder to ``dst``; an old converted dataset there (with
    ``overwrite``) is moved aside first and deleted last."""
    check_output(dst, overwrite=overwrite)
    old = None
    if dst.exists():
        old = dst.resolve().parent / f".{dst.name}.old-{os.getpid()}"
        dst.rename(old)
    staging.rename(dst)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
