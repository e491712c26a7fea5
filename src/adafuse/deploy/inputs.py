"""In-memory sensor frames to the experts' input tensors, the same encodings as the dataset.

The dataset loader (`adafuse.data.loader.DetectionDataset`) reads files; a deployed detector
gets arrays from a camera. `FrameEncoder` applies the same modality encodings to arrays
(docs/dataset.md, "Modality inputs"): RGB as BGR, depth as jet over a fixed 0.5-8 m (missing
depth black), optical flow from the previous frame of the stream (zero flow, (128, 128, 0),
on the first frame or after a gap), ``rgb+depth`` stacked; then the model's resize and the
Fast R-CNN pixel means. Tests check it gives the loader's tensors bit for bit.

Accepted inputs:

* ``rgb``: (H, W, 3) uint8, numpy or torch; a torch tensor may also be (3, H, W). Channel order
  ``"rgb"`` (PIL, matplotlib, most cameras) or ``"bgr"`` (OpenCV's ``imread``).
* ``depth``: (H, W) depth, numpy or torch (also (1, H, W)), in millimetres by default
  (``depth_unit="mm"``: the 16-bit PNGs of the dataset) or metres (``"m"``); 0, negative and
  NaN values mean no reading.

A sensor array that is none of these (another shape or dtype, an empty frame, or a depth
frame of another size than the RGB frame) raises AdafuseError by default
(``on_bad_sensor="raise"``); with ``on_bad_sensor="missing"`` it is treated as that sensor
missing on this frame and the reason is kept in `EncodedFrame.bad_sensors` (where RGB and
depth differ in size, depth is the one dropped: it is registered to the RGB camera).
"""

from __future__ import annotations

import functools
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import torch
from torch import Tensor

from adafuse.core.errors import AdafuseError
from adafuse.data.encoders import DEPTH_FAR_M, DEPTH_NEAR_M, depth_to_jet
from adafuse.data.flow import FlowSettings, compute_flow, encode_flow, zero_flow_image
from adafuse.data.modalities import get_modality, pixel_means
from adafuse.detector import MissingSensorError

__all__ = ["BAD_SENSOR_RULES", "SENSORS", "EncodedFrame", "FrameEncoder", "as_bgr",
           "as_depth_mm", "jet_depth_bgr", "sensors_for"]

# The sensors a deployed detector reads; every modality is made from these.
SENSORS = ("rgb", "depth")
_ENCODABLE = ("rgb", "depth", "flow", "rgb+depth")
# What a malformed sensor array does: raise AdafuseError, or count as that sensor missing.
BAD_SENSOR_RULES = ("raise", "missing")


def sensors_for(modality: str) -> tuple[str, ...]:
    """The sensors a modality's encoder reads (``flow`` and ``rgb`` read the RGB camera)."""
    return tuple(get_modality(modality).sources)


def _to_numpy(x: Any, name: str) -> np.ndarray:
    if isinstance(x, Tensor):
        x = x.detach().cpu()
        if x.ndim == 3 and x.shape[0] in (1, 3) and x.shape[-1] not in (1, 3):
            x = x.permute(1, 2, 0)  # (C, H, W) tensor -> (H, W, C)
        return x.numpy()
    if isinstance(x, np.ndarray):
        return x
    raise AdafuseError(f"{name}: expected a numpy array or a torch tensor, got "
                       f"{type(x).__name__}")


def as_bgr(rgb: Any, color_order: str = "rgb") -> np.ndarray:
    """(H, W, 3) uint8 BGR (the networks' channel order) from an RGB camera frame."""
    if color_order not in ("rgb", "bgr"):
        raise AdafuseError(f"color_order must be 'rgb' or 'bgr', got {color_order!r}")
    img = _to_numpy(rgb, "rgb")
    if img.ndim != 3 or img.shape[2] != 3:
        raise AdafuseError(f"rgb: expected an (H, W, 3) colour image, got shape {img.shape}")
    if img.dtype != np.uint8:
        raise AdafuseError(f"rgb: expected uint8 values 0-255, got {img.dtype} (convert with "
                           "(x * 255).round().astype(np.uint8) for 0-1 floats)")
    if img.shape[0] == 0 or img.shape[1] == 0:
        raise AdafuseError(f"rgb: empty frame, shape {img.shape}")
    img = np.ascontiguousarray(img)
    # OpenCV's channel swap: a vectorised copy, ~5x faster than numpy's reversed view copy.
    return cv2.cvtColor(img, cv2.COLOR_RGB2BGR) if color_order == "rgb" else img


def as_depth_mm(depth: Any, depth_unit: str = "mm") -> np.ndarray:
    """(H, W) uint16 millimetres (0 = no reading) from a depth frame."""
    if depth_unit not in ("mm", "m"):
        raise AdafuseError(f"depth_unit must be 'mm' or 'm', got {depth_unit!r}")
    d = _to_numpy(depth, "depth")
    if d.ndim == 3 and d.shape[2] == 1:
        d = d[..., 0]
    if d.ndim != 2:
        raise AdafuseError(f"depth: expected an (H, W) depth image, got shape {d.shape}")
    if d.shape[0] == 0 or d.shape[1] == 0:
        raise AdafuseError(f"depth: empty frame, shape {d.shape}")
    if d.dtype == np.uint16 and depth_unit == "mm":
        return d
    if not (np.issubdtype(d.dtype, np.integer) or np.issubdtype(d.dtype, np.floating)):
        raise AdafuseError(f"depth: expected numbers, got {d.dtype}")
    mm = d.astype(np.float64) * (1000.0 if depth_unit == "m" else 1.0)
    mm = np.nan_to_num(mm, nan=0.0, posinf=0.0, neginf=0.0)
    return np.clip(np.rint(mm), 0, 65535).astype(np.uint16)


@functools.cache
def _jet_lut() -> np.ndarray:
    """(65536, 3) uint8: the jet BGR colour of every 16-bit depth value. `depth_to_jet` is a
    function of each pixel's value alone, so a table look-up gives the same image (one
    gather instead of eight passes over the frame)."""
    values = np.arange(65536, dtype=np.uint16).reshape(256, 256)
    return np.ascontiguousarray(depth_to_jet(values, DEPTH_NEAR_M, DEPTH_FAR_M)
                                .reshape(65536, 3)[:, ::-1])


@functools.cache
def _jet_lut_float() -> np.ndarray:
    """(65536, 3) float32: `_jet_lut` minus the pixel means, the depth expert's input values."""
    return _jet_lut().astype(np.float32) - pixel_means(3)


def jet_depth_bgr(depth_mm: np.ndarray) -> np.ndarray:
    """(H, W) uint16 mm -> (H, W, 3) uint8 jet BGR, as `adafuse.data.modalities.encode_depth`
    (the depth expert's input and the depth panel of annotated frames)."""
    return np.take(_jet_lut(), depth_mm, axis=0)  # np.take: ~4x faster than indexing


@dataclass
class EncodedFrame:
    """One frame ready for the experts.

    Attributes:
        images: modality -> (1, C, H', W') float32 mean-subtracted tensor, H', W' after the
            model's resize; only the modalities whose sensors are present.
        present: modality -> whether its sensors delivered the frame.
        input_size: (H, W) of the frame as given; size: (H', W') the experts see.
        flow_seconds: time spent computing optical flow (0 without a flow modality).
        bad_sensors: sensor -> why its array was treated as missing
            (``on_bad_sensor="missing"``); empty otherwise.
    """

    images: dict[str, Tensor]
    present: dict[str, bool]
    input_size: tuple[int, int]
    size: tuple[int, int]
    flow_seconds: float
    bad_sensors: dict[str, str] = field(default_factory=dict)


class FrameEncoder:
    """Encodes a stream of frames for a model's modalities; keeps the previous RGB frame for
    optical flow.

    Args:
        modalities: the model's modalities (``rgb``, ``depth``, ``flow``, ``rgb+depth``).
        scale: resize factor of the model (1.0: the experts see the frame's own size).
        flow: optical-flow settings (``auto`` resolves to Farneback on the CPU).
        color_order: ``"rgb"`` or ``"bgr"`` for RGB frames.
        depth_unit: ``"mm"`` or ``"m"`` for depth frames.
        on_bad_sensor: ``"raise"`` (AdafuseError for a malformed sensor array) or
            ``"missing"`` (that sensor is missing on the frame; see the module docstring).
    """

    def __init__(self, *, modalities: Sequence[str], scale: float = 1.0,
                 flow: FlowSettings | None = None, color_order: str = "rgb",
                 depth_unit: str = "mm", on_bad_sensor: str = "raise") -> None:
        if color_order not in ("rgb", "bgr"):
            raise AdafuseError(f"color_order must be 'rgb' or 'bgr', got {color_order!r}")
        if depth_unit not in ("mm", "m"):
            raise AdafuseError(f"depth_unit must be 'mm' or 'm', got {depth_unit!r}")
        if on_bad_sensor not in BAD_SENSOR_RULES:
            raise AdafuseError(f"on_bad_sensor must be 'raise' or 'missing', got "
                               f"{on_bad_sensor!r}")
        for m in modalities:
            get_modality(m)
            if m not in _ENCODABLE:
                raise AdafuseError(f"modality {m!r} has no in-memory encoder; the deployed "
                                   f"detector encodes {', '.join(_ENCODABLE)}")
        self.modalities = tuple(modalities)
        self.scale = float(scale)
        self.color_order = color_order
        self.depth_unit = depth_unit
        self.on_bad_sensor = on_bad_sensor
        self.needs_flow = any(get_modality(m).needs_flow for m in self.modalities)
        self.flow_settings = (flow or FlowSettings()).resolved() if self.needs_flow else None
        self._previous_bgr: np.ndarray | None = None

    def reset(self) -> None:
        """Start a new stream: the next frame gets zero flow."""
        self._previous_bgr = None

    def _resize(self, pixels: np.ndarray) -> np.ndarray:
        if self.scale == 1.0:
            return pixels
        # As DetectionDataset: area averaging when shrinking, 3-channel groups at a time.
        h0, w0 = pixels.shape[:2]
        w1, h1 = max(1, round(w0 * self.scale)), max(1, round(h0 * self.scale))
        interp = cv2.INTER_AREA if self.scale < 1 else cv2.INTER_LINEAR
        groups = [cv2.resize(np.ascontiguousarray(pixels[..., k:k + 3]), (w1, h1),
                             interpolation=interp) for k in range(0, pixels.shape[2], 3)]
        return np.concatenate(groups, axis=2)

    def _tensor(self, pixels: np.ndarray) -> Tensor:
        """(H, W, C) uint8 -> (1, C, H', W') float32 minus the means (channels-last memory)."""
        pixels = self._resize(pixels)
        means = pixel_means(pixels.shape[2])
        if pixels.shape[2] == 3:
            # One vectorised pass: uint8 -> float32 minus the float32 means, the same values
            # as the loader's astype(float32) - means.
            values = cv2.subtract(np.ascontiguousarray(pixels),
                                  (*(float(v) for v in means), 0.0), dtype=cv2.CV_32F)
        else:
            values = np.subtract(pixels, means, dtype=np.float32)
        return torch.from_numpy(values).permute(2, 0, 1)[None]

    def _depth_tensor(self, depth_mm: np.ndarray) -> Tensor:
        """The depth expert's input straight from millimetres (look-up of the encoded and
        mean-subtracted values; with a resize, the jet image is resized first, as the loader
        does)."""
        if self.scale != 1.0:
            return self._tensor(jet_depth_bgr(depth_mm))
        values = np.take(_jet_lut_float(), depth_mm, axis=0)
        return torch.from_numpy(values).permute(2, 0, 1)[None]

    def _convert(self, sensors: Mapping[str, Any]
                 ) -> tuple[np.ndarray | None, np.ndarray | None, dict[str, str]]:
        """(H, W, 3) uint8 BGR or None, (H, W) uint16 mm or None, and {sensor: why it was
        dropped} under ``on_bad_sensor="missing"`` (under ``"raise"``, AdafuseError)."""
        bad: dict[str, str] = {}
        keep = self.on_bad_sensor == "missing"
        hint = " (on_bad_sensor='missing' treats a malformed frame as a missing sensor)"
        converted: dict[str, np.ndarray | None] = {}
        for sensor, convert in (("rgb", lambda x: as_bgr(x, self.color_order)),
                                ("depth", lambda x: as_depth_mm(x, self.depth_unit))):
            value = sensors.get(sensor)
            converted[sensor] = None
            if value is None:
                continue
            try:
                converted[sensor] = convert(value)
            except AdafuseError as exc:
                if not keep:
                    raise AdafuseError(f"{exc}{hint}") from None
                bad[sensor] = str(exc)
        bgr, depth = converted["rgb"], converted["depth"]
        if bgr is not None and depth is not None and bgr.shape[:2] != depth.shape:
            why = (f"rgb {bgr.shape[:2]} and depth {depth.shape} frames differ in size; the "
                   "sensors must be registered to the same pixels")
            if not keep:
                raise AdafuseError(why + hint)
            # Depth is registered to the RGB camera: the RGB frame sets the frame's pixels.
            bad["depth"], depth = why, None
        return bgr, depth, bad

    def encode(self, sensors: Mapping[str, Any]) -> EncodedFrame:
        """Encode one frame; ``sensors`` maps ``"rgb"`` / ``"depth"`` to arrays or None
        (missing). Raises AdafuseError for malformed arrays or sensors of different sizes
        (``on_bad_sensor="raise"``), or drops them into `EncodedFrame.bad_sensors`
        (``"missing"``); a frame left without any sensor raises `MissingSensorError`."""
        unknown = sorted(set(sensors) - set(SENSORS))
        if unknown:
            raise AdafuseError(f"unknown sensor(s) {', '.join(unknown)}; sensors are "
                               f"{', '.join(SENSORS)}")
        bgr, depth, bad = self._convert(sensors)
        if bgr is None and depth is None:
            if bad:
                # The stream is broken too: the next frame's flow starts from zero.
                self._previous_bgr = None
                raise MissingSensorError("no usable sensor on this frame: " + "; ".join(
                    f"{k}: {v}" for k, v in bad.items()))
            raise AdafuseError("every sensor is missing: pass an rgb or a depth frame")
        size0 = bgr.shape[:2] if bgr is not None else depth.shape
        have = {"rgb": bgr is not None, "depth": depth is not None}
        present = {m: all(have[s] for s in sensors_for(m)) for m in self.modalities}
        images: dict[str, Tensor] = {}
        flow_seconds = 0.0
        for m in self.modalities:
            if not present[m]:
                continue
            if m == "rgb":
                images[m] = self._tensor(bgr)
            elif m == "depth":
                images[m] = self._depth_tensor(depth)
            elif m == "rgb+depth":
                images[m] = self._tensor(np.concatenate((bgr, jet_depth_bgr(depth)), axis=2))
            else:  # flow, from the previous RGB frame of the stream
                t0 = time.perf_counter()
                prev = self._previous_bgr
                if prev is None or prev.shape != bgr.shape:
                    encoded = zero_flow_image(*bgr.shape[:2])
                else:
                    flow = compute_flow(prev, bgr, self.flow_settings.method)
                    encoded = encode_flow(flow, self.flow_settings.max_flow_fraction
                                          * bgr.shape[1])
                flow_seconds += time.perf_counter() - t0
                images[m] = self._tensor(encoded)
        if self.needs_flow:
            # A frame without RGB breaks the stream: flow restarts from zero afterwards.
            self._previous_bgr = bgr
        first = next(iter(images.values()), None)
        size = (tuple(first.shape[-2:]) if first is not None
                else tuple(self._resize(np.zeros((*size0, 3), np.uint8)).shape[:2]))
        return EncodedFrame(images=images, present=present,
                            input_size=(int(size0[0]), int(size0[1])),
                            size=(int(size[0]), int(size[1])), flow_seconds=flow_seconds,
                            bad_sensors=bad)
