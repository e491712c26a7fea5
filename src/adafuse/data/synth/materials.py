"""Surface materials: procedural albedo textures and the infrared reflectivity depth sees.

A texture maps hit points to linear-light albedo (N, 3) in [0, 1] and an infrared reflectivity
(N,) in [0, 1]. Reflectivity drives the depth sensor's return signal: dark fabric, hair and glass
return little infrared light and so produce holes, as in a real Kinect.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

_NOISE_SIZE = 256


def _make_noise() -> np.ndarray:
    """Tileable smooth value noise in [-1, 1], fixed for the generator (not seeded per dataset)."""
    rng = np.random.default_rng(20160101)
    octaves = []
    for cells, weight in ((8, 0.5), (32, 0.3), (128, 0.2)):
        coarse = rng.standard_normal((cells, cells)).astype(np.float32)
        tiled = np.tile(coarse, (3, 3))
        up = cv2.resize(tiled, (3 * _NOISE_SIZE, 3 * _NOISE_SIZE), interpolation=cv2.INTER_CUBIC)
        octaves.append(weight * up[_NOISE_SIZE : 2 * _NOISE_SIZE, _NOISE_SIZE : 2 * _NOISE_SIZE])
    noise = np.sum(octaves, axis=0)
    return (noise / np.abs(noise).max()).astype(np.float32)


NOISE = _make_noise()


def noise_at(u: np.ndarray, v: np.ndarray, scale: float) -> np.ndarray:
    """Sample the tiled noise at surface coordinates (metres) with ``scale`` texels per metre."""
    # The noise is 256 texels wide, so masking the low 8 bits wraps it (also for negatives).
    iu = (u * np.float32(scale)).astype(np.int32) & (_NOISE_SIZE - 1)
    iv = (v * np.float32(scale)).astype(np.int32) & (_NOISE_SIZE - 1)
    return NOISE[iv, iu]


@dataclass
class Material:
    """How a surface looks: an albedo pattern, infrared reflectivity and indoor/outdoor zone.

    ``pattern``: "solid" (albedo with a little noise), "checker" (floor tiles on the world x/y
    plane, ``period`` metres), "stripes" (horizontal bands, ``period`` metres apart: clothing),
    "windows" (a facade grid of dark glass panes with low reflectivity), "bark", "foliage".
    ``ir``: infrared reflectivity of the base colour. ``zone``: 0 lit by indoor lamps, 1 by sky.
    """

    albedo: tuple[float, float, float]
    ir: float = 0.5
    pattern: str = "solid"
    second: tuple[float, float, float] = (0.0, 0.0, 0.0)
    period: float = 0.5
    grain: float = 0.08
    zone: int = 0

    def shade(self, world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> albedo (N, 3) float32 and infrared reflectivity (N,)."""
        n = len(world)
        base = np.asarray(self.albedo, np.float32)
        ir = np.full(n, self.ir, np.float32)
        if self.pattern == "checker":
            cell = (np.floor(world[:, 0] / self.period) + np.floor(world[:, 1] / self.period)) % 2
            alb = np.where(cell[:, None] > 0, base, np.asarray(self.second, np.float32))
        elif self.pattern == "street":
            # Road (|x| < 4 m, albedo), sidewalk tiles (4-11 m, second), grass beyond.
            ax = np.abs(world[:, 0])
            tile = (np.floor(world[:, 0] / self.period) + np.floor(world[:, 1] / self.period)) % 2
            walk = np.asarray(self.second, np.float32) * (1.0 - 0.12 * tile[:, None])
            alb = np.where((ax < 4.0)[:, None], base, walk)
            alb = np.where((ax > 11.0)[:, None], np.array([0.1, 0.22, 0.07], np.float32), alb)
            lane = (np.abs(ax - 0.1) < 0.08) & ((world[:, 1] % 6.0) < 3.0)  # dashed centre line
            alb = np.where(lane[:, None], np.array([0.8, 0.8, 0.75], np.float32), alb)
            ir = np.where(ax < 4.0, self.ir, 0.55).astype(np.float32)
        elif self.pattern == "stripes":
            band = np.floor(world[:, 2] / self.period * 4.0) % 2
            alb = np.where(band[:, None] > 0, base, np.asarray(self.second, np.float32))
        elif self.pattern == "windows":
            # Facade coordinates: along the wall (x or y) and height z; panes 1.2 x 1.5 m.
            along = world[:, 1] + world[:, 0]
            pane = ((along % 3.0) > 0.9) & ((world[:, 2] % 3.2) > 1.1) & (world[:, 2] > 1.0)
            alb = np.where(pane[:, None], np.asarray(self.second, np.float32), base)
            ir = np.where(pane, 0.01, ir).astype(np.float32)  # glass returns almost no IR
        elif self.pattern in ("bark", "foliage"):
            g = noise_at(world[:, 0] + world[:, 1], world[:, 2] * 3.0, 40.0)
            alb = base * (1.0 + 0.45 * g[:, None])
        else:
            alb = np.broadcast_to(base, (n, 3))
        grain = noise_at(world[:, 0] + world[:, 2], world[:, 1] - world[:, 2], 25.0)
        alb = np.clip(alb * (1.0 + self.grain * grain[:, None]), 0.0, 1.0)
        return alb.astype(np.float32), ir


@dataclass
class PosterMaterial:
    """A wall poster showing a person (an RGB distractor that is flat in depth).

    ``colors`` (4, 3): background, skin, shirt, trousers. The poster hangs on a wall: its
    horizontal axis is world axis ``u_axis`` starting at ``u0``, its bottom edge at height
    ``z0``; the figure is drawn in those poster coordinates.
    """

    colors: np.ndarray
    u_axis: int
    u0: float
    z0: float
    width: float = 0.8
    height: float = 1.6
    ir: float = 0.6
    zone: int = 0

    def shade(self, world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u = (world[:, self.u_axis] - self.u0) / self.width - 0.5  # [-0.5, 0.5], 0 at the centre
        v = (world[:, 2] - self.z0) / self.height  # [0, 1] bottom to top
        bg, skin, shirt, trousers = (np.asarray(c, np.float32) for c in self.colors)
        alb = np.broadcast_to(bg, (len(u), 3)).copy()
        head = (u / 0.11) ** 2 + ((v - 0.86) / 0.07) ** 2 < 1.0
        torso = (np.abs(u) < 0.2) & (v > 0.5) & (v < 0.79)
        legs = (np.abs(u) < 0.17) & (np.abs(u) > 0.02) & (v > 0.06) & (v <= 0.5)
        alb[torso] = shirt
        alb[legs] = trousers
        alb[head] = skin
        return alb, np.full(len(u), self.ir, np.float32)
