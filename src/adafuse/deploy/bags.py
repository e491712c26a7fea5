"""``adafuse detect`` on a robot recording: a bag as a `FrameSource`, and the detections
written back as a ROS 2 bag.

Input: `open_bag_source` opens a ROS 1 or ROS 2 bag with `adafuse.data.real.bags`
(topics, pairing by header stamp, decoding, depth registration) and gives its frames as
`BagFrame` s, which `adafuse.deploy.run.detect_to_folder` processes like a folder's: a frame
whose partner message is missing runs with that sensor missing, a message that cannot be
decoded is that sensor missing on that frame (``--strict`` stops). Each frame's record in
``frames.json`` carries its bag stamps (``stamp_ns``, ``stamps_ns``, ``bag_time_ns``,
``pair_offset_ms``, ``messages``: each topic's message index, and ``frame_id``).

Output: `write_detections_bag` writes, from a finished detect output folder, a ROS 2 bag
(mcap or sqlite3 storage) with one message per frame on two topics, stamped with the frame's
header stamp and logged at the colour message's bag time, so that it plays beside the input in
RViz or Foxglove:

* ``/adafuse/detections``: ``vision_msgs/msg/Detection2DArray`` (vision_msgs 4, ROS 2 Humble
  and later), one ``Detection2D`` per detection: ``bbox`` centre and size in pixels of the
  colour image, one hypothesis ``class_id "person"`` with the fused score, ``id`` its rank;
* ``/adafuse/gate_weights``: ``adafuse_msgs/msg/GateWeights`` (`GATE_WEIGHTS_MSG`): the
  experts' names, which were present, the frame's gate weights and each detection's.

Both types are registered from their message definition text (`MESSAGE_DEFINITIONS`), which
the bag embeds, so readers need no ROS package to decode them.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from adafuse.core.errors import AdafuseError
from adafuse.data.real.bags import DEFAULT_TOLERANCE_S, FrameRef, Recording, open_recording
from adafuse.deploy.sources import SENSORS, FolderFrame, FrameSource, SensorFrame

__all__ = ["DETECTIONS_TOPIC", "GATE_TOPIC", "GATE_WEIGHTS_MSG", "MESSAGE_DEFINITIONS",
           "BagFrame", "open_bag_source", "write_detections_bag"]

DETECTIONS_TOPIC = "/adafuse/detections"
GATE_TOPIC = "/adafuse/gate_weights"
DETECTIONS_TYPE = "vision_msgs/msg/Detection2DArray"
GATE_TYPE = "adafuse_msgs/msg/GateWeights"

GATE_WEIGHTS_MSG = """\
# adafuse's mixture-of-experts gate on one frame.
std_msgs/Header header
string[] modalities         # the experts, in the order of the weights
bool[] present              # whether each expert's sensor delivered the frame
float32[] frame_weights     # the frame's mean gate weight per expert (NaN: no detection)
float32[] scores            # D fused person probabilities, as in the detections topic
float32[] detection_weights # D x M row-major: detection i's weight of each expert
"""

# vision_msgs 4.x (ROS 2 Humble and later), as released; and adafuse's gate message.
MESSAGE_DEFINITIONS: dict[str, str] = {
    "vision_msgs/msg/Point2D": "float64 x\nfloat64 y\n",
    "vision_msgs/msg/Pose2D": "vision_msgs/Point2D position\nfloat64 theta\n",
    "vision_msgs/msg/BoundingBox2D": "vision_msgs/Pose2D center\nfloat64 size_x\n"
                                     "float64 size_y\n",
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/ObjectHypothesisWithPose": "vision_msgs/ObjectHypothesis hypothesis\n"
                                                "geometry_msgs/PoseWithCovariance pose\n",
    "vision_msgs/msg/Detection2D": "std_msgs/Header header\n"
                                   "vision_msgs/ObjectHypothesisWithPose[] results\n"
                                   "vision_msgs/BoundingBox2D bbox\nstring id\n",
    DETECTIONS_TYPE: "std_msgs/Header header\nvision_msgs/Detection2D[] detections\n",
    GATE_TYPE: GATE_WEIGHTS_MSG,
}


@dataclass(eq=False)
class BagFrame(FolderFrame):
    """A frame of a bag: `FolderFrame` whose sensors are decoded from the recording's
    messages (``files`` names them ``TOPIC#INDEX``)."""

    recording: Recording | None = None
    ref: FrameRef | None = None
    registered: dict[str, str] = field(default_factory=dict)

    def read_sensors(self, *, sensors: tuple[str, ...] | list[str] = SENSORS,
                     size: tuple[int, int] | None = None) -> SensorFrame:
        """Decode the frame's messages of ``sensors``; a message that cannot be decoded, or
        is not of the recording's frame size, is reported in `SensorFrame.problems`."""
        assert self.recording is not None and self.ref is not None
        got, problems = self.recording.read(self.ref)
        expected = self.size or size
        images: dict[str, np.ndarray | None] = {}
        for sensor in sensors:
            img = got.get(sensor)
            if img is not None and expected is not None and img.shape[:2] != tuple(expected):
                problems[sensor] = (f"{self.recording.where(sensor, self.ref.messages[sensor])}"
                                    f": {sensor} image is {img.shape[1]}x{img.shape[0]}, the "
                                    f"recording's frames are {expected[1]}x{expected[0]}")
                img = None
            images[sensor] = img
        problems = {s: v for s, v in problems.items() if s in sensors}
        absent = {s: why for s, why in self.absent.items() if s in sensors}
        return SensorFrame(images=images, problems=problems, absent=absent)


def _size(recording: Recording) -> tuple[int, int] | None:
    """(H, W) of the recording's frames: the colour topic's most common size (depth is
    registered to it), else the depth topic's."""
    for sensor in ("rgb", "depth"):
        topic = recording.topics.get(sensor)
        if topic is not None and recording.index[topic].sizes:
            w, h = recording.index[topic].sizes.most_common(1)[0][0].split("x")
            return int(h), int(w)
    return None


def open_bag_source(path: str | Path, *, rgb_topic: str | None = None,
                    depth_topic: str | None = None,
                    tolerance_s: float = DEFAULT_TOLERANCE_S,
                    rgb_info_topic: str | None = None, depth_info_topic: str | None = None,
                    progress: bool = True, warn: Any = None
                    ) -> tuple[FrameSource, Recording]:
    """A bag's frames for `adafuse.deploy.run.detect_to_folder`, and the open `Recording`
    (close it after the run). Arguments as `adafuse.data.real.bags.open_recording`."""
    rec = open_recording(path, rgb_topic=rgb_topic, depth_topic=depth_topic,
                         tolerance_s=tolerance_s, rgb_info_topic=rgb_info_topic,
                         depth_info_topic=depth_info_topic, progress=progress, warn=warn)
    size = _size(rec)
    frame_id = rec.frame_ids.get("rgb", rec.frame_ids.get("depth", ""))
    tol_ms = tolerance_s * 1e3
    frames: list[FolderFrame] = []
    for ref in rec.frames:
        files = {s: Path(f"{rec.topics[s]}#{i}") for s, i in ref.messages.items()}
        absent = {s: f"{rec.path}: no {rec.topics[s]} message within {tol_ms:.1f} ms of "
                     f"this frame's stamp ({ref.stamp_ns / 1e9:.6f} s)"
                  for s in rec.sensors if s not in ref.messages}
        frames.append(BagFrame(image_id=ref.index + 1, name=f"{ref.index:06d}", sequence="",
                               files=files, size=size, absent=absent,
                               extra={**ref.record(), "frame_id": frame_id},
                               recording=rec, ref=ref))
    src = FrameSource(kind="bag", root=rec.path, split=None, frames=frames,
                      sensors=rec.sensors)
    return src, rec


def _typestore() -> Any:
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    types: dict[str, Any] = {}
    for name, text in MESSAGE_DEFINITIONS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def _header(store: Any, stamp_ns: int, frame_id: str) -> Any:
    t = store.types
    return t["std_msgs/msg/Header"](
        stamp=t["builtin_interfaces/msg/Time"](sec=int(stamp_ns // 1_000_000_000),
                                               nanosec=int(stamp_ns % 1_000_000_000)),
        frame_id=frame_id)


def _detections(store: Any, header: Any, entries: list[dict[str, Any]]) -> Any:
    t = store.types
    pose = t["geometry_msgs/msg/PoseWithCovariance"](
        pose=t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0),
            orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)),
        covariance=np.zeros(36, np.float64))
    dets = []
    for rank, e in enumerate(entries):
        x, y, w, h = (float(v) for v in e["bbox"])
        dets.append(t["vision_msgs/msg/Detection2D"](
            header=header,
            results=[t["vision_msgs/msg/ObjectHypothesisWithPose"](
                hypothesis=t["vision_msgs/msg/ObjectHypothesis"](class_id="person",
                                                                 score=float(e["score"])),
                pose=pose)],
            bbox=t["vision_msgs/msg/BoundingBox2D"](
                center=t["vision_msgs/msg/Pose2D"](
                    position=t["vision_msgs/msg/Point2D"](x=x + w / 2, y=y + h / 2),
                    theta=0.0),
                size_x=w, size_y=h),
            id=str(rank)))
    return t[DETECTIONS_TYPE](header=header, detections=dets)


def _gate(store: Any, header: Any, record: dict[str, Any], entries: list[dict[str, Any]],
          modalities: list[str]) -> Any:
    frame = record.get("frame_gate_weights") or {}
    weights = np.array([[e["gate_weights"].get(m, np.nan) for m in modalities]
                        for e in entries], np.float32).reshape(-1, len(modalities))
    return store.types[GATE_TYPE](
        header=header, modalities=list(modalities),
        present=np.array([bool(record.get("present", {}).get(m)) for m in modalities],
                         np.bool_),
        frame_weights=np.array([np.nan if frame.get(m) is None else frame[m]
                                for m in modalities], np.float32),
        scores=np.array([e["score"] for e in entries], np.float32),
        detection_weights=weights.ravel())


def write_detections_bag(path: str | Path, *, detect_out: str | Path,
                         storage: str = "mcap") -> int:
    """Write the detections of the detect output folder ``detect_out`` (made from a bag:
    its frames.json records hold the stamps) as a ROS 2 bag folder ``path`` (module
    docstring); ``storage`` ``mcap`` or ``sqlite3``. Returns the frames written. The bag is
    written beside ``path`` under a temporary name and renamed when complete."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    path, detect_out = Path(path), Path(detect_out)
    if path.suffix.lower() == ".bag":
        raise AdafuseError(f"{path}: --out-bag writes a ROS 2 bag (a folder, mcap or sqlite3 "
                           "storage); ROS 1 .bag output is not supported")
    if path.exists():
        raise AdafuseError(f"{path}: exists; the output bag is never overwritten (remove it "
                           "or choose another --out-bag)")
    plugins = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
    if storage not in plugins:
        raise AdafuseError(f"--out-bag-storage must be mcap or sqlite3, got {storage!r}")
    records = json.loads((detect_out / "frames.json").read_text())
    results = json.loads((detect_out / "results.json").read_text())
    run = json.loads((detect_out / "run.json").read_text())
    modalities = list(run.get("modalities", []))
    if records and "stamp_ns" not in records[0]:
        raise AdafuseError(f"{detect_out}: not made from a bag (its frames.json has no stamps); "
                           "--out-bag needs a bag --input")
    by_image: dict[int, list[dict[str, Any]]] = {r["image_id"]: [] for r in records}
    for e in results:
        by_image.setdefault(e["image_id"], []).append(e)
    store = _typestore()
    tmp = path.with_name(f".{path.name}.partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    # The bag's file inside the folder takes the folder's name: write under the final name's
    # stem in a temporary parent, then move the whole folder.
    tmp.mkdir(parents=True)
    inner = tmp / path.name
    try:
        with Writer(inner, version=9, storage_plugin=plugins[storage]) as writer:
            det_con = writer.add_connection(DETECTIONS_TOPIC, DETECTIONS_TYPE, typestore=store)
            gate_con = writer.add_connection(GATE_TOPIC, GATE_TYPE, typestore=store)
            for record in records:
                entries = sorted(by_image.get(record["image_id"], []),
                                 key=lambda e: -e["score"])
                header = _header(store, int(record["stamp_ns"]), str(record.get("frame_id", "")))
                log_ns = int(record.get("bag_time_ns") or record["stamp_ns"])
                writer.write(det_con, log_ns, store.serialize_cdr(
                    _detections(store, header, entries), DETECTIONS_TYPE))
                writer.write(gate_con, log_ns, store.serialize_cdr(
                    _gate(store, header, record, entries, modalities), GATE_TYPE))
        inner.rename(path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return len(records)
