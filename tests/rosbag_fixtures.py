"""Tiny robot recordings written with rosbags' own writers (ROS 1 bag, ROS 2 sqlite3 and mcap)
for tests/test_rosbag.py: a few synthetic RGB-D frames of one person standing before a wall.

Frame k's colour stamp is ``T0 + k * PERIOD + jitter``, its depth stamp the colour stamp plus an
offset of a few milliseconds (`RGB_JITTER_NS`, `DEPTH_OFFSET_NS`), and the recorder logs frame
k's messages at ``T0 + k * PERIOD`` plus 2 ms (colour) or 4 ms (depth), whatever their stamps.
Depth message `DROPPED` is left out, so that frame has no depth partner.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

T0 = 1_700_000_000 * 1_000_000_000
PERIOD = 33_333_333
RGB_JITTER_NS = [0, 1_500_000, -2_000_000, 800_000, -600_000, 2_500_000]
DEPTH_OFFSET_NS = [3_000_000, -4_000_000, 5_000_000, 0, -2_500_000, 1_000_000]
DROPPED = 3
W, H = 160, 120
PERSON = (70, 20, 95, 110)  # x1, y1, x2, y2 pixels
RGB_TOPIC, DEPTH_TOPIC = "/camera/color/image_raw", "/camera/aligned_depth_to_color/image_raw"


def scene(k: int) -> tuple[np.ndarray, np.ndarray]:
    """Frame k: (H, W, 3) uint8 BGR and (H, W) uint16 mm (wall 4 m, person 2 m, a hole)."""
    bgr = np.zeros((H, W, 3), np.uint8)
    bgr[..., 0] = np.linspace(40, 200, W, dtype=np.uint8)[None, :]
    bgr[..., 1] = 90
    bgr[..., 2] = np.linspace(30, 120, H, dtype=np.uint8)[:, None]
    x1, y1, x2, y2 = PERSON
    bgr[y1:y2, x1 + k:x2 + k] = (20, 60, 230)
    depth = np.full((H, W), 4000, np.uint16)
    depth[y1:y2, x1 + k:x2 + k] = 2000 + 10 * k
    depth[:8, :12] = 0  # no reading
    return bgr, depth


def typestore(ros1: bool):
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)


def header(store, stamp: int, frame_id: str):
    t = store.types
    kw = {"stamp": t["builtin_interfaces/msg/Time"](sec=stamp // 10**9, nanosec=stamp % 10**9),
          "frame_id": frame_id}
    if "seq" in t["std_msgs/msg/Header"].__dataclass_fields__:
        kw["seq"] = 0
    return t["std_msgs/msg/Header"](**kw)


def image_msg(store, stamp: int, frame_id: str, img: np.ndarray, encoding: str, *,
              pad: int = 0, bigendian: bool = False):
    """A sensor_msgs/Image of ``img`` (as its encoding lays it out), rows padded by ``pad``."""
    arr = img.astype(img.dtype.newbyteorder(">" if bigendian else "<"))
    h, w = arr.shape[:2]
    rows = arr.reshape(h, -1).view(np.uint8).reshape(h, -1)
    step = rows.shape[1] + pad
    data = np.zeros((h, step), np.uint8)
    data[:, :rows.shape[1]] = rows
    return store.types["sensor_msgs/msg/Image"](
        header=header(store, stamp, frame_id), height=h, width=w, encoding=encoding,
        is_bigendian=int(bigendian), step=step, data=data.ravel())


def compressed_msg(store, stamp: int, frame_id: str, data: bytes, fmt: str):
    return store.types["sensor_msgs/msg/CompressedImage"](
        header=header(store, stamp, frame_id), format=fmt,
        data=np.frombuffer(data, np.uint8).copy())


def color_as(bgr: np.ndarray, encoding: str) -> np.ndarray:
    """``bgr`` laid out as ``encoding`` stores it."""
    return {"bgr8": lambda: bgr, "rgb8": lambda: bgr[..., ::-1],
            "rgba8": lambda: cv2.cvtColor(bgr, cv2.COLOR_BGR2RGBA),
            "bgra8": lambda: cv2.cvtColor(bgr, cv2.COLOR_BGR2BGRA),
            "mono8": lambda: cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)}[encoding]()


def compressed_depth_16(depth_mm: np.ndarray) -> bytes:
    """compressed_depth_image_transport's 16UC1 layout: 12-byte header, 16-bit PNG."""
    ok, png = cv2.imencode(".png", depth_mm)
    assert ok
    return struct.pack("<iff", 0, 0.0, 0.0) + png.tobytes()


def compressed_depth_32(depth_mm: np.ndarray, quant_a: float = 100.0, quant_b: float = 10.0
                        ) -> bytes:
    """32FC1: quantised inverse depth q = A / z + B (z metres), 0 = no reading."""
    z = depth_mm.astype(np.float64) / 1000.0
    with np.errstate(divide="ignore"):
        q = np.where(z > 0, quant_a / z + quant_b, 0)
    ok, png = cv2.imencode(".png", np.clip(np.rint(q), 0, 65535).astype(np.uint16))
    assert ok
    return struct.pack("<iff", 0, quant_a, quant_b) + png.tobytes()


def color_message(store, stamp: int, frame_id: str, bgr: np.ndarray, encoding: str):
    if encoding == "jpeg":
        return compressed_msg(store, stamp, frame_id, cv2.imencode(".jpg", bgr)[1].tobytes(),
                              "bgr8; jpeg compressed bgr8")
    if encoding == "png":
        return compressed_msg(store, stamp, frame_id, cv2.imencode(".png", bgr)[1].tobytes(),
                              "png")
    return image_msg(store, stamp, frame_id, color_as(bgr, encoding), encoding, pad=4)


def depth_message(store, stamp: int, frame_id: str, depth_mm: np.ndarray, encoding: str):
    if encoding == "16UC1":
        return image_msg(store, stamp, frame_id, depth_mm, "16UC1")
    if encoding == "32FC1":
        metres = np.where(depth_mm > 0, depth_mm / 1000.0, np.nan).astype(np.float32)
        return image_msg(store, stamp, frame_id, metres, "32FC1")
    if encoding == "compressedDepth":
        return compressed_msg(store, stamp, frame_id, compressed_depth_16(depth_mm),
                              "16UC1; compressedDepth png")
    return image_msg(store, stamp, frame_id, depth_mm, encoding)  # anything else, as is


@dataclass
class Recording:
    """What `write_recording` wrote (the expected values)."""

    path: Path
    rgb_stamps: list[int]
    depth_stamps: list[int]
    frames: list[tuple[np.ndarray, np.ndarray]]
    extra_topics: dict[str, str] = field(default_factory=dict)


def write_recording(path: Path, *, storage: str = "mcap", frames: int = 6,
                    color_encoding: str = "rgb8", depth_encoding: str = "16UC1",
                    dropped: tuple[int, ...] = (DROPPED,), depth_frame_id: str = "camera_color",
                    rgb_stamps: list[int] | None = None, depth_shift_ns: int = 0,
                    second_color_topic: bool = False, camera_info: bool = False) -> Recording:
    """Write a recording; ``storage``: ``ros1`` (path ends .bag), ``sqlite3`` or ``mcap`` (a
    ROS 2 bag folder). ``rgb_stamps`` replaces the colour stamps (e.g. out of order);
    ``depth_shift_ns`` moves every depth stamp (no pairs); ``second_color_topic`` adds a
    compressed copy of the colour topic (the topic choice is ambiguous then)."""
    ros1 = storage == "ros1"
    store = typestore(ros1)
    stamps = rgb_stamps or [T0 + k * PERIOD + RGB_JITTER_NS[k % 6] for k in range(frames)]
    depth_stamps = [stamps[k] + DEPTH_OFFSET_NS[k % 6] + depth_shift_ns for k in range(frames)
                    if k not in dropped]
    images = [scene(k) for k in range(frames)]
    msgs = []  # (log time, topic, msgtype, message)
    for k in range(frames):
        bgr, depth = images[k]
        msgs.append((T0 + k * PERIOD + 2_000_000, RGB_TOPIC, _type(color_encoding),
                     color_message(store, stamps[k], "camera_color", bgr, color_encoding)))
        if second_color_topic:
            msgs.append((T0 + k * PERIOD + 2_500_000, RGB_TOPIC + "/compressed", _type("jpeg"),
                         color_message(store, stamps[k], "camera_color", bgr, "jpeg")))
    j = 0
    for k in range(frames):
        if k in dropped:
            continue
        msgs.append((T0 + k * PERIOD + 4_000_000, DEPTH_TOPIC, _type(depth_encoding),
                     depth_message(store, depth_stamps[j], depth_frame_id, images[k][1],
                                   depth_encoding)))
        j += 1
    extra = {}
    if camera_info:
        for topic, frame_id in (("/camera/color/camera_info", "camera_color"),
                                ("/camera/depth/camera_info", depth_frame_id)):
            msgs.append((stamps[0], topic, "sensor_msgs/msg/CameraInfo",
                         camera_info_msg(store, stamps[0], frame_id)))
            extra[topic] = "sensor_msgs/msg/CameraInfo"
    msgs.sort(key=lambda m: m[0])
    _write(path, storage, store, msgs)
    return Recording(path=path, rgb_stamps=stamps, depth_stamps=depth_stamps, frames=images,
                     extra_topics=extra)


def camera_info_msg(store, stamp: int, frame_id: str, *, fx: float = 100.0):
    t = store.types
    info = t["sensor_msgs/msg/CameraInfo"]
    roi = t["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                 do_rectify=False)
    k = np.array([fx, 0, W / 2, 0, fx, H / 2, 0, 0, 1], np.float64)
    fields = info.__dataclass_fields__
    kw = {"header": header(store, stamp, frame_id), "height": H, "width": W,
          "distortion_model": "plumb_bob", "binning_x": 0, "binning_y": 0, "roi": roi}
    names = ("D", "K", "R", "P") if "K" in fields else ("d", "k", "r", "p")
    kw[names[0]] = np.zeros(5, np.float64)
    kw[names[1]] = k
    kw[names[2]] = np.eye(3).ravel()
    kw[names[3]] = np.array([fx, 0, W / 2, 0, 0, fx, H / 2, 0, 0, 0, 1, 0], np.float64)
    return info(**kw)


def _type(encoding: str) -> str:
    compressed = encoding in ("jpeg", "png", "compressedDepth")
    return "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"


def _write(path: Path, storage: str, store, msgs) -> None:
    if storage == "ros1":
        from rosbags.rosbag1 import Writer

        with Writer(path) as writer:
            cons = {}
            for log, topic, msgtype, msg in msgs:
                if topic not in cons:
                    cons[topic] = writer.add_connection(topic, msgtype, typestore=store)
                writer.write(cons[topic], log, store.serialize_ros1(msg, msgtype))
        return
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugin = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}[storage]
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        cons = {}
        for log, topic, msgtype, msg in msgs:
            if topic not in cons:
                cons[topic] = writer.add_connection(topic, msgtype, typestore=store)
            writer.write(cons[topic], log, store.serialize_cdr(msg, msgtype))
