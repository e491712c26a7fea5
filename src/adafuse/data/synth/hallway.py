"""The hallway preset: RGB-D People's set-up (three vertical Kinects in a university hallway).

A world (hallway_world.py) is seen by three fixed sensors; each sensor's frames are one
sequence, ``<split><k>_cam<camera>`` (as `adafuse convert rgbd-people` names the real data's
cameras), all three over the same seconds of the same scene under the same light
(hallway_light.py). A sensor never moves, so its optical flow is the people's motion.

Condition labels (`HALLWAY_CONDITIONS`): ``sunlit`` when direct sun through the windows
falls on at least `SUNLIT_MIN_FRACTION` of the frame strongly enough to blind the depth
sensor (infrared of at least `SUNLIT_MIN_IR` of full sun, which raises its dropout threshold
fourfold: sunlight drowns its infrared pattern), else ``dark_indoor`` when the median
illuminance of what the sensor sees is below the policy's ``dark_lux`` (30 lx: the RGB camera
at its limits), else ``bright_indoor``. The first two are InOutDoor-Sim's labels of the same
meaning; ``sunlit`` is new.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from adafuse.data.synth.frames import Frame, GroundTruthPolicy, annotate_people
from adafuse.data.synth.geometry import Intrinsics, RayGrid
from adafuse.data.synth.hallway_light import (
    HALLWAY_TIMES_OF_DAY,
    HallwayLightingModel,
    LightingTimeline,
    draw_timeline,
    illuminate_hallway,
)
from adafuse.data.synth.hallway_world import (
    RIG_HEIGHT,
    SENSOR_SPACING,
    SENSOR_YAWS,
    Hallway,
    build_hallway,
)
from adafuse.data.synth.render import render
from adafuse.data.synth.sensors import (
    DepthSensorModel,
    ExposureState,
    RGBCameraModel,
    capture_rgb,
    measure_depth,
)
from adafuse.data.synth.sequences import FPS, SPLITS

HALLWAY_CONDITIONS = ("bright_indoor", "dark_indoor", "sunlit")
CAMERAS = len(SENSOR_YAWS)
SUNLIT_MIN_FRACTION = 0.02
SUNLIT_MIN_IR = 0.1  # `Illumination.ambient_ir`: 1 + 30 x 0.1 = 4 x the depth threshold
# Mixed into the world seeds, so a hallway world never shares its random stream with the
# InOutDoor-Sim route of the same (seed, split, index).
_HALLWAY_STREAM = 1011


@dataclass(frozen=True)
class HallwaySpec:
    """One sensor's sequence: ``world`` = (split index, index in split) seeds the hallway,
    ``camera`` (0-2, left to right) picks the sensor; ``duration_s`` is the world's length in
    seconds (the preset's, whatever ``--frames`` does, so the three sensors see one scene)."""

    name: str
    split: str
    time_of_day: str
    world: tuple[int, int]
    camera: int
    duration_s: float


def hallway_specs(counts: tuple[int, int, int], durations_s: tuple[float, float, float]
                  ) -> tuple[HallwaySpec, ...]:
    """``counts`` = (train, val, test) worlds, three sequences each (one per sensor). Times
    of day alternate within a split (day first), so a split of two or more worlds has both,
    and every condition; a world's content depends only on (seed, split, index in split)."""
    specs = []
    for s, (split, n) in enumerate(zip(SPLITS, counts, strict=True)):
        for k in range(n):
            tod = HALLWAY_TIMES_OF_DAY[k % 2]
            for cam in range(CAMERAS):
                specs.append(HallwaySpec(f"{split}{k:02d}_cam{cam}", split, tod, (s, k), cam,
                                         float(durations_s[s])))
    return tuple(specs)


def hallway_info() -> dict:
    """The rig, for ``info`` in annotations.json."""
    return {"cameras": CAMERAS, "mounting": "vertical (portrait images)",
            "height_m": RIG_HEIGHT, "spacing_m": SENSOR_SPACING,
            "yaw_deg": [round(float(np.degrees(y)), 1) for y in SENSOR_YAWS]}


def hallway_world(spec: HallwaySpec, seed: int) -> tuple[Hallway, LightingTimeline]:
    """The hallway and its light for ``spec``'s world (the same for its three sensors)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, *spec.world, 0, _HALLWAY_STREAM]))
    hall = build_hallway(rng, spec.duration_s)
    return hall, draw_timeline(spec.time_of_day, spec.duration_s, hall.window_side, rng)


def generate_hallway_frames(spec: HallwaySpec, n_frames: int, frame_step: int,
                            intrinsics: Intrinsics, seed: int,
                            policy: GroundTruthPolicy | None = None) -> Iterator[Frame]:
    """Yield one sensor's frames; the same arguments always give the same pixels."""
    hall, timeline = hallway_world(spec, seed)
    yield from capture_hallway(hall, timeline, spec.camera, n_frames, frame_step, intrinsics,
                               noise_key=(seed, *spec.world, 1, spec.camera), policy=policy)


def capture_hallway(hall: Hallway, timeline: LightingTimeline, camera: int, n_frames: int,
                    frame_step: int, intrinsics: Intrinsics, noise_key: tuple[int, ...],
                    policy: GroundTruthPolicy | None = None,
                    rgb_model: RGBCameraModel | None = None,
                    depth_model: DepthSensorModel | None = None,
                    light_model: HallwayLightingModel | None = None) -> Iterator[Frame]:
    """Frames 0, ``frame_step``, 2 ``frame_step``, ... of the 30 Hz stream of sensor
    ``camera`` in ``hall`` (any hallway: the tests build small ones). Frame i's sensor noise
    comes from ``SeedSequence([*noise_key, i])``. The sensor is fixed: no motion blur, no
    depth smear; the auto-exposure adapts as over the ``frame_step`` frames in between."""
    policy = policy or GroundTruthPolicy()
    rgb_model = rgb_model or RGBCameraModel()
    depth_model = depth_model or DepthSensorModel()
    pose = hall.sensor_pose(camera)
    grid = RayGrid(intrinsics, margin_x=intrinsics.width // 2, margin_y=intrinsics.height // 2)
    exposure = ExposureState()
    still = (0.0, 0.0)  # yaw and pitch rates, rad/s
    lamps_before = None
    for i in range(n_frames):
        time = i * frame_step / FPS
        rng = np.random.default_rng(np.random.SeedSequence([*noise_key, i]))
        objects, present = hall.objects_at(time, pose)
        geo = render(objects, pose, grid)
        light = timeline.at(time)
        # Every person casts a shadow, also those behind the sensor.
        casters = [(np.append(p.position(time), p.appearance.height / 2), p.appearance.height)
                   for p in hall.people]
        lit, lux = illuminate_hallway(geo, light, hall, casters, light_model)
        shot = capture_rgb(lit.radiance, rgb_model, exposure, still, intrinsics.fx, rng,
                           frames_elapsed=frame_step)
        depth_mm = measure_depth(geo, lit.ambient_ir, depth_model, still, intrinsics.fx, rng)
        lit_lux = lux[lux >= 0]
        scene_lux = float(np.median(lit_lux)) if lit_lux.size else 0.0
        sunlit = float(np.mean(lit.ambient_ir >= SUNLIT_MIN_IR))
        if sunlit >= SUNLIT_MIN_FRACTION:
            label = "sunlit"
        elif scene_lux < policy.dark_lux:
            label = "dark_indoor"
        else:
            label = "bright_indoor"
        conditions = {
            "label": label,
            "indoor": True,
            "time_of_day": timeline.time_of_day,
            "camera": camera,
            "lamps_on": light.lamp_lux > 0,
            # Switched since the previous kept frame: the exposure is off for a frame or two
            # and the brightness change breaks optical flow there.
            "lamps_switched": lamps_before is not None and lamps_before != (light.lamp_lux > 0),
            "sun": bool(timeline.sun_lux > 0 and light.sun_lux > 0.5 * timeline.sun_lux),
            "sunlit_fraction": round(sunlit, 3),
            "illuminance_lux": round(scene_lux, 2),
            "exposure_ms": round(shot.exposure_s * 1000.0, 4),
            "gain": round(shot.gain, 3),
            "blur_px": round(shot.blur_px, 2),
        }
        lamps_before = light.lamp_lux > 0
        people = annotate_people(geo, present, intrinsics, policy)
        # Per person, the fraction of its visible pixels in sun strong enough to blind depth.
        owner = geo.person.ravel().astype(np.int64) + 1
        pixels = np.bincount(owner, minlength=len(hall.people) + 1)
        in_sun = np.bincount(owner, weights=(lit.ambient_ir >= SUNLIT_MIN_IR).ravel(),
                             minlength=len(hall.people) + 1)
        for person in people:
            pid = person["track_id"] + 1
            person["sunlit_fraction"] = round(float(in_sun[pid] / pixels[pid]), 3)
        yield Frame(i, round(time, 4), shot.image, depth_mm, conditions, people)
