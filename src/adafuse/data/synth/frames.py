"""One sequence, frame by frame: pose the robot, render, light, expose, measure, annotate."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from adafuse.data.annotations import SIM_CONDITIONS
from adafuse.data.synth.geometry import Intrinsics, Pose, RayGrid, camera_rotation
from adafuse.data.synth.randomize import DomainRandomisation, randomise_world
from adafuse.data.synth.render import ZONE_INDOOR, GeometryBuffers, render
from adafuse.data.synth.sensors import (
    DepthSensorModel,
    ExposureState,
    Lighting,
    RGBCameraModel,
    capture_rgb,
    illuminate,
    measure_depth,
)
from adafuse.data.synth.sequences import FPS, SequenceSpec, Trajectory
from adafuse.data.synth.world import World, build_world

CAMERA_HEIGHT_M = 1.0
CONDITIONS = SIM_CONDITIONS


@dataclass(frozen=True)
class GroundTruthPolicy:
    """When a person is annotated and when the annotation is ignored (no-reward-no-penalty).

    A person is annotated when at least ``min_pixels`` of it are visible. It is ignored when
    less than ``min_visible_fraction`` of the whole body is visible (occluded or truncated) or
    when its visible box is under ``min_height_frac`` of the image height: the "reasonable"
    protocol of pedestrian benchmarks (Caltech, KAIST), 48 px at 480 rows, about 18 m away.
    Motion-blur label: blur longer than ``blur_frac`` of the image width.
    """

    min_pixels: int = 12
    min_visible_fraction: float = 0.65
    min_height_frac: float = 0.10
    dark_lux: float = 30.0
    blur_frac: float = 0.01

    def ignores(self, visible_fraction: float, box_height_px: float, image_height: int) -> bool:
        """True for a person who neither counts nor is a false positive when detected."""
        return (visible_fraction < self.min_visible_fraction
                or box_height_px < self.min_height_frac * image_height)


@dataclass
class Frame:
    index: int
    timestamp: float
    rgb: np.ndarray  # (H, W, 3) uint8
    depth_mm: np.ndarray  # (H, W) uint16
    conditions: dict
    people: list[dict]


def sequence_lighting(spec: SequenceSpec, rng: np.random.Generator) -> dict:
    """Per-sequence constants of the light: the sun's position and the sky's brightness."""
    if spec.time_of_day == "midday":
        elevation = np.radians(rng.uniform(35, 55))
        azimuth = rng.uniform(-np.pi, np.pi)
        sun = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                        np.sin(elevation)])
        return dict(sky_lux=float(rng.uniform(9000, 14000)),
                    sun_lux=float(rng.uniform(50000, 70000)), sun_direction=sun,
                    outdoor_tint=np.array([1.0, 1.0, 1.0], np.float32))
    # Dusk with street lighting: the camera needs its longest exposure and high gain, so the
    # street is noisy and blurs with every shake, but people stay visible to it.
    return dict(sky_lux=float(rng.uniform(8, 30)), sun_lux=0.0,
                sun_direction=np.array([0.0, 0.0, 1.0]),
                outdoor_tint=np.array([0.8, 0.95, 1.3], np.float32))


# Dark corridors: emergency or night lighting, 0.3-3 lx (log-uniform per sequence).
DARK_LUX_RANGE = (0.3, 3.0)
# People the robot meets at close range, per second of route (besides the background crowd).
MEETINGS_PER_SECOND = 0.6
BACKGROUND_PEOPLE_PER_METRE = 0.04
INDOOR_TINT = (1.15, 1.0, 0.78)  # tungsten lamps


def generate_frames(spec: SequenceSpec, n_frames: int, frame_step: int,
                    intrinsics: Intrinsics, seed: int,
                    policy: GroundTruthPolicy | None = None,
                    camera: RGBCameraModel | None = None,
                    depth_model: DepthSensorModel | None = None,
                    randomisation: DomainRandomisation | None = None) -> Iterator[Frame]:
    """Yield the frames of one sequence; the same arguments always give the same pixels.

    ``randomisation``: domain randomisation (`randomize.py`) on top of the world, or None.
    """
    policy = policy or GroundTruthPolicy()
    camera = camera or RGBCameraModel()
    depth_model = depth_model or DepthSensorModel()
    world_rng = np.random.default_rng(np.random.SeedSequence([seed, *spec.world, 0]))
    n_steps = n_frames * frame_step
    traj = Trajectory(spec, n_steps, world_rng)
    route = (np.arange(n_steps) / FPS, np.stack([traj.x, traj.y], axis=1))
    world: World = build_world(world_rng, y_start=float(traj.y.min()),
                               y_end=float(traj.y.max()), door_y=traj.door_y,
                               people_per_metre=BACKGROUND_PEOPLE_PER_METRE, route=route,
                               meetings_per_second=MEETINGS_PER_SECOND)
    light_const = sequence_lighting(spec, world_rng)
    dark_lux = float(np.exp(world_rng.uniform(*np.log(DARK_LUX_RANGE))))
    indoor_tint, lux_scale = np.array(INDOOR_TINT, np.float32), 1.0
    if randomisation is not None:
        dr = randomise_world(world, randomisation, (seed, *spec.world), spec.time_of_day)
        light_const = dr.apply(light_const)
        indoor_tint, lux_scale = dr.indoor_tint(), dr.indoor_scale
    grid = RayGrid(intrinsics, margin_x=intrinsics.width // 2, margin_y=intrinsics.height // 2)
    exposure = ExposureState()
    blur_threshold = policy.blur_frac * intrinsics.width
    for i in range(n_frames):
        # The auto-exposure adapts as over the frame_step 30 Hz frames since the last kept
        # frame (metering each skipped frame would cost as much as rendering it).
        step = i * frame_step
        state = traj.state(step)
        time = step / FPS
        rng = np.random.default_rng(np.random.SeedSequence([seed, *spec.world, 1, i]))
        pose = Pose(camera_rotation(state.yaw, state.pitch, state.roll),
                    np.array([state.x, state.y, CAMERA_HEIGHT_M]))
        objects, present = world.objects_at(time, np.array([state.x, state.y]), state.yaw)
        geo = render(objects, pose, grid, outdoor_portal=world.portal(pose, grid))
        seg = state.segment
        indoor_lux = (dark_lux if seg.indoor_lux < 50 else seg.indoor_lux) * lux_scale
        # A closed door lets no daylight in (world.DOOR_OPENS_AT).
        door_y = world.door_y if world.door_open(np.array([state.x, state.y])) else np.inf
        light = Lighting(indoor_lux=indoor_lux, door_y=door_y,
                         indoor_tint=indoor_tint, **light_const)
        casters = [(np.append(p.position(time), p.appearance.height / 2), p.appearance.height)
                   for p in present]
        lit = illuminate(geo, light, world.buildings, casters)
        rates = (float(traj.yaw_rate[step]), float(traj.pitch_rate[step]))
        shot = capture_rgb(lit.radiance, camera, exposure, rates, intrinsics.fx, rng,
                           frames_elapsed=frame_step)
        depth_mm = measure_depth(geo, lit.ambient_ir, depth_model, rates, intrinsics.fx, rng)

        # Indoor or outdoor by what the camera sees: near the door the view is of the street.
        outdoor_view = float(np.mean(geo.zone != ZONE_INDOOR))
        outdoors = outdoor_view > 0.5
        scene_lux = light.sky_lux if outdoors else indoor_lux
        if shot.blur_px >= blur_threshold:
            label = "motion_blur"
        elif outdoors:
            label = "outdoor"
        elif indoor_lux < policy.dark_lux:
            label = "dark_indoor"
        else:
            label = "bright_indoor"
        conditions = {
            "label": label,
            "indoor": not outdoors,
            "robot_indoors": bool(state.y < world.door_y),
            "outdoor_view_fraction": round(outdoor_view, 3),
            "time_of_day": spec.time_of_day,
            "sun": bool(outdoors and light.sun_lux > 0),
            "sunlit_fraction": round(float(np.mean(lit.sun_fraction > 0)), 3),
            "illuminance_lux": round(float(scene_lux), 2),
            "exposure_ms": round(shot.exposure_s * 1000.0, 4),
            "gain": round(shot.gain, 3),
            "blur_px": round(shot.blur_px, 2),
            "robot_motion": seg.motion,
        }
        people = annotate_people(geo, present, intrinsics, policy)
        yield Frame(i, round(time, 4), shot.image, depth_mm, conditions, people)


def annotate_people(geo: GeometryBuffers, present: list, intrinsics: Intrinsics,
                    policy: GroundTruthPolicy) -> list[dict]:
    """Boxes of the visible part of each person, with visibility measured from the render."""
    counts = np.bincount(geo.person.ravel().astype(np.int64) + 1)
    by_id = {p.person_id: p for p in present}
    out = []
    for pid, (amodal_total, amodal_in_image) in sorted(geo.amodal.items()):
        visible = int(counts[pid + 1]) if pid + 1 < len(counts) else 0
        if visible < policy.min_pixels or amodal_total == 0:
            continue
        x0, y0, x1, y1 = geo.amodal_boxes[pid]
        x0, y0 = max(x0, 0), max(y0, 0)
        x1, y1 = min(x1, intrinsics.width), min(y1, intrinsics.height)
        mask = geo.person[y0:y1, x0:x1] == pid
        ys, xs = np.nonzero(mask)
        bx0, by0 = int(xs.min()) + x0, int(ys.min()) + y0
        bx1, by1 = int(xs.max()) + 1 + x0, int(ys.max()) + 1 + y0
        visible_fraction = visible / amodal_total
        truncated = amodal_in_image < amodal_total
        occluded = visible < 0.98 * amodal_in_image
        height = by1 - by0
        person = by_id[pid]
        # Median true depth of the visible pixels: the distance the depth sensor would see.
        dist = float(np.median(geo.depth[y0:y1, x0:x1][mask]))
        ignore = policy.ignores(visible_fraction, height, intrinsics.height)
        out.append({
            "track_id": int(pid),
            "bbox_xyxy": [bx0, by0, bx1, by1],
            "visible_fraction": round(float(visible_fraction), 4),
            "visible_pixels": visible,
            "distance_m": round(dist, 3),
            "truncated": bool(truncated),
            "occluded": bool(occluded),
            "ignore": bool(ignore),
            "height_m": round(person.appearance.height, 3),
            "walking": person.path.speed > 0,
        })
    return out

