"""Sensor corruptions at severities 1-5 for the robustness benchmark (docs/robustness.md).

Every corruption acts on one *raw* sensor array before any encoding:

* ``rgb``: (H, W, 3) uint8 as OpenCV reads it (BGR order; none of these corruptions depends on
  the channel order);
* ``depth``: (H, W) uint16 millimetres, 0 = no reading. A depth corruption never creates a
  reading where there was none (0 stays 0) and keeps millimetres.

Optical flow is not corrupted by itself: it is recomputed from the corrupted RGB frames (the
data layer's ``corruption`` hook, `adafuse.data.loader.DetectionDataset`). A missing sensor is
not a pixel corruption either; `adafuse.engine.robustness` passes it to the fusion as missing.

Functions take ``(image, param, rng)`` where ``param`` is the row of `CorruptionSpec.params`
for the severity; `CorruptionSpec.apply` picks it and returns the input itself at severity 0.
Spatial parameters (blur radii, blob sizes, edge bands) are given in pixels of a 640 px wide
image and scaled with the image width, so a corruption looks the same at every resolution;
at 640 px they match the pixel values of ``imagecorruptions`` (Michaelis et al. 2019), whose
other parameters are used unchanged where a corruption exists there. The package itself is not
used: it does not import with our dependencies (docs/robustness.md says why).

Randomness comes only from the ``rng`` argument; `FrameCorruption` seeds it from (seed,
corruption, severity, image id), so a frame's corruption is the same in every modality that
reads the frame and in every run.
"""

from __future__ import annotations

import zlib
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from adafuse.core.errors import AdafuseError

__all__ = [
    "CORRUPTIONS",
    "DEFAULT_CORRUPTIONS",
    "QUICK_CORRUPTIONS",
    "REFERENCE_WIDTH",
    "SEVERITIES",
    "CorruptionSpec",
    "FrameCorruption",
    "corrupt",
    "get_corruption",
]

SEVERITIES = (1, 2, 3, 4, 5)
# Spatial parameters are in pixels of an image this wide (scaled with the actual width).
REFERENCE_WIDTH = 640
# The sRGB-like encoding of the dataset's camera (docs/dataset.md): linear light = x ** 2.2.
GAMMA = 2.2
# The dataset camera's full well and read noise (electrons), used by low_light.
FULL_WELL_E = 10000.0
READ_NOISE_E = 4.0
# Kinect-like depth sensor constants (docs/dataset.md, DepthSensorModel).
NOISE_A_M = 0.0012
NOISE_B_M = 0.0019
FOCAL_IR_PX = 580.0
BASELINE_M = 0.075


# --------------------------------------------------------------------------------------------
# helpers


def _scale(image: np.ndarray) -> float:
    """Factor from pixels at REFERENCE_WIDTH to pixels of ``image``."""
    return image.shape[1] / REFERENCE_WIDTH


def _unit(image: np.ndarray) -> np.ndarray:
    return image.astype(np.float32) / 255.0


def _uint8(x: np.ndarray) -> np.ndarray:
    return (np.clip(x, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def _filter(x: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    return cv2.filter2D(x, -1, kernel.astype(np.float32), borderType=cv2.BORDER_REFLECT)


def _smooth_field(h: int, w: int, cell_px: float, rng: np.random.Generator) -> np.ndarray:
    """(h, w) float32 smooth random field: uniform noise on a grid of ``cell_px`` cells,
    bicubically upsampled (blob size about one cell)."""
    gh, gw = max(2, int(np.ceil(h / cell_px)) + 1), max(2, int(np.ceil(w / cell_px)) + 1)
    grid = rng.random((gh, gw), dtype=np.float32)
    return cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)


def _fractal(h: int, w: int, decay: float, rng: np.random.Generator) -> np.ndarray:
    """(h, w) float32 in [0, 1]: sum of noise octaves, octave k weighted decay**-k (a
    plasma-fractal look; larger ``decay`` = smoother)."""
    out = np.zeros((h, w), np.float32)
    octaves = max(1, int(np.ceil(np.log2(max(h, w)))) - 1)
    for k in range(octaves):
        g = 2 ** (k + 1) + 1
        grid = rng.random((g, g), dtype=np.float32)
        out += cv2.resize(grid, (w, h), interpolation=cv2.INTER_LINEAR) * decay ** (-k)
    out -= out.min()
    return out / max(float(out.max()), 1e-6)


def _top_fraction(field_: np.ndarray, fraction: float) -> np.ndarray:
    """Boolean mask of the ``fraction`` of pixels where ``field_`` is largest."""
    if fraction <= 0:
        return np.zeros(field_.shape, bool)
    return field_ >= np.quantile(field_, 1.0 - fraction)


def _depth_m(depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    valid = depth > 0
    return depth.astype(np.float32) / 1000.0, valid


def _to_mm(z: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Metres -> uint16 millimetres; invalid pixels 0, valid ones at least 1 mm (a reading
    never turns into "no reading" by rounding)."""
    mm = np.clip(np.round(z * 1000.0), 1, 65535)
    return np.where(valid, mm, 0).astype(np.uint16)


def _depth_edges(z: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Valid pixels at a depth discontinuity: the 3x3 range of valid depths exceeds
    5 cm + 4% of the depth (the dataset sensor's edge rule). Hole borders are not edges."""
    k = np.ones((3, 3), np.uint8)
    zmax = cv2.dilate(np.where(valid, z, 0.0).astype(np.float32), k)
    zmin = cv2.erode(np.where(valid, z, 1e4).astype(np.float32), k)
    return valid & (zmax - zmin > 0.05 + 0.04 * z)


def _distance_to(mask: np.ndarray) -> np.ndarray:
    """(H, W) float32 Euclidean distance in pixels to the nearest True pixel of ``mask``
    (inf where the mask is empty)."""
    if not mask.any():
        return np.full(mask.shape, np.inf, np.float32)
    return cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 3)


# --------------------------------------------------------------------------------------------
# RGB corruptions: (H, W, 3) uint8 -> (H, W, 3) uint8


def gaussian_noise(image: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Additive Gaussian noise of standard deviation ``sigma`` (fraction of full scale)."""
    x = _unit(image)
    return _uint8(x + rng.normal(0.0, sigma, x.shape).astype(np.float32))


def shot_noise(image: np.ndarray, photons: float, rng: np.random.Generator) -> np.ndarray:
    """Poisson noise: full scale = ``photons`` photons."""
    x = _unit(image)
    return _uint8(rng.poisson(x * photons).astype(np.float32) / photons)


def impulse_noise(image: np.ndarray, amount: float, rng: np.random.Generator) -> np.ndarray:
    """Salt-and-pepper: a fraction ``amount`` of the values set to 0 or 255 (half each)."""
    out = image.copy()
    u = rng.random(image.shape)
    out[u < amount / 2] = 0
    out[(u >= amount / 2) & (u < amount)] = 255
    return out


def defocus_blur(image: np.ndarray, param: tuple[float, float],
                 rng: np.random.Generator) -> np.ndarray:
    """Disk (out-of-focus) kernel of radius ``param[0]`` px at 640 wide, its edge softened by
    a Gaussian of sigma ``param[1]`` px (as imagecorruptions' alias blur)."""
    radius, alias = param[0] * _scale(image), param[1]
    n = int(np.ceil(radius)) + 1
    yy, xx = np.mgrid[-n : n + 1, -n : n + 1].astype(np.float32)
    # Area coverage of each kernel pixel by the disk (smooth in the radius, so radii below a
    # pixel still blur a little).
    kernel = np.clip(radius + 0.5 - np.sqrt(xx**2 + yy**2), 0.0, 1.0)
    kernel = cv2.GaussianBlur(kernel, (0, 0), max(alias, 1e-3))
    kernel /= kernel.sum()
    return _uint8(_filter(_unit(image), kernel))


def motion_kernel(length: float, angle: float) -> np.ndarray:
    """Normalised (K, K) float32 line kernel of ``length`` px at ``angle`` radians (uniform
    weights: the camera turns at a constant rate during the exposure)."""
    n = int(np.ceil(length / 2)) + 1
    kernel = np.zeros((2 * n + 1, 2 * n + 1), np.float32)
    steps = max(2, int(np.ceil(length * 4)))
    for t in np.linspace(-length / 2, length / 2, steps):
        x, y = n + t * np.cos(angle), n + t * np.sin(angle)
        x0, y0 = int(np.floor(x)), int(np.floor(y))
        fx, fy = x - x0, y - y0
        # Bilinear splat of the sample point.
        kernel[y0, x0] += (1 - fx) * (1 - fy)
        kernel[y0, x0 + 1] += fx * (1 - fy)
        kernel[y0 + 1, x0] += (1 - fx) * fy
        kernel[y0 + 1, x0 + 1] += fx * fy
    return kernel / kernel.sum()


def motion_blur(image: np.ndarray, length: float, rng: np.random.Generator) -> np.ndarray:
    """Camera motion blur: a line kernel of ``length`` px at 640 wide in a random direction,
    applied to linear light (as the blur happens on the sensor, before the gamma encoding)."""
    angle = rng.uniform(0.0, np.pi)
    lin = _unit(image) ** GAMMA
    blurred = _filter(lin, motion_kernel(length * _scale(image), angle))
    return _uint8(np.clip(blurred, 0.0, 1.0) ** (1.0 / GAMMA))


def fog(image: np.ndarray, param: tuple[float, float], rng: np.random.Generator) -> np.ndarray:
    """imagecorruptions' fog: add ``param[0]`` x a fractal haze of smoothness ``param[1]``, then
    rescale so the brightest pixel keeps its value (contrast falls)."""
    strength, decay = param
    x = _unit(image)
    peak = float(x.max())
    haze = _fractal(x.shape[0], x.shape[1], decay, rng)[..., None]
    return _uint8((x + strength * haze) * peak / (peak + strength))


def brightness(image: np.ndarray, delta: float, rng: np.random.Generator) -> np.ndarray:
    """Add ``delta`` to the HSV value channel (glare, over-exposure)."""
    hsv = cv2.cvtColor(_unit(image), cv2.COLOR_BGR2HSV)
    hsv[..., 2] = np.clip(hsv[..., 2] + delta, 0.0, 1.0)
    return _uint8(cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR))


def contrast(image: np.ndarray, factor: float, rng: np.random.Generator) -> np.ndarray:
    """Scale every channel's deviation from its mean by ``factor``."""
    x = _unit(image)
    mean = x.mean(axis=(0, 1), keepdims=True)
    return _uint8((x - mean) * factor + mean)


def jpeg_compression(image: np.ndarray, quality: int, rng: np.random.Generator) -> np.ndarray:
    """JPEG encode and decode at ``quality`` (OpenCV's encoder)."""
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise AdafuseError("jpeg_compression: OpenCV could not encode the image")
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)


def pixelate(image: np.ndarray, factor: float, rng: np.random.Generator) -> np.ndarray:
    """Downsample by ``factor`` (area averaging), upsample back with nearest neighbours."""
    h, w = image.shape[:2]
    small = cv2.resize(image, (max(1, round(w * factor)), max(1, round(h * factor))),
                       interpolation=cv2.INTER_AREA)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_NEAREST)


def low_light(image: np.ndarray, param: tuple[float, float],
              rng: np.random.Generator) -> np.ndarray:
    """Less light reaches the sensor: linear light times ``param[0]``, so full scale collects
    ``param[0] * FULL_WELL_E`` electrons; shot noise (Poisson on the electrons) and read noise
    (READ_NOISE_E, Gaussian) are added, then the camera's analogue gain ``param[1]`` amplifies
    signal and noise alike, and the result is gamma encoded and quantised to 8 bits."""
    light, gain = param
    electrons = _unit(image) ** GAMMA * (light * FULL_WELL_E)
    noisy = rng.poisson(electrons).astype(np.float32)
    noisy += rng.normal(0.0, READ_NOISE_E, noisy.shape).astype(np.float32)
    lin = np.clip(noisy * gain / FULL_WELL_E, 0.0, 1.0)
    return _uint8(lin ** (1.0 / GAMMA))


# --------------------------------------------------------------------------------------------
# depth corruptions: (H, W) uint16 mm -> (H, W) uint16 mm, 0 stays 0


def depth_noise(depth: np.ndarray, factor: float, rng: np.random.Generator) -> np.ndarray:
    """Kinect axial noise (Nguyen et al. 2012), sigma(z) = 1.2 mm + 1.9 mm (z - 0.4 m)^2,
    times ``factor``, added to every reading (on top of the sensor's own noise)."""
    z, valid = _depth_m(depth)
    sigma = factor * (NOISE_A_M + NOISE_B_M * (z - 0.4) ** 2)
    return _to_mm(z + sigma * rng.standard_normal(z.shape, dtype=np.float32), valid)


def holes_random(depth: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """Spatially correlated dropouts (speckle, absorbing materials): blobs of about 8 px at
    640 wide covering ``fraction`` of the image lose their readings."""
    h, w = depth.shape
    holes = _top_fraction(_smooth_field(h, w, max(1.0, 8 * _scale(depth)), rng), fraction)
    return np.where(holes, 0, depth).astype(np.uint16)


def holes_edges(depth: np.ndarray, param: tuple[float, float],
                rng: np.random.Generator) -> np.ndarray:
    """Readings lost at depth discontinuities: pixels within ``param[0]`` px (at 640 wide) of
    an edge drop out with probability ``param[1]`` (occlusion shadows of the projector)."""
    radius, prob = param
    z, valid = _depth_m(depth)
    band = _distance_to(_depth_edges(z, valid)) <= radius * _scale(depth)
    drop = band & (rng.random(depth.shape) < prob)
    return np.where(drop, 0, depth).astype(np.uint16)


def range_truncation(depth: np.ndarray, max_m: float, rng: np.random.Generator) -> np.ndarray:
    """No reading beyond ``max_m`` metres (a weaker projector, a shorter-range sensor)."""
    return np.where(depth > max_m * 1000.0, 0, depth).astype(np.uint16)


def flying_pixels(depth: np.ndarray, param: tuple[float, float],
                  rng: np.random.Generator) -> np.ndarray:
    """Mixed pixels at depth edges: a fraction ``param[1]`` of the valid pixels within
    ``param[0]`` px (at 640 wide) of an edge take a depth uniformly between the nearest and
    the farthest valid depth of their 5x5 neighbourhood (between foreground and background)."""
    radius, prob = param
    z, valid = _depth_m(depth)
    band = valid & (_distance_to(_depth_edges(z, valid)) <= radius * _scale(depth))
    fly = band & (rng.random(depth.shape) < prob)
    k = np.ones((5, 5), np.uint8)
    zmax = cv2.dilate(np.where(valid, z, 0.0).astype(np.float32), k)
    zmin = cv2.erode(np.where(valid, z, 1e4).astype(np.float32), k)
    mixed = zmin + rng.random(depth.shape, dtype=np.float32) * (zmax - zmin)
    return _to_mm(np.where(fly, mixed, z), valid)


def quantization(depth: np.ndarray, steps: float, rng: np.random.Generator) -> np.ndarray:
    """Coarser disparity: depth re-quantised to 1/``steps`` pixel of disparity for the
    sensor's focal length (580 px) and baseline (7.5 cm); the dataset's sensor has 8 steps
    per pixel (about 4.5 cm at 4 m), 1 step gives 37 cm at 4 m."""
    z, valid = _depth_m(depth)
    fb = FOCAL_IR_PX * BASELINE_M
    disparity = np.round(fb / np.maximum(z, 1e-3) * steps) / steps
    # A disparity rounded to zero is beyond the sensor's range: no reading.
    ok = valid & (disparity > 0)
    return _to_mm(fb / np.maximum(disparity, 1e-6), ok)


def sun_dropout(depth: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """Sunlight swamps the projector pattern: large patches (about 1/5 of the image width)
    covering ``fraction`` of the image lose 90% of their readings (speckled, not solid)."""
    h, w = depth.shape
    patches = _top_fraction(_smooth_field(h, w, max(2.0, w / 5), rng), fraction)
    drop = patches & (rng.random(depth.shape) < 0.9)
    return np.where(drop, 0, depth).astype(np.uint16)


# --------------------------------------------------------------------------------------------
# the registry


@dataclass(frozen=True)
class CorruptionSpec:
    """One corruption.

    Attributes:
        name: registry key.
        source: the raw sensor it acts on (``rgb`` or ``depth``, a key of an image's
            ``modalities`` in annotations.json).
        family: ``noise``, ``blur``, ``weather``, ``digital``, ``camera`` or ``depth``.
        fn: ``(raw, param, rng) -> raw`` (same shape and dtype).
        params: the parameter for severities 1..5.
        meaning: what the parameter is, for docs and reports.
    """

    name: str
    source: str
    family: str
    fn: Callable[[np.ndarray, Any, np.random.Generator], np.ndarray]
    params: tuple[Any, ...]
    meaning: str

    def apply(self, raw: np.ndarray, severity: int, rng: np.random.Generator) -> np.ndarray:
        """``raw`` corrupted at ``severity`` (0 returns ``raw`` itself, unchanged)."""
        if severity == 0:
            return raw
        if not 1 <= severity <= len(self.params):
            raise AdafuseError(f"corruption {self.name}: severity must be 0-{len(self.params)}, "
                               f"got {severity}")
        if self.source == "rgb" and (raw.ndim != 3 or raw.shape[2] != 3 or raw.dtype != np.uint8):
            raise AdafuseError(f"corruption {self.name}: needs (H, W, 3) uint8 RGB, got "
                               f"{raw.dtype} {raw.shape}")
        if self.source == "depth" and (raw.ndim != 2 or raw.dtype != np.uint16):
            raise AdafuseError(f"corruption {self.name}: needs (H, W) uint16 depth in mm, got "
                               f"{raw.dtype} {raw.shape}")
        out = self.fn(raw, self.params[severity - 1], rng)
        assert out.shape == raw.shape and out.dtype == raw.dtype, (self.name, out.shape)
        return out


def _spec(name: str, source: str, family: str, fn: Callable, params: tuple,
          meaning: str) -> tuple[str, CorruptionSpec]:
    if len(params) != len(SEVERITIES):
        raise ValueError(f"{name}: {len(params)} severity parameters")
    return name, CorruptionSpec(name, source, family, fn, params, meaning)


CORRUPTIONS: dict[str, CorruptionSpec] = dict([
    _spec("gaussian_noise", "rgb", "noise", gaussian_noise, (0.08, 0.12, 0.18, 0.26, 0.38),
          "sigma, fraction of full scale"),
    _spec("shot_noise", "rgb", "noise", shot_noise, (60, 25, 12, 5, 3),
          "photons at full scale"),
    _spec("impulse_noise", "rgb", "noise", impulse_noise, (0.03, 0.06, 0.09, 0.17, 0.27),
          "fraction of values set to 0 or 255"),
    _spec("defocus_blur", "rgb", "blur", defocus_blur,
          ((3, 0.1), (4, 0.5), (6, 0.5), (8, 0.5), (10, 0.5)),
          "(disk radius px at 640 wide, edge softening sigma px)"),
    _spec("motion_blur", "rgb", "camera", motion_blur, (6, 10, 16, 24, 36),
          "blur length px at 640 wide, random direction, in linear light"),
    _spec("fog", "rgb", "weather", fog, ((1.5, 2.0), (2.0, 2.0), (2.5, 1.7), (2.5, 1.5),
                                          (3.0, 1.4)),
          "(haze strength, fractal smoothness)"),
    _spec("brightness", "rgb", "weather", brightness, (0.1, 0.2, 0.3, 0.4, 0.5),
          "added to HSV value"),
    _spec("contrast", "rgb", "digital", contrast, (0.4, 0.3, 0.2, 0.1, 0.05),
          "factor on the deviation from the mean"),
    _spec("jpeg_compression", "rgb", "digital", jpeg_compression, (25, 18, 15, 10, 7),
          "JPEG quality"),
    _spec("pixelate", "rgb", "digital", pixelate, (0.6, 0.5, 0.4, 0.3, 0.25),
          "downsampling factor"),
    _spec("low_light", "rgb", "camera", low_light,
          ((0.3, 2.0), (0.15, 2.5), (0.08, 3.0), (0.04, 4.0), (0.02, 4.0)),
          "(fraction of the light, analogue gain); output level = product"),
    _spec("depth_noise", "depth", "depth", depth_noise, (1.0, 2.0, 4.0, 7.0, 10.0),
          "times the Kinect axial sigma(z)"),
    _spec("holes_random", "depth", "depth", holes_random, (0.05, 0.1, 0.2, 0.3, 0.45),
          "fraction of the image in 8 px blobs"),
    _spec("holes_edges", "depth", "depth", holes_edges,
          ((0, 0.5), (1, 0.7), (2, 0.85), (3, 1.0), (4, 1.0)),
          "(band radius px at 640 wide, drop probability)"),
    _spec("range_truncation", "depth", "depth", range_truncation, (6.0, 5.0, 4.0, 3.0, 2.0),
          "metres beyond which nothing is read"),
    _spec("flying_pixels", "depth", "depth", flying_pixels,
          ((0, 0.2), (0.5, 0.35), (1, 0.5), (1.5, 0.7), (2, 0.9)),
          "(band radius px at 640 wide, fraction of band pixels)"),
    _spec("quantization", "depth", "depth", quantization, (4.0, 2.0, 1.0, 0.5, 0.25),
          "disparity steps per pixel (the sensor has 8)"),
    _spec("sun_dropout", "depth", "depth", sun_dropout, (0.05, 0.1, 0.2, 0.3, 0.45),
          "fraction of the image in sunlit patches"),
])

# The default set: one or two per family (every depth one). `all` adds shot and impulse noise
# and pixelation, close relatives of gaussian_noise and jpeg_compression.
DEFAULT_CORRUPTIONS = ("gaussian_noise", "defocus_blur", "motion_blur", "fog", "brightness",
                       "contrast", "jpeg_compression", "low_light", "depth_noise",
                       "holes_random", "holes_edges", "range_truncation", "flying_pixels",
                       "quantization", "sun_dropout")
# --quick: a camera, a digital and a noise corruption, three depth ones.
QUICK_CORRUPTIONS = ("low_light", "motion_blur", "jpeg_compression", "depth_noise",
                     "holes_edges", "range_truncation")


def get_corruption(name: str) -> CorruptionSpec:
    """The registry entry, or an AdafuseError listing the names."""
    try:
        return CORRUPTIONS[name]
    except KeyError:
        raise AdafuseError(f"unknown corruption {name!r}; choose from "
                           f"{', '.join(CORRUPTIONS)}") from None


def _rng(seed: int, name: str, severity: int, image_id: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(
        [int(seed), zlib.crc32(name.encode()), int(severity), int(image_id)]))


def corrupt(raw: np.ndarray, *, name: str, severity: int, seed: int = 0,
            image_id: int = 0) -> np.ndarray:
    """``raw`` corrupted by corruption ``name`` at ``severity`` (0 = unchanged), with the
    randomness of (``seed``, ``name``, ``severity``, ``image_id``)."""
    if image_id < 0 or seed < 0:
        raise AdafuseError(f"corruption seed and image id must be >= 0, got {seed}, {image_id}")
    return get_corruption(name).apply(raw, severity, _rng(seed, name, severity, image_id))


@dataclass
class FrameCorruption:
    """The data layer's corruption hook for one corruption at one severity:
    ``(source, raw, image_id) -> raw`` (`adafuse.data.loader.DetectionDataset`).

    Sources other than the corruption's are returned unchanged (the same object), and
    `applies_to` tells the loader which sources it need not read. The last few results are
    kept, since a frame's RGB is read by several modalities (rgb, flow as current frame, flow
    of the next frame as previous); they are read-only arrays.
    """

    name: str
    severity: int
    seed: int = 0
    keep: int = 8
    _cache: OrderedDict = field(default_factory=OrderedDict, repr=False, compare=False)

    def __post_init__(self) -> None:
        spec = get_corruption(self.name)
        if not 0 <= self.severity <= len(spec.params):
            raise AdafuseError(f"corruption {self.name}: severity must be 0-{len(spec.params)}, "
                               f"got {self.severity}")
        self.source = spec.source

    def applies_to(self, source: str) -> bool:
        return source == self.source and self.severity > 0

    def __call__(self, source: str, raw: np.ndarray, image_id: int) -> np.ndarray:
        if not self.applies_to(source):
            return raw
        key = (source, int(image_id))
        hit = self._cache.get(key)
        if hit is not None and hit[0].shape == raw.shape and np.array_equal(hit[0], raw):
            self._cache.move_to_end(key)
            return hit[1]
        out = corrupt(raw, name=self.name, severity=self.severity, seed=self.seed,
                      image_id=int(image_id))
        out.setflags(write=False)
        self._cache[key] = (raw.copy(), out)
        while len(self._cache) > self.keep:
            self._cache.popitem(last=False)
        return out

    def __str__(self) -> str:
        return f"{self.name}@{self.severity} (seed {self.seed})"
