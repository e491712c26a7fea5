"""Physically motivated sensor models: scene lighting, an RGB camera and a Kinect-like depth sensor.

All parameters are documented in docs/dataset.md. Units: illuminance in lux, radiance in
cd/m^2 (nit), exposure in seconds, depth in metres inside the model and millimetres on disk.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

from adafuse.data.synth.geometry import AxisBox
from adafuse.data.synth.render import ZONE_INDOOR, ZONE_OUTDOOR, ZONE_SKY, GeometryBuffers

# ---------------------------------------------------------------------------------------------
# Lighting
# ---------------------------------------------------------------------------------------------


DOOR_AREA = 2.6 * 2.4  # m^2, the corridor's exit (world.DOOR_HALF_WIDTH, DOOR_HEIGHT)
DOOR_CENTRE_HEIGHT = 1.2
STREET_ALBEDO = 0.25  # mean albedo of what is seen through the door


@dataclass
class Lighting:
    """Illumination of one frame.

    indoor_lux: horizontal illuminance under the corridor lamps. sky_lux: horizontal illuminance
    from the sky outdoors (about 10,000 lx at midday under sun, 10-300 lx at dusk). sun_lux:
    direct-sun illuminance on a surface facing the sun (0 when the sun is down or hidden).
    sun_direction: unit vector towards the sun. Tints are per-channel illuminant colours.
    lamp_spacing: metres between ceiling lamps, which makes pools of light along the corridor.
    """

    indoor_lux: float
    sky_lux: float
    sun_lux: float
    sun_direction: np.ndarray
    indoor_tint: np.ndarray
    outdoor_tint: np.ndarray
    door_y: float
    lamp_spacing: float = 4.0


@dataclass
class Illumination:
    radiance: np.ndarray  # (H, W, 3) float32, cd/m^2
    sun_fraction: np.ndarray  # (H, W) direct sun on the surface / sun_lux, in [0, 1]
    ambient_ir: np.ndarray  # (H, W) sunlight-like ambient infrared, relative to full sun


def sun_shadowed(points: np.ndarray, direction: np.ndarray, boxes: list[AxisBox],
              casters: list[tuple[np.ndarray, float]]) -> np.ndarray:
    """(N,) bool: the ray from each point towards the sun hits a building or a person.

    ``casters`` are people approximated as upright ellipsoids (centre (3,), stature).
    """
    lo = np.array([b.lo for b in boxes], np.float64).reshape(-1, 3)
    hi = np.array([b.hi for b in boxes], np.float64).reshape(-1, 3)
    centers = np.array([c for c, _ in casters], np.float64).reshape(-1, 3)
    radii = np.array([[0.22, 0.22, s / 2] for _, s in casters], np.float64).reshape(-1, 3)
    return _shadow_kernel(np.ascontiguousarray(points, np.float64),
                          np.asarray(direction, np.float64), lo, hi, centers, radii)


@njit(cache=True, fastmath=True)
def _shadow_kernel(points, d, lo, hi, centers, radii):
    out = np.zeros(points.shape[0], np.bool_)
    for i in range(points.shape[0]):
        p = points[i] + 1e-3 * d
        for b in range(lo.shape[0]):
            t_enter, t_exit = -np.inf, np.inf
            for k in range(3):
                if abs(d[k]) < 1e-12:
                    if p[k] < lo[b, k] or p[k] > hi[b, k]:
                        t_enter = np.inf
                    continue
                ta = (lo[b, k] - p[k]) / d[k]
                tb = (hi[b, k] - p[k]) / d[k]
                t_enter = max(t_enter, min(ta, tb))
                t_exit = min(t_exit, max(ta, tb))
            if t_enter <= t_exit and t_exit > 0:
                out[i] = True
                break
        if out[i]:
            continue
        for c in range(centers.shape[0]):
            o0 = (p[0] - centers[c, 0]) / radii[c, 0]
            o1 = (p[1] - centers[c, 1]) / radii[c, 1]
            o2 = (p[2] - centers[c, 2]) / radii[c, 2]
            d0, d1, d2 = d[0] / radii[c, 0], d[1] / radii[c, 1], d[2] / radii[c, 2]
            a = d0 * d0 + d1 * d1 + d2 * d2
            bb = o0 * d0 + o1 * d1 + o2 * d2
            cc = o0 * o0 + o1 * o1 + o2 * o2 - 1.0
            if cc > 0 and bb < 0 and bb * bb - a * cc > 0:
                out[i] = True
                break
    return out


def illuminate(geo: GeometryBuffers, light: Lighting, boxes: list[AxisBox],
               casters: list[tuple[np.ndarray, float]]) -> Illumination:
    """Radiance of every pixel: Lambertian surfaces under lamps, sky and sun; a sky dome.

    Indoors: lamps every ``lamp_spacing`` metres, floors lit more than walls, plus daylight
    through the open door as an area light of the street's mean luminance,
    E = L * A * cos(surface) * cos(door) / d^2 (d at least the door's size). Outdoors: sky
    light by the normal's elevation and direct sun where the shadow rays reach it.
    """
    h, w = geo.zone.shape
    shade_half = np.zeros(((h + 1) // 2, (w + 1) // 2), np.float32)
    sun = light.sun_lux > 0 and bool((geo.zone == ZONE_OUTDOOR).any())
    if sun:
        # Shadow rays at half resolution: shadows are large and the optics blur them anyway.
        lit_half = (geo.zone[::2, ::2] == ZONE_OUTDOOR) & (
            geo.normal[::2, ::2] @ light.sun_direction.astype(np.float32) > 0)
        ys, xs = np.nonzero(lit_half)
        pts = geo.world[::2, ::2][ys, xs].astype(np.float64)
        shade_half[ys, xs] = ~sun_shadowed(pts, light.sun_direction, boxes, casters)
    street = STREET_ALBEDO * (light.sky_lux + 0.5 * light.sun_lux) / np.pi
    radiance = np.empty((h, w, 3), np.float32)
    sun_fraction = np.empty((h, w), np.float32)
    ambient_ir = np.empty((h, w), np.float32)
    _light_kernel(geo.zone, geo.normal, geo.world, geo.albedo, geo.rays_world, geo.ray_length,
                  shade_half, float(light.indoor_lux), float(light.sky_lux),
                  float(light.sun_lux) if sun else 0.0,
                  np.asarray(light.sun_direction, np.float64), float(light.lamp_spacing),
                  float(light.door_y) if np.isfinite(light.door_y) else np.inf, float(street),
                  light.indoor_tint.astype(np.float32), light.outdoor_tint.astype(np.float32),
                  radiance, sun_fraction, ambient_ir)
    return Illumination(radiance, sun_fraction, ambient_ir)


@njit(cache=True)
def _light_kernel(zone, normal, world, albedo, rays, ray_length, shade_half, indoor_lux,
                  sky_lux, sun_lux, sun_dir, lamp_spacing, door_y, street, indoor_tint,
                  outdoor_tint, radiance, sun_fraction, ambient_ir):
    inv_pi = 1.0 / np.pi
    sky_ir = 0.1 * sky_lux / 60000.0
    sky_colour = (0.75, 0.9, 1.2)
    for i in range(zone.shape[0]):
        for j in range(zone.shape[1]):
            z = zone[i, j]
            nx, ny, nz = normal[i, j, 0], normal[i, j, 1], normal[i, j, 2]
            sun_fraction[i, j] = 0.0
            ambient_ir[i, j] = 0.0
            if z == ZONE_SKY:
                elev = min(max(-rays[i, j, 2] / ray_length[i, j], 0.0), 1.0)
                lum = sky_lux * inv_pi * (1.0 - 0.4 * elev)
                for c in range(3):
                    radiance[i, j, c] = lum * outdoor_tint[c] * sky_colour[c]
                continue
            if z == ZONE_INDOOR:
                cl = np.cos(np.pi * world[i, j, 1] / lamp_spacing)
                e = indoor_lux * (0.55 + 0.45 * cl * cl) * (0.6 + 0.4 * nz)
                if door_y < np.inf:
                    tx = -world[i, j, 0]
                    ty = door_y - world[i, j, 1]
                    tz = DOOR_CENTRE_HEIGHT - world[i, j, 2]
                    d2 = max(tx * tx + ty * ty + tz * tz, DOOR_AREA)
                    cos_s = max(nx * tx + ny * ty + nz * tz, 0.0)
                    e += street * DOOR_AREA * cos_s * max(ty, 0.0) / (d2 * d2)
                tint = indoor_tint
            else:
                e = sky_lux * (0.55 + 0.45 * nz)
                if sun_lux > 0.0:
                    cos_sun = nx * sun_dir[0] + ny * sun_dir[1] + nz * sun_dir[2]
                    if cos_sun > 0.0:
                        f = min(cos_sun, 1.0) * shade_half[i // 2, j // 2]
                        sun_fraction[i, j] = f
                        e += sun_lux * f
                ambient_ir[i, j] = sun_fraction[i, j] + sky_ir
                tint = outdoor_tint
            for c in range(3):
                radiance[i, j, c] = albedo[i, j, c] * e * inv_pi * tint[c]


# ---------------------------------------------------------------------------------------------
# RGB camera
# ---------------------------------------------------------------------------------------------


@dataclass
class RGBCameraModel:
    """A rolling-average auto-exposure camera with shot and read noise.

    sensitivity: electrons per (cd/m^2 * s) at a pixel. full_well: electrons at saturation.
    read_noise: electrons RMS. exposure_min/max: seconds (max = one 30 Hz frame).
    gain_max: analogue gain limit; beyond it, dark scenes simply come out dark.
    ae_target: mean linear level the exposure aims for; ae_speed: fraction of the log error
    corrected per frame (cameras adapt over several frames, so a door to the sun over-exposes).
    awb_strength: how much of the illuminant colour grey-world white balance removes.
    """

    sensitivity: float = 2500.0
    full_well: float = 6000.0
    read_noise: float = 3.0
    exposure_min: float = 2e-5
    exposure_max: float = 1.0 / 30.0
    gain_max: float = 16.0
    ae_target: float = 0.18
    ae_speed: float = 0.35
    awb_strength: float = 0.8
    gamma: float = 2.2


@dataclass
class ExposureState:
    log_exposure_product: float | None = None  # log(exposure time * gain) of the last frame


@dataclass
class Capture:
    image: np.ndarray  # (H, W, 3) uint8, RGB
    exposure_s: float
    gain: float
    blur_px: float


def metered_level(radiance: np.ndarray) -> float:
    """The log-average (geometric mean) radiance below the top fifth of the frame (the sky).

    A log average exposes for the scene rather than for a small very bright patch: from a dark
    corridor the sunlit door blows out instead of turning the corridor black.
    """
    h = radiance.shape[0]
    g = radiance[h // 5 :: 2, ::2, 1]
    return float(np.exp(np.log(np.maximum(g, 1e-4)).mean()))


def motion_blur(image: np.ndarray, blur_xy: tuple[float, float]) -> np.ndarray:
    """Linear motion blur by a line kernel of length |blur_xy| pixels in its direction."""
    length = float(np.hypot(*blur_xy))
    if length < 1.0:
        return image
    size = int(np.ceil(length)) | 1
    kernel = np.zeros((size, size), np.float32)
    c = size // 2
    dx, dy = blur_xy[0] / length, blur_xy[1] / length
    half = (length - 1) / 2
    for s in np.linspace(-half, half, max(2, int(np.ceil(length)) * 2)):
        kernel[int(round(c + s * dy)), int(round(c + s * dx))] += 1.0
    kernel /= kernel.sum()
    return cv2.filter2D(image, -1, kernel, borderType=cv2.BORDER_REFLECT)


def capture_rgb(radiance: np.ndarray, cam: RGBCameraModel, state: ExposureState,
                angular_velocity: tuple[float, float], focal_px: float,
                rng: np.random.Generator, frames_elapsed: int = 1) -> Capture:
    """Expose, blur, add noise, white-balance and gamma-encode one frame.

    angular_velocity: (yaw rate, pitch rate) in rad/s; the image moves by focal * rate * exposure
    pixels during the exposure, which is why dark scenes (long exposure) blur more.
    frames_elapsed: 30 Hz frames since the previous call; the auto-exposure adapts as over that
    many frames (towards the current scene), so a sparse dataset adapts as fast in seconds.
    """
    wanted = np.log(cam.ae_target * cam.full_well / (cam.sensitivity * metered_level(radiance)))
    if state.log_exposure_product is None:
        state.log_exposure_product = float(wanted)
    else:
        speed = 1.0 - (1.0 - cam.ae_speed) ** max(1, frames_elapsed)
        state.log_exposure_product += speed * float(wanted - state.log_exposure_product)
    product = float(np.exp(state.log_exposure_product))
    exposure = float(np.clip(product, cam.exposure_min, cam.exposure_max))
    gain = float(np.clip(product / exposure, 1.0, cam.gain_max))

    blur = (focal_px * angular_velocity[0] * exposure, focal_px * angular_velocity[1] * exposure)
    blurred = motion_blur(radiance, blur)
    noise = rng.standard_normal(blurred.shape, np.float32)
    # Grey-world white balance that removes most, not all, of the illuminant's colour cast.
    sample = np.minimum(blurred[::4, ::4] * (cam.sensitivity * exposure), cam.full_well)
    means = sample.reshape(-1, 3).mean(axis=0) + 1e-6
    wb = ((means[1] / means) ** cam.awb_strength).astype(np.float64)
    encoded = np.empty(blurred.shape, np.uint8)
    _expose_kernel(blurred, noise, float(cam.sensitivity * exposure), float(cam.read_noise**2),
                   float(cam.full_well), wb * gain / cam.full_well, _gamma_lut(cam.gamma),
                   encoded)
    return Capture(encoded, exposure, gain, float(np.hypot(*blur)))


@njit(cache=True)
def _expose_kernel(radiance, noise, electrons_per_nit, read_var, full_well, scale, lut, out):
    """Charge with shot and read noise, capped by the full well (saturated pixels are flat),
    then white balance and gain (``scale`` per channel) and the output gamma table."""
    top = lut.shape[0] - 1
    for i in range(radiance.shape[0]):
        for j in range(radiance.shape[1]):
            for c in range(3):
                e = radiance[i, j, c] * electrons_per_nit
                q = min(e + noise[i, j, c] * np.sqrt(e + read_var), full_well)
                v = min(max(q * scale[c], 0.0), 1.0)
                out[i, j, c] = lut[int(v * top + 0.5)]


_LUTS: dict[float, np.ndarray] = {}


def _gamma_lut(gamma: float) -> np.ndarray:
    """12-bit linear -> 8-bit gamma-encoded table (a camera's output LUT)."""
    if gamma not in _LUTS:
        x = np.linspace(0.0, 1.0, 4096)
        _LUTS[gamma] = (np.power(x, 1.0 / gamma) * 255.0 + 0.5).astype(np.uint8)
    return _LUTS[gamma]


# ---------------------------------------------------------------------------------------------
# Depth sensor
# ---------------------------------------------------------------------------------------------


@dataclass
class DepthSensorModel:
    """Kinect-like active depth.

    A pixel returns when its infrared signal, reflectivity * sqrt(cos incidence) / z^2, clears a
    threshold (``signal_threshold`` at 1 m, soft by ``softness`` in log units); sunlight on the
    surface raises the threshold (``sun_interference``). Independently of the signal, the
    pattern's resolution makes readings increasingly missing from ``reliable_range`` to
    ``max_range`` (probability ((z - reliable) / (max - reliable))^1.5); beyond, none.
    Axial noise sigma(z) = noise_a + noise_b * (z - 0.4)^2 metres (Nguyen et al. 2012). Depth is
    quantised in disparity (1/``subpixel`` pixel of ``focal_ir`` * ``baseline``). At depth edges
    pixels drop out or fly between foreground and background. ``exposure_s`` is the infrared
    integration time: camera motion during it smears edges by a pixel or two.
    """

    min_range: float = 0.5
    reliable_range: float = 4.5
    max_range: float = 8.0
    signal_threshold: float = 0.008
    softness: float = 0.35
    sun_interference: float = 30.0
    noise_a: float = 0.0012
    noise_b: float = 0.0019
    focal_ir: float = 580.0
    baseline: float = 0.075
    subpixel: float = 8.0
    edge_drop: float = 0.4
    edge_fly: float = 0.3
    exposure_s: float = 0.002


def _smooth_noise(shape: tuple[int, int], cell: int, rng: np.random.Generator) -> np.ndarray:
    h, w = shape
    coarse = rng.standard_normal((h // cell + 2, w // cell + 2)).astype(np.float32)
    up = cv2.resize(coarse, ((w // cell + 2) * cell, (h // cell + 2) * cell),
                    interpolation=cv2.INTER_CUBIC)
    return up[:h, :w] / 0.75  # cubic upsampling shrinks the variance; keep it near 1


def measure_depth(geo: GeometryBuffers, ambient_ir: np.ndarray, model: DepthSensorModel,
                  angular_velocity: tuple[float, float], focal_px: float,
                  rng: np.random.Generator) -> np.ndarray:
    """(H, W) uint16 depth in millimetres, 0 where the sensor gives no reading."""
    z = geo.depth
    shape = z.shape
    # Random fields first, in a fixed order, so the same generator state gives the same image.
    # Dropouts come in blobs (speckle, sun patches): correlated plus white noise.
    field = 0.8 * _smooth_noise(shape, 8, rng) + 0.6 * rng.standard_normal(shape, np.float32)
    axial = rng.standard_normal(shape, np.float32)
    pick = rng.random(shape, np.float32)
    mix = rng.random(shape, np.float32)

    # Depth edges: local depth range within 3x3 larger than a distance-dependent step.
    z_for_edges = np.where(np.isfinite(z), z, 50.0).astype(np.float32)
    kernel = np.ones((3, 3), np.uint8)
    z_max = cv2.dilate(z_for_edges, kernel)
    z_min = cv2.erode(z_for_edges, kernel)
    edges = ((z_max - z_min) > (0.05 + 0.04 * z_for_edges)).astype(np.uint8)
    smear = int(round(focal_px * float(np.hypot(*angular_velocity)) * model.exposure_s))
    if smear >= 1:
        edges = cv2.dilate(edges, np.ones((2 * smear + 1,) * 2, np.uint8))
    out = np.empty(shape, np.uint16)
    _depth_kernel(z, geo.normal, geo.rays_world, geo.ray_length, geo.ir, ambient_ir, field,
                  axial, pick, mix, edges, z_min, z_max, model.min_range, model.reliable_range,
                  model.max_range, model.signal_threshold, model.softness,
                  model.sun_interference, model.noise_a, model.noise_b,
                  model.focal_ir * model.baseline, model.subpixel, model.edge_drop,
                  model.edge_fly, out)
    return out


@njit(cache=True)
def _depth_kernel(z, normal, rays, ray_length, ir, ambient_ir, field, axial, pick, mix, edges,
                  z_min, z_max, min_range, reliable_range, max_range, signal_threshold,
                  softness, sun_interference, noise_a, noise_b, fb, subpixel, edge_drop,
                  edge_fly, out):
    span = max_range - reliable_range
    for i in range(z.shape[0]):
        for j in range(z.shape[1]):
            out[i, j] = 0
            zz = z[i, j]
            if not (min_range <= zz <= max_range):  # also false for inf (sky)
                continue
            cos_inc = abs(normal[i, j, 0] * rays[i, j, 0] + normal[i, j, 1] * rays[i, j, 1]
                          + normal[i, j, 2] * rays[i, j, 2]) / ray_length[i, j]
            # Structured light still decodes at oblique incidence: signal ~ sqrt(cos).
            signal = max(ir[i, j] * np.sqrt(max(cos_inc, 1e-3)) / (zz * zz), 1e-9)
            threshold = signal_threshold * (1.0 + sun_interference * ambient_ir[i, j])
            margin = np.log(threshold / signal) / softness
            p_range = min(max((zz - reliable_range) / span, 1e-4), 1.0 - 1e-4) ** 1.5
            margin = max(margin, np.log(p_range / (1.0 - p_range)))  # logit: same scale
            # Drop with probability sigmoid(margin): 1.70 * N(0, 1) approximates the logistic.
            if 1.70 * field[i, j] < margin:
                continue
            noisy = zz + axial[i, j] * (noise_a + noise_b * (zz - 0.4) ** 2)
            disparity = np.round(fb / max(noisy, 0.1) * subpixel) / subpixel
            value = fb / max(disparity, 1e-3)
            if edges[i, j]:
                if pick[i, j] < edge_drop:
                    continue
                if pick[i, j] < edge_drop + edge_fly:  # a flying pixel between the surfaces
                    lo = z_min[i, j]
                    value = lo + mix[i, j] * (min(z_max[i, j], max_range) - lo)
            if min_range <= value <= max_range:
                out[i, j] = np.uint16(np.round(value * 1000.0))
