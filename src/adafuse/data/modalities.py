"""Modality encoders: one frame of a dataset -> the uint8 image an expert reads.

Every encoder returns an (H, W, C) uint8 array in the networks' channel order, which is Caffe's
BGR for colour-like images (the pixel means of METHOD.md, BGR 102.98, 115.95, 122.77, are
subtracted from every 3-channel group by the loader). The registry `MODALITIES` is a plain dict:
adding a modality (thermal, a lidar projection) means writing one encoder function and adding one
entry naming it and the dataset files (``image["modalities"]`` keys) it reads.

Encodings (docs/dataset.md, "Modality inputs"):

* ``rgb``: the RGB PNG as BGR.
* ``depth``: `adafuse.data.encoders.depth_to_jet` of the 16-bit millimetre PNG (jet over a fixed
  0.5-8 m, missing depth black), as BGR.
* ``flow``: optical flow from the previous frame of the sequence, see `adafuse.data.flow`
  (channels u, v, magnitude; zero flow (128, 128, 0) on a sequence's first frame; cached).
* ``rgb+depth``: the two stacked, 6 channels (BGR then jet BGR) for channel (early) fusion.
* ``rgb+depth+flow``: those six, then the flow channels: channel fusion of RGB-D-OF (9).
* ``thermal``: the LWIR image (`adafuse.data.encoders.thermal_to_8bit`: 8-bit as stored,
  16-bit raw stretched per frame between its 1st and 99th percentile) as grey in all three
  channels; a measurement of temperature, not colour, so training flips it but never
  colour-jitters it.
* ``rgb+thermal``: RGB as BGR then thermal, 6 channels, for channel fusion of RGB-T.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from adafuse.core.errors import AdafuseError
from adafuse.data.encoders import DEPTH_FAR_M, DEPTH_NEAR_M, depth_to_jet, thermal_to_8bit
from adafuse.data.flow import FlowCache

__all__ = [
    "MODALITIES",
    "PIXEL_MEANS_BGR",
    "FrameContext",
    "Modality",
    "encode_depth",
    "encode_flow_frame",
    "encode_rgb",
    "encode_rgb_depth",
    "encode_rgb_thermal",
    "encode_thermal",
    "get_modality",
    "pixel_means",
    "read_depth_mm",
    "read_thermal",
]

# Fast R-CNN's ImageNet pixel means in BGR order, also subtracted from jet depth and flow
# images (as the release does for jet depth).
PIXEL_MEANS_BGR = (102.98, 115.95, 122.77)


@dataclass(frozen=True)
class FrameContext:
    """What an encoder may read for one frame.

    Attributes:
        root: dataset folder (file paths in ``image`` are relative to it).
        image: the frame's ``images`` record from annotations.json.
        previous: the record of the previous frame of the same sequence, or None for the first.
        flow_cache: makes and caches flow images (None when the modality needs no flow).
    """

    root: Path
    image: Mapping[str, Any]
    previous: Mapping[str, Any] | None = None
    flow_cache: FlowCache | None = None

    def path(self, source: str, image: Mapping[str, Any] | None = None) -> Path:
        """File of dataset modality ``source`` (e.g. "rgb", "depth") of ``image`` (default the
        current frame)."""
        record = self.image if image is None else image
        try:
            rel = record["modalities"][source]
        except KeyError:
            raise AdafuseError(
                f"{self.root / 'annotations.json'}: image {record.get('id')} has no "
                f"{source!r} file"
            ) from None
        return self.root / rel


Encoder = Callable[[FrameContext], np.ndarray]


@dataclass(frozen=True)
class Modality:
    """A registry entry.

    Attributes:
        encode: FrameContext -> (H, W, channels) uint8, network channel order.
        sources: dataset modalities (keys of ``image["modalities"]``) the encoder reads.
        channels: number of channels it returns (a multiple of 3: means are per BGR group).
        needs_flow: whether it reads `FrameContext.flow_cache` and the previous frame.
        camera_groups: first channels of the 3-channel groups that are camera colour (BGR),
            which training may colour-jitter (`adafuse.data.augment`); measurements encoded
            as colours (jet depth, flow) are left out.
        horizontal_motion_channels: channels that encode horizontal motion around 128
            (flow's u), negated when training flips an image.
    """

    encode: Encoder
    sources: tuple[str, ...]
    channels: int = 3
    needs_flow: bool = False
    camera_groups: tuple[int, ...] = ()
    horizontal_motion_channels: tuple[int, ...] = ()


def encode_rgb(ctx: FrameContext) -> np.ndarray:
    """(H, W, 3) uint8 BGR."""
    path = ctx.path("rgb")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise AdafuseError(f"{path}: missing or unreadable RGB image")
    return img


def read_depth_mm(path: Path) -> np.ndarray:
    """(H, W) uint16 millimetres, 0 = no reading."""
    depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if depth is None:
        raise AdafuseError(f"{path}: missing or unreadable depth image")
    if depth.ndim != 2 or depth.dtype != np.uint16:
        raise AdafuseError(
            f"{path}: depth must be a single-channel 16-bit PNG, got {depth.dtype} {depth.shape}"
        )
    return depth


def encode_depth(ctx: FrameContext) -> np.ndarray:
    """(H, W, 3) uint8 BGR jet colours over a fixed DEPTH_NEAR_M-DEPTH_FAR_M range, missing
    depth (0) black."""
    rgb = depth_to_jet(read_depth_mm(ctx.path("depth")), DEPTH_NEAR_M, DEPTH_FAR_M)
    return np.ascontiguousarray(rgb[..., ::-1])


def encode_flow_frame(ctx: FrameContext) -> np.ndarray:
    """(H, W, 3) uint8 encoded flow (u, v, magnitude) from the previous frame; see
    `adafuse.data.flow` for the encoding and the first-frame rule."""
    if ctx.flow_cache is None:
        raise ValueError("the flow modality needs a FlowCache in the FrameContext")
    previous = None if ctx.previous is None else ctx.path("rgb", ctx.previous)
    return ctx.flow_cache.encoded(
        current=ctx.path("rgb"), previous=previous, sequence=str(ctx.image.get("sequence", ""))
    )


def _stack(ctx: FrameContext, first: tuple[str, Encoder], second: tuple[str, Encoder]
           ) -> np.ndarray:
    """Two encoders' (H, W, 3) images of registered sensors (source name, encoder)
    concatenated along the channels; AdafuseError naming both files if they differ in size."""
    (name_a, encode_a), (name_b, encode_b) = first, second
    a, b = encode_a(ctx), encode_b(ctx)
    if a.shape != b.shape:
        raise AdafuseError(
            f"{ctx.path(name_a)} and {ctx.path(name_b)} differ in size: {a.shape[:2]} vs "
            f"{b.shape[:2]}"
        )
    return np.concatenate((a, b), axis=2)


def encode_rgb_depth(ctx: FrameContext) -> np.ndarray:
    """(H, W, 6) uint8: RGB as BGR (channels 0-2), then jet depth as BGR (channels 3-5)."""
    return _stack(ctx, ("rgb", encode_rgb), ("depth", encode_depth))


def encode_rgb_depth_flow(ctx: FrameContext) -> np.ndarray:
    """(H, W, 9) uint8: `encode_rgb_depth`'s six channels, then encoded flow (channels 6-8)."""
    return np.concatenate((encode_rgb_depth(ctx), encode_flow_frame(ctx)), axis=2)


def read_thermal(path: Path) -> np.ndarray:
    """(H, W) uint8 or uint16 as stored; a 3-channel file (the JPEGs of KAIST and LLVIP store
    the grey LWIR image in three equal channels) gives its first channel."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise AdafuseError(f"{path}: missing or unreadable thermal image")
    if img.ndim == 3:
        img = img[..., 0]
    if img.dtype not in (np.uint8, np.uint16):
        raise AdafuseError(f"{path}: thermal must be an 8- or 16-bit image, got {img.dtype}")
    return img


def encode_thermal(ctx: FrameContext) -> np.ndarray:
    """(H, W, 3) uint8: the 8-bit thermal grey level (`thermal_to_8bit`) in every channel, so
    that the 3-channel experts (and their pixel means) take it as they take a grey photo."""
    grey = thermal_to_8bit(read_thermal(ctx.path("thermal")))
    return np.ascontiguousarray(np.repeat(grey[..., None], 3, axis=2))


def encode_rgb_thermal(ctx: FrameContext) -> np.ndarray:
    """(H, W, 6) uint8: RGB as BGR (channels 0-2), then thermal grey (channels 3-5)."""
    return _stack(ctx, ("rgb", encode_rgb), ("thermal", encode_thermal))


MODALITIES: dict[str, Modality] = {
    "rgb": Modality(encode=encode_rgb, sources=("rgb",), camera_groups=(0,)),
    "depth": Modality(encode=encode_depth, sources=("depth",)),
    "flow": Modality(encode=encode_flow_frame, sources=("rgb",), needs_flow=True,
                     horizontal_motion_channels=(0,)),
    "rgb+depth": Modality(encode=encode_rgb_depth, sources=("rgb", "depth"), channels=6,
                          camera_groups=(0,)),
    "rgb+depth+flow": Modality(encode=encode_rgb_depth_flow, sources=("rgb", "depth"),
                               channels=9, needs_flow=True, camera_groups=(0,),
                               horizontal_motion_channels=(6,)),
    # Thermal grey levels are temperatures: no camera_groups, so never colour-jittered.
    "thermal": Modality(encode=encode_thermal, sources=("thermal",)),
    "rgb+thermal": Modality(encode=encode_rgb_thermal, sources=("rgb", "thermal"), channels=6,
                            camera_groups=(0,)),
}


def get_modality(name: str) -> Modality:
    """The registry entry for ``name``, or an AdafuseError listing the valid names."""
    try:
        return MODALITIES[name]
    except KeyError:
        raise AdafuseError(
            f"unknown modality {name!r}; choose one of {', '.join(MODALITIES)}"
        ) from None


def pixel_means(channels: int) -> np.ndarray:
    """(channels,) float32: PIXEL_MEANS_BGR repeated for each 3-channel group."""
    if channels % 3 != 0:
        raise ValueError(f"channels must be a multiple of 3, got {channels}")
    return np.tile(np.asarray(PIXEL_MEANS_BGR, np.float32), channels // 3)
