"""Depth registration: depth is taken to be registered to the colour camera (the same pixels,
as the RGB-D drivers' ``aligned_depth_to_color`` / ``depth_registered`` topics are).
`check_registered` refuses depth images of another size than the colour images and, where the
two topics' ``frame_id`` differ, warns once; given both ``camera_info`` topics, depth is
reprojected into the colour camera instead (`DepthRegistration`: pinhole cameras with their
plumb-bob distortion; the two optical centres are taken to coincide, since camera_info does
not hold the transform between the cameras).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from adafuse.core.errors import AdafuseError
from adafuse.data.real.bags.indexing import TopicIndex
from adafuse.data.real.bags.reading import Bag

__all__ = ["CameraModel", "DepthRegistration", "check_registered"]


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


def check_registered(bag: Bag, topics: dict[str, str | None], index: dict[str, TopicIndex],
                     warn: Callable[[str], None] | None) -> None:
    """AdafuseError where depth and colour images differ in size (depth cannot be registered
    then); ``warn`` where the two topics' frame ids differ (depth is taken to be registered)."""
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
