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


def _shadowed(points: np.ndarray, direction: np.ndarray, boxes: list[AxisBox],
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
    """Radiance of every pixel: Lambertian surfaces under lamps, sky and sun; a sky dome."""
    nz = geo.normal[..., 2]
    y = geo.world[..., 1]
    zone = geo.zone
    indoor = zone == ZONE_INDOOR
    outdoor = zone == ZONE_OUTDOOR
    # Ceiling lamps every lamp_spacing metres light floors more than walls.
    lamps = 0.55 + 0.45 * np.cos(np.float32(np.pi / light.lamp_spacing) * y) ** 2
    e_in = light.indoor_lux * lamps * (0.6 + 0.4 * nz)
    if np.isfinite(light.door_y):
        # Daylight through the open door, an area light of the street's mean luminance:
        # E = L * A * cos(surface) * cos(door) / d^2, capped where d ~ the door's size.
        to_door = np.array([0.0, light.door_y, DOOR_CENTRE_HEIGHT], np.float32) - geo.world
        d2 = np.maximum(np.einsum("hwc,hwc->hw", to_door, to_door), DOOR_AREA)
        cos_surface = np.clip(np.einsum("hwc,hwc->hw", geo.normal, to_door), 0, None)
        cos_door = np.clip(to_door[..., 1], 0, None)
        street = STREET_ALBEDO * (light.sky_lux + 0.5 * light.sun_lux) / np.pi
        e_in += street * DOOR_AREA * cos_surface * cos_door / (d2 * d2)
    e_out = light.sky_lux * (0.55 + 0.45 * nz)
    sun_fraction = np.zeros(zone.shape, np.float32)
    if light.sun_lux > 0 and outdoor.any():
        cos_sun = np.clip(geo.normal @ light.sun_direction.astype(np.float32), 0.0, 1.0)
        lit = outdoor & (cos_sun > 0)
        # Shadow rays at half resolution: shadows are large and the optics blur them anyway.
        lit_half = lit[::2, ::2]
        ys, xs = np.nonzero(lit_half)
        pts = geo.world[::2, ::2][ys, xs].astype(np.float64)
        shade_half = np.zeros(lit_half.shape, np.float32)
        shade_half[ys, xs] = ~_shadowed(pts, light.sun_direction, boxes, casters)
        shade = cv2.resize(shade_half, (zone.shape[1], zone.shape[0]),
                           interpolation=cv2.INTER_NEAREST)
        sun_fraction = np.where(lit, cos_sun * shade, 0.0).astype(np.float32)
        e_out = e_out + light.sun_lux * sun_fraction
    e = np.where(indoor, e_in, e_out).astype(np.float32)
    tint = np.where(indoor[..., None], light.indoor_tint, light.outdoor_tint).astype(np.float32)
    radiance = geo.albedo * (e * np.float32(1 / np.pi))[..., None] * tint
    sky = zone == ZONE_SKY
    if sky.any():
        # Brighter towards the horizon; sky luminance ~ sky illuminance / pi times a gain.
        elev = np.clip(-geo.rays_world[..., 2][sky] / geo.ray_length[sky], 0, 1)
        lum = light.sky_lux / np.pi * (1.0 - 0.4 * elev)
        radiance[sky] = lum[:, None] * light.outdoor_tint * np.array([0.75, 0.9, 1.2], np.float32)
    ambient_ir = sun_fraction + np.where(outdoor, np.float32(0.1 * light.sky_lux / 60000.0), 0)
    return Illumination(radiance.astype(np.float32), sun_fraction, ambient_ir.astype(np.float32))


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

    sensitivity: float = 8000.0
    full_well: float = 10000.0
    read_noise: float = 4.0
    exposure_min: float = 1e-4
    exposure_max: float = 1.0 / 30.0
    gain_max: float = 8.0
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
                rng: np.random.Generator) -> Capture:
    """Expose, blur, add noise, white-balance and gamma-encode one frame.

    angular_velocity: (yaw rate, pitch rate) in rad/s; the image moves by focal * rate * exposure
    pixels during the exposure, which is why dark scenes (long exposure) blur more.
    """
    wanted = np.log(cam.ae_target * cam.full_well / (cam.sensitivity * metered_level(radiance)))
    if state.log_exposure_product is None:
        state.log_exposure_product = float(wanted)
    else:
        state.log_exposure_product += cam.ae_speed * float(wanted - state.log_exposure_product)
    product = float(np.exp(state.log_exposure_product))
    exposure = float(np.clip(product, cam.exposure_min, cam.exposure_max))
    gain = float(np.clip(product / exposure, 1.0, cam.gain_max))

    blur = (focal_px * angular_velocity[0] * exposure, focal_px * angular_velocity[1] * exposure)
    blurred = motion_blur(radiance, blur)
    electrons = blurred * np.float32(cam.sensitivity * exposure)
    noise = rng.standard_normal(electrons.shape, np.float32)
    # The full well caps the collected charge, so saturated pixels come out flat (255).
    noisy = np.minimum(electrons + noise * np.sqrt(electrons + np.float32(cam.read_noise**2)),
                       np.float32(cam.full_well))
    # Grey-world white balance that removes most, not all, of the illuminant's colour cast.
    means = np.minimum(electrons[::4, ::4], cam.full_well).reshape(-1, 3).mean(axis=0) + 1e-6
    wb = (means[1] / means) ** cam.awb_strength
    linear = np.clip(noisy * (wb * gain / cam.full_well).astype(np.float32), 0.0, 1.0)
    lut = _gamma_lut(cam.gamma)
    encoded = lut[(linear * (len(lut) - 1) + 0.5).astype(np.int32)]
    return Capture(encoded, exposure, gain, float(np.hypot(*blur)))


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
    sun_interference: float = 8.0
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
    valid = np.isfinite(z) & (z >= model.min_range) & (z <= model.max_range)
    zc = np.where(valid, z, 1.0).astype(np.float32)
    n, d = geo.normal, geo.rays_world
    cos_inc = np.abs(n[..., 0] * d[..., 0] + n[..., 1] * d[..., 1] + n[..., 2] * d[..., 2])
    cos_inc /= geo.ray_length
    # Structured light still decodes at oblique incidence, so the signal falls with sqrt(cos).
    signal = geo.ir * np.sqrt(np.maximum(cos_inc, 1e-3)) / (zc * zc)
    threshold = model.signal_threshold * (1.0 + model.sun_interference * ambient_ir)
    margin = np.log(threshold / np.maximum(signal, 1e-9)) / model.softness
    span = model.max_range - model.reliable_range
    p_range = np.clip((zc - model.reliable_range) / span, 1e-4, 1 - 1e-4) ** 1.5
    margin = np.maximum(margin, np.log(p_range / (1.0 - p_range)))  # logit: same scale
    # A pixel drops out with probability sigmoid(margin). Dropouts come in blobs (speckle, sun
    # patches): compare with correlated noise, scaled by 1.70 so its normal distribution
    # approximates the logistic one (P(1.70 * N(0, 1) < m) ~ sigmoid(m)).
    field = 0.8 * _smooth_noise(z.shape, 8, rng) + 0.6 * rng.standard_normal(z.shape, np.float32)
    valid &= 1.70 * field >= margin

    sigma = model.noise_a + model.noise_b * (zc - 0.4) ** 2
    noisy = zc + rng.standard_normal(z.shape, np.float32) * sigma
    fb = model.focal_ir * model.baseline
    disparity = np.round(fb / np.maximum(noisy, 0.1) * model.subpixel) / model.subpixel
    quantised = fb / np.maximum(disparity, 1e-3)

    # Depth edges: local depth range within 3x3 larger than a distance-dependent step.
    z_for_edges = np.where(np.isfinite(z), z, 50.0).astype(np.float32)
    kernel = np.ones((3, 3), np.uint8)
    z_max = cv2.dilate(z_for_edges, kernel)
    z_min = cv2.erode(z_for_edges, kernel)
    edges = (z_max - z_min) > (0.05 + 0.04 * z_for_edges)
    smear = int(round(focal_px * float(np.hypot(*angular_velocity)) * model.exposure_s))
    if smear >= 1:
        edges = cv2.dilate(edges.astype(np.uint8), np.ones((2 * smear + 1,) * 2, np.uint8)) > 0
    r = rng.random(z.shape, np.float32)
    drop = edges & (r < model.edge_drop)
    fly = edges & (r >= model.edge_drop) & (r < model.edge_drop + model.edge_fly)
    mix = rng.random(z.shape, np.float32)
    flying = z_min + mix * (np.minimum(z_max, model.max_range) - z_min)
    out = np.where(fly, flying, quantised)
    valid &= ~drop
    valid &= (out >= model.min_range) & (out <= model.max_range)
    return np.where(valid, np.round(out * 1000.0), 0).astype(np.uint16)
