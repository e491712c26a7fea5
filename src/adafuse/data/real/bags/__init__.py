"""Robot recordings: ROS 1 ``.bag`` files and ROS 2 bags (a bag folder, or its ``.db3`` or
``.mcap`` file) of an RGB-D camera, read with ``rosbags`` (no ROS installation needed).

One module per job, each importing only those above it:

* `decoding`: image messages (raw, compressed, compressedDepth) to (H, W, 3) uint8 BGR and
  (H, W) uint16 millimetres, and which encodings are read as which sensor.
* `reading`: `Bag` (a bag opened with rosbags: topics, messages, one-line errors), `is_bag`,
  and the choice of the colour and depth topics.
* `indexing`: the first pass over the two topics, headers only (stamps, encodings, sizes,
  frame ids).
* `pairing`: colour and depth messages paired by header stamp (`pair_stamps`).
* `registration`: whether depth is registered to the colour camera, and its reprojection
  into it (`DepthRegistration`) from both ``camera_info`` topics.
* `recording`: `open_recording` (all of the above) and `Recording`, whose frames are decoded
  one at a time during a second pass; its docstring lists the errors.
* `check`: `check_bag`, the summary and problems of ``adafuse check-data`` on a bag.
* `convert`: `convert_bag`, a recording's frames into the own-data layout.
"""

from adafuse.data.real.bags.check import BagCheck, check_bag
from adafuse.data.real.bags.convert import BagConvertSummary, convert_bag
from adafuse.data.real.bags.decoding import (
    COLOR_ENCODINGS,
    DEPTH_ENCODINGS,
    decode_color,
    decode_depth,
)
from adafuse.data.real.bags.pairing import DEFAULT_TOLERANCE_S, Pairing, pair_stamps
from adafuse.data.real.bags.reading import BAG_SUFFIXES, Bag, is_bag
from adafuse.data.real.bags.recording import FrameRef, Recording, open_recording
from adafuse.data.real.bags.registration import CameraModel, DepthRegistration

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
