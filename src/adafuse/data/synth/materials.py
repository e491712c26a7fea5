"""Surface materials: procedural albedo textures and the infrared reflectivity depth sees.

A texture maps hit points to linear-light albedo (N, 3) in [0, 1] and an infrared reflectivity
(N,) in [0, 1]. Reflectivity drives the depth sensor's return signal: dark fabric, hair and glass
return little infrared light and so produce holes, as in a real Kinect.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

_NOISE_SIZE = 256


def tileable_noise(rng: np.random.Generator, size: int,
                   octaves: tuple[tuple[int, float], ...]) -> np.ndarray:
    """Tileable smooth value noise (size, size) in [-1, 1]: per (cells, weight) octave a
    Gaussian grid of cells x cells upsampled bicubically (wrapped), summed and normalised."""
    layers = []
    for cells, weight in octaves:
        coarse = rng.standard_normal((cells, cells)).astype(np.float32)
        tiled = np.tile(coarse, (3, 3))
        up = cv2.resize(tiled, (3 * size, 3 * size), interpolation=cv2.INTER_CUBIC)
        layers.append(weight * up[size : 2 * size, size : 2 * size])
    noise = np.sum(layers, axis=0)
    return (noise / np.abs(noise).max()).astype(np.float32)


def _make_noise() -> np.ndarray:
    """Tileable smooth value noise in [-1, 1], fixed for the generator (not seeded per dataset)."""
    return tileable_noise(np.random.default_rng(20160101), _NOISE_SIZE,
                          ((8, 0.5), (32, 0.3), (128, 0.2)))


NOISE = _make_noise()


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

    def params(self) -> np.ndarray:
        """This material as one row of the shading table (see `shade_pixels`)."""
        row = np.zeros(PARAM_SIZE)
        row[0] = PATTERNS[self.pattern]
        row[1:4], row[4:7] = self.albedo, self.second
        row[7], row[8], row[9] = self.period, self.grain, self.ir
        return row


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

    def params(self) -> np.ndarray:
        row = np.zeros(PARAM_SIZE)
        row[0] = PATTERNS["poster"]
        row[9] = self.ir
        row[10:15] = (self.u_axis, self.u0, self.z0, self.width, self.height)
        row[15:27] = np.asarray(self.colors, np.float64).ravel()
        return row


# Shading-table layout: pattern code, albedo (3), second colour (3), period, grain, ir,
# poster u axis, u0, z0, width, height, poster colours (4 x 3: background, skin, shirt, trousers).
PATTERNS = {"solid": 0, "checker": 1, "street": 2, "stripes": 3, "windows": 4, "bark": 5,
            "foliage": 5, "poster": 6}
PARAM_SIZE = 27


def shade_pixels(owner: np.ndarray, world: np.ndarray, table: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Albedo (H, W, 3) and infrared reflectivity (H, W) of every pixel.

    owner: (H, W) int32 row of ``table`` (from `Material.params`) per pixel, 0 = sky.
    world: (H, W, 3) float32 hit points. Only visible pixels are shaded (deferred shading).
    """
    albedo = np.zeros(world.shape, np.float32)
    ir = np.zeros(owner.shape, np.float32)
    _shade_kernel(owner, world, np.ascontiguousarray(table), NOISE, albedo, ir)
    return albedo, ir


@njit(cache=True, fastmath=True)
def _noise(u, v, scale, noise):
    return noise[int(v * scale) & (_NOISE_SIZE - 1), int(u * scale) & (_NOISE_SIZE - 1)]


@njit(cache=True, fastmath=True)
def _shade_kernel(owner, world, table, noise, albedo, ir):
    for i in range(owner.shape[0]):
        for j in range(owner.shape[1]):
            m = owner[i, j]
            if m == 0:
                continue
            p = table[m]
            x, y, z = world[i, j, 0], world[i, j, 1], world[i, j, 2]
            code = int(p[0])
            r, g, b = p[1], p[2], p[3]
            refl = p[9]
            second = False
            factor = 1.0
            if code == 1:  # checker tiles on the ground plane
                second = (np.floor(x / p[7]) + np.floor(y / p[7])) % 2 == 0
            elif code == 2:  # road |x| < 4 m, sidewalk tiles to 11 m, grass beyond
                ax = abs(x)
                if ax >= 4.0:
                    tile = (np.floor(x / p[7]) + np.floor(y / p[7])) % 2
                    r, g, b = p[4], p[5], p[6]
                    factor = 1.0 - 0.12 * tile
                    refl = 0.55
                    if ax > 11.0:
                        r, g, b, factor = 0.1, 0.22, 0.07, 1.0
                elif abs(ax - 0.1) < 0.08 and (y % 6.0) < 3.0:  # dashed centre line
                    r, g, b = 0.8, 0.8, 0.75
            elif code == 3:  # horizontal stripes (clothing)
                second = np.floor(z / p[7] * 4.0) % 2 == 0
            elif code == 4:  # facade with glass panes 2.1 x 2.1 m every 3 x 3.2 m
                if ((y + x) % 3.0) > 0.9 and (z % 3.2) > 1.1 and z > 1.0:
                    second = True
                    refl = 0.01  # glass returns almost no infrared
            elif code == 5:  # bark, foliage
                factor = 1.0 + 0.45 * _noise(x + y, z * 3.0, 40.0, noise)
            elif code == 6:  # poster of a person
                u = ((x if p[10] == 0 else y) - p[11]) / p[13] - 0.5
                v = (z - p[12]) / p[14]
                k = 0  # background
                if (u / 0.11) ** 2 + ((v - 0.86) / 0.07) ** 2 < 1.0:
                    k = 1
                elif abs(u) < 0.2 and 0.5 < v < 0.79:
                    k = 2
                elif 0.02 < abs(u) < 0.17 and 0.06 < v <= 0.5:
                    k = 3
                r, g, b = p[15 + 3 * k], p[16 + 3 * k], p[17 + 3 * k]
            if second:
                r, g, b = p[4], p[5], p[6]
            grain = 1.0 + p[8] * _noise(x + z, y - z, 25.0, noise)
            albedo[i, j, 0] = min(max(r * factor * grain, 0.0), 1.0)
            albedo[i, j, 1] = min(max(g * factor * grain, 0.0), 1.0)
            albedo[i, j, 2] = min(max(b * factor * grain, 0.0), 1.0)
            ir[i, j] = refl
