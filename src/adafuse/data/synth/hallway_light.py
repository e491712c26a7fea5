"""Light in the hallway: ceiling lamps switched on and off, daylight and sun through windows.

Units as in sensors.py: illuminance in lux, radiance in cd/m^2, seconds. Each sequence has a
`LightingTimeline` (drawn per world, shared by its three sensors) that says what the light
is at every instant:

* ``day``: a clear sky outside (8,000-16,000 lx) and a low sun (15-35 degrees up, within 35
  degrees of the window wall's normal), so sun patches lie across the floor and on the people
  who walk through them; once per sequence a small cloud passes the sun: its edge covers the
  sun over 0.2-0.5 s from 25-40% of the sequence, keeps it covered for 15-25% of the
  sequence and uncovers it as fast. The lamps are on (60%) or off all along.
* ``evening``: outside is dark (0.5-10 lx: dusk or night with city light); the lamps (200-500
  lx) are switched on or off once, between 30% and 70% of the sequence; with them off only
  emergency lighting is left (0.3-3 lx, as InOutDoor-Sim's dark corridors), where the RGB
  camera fails.

So every sequence has two conditions (sun and cloud, or lamps on and off).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from adafuse.data.synth.frames import DARK_LUX_RANGE
from adafuse.data.synth.hallway_world import ZONE_LAMP, ZONE_WINDOW, Hallway
from adafuse.data.synth.render import ZONE_SKY, GeometryBuffers
from adafuse.data.synth.sensors import Illumination, sun_shadowed

HALLWAY_TIMES_OF_DAY = ("day", "evening")
# Full sun's illuminance: `Illumination.ambient_ir` is relative to it (sensors.py).
FULL_SUN_LUX = 60000.0
LAMP_TINT = np.array([1.1, 1.0, 0.85], np.float32)  # warm white fluorescent / LED
DAYLIGHT_TINT = np.array([0.95, 1.0, 1.08], np.float32)


@dataclass(frozen=True)
class HallwayLightingModel:
    """How daylight comes in and how the lamps look (documented in docs/dataset.md).

    glass_transmission: fraction of visible light the window panes pass.
    glass_ir_transmission: fraction of the sun's near infrared they pass (float glass passes
    most of it: a sun patch indoors blinds a structured-light sensor as outdoors).
    glass_reflection: fraction of the indoor light a pane reflects (dark windows at night
    show a dim reflection, not black). ground_albedo: mean albedo of what a window sees below
    the horizon. lamp_luminance: cd/m^2 of a lamp panel per lux the lamps give (a 400 lx
    hallway's panels glow at 6,000 cd/m^2: they saturate the camera).
    """

    glass_transmission: float = 0.8
    glass_ir_transmission: float = 0.75
    glass_reflection: float = 0.08
    ground_albedo: float = 0.2
    lamp_luminance: float = 15.0


@dataclass(frozen=True)
class HallwayLight:
    """The light at one instant: ``lamp_lux`` under a lamp row (0 when off), ``base_lux``
    always there (emergency lighting, neighbouring rooms), ``sky_lux`` the horizontal
    illuminance outdoors from the sky, ``sun_lux`` direct sun outdoors after clouds and
    ``sun_direction`` (3,) the unit vector towards the sun."""

    lamp_lux: float
    base_lux: float
    sky_lux: float
    sun_lux: float
    sun_direction: np.ndarray


@dataclass(frozen=True)
class LightingTimeline:
    """A world's light over its sequence (module docstring), changed at ``event_s``.

    Evening: the lamps are on before the event when ``first_on``, off after (or the
    reverse). Day: a cloud's edge starts covering the sun at the event, taking ``ramp_s``
    seconds, and ``cloud_s`` seconds later starts uncovering it as fast; ``lamps_on`` is the
    lamps' state all day.
    """

    time_of_day: str
    event_s: float
    first_on: bool
    lamp_lux: float
    base_lux: float
    sky_lux: float
    sun_lux: float
    sun_direction: tuple[float, float, float]
    ramp_s: float = 0.0
    cloud_s: float = 0.0
    lamps_on: bool = True

    def at(self, time: float) -> HallwayLight:
        before = time < self.event_s
        sun = np.asarray(self.sun_direction, np.float64)
        if self.time_of_day == "evening":
            on = before == self.first_on
            return HallwayLight(self.lamp_lux if on else 0.0, self.base_lux, self.sky_lux,
                                0.0, sun)
        # Smoothstep through each cloud edge; behind the cloud the sun casts no patches.
        def edge(start: float) -> float:
            u = float(np.clip((time - start) / max(self.ramp_s, 1e-6), 0.0, 1.0))
            return u * u * (3 - 2 * u)

        covered = edge(self.event_s) - edge(self.event_s + self.ramp_s + self.cloud_s)
        sun_lux = self.sun_lux * (1.0 - covered)
        return HallwayLight(self.lamp_lux if self.lamps_on else 0.0, self.base_lux,
                            self.sky_lux, sun_lux, sun)


def draw_timeline(time_of_day: str, duration_s: float, window_side: float,
                  rng: np.random.Generator) -> LightingTimeline:
    """The light of one world over ``duration_s`` seconds (module docstring)."""
    base = float(np.exp(rng.uniform(*np.log(DARK_LUX_RANGE))))
    if time_of_day == "evening":
        return LightingTimeline("evening", float(rng.uniform(0.3, 0.7)) * duration_s,
                                bool(rng.random() < 0.5), float(rng.uniform(200, 500)), base,
                                float(rng.uniform(0.5, 10.0)), 0.0, (0.0, 0.0, -1.0))
    elevation = np.radians(rng.uniform(15, 35))
    # Horizontal direction out through the window wall, within 35 degrees of its normal, so
    # the patches lie on the floor beside their windows, also near the rig.
    azimuth = np.radians(rng.uniform(-35, 35)) + (0.0 if window_side > 0 else np.pi)
    sun = (float(np.cos(elevation) * np.cos(azimuth)), float(np.cos(elevation) * np.sin(azimuth)),
           float(np.sin(elevation)))
    ramp = float(rng.uniform(0.2, 0.5))
    return LightingTimeline("day", float(rng.uniform(0.25, 0.4)) * duration_s, True,
                            float(rng.uniform(250, 500)), base, float(rng.uniform(8000, 16000)),
                            float(rng.uniform(45000, 70000)), sun, ramp_s=ramp,
                            cloud_s=float(rng.uniform(0.15, 0.25)) * duration_s,
                            lamps_on=bool(rng.random() < 0.6))


@njit(cache=True, fastmath=True)
def _window_hit(px, py, pz, s, window_x, windows):
    """True when the ray from (px, py, pz) along ``s`` leaves through a window aperture."""
    if abs(s[0]) < 1e-9:
        return False
    t = (window_x - px) / s[0]
    if t <= 0.0:
        return False
    qy, qz = py + t * s[1], pz + t * s[2]
    for w in range(windows.shape[0]):
        if windows[w, 0] <= qy <= windows[w, 1] and windows[w, 2] <= qz <= windows[w, 3]:
            return True
    return False


@njit(cache=True)
def _sun_candidates(zone, normal, world, s, window_x, windows):
    """(H, W) bool: indoor surfaces facing the sun that it reaches through a window."""
    out = np.zeros(zone.shape, np.bool_)
    for i in range(zone.shape[0]):
        for j in range(zone.shape[1]):
            if zone[i, j] != 0:
                continue
            if normal[i, j, 0] * s[0] + normal[i, j, 1] * s[1] + normal[i, j, 2] * s[2] <= 0.0:
                continue
            out[i, j] = _window_hit(world[i, j, 0], world[i, j, 1], world[i, j, 2], s,
                                    window_x, windows)
    return out


@njit(cache=True)
def _hallway_kernel(zone, normal, world, albedo, shade_half, lamp_lux, base_lux, lamp_spacing,
                    lamp_offset, window_x, side, windows, window_lum, sun_in, sun_ir, s,
                    lamp_lum, reflection, lamp_tint, day_tint, radiance, sun_fraction,
                    ambient_ir, illuminance):
    inv_pi = 1.0 / np.pi
    for i in range(zone.shape[0]):
        for j in range(zone.shape[1]):
            z = zone[i, j]
            nx, ny, nz = normal[i, j, 0], normal[i, j, 1], normal[i, j, 2]
            px, py, pz = world[i, j, 0], world[i, j, 1], world[i, j, 2]
            sun_fraction[i, j] = 0.0
            ambient_ir[i, j] = 0.0
            illuminance[i, j] = -1.0  # not a lit surface (panes, lamps, nothing hit)
            if z == ZONE_SKY:
                for c in range(3):
                    radiance[i, j, c] = 0.0
                continue
            if z == ZONE_WINDOW:
                # The view out: ground below, brighter sky above (by the height on the pane),
                # plus the pane's reflection of the lit hallway.
                f = min(max((pz - windows[0, 2]) / (windows[0, 3] - windows[0, 2]), 0.0), 1.0)
                out = window_lum * (0.5 + f)
                refl = reflection * (lamp_lux + base_lux) * inv_pi
                for c in range(3):
                    radiance[i, j, c] = albedo[i, j, c] * (out * day_tint[c]
                                                           + refl * lamp_tint[c])
                continue
            cl = np.cos(np.pi * (py - lamp_offset) / lamp_spacing)
            e_lamp = (lamp_lux * (0.55 + 0.45 * cl * cl) + base_lux) * (0.6 + 0.4 * nz)
            if z == ZONE_LAMP:
                glow = lamp_lum * lamp_lux + e_lamp * inv_pi
                for c in range(3):
                    radiance[i, j, c] = albedo[i, j, c] * glow * lamp_tint[c]
                continue
            # Diffuse daylight: each window an area light of the outside's luminance,
            # E = L A cos(surface) cos(window) / d^2 (d at least the window's size).
            e_day = 0.0
            for w in range(windows.shape[0]):
                area = (windows[w, 1] - windows[w, 0]) * (windows[w, 3] - windows[w, 2])
                tx = window_x - px
                ty = 0.5 * (windows[w, 0] + windows[w, 1]) - py
                tz = 0.5 * (windows[w, 2] + windows[w, 3]) - pz
                d2 = max(tx * tx + ty * ty + tz * tz, area)
                cos_s = max(nx * tx + ny * ty + nz * tz, 0.0)
                e_day += window_lum * area * cos_s * max(side * tx, 0.0) / (d2 * d2)
            f = 0.0
            if sun_in > 0.0:
                cos_sun = nx * s[0] + ny * s[1] + nz * s[2]
                if cos_sun > 0.0 and _window_hit(px, py, pz, s, window_x, windows):
                    f = min(cos_sun, 1.0) * shade_half[i // 2, j // 2]
            sun_fraction[i, j] = f
            ambient_ir[i, j] = sun_ir * f
            e_sun = sun_in * f
            illuminance[i, j] = e_lamp + e_day + e_sun
            for c in range(3):
                radiance[i, j, c] = albedo[i, j, c] * inv_pi * (
                    e_lamp * lamp_tint[c] + (e_day + e_sun) * day_tint[c])


def illuminate_hallway(geo: GeometryBuffers, light: HallwayLight, hall: Hallway,
                       casters: list[tuple[np.ndarray, float]],
                       model: HallwayLightingModel | None = None
                       ) -> tuple[Illumination, np.ndarray]:
    """Radiance of every pixel of a hallway render, and the illuminance (H, W) in lux of
    every lit surface (-1 for panes and lamps, which emit).

    Lamps: rows every ``lamp_spacing`` metres, floors lit more than walls (as
    `adafuse.data.synth.sensors.illuminate` lights a corridor). Daylight through each window:
    an area light of the view out, L = t (sky/2 + ground/2) / pi with the ground at
    ``ground_albedo`` under sky and sun. Direct sun where the ray towards the sun leaves
    through a window aperture and no person (``casters``: (centre (3,), stature)) or box in
    ``hall.occluders`` blocks it (shadow rays at half resolution, as outdoors).
    ``ambient_ir``: the sun patch's infrared through glass, relative to full sun.
    """
    model = model or HallwayLightingModel()
    h, w = geo.zone.shape
    s = np.asarray(light.sun_direction, np.float64)
    windows = np.ascontiguousarray(hall.windows, np.float64)
    if windows.shape[0] == 0:
        windows = np.array([[0.0, 0.0, 1.0, 2.0]])  # no window: an empty aperture
    shade_half = np.zeros(((h + 1) // 2, (w + 1) // 2), np.float32)
    sun_in = light.sun_lux * model.glass_transmission
    if sun_in > 0 and hall.window_side * s[0] > 0:
        cand = _sun_candidates(geo.zone[::2, ::2], geo.normal[::2, ::2], geo.world[::2, ::2],
                               s, hall.window_x, windows)
        ys, xs = np.nonzero(cand)
        if len(ys):
            pts = geo.world[::2, ::2][ys, xs].astype(np.float64)
            shade_half[ys, xs] = ~sun_shadowed(pts, s, hall.occluders, casters)
    else:
        sun_in = 0.0
    sky = light.sky_lux
    ground = model.ground_albedo * (sky + light.sun_lux * max(s[2], 0.0))
    window_lum = model.glass_transmission * 0.5 * (sky + ground) / np.pi
    radiance = np.empty((h, w, 3), np.float32)
    sun_fraction = np.empty((h, w), np.float32)
    ambient_ir = np.empty((h, w), np.float32)
    illuminance = np.empty((h, w), np.float32)
    sun_ir = model.glass_ir_transmission * light.sun_lux / FULL_SUN_LUX
    _hallway_kernel(geo.zone, geo.normal, geo.world, geo.albedo, shade_half,
                    float(light.lamp_lux), float(light.base_lux), float(hall.lamp_spacing),
                    float(hall.lamp_offset), float(hall.window_x), float(hall.window_side),
                    windows, float(window_lum), float(sun_in), float(sun_ir), s,
                    float(model.lamp_luminance), float(model.glass_reflection), LAMP_TINT,
                    DAYLIGHT_TINT, radiance, sun_fraction, ambient_ir, illuminance)
    return Illumination(radiance, sun_fraction, ambient_ir), illuminance
