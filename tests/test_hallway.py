"""The hallway preset (RGB-D People's set-up): determinism, three fixed portrait sensors per
world, every condition in every split, the counting policy, and the physics a fixed sensor
gives: zero flow on a static scene, flow on a walking person, depth lost in sun patches."""

from __future__ import annotations

import json
import re
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest

from adafuse.cli import main
from adafuse.core.errors import AdafuseError
from adafuse.data.annotations import condition_order
from adafuse.data.flow import compute_flow
from adafuse.data.synth.dataset import SynthConfig, generate_dataset
from adafuse.data.synth.frames import GroundTruthPolicy
from adafuse.data.synth.geometry import Intrinsics, RayGrid
from adafuse.data.synth.hallway import (
    HALLWAY_CONDITIONS,
    HallwaySpec,
    capture_hallway,
    hallway_world,
)
from adafuse.data.synth.hallway_light import (
    HallwayLightingModel,
    LightingTimeline,
    illuminate_hallway,
)
from adafuse.data.synth.people import Person, PersonAppearance, WalkPath
from adafuse.data.synth.render import render
from adafuse.data.synth.sensors import DepthSensorModel, measure_depth
from adafuse.data.synth.sequences import PRESETS
from adafuse.data.synth.statistics import format_statistics
from synth_fixtures import file_digests

SMALL = dict(preset="hallway", seed=0, worlds=(2, 2, 2), frames=72, size=(96, 128))




@pytest.fixture(scope="module")
def hall_ds(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("hallway") / "ds"
    generate_dataset(out, SynthConfig.resolve(**SMALL), workers=1, progress=False)
    return out


@pytest.fixture(scope="module")
def data(hall_ds) -> dict:
    return json.loads((hall_ds / "annotations.json").read_text())


def test_same_seed_gives_identical_bytes_also_in_parallel(hall_ds, tmp_path):
    again = tmp_path / "again"
    # Without the figures (drawn from the files compared here), which take a third of the time.
    generate_dataset(again, SynthConfig.resolve(**SMALL), workers=2, progress=False,
                     contact_sheet=False)
    figures = {"contact_sheet.png", "people.png"}
    first = file_digests(hall_ds)
    assert {k: v for k, v in first.items() if k not in figures} == file_digests(again)
    assert figures <= set(first)


def test_three_portrait_sensors_per_world_one_sequence_each(data):
    assert data["splits"]["val"] == ["val00_cam0", "val00_cam1", "val00_cam2",
                                     "val01_cam0", "val01_cam1", "val01_cam2"]
    assert data["info"]["rig"]["cameras"] == 3
    assert data["info"]["rig"]["yaw_deg"] == [45.0, 0.0, -45.0]
    k = data["intrinsics"]
    # A Kinect turned on its side: fx = fy = 525 px at 480x640, here scaled to 96x128.
    assert (k["width"], k["height"]) == (96, 128)
    assert k["fx"] == k["fy"] == pytest.approx(525.0 * 128 / 640)
    assert all(im["width"] < im["height"] for im in data["images"])
    cams = {im["sequence"]: im["conditions"]["camera"] for im in data["images"]}
    assert all(seq.endswith(f"_cam{cam}") for seq, cam in cams.items())
    # The three sensors of a world see the same seconds under the same light.
    by_world: dict[str, set] = {}
    for im in data["images"]:
        key = (im["sequence"][:-5], im["frame_index"])
        by_world.setdefault(key, set()).add((im["timestamp"], im["conditions"]["lamps_on"]))
    assert all(len(v) == 1 for v in by_world.values())


def test_sensors_are_fixed(data):
    # No camera motion: no motion blur in any frame of the dataset.
    assert all(im["conditions"]["blur_px"] == 0.0 for im in data["images"])
    # A static scene captured 1/3 s apart differs only by sensor noise, in depth and in RGB
    # (a sensor that moved by a pixel would change the wall and floor edges everywhere).
    hall, _ = hallway_world(HallwaySpec("t", "train", "day", (0, 0), 1, 2.4), 0)
    hall.people = []
    k = Intrinsics.kinect_portrait(96, 128)
    frames = list(capture_hallway(hall, _lit_evening(), 1, 3, 5, k, noise_key=(0,)))
    a, b = frames[0].depth_mm.astype(float), frames[2].depth_mm.astype(float)
    both = (a > 0) & (b > 0)
    assert both.mean() > 0.3
    assert np.mean(np.abs(a - b)[both] > 0.05 * a[both]) < 0.01
    rgb = np.abs(frames[0].rgb.astype(float) - frames[2].rgb.astype(float)).mean(axis=2)
    assert np.mean(rgb > 15) < 0.001


def test_every_split_holds_every_condition_and_both_times_of_day(data):
    assert data["condition_labels"] == list(HALLWAY_CONDITIONS)
    for split in ("train", "val", "test"):
        images = [im for im in data["images"] if im["split"] == split]
        assert {im["conditions"]["label"] for im in images} == set(HALLWAY_CONDITIONS), split
        assert {im["conditions"]["time_of_day"] for im in images} == {"day", "evening"}
    # Each evening sequence switches its lamps once between its first and last frame; by
    # day they stay as they are.
    switches: dict[str, int] = {}
    for im in data["images"]:
        c = im["conditions"]
        switches[im["sequence"]] = switches.get(im["sequence"], 0) + c["lamps_switched"]
    tod = data["info"]["times_of_day"]
    assert {seq: n for seq, n in switches.items() if tod[seq] == "evening"} == {
        seq: 1 for seq in switches if tod[seq] == "evening"}
    assert all(n == 0 for seq, n in switches.items() if tod[seq] == "day")
    # The labels sort like InOutDoor-Sim's (its two first), and the tables list them.
    assert condition_order(data["images"]) == ["bright_indoor", "dark_indoor", "sunlit"]
    text = format_statistics(data)
    assert "sunlit" in text.splitlines()[0] and "beyond 8 m (no depth)" in text
    assert re.search(r"\(\d+\.\d per frame\), \d+% walking", text)
    # Each person records how much of it the sun blinds for the depth sensor.
    shares = [a["sunlit_fraction"] for a in data["annotations"]]
    assert all(0.0 <= f <= 1.0 for f in shares) and any(f > 0 for f in shares)


def test_counting_policy_of_v2_and_people_walking_standing_and_far(data):
    policy = GroundTruthPolicy()
    assert data["ignore_policy"] == {f.name: getattr(policy, f.name) for f in fields(policy)}
    for a in data["annotations"]:
        assert a["ignore"] == policy.ignores(a["visible_fraction"], a["bbox"][3], 128)
    counted = [a for a in data["annotations"] if not a["ignore"]]
    assert any(a["walking"] for a in counted) and any(not a["walking"] for a in counted)
    assert any(a["distance_m"] > 8.0 for a in counted)  # beyond the depth sensor's range


def test_frames_and_size_options(tmp_path, capsys):
    preset = PRESETS["hallway"]
    assert (preset.width, preset.height, preset.frame_step) == (480, 640, 3)
    cfg = SynthConfig.resolve(preset="hallway", frames=120)
    assert sum(cfg.frames) == 120 and len(cfg.frames) == 3 * sum(preset.sequences)
    full = SynthConfig.resolve(preset="hallway")
    # Fewer frames sample the same seconds of the same worlds more sparsely.
    assert [s.duration_s for s in cfg.specs()] == [s.duration_s for s in full.specs()]
    assert all(abs(n * step - n0 * step0) <= step for n, step, n0, step0 in
               zip(cfg.frames, cfg.frame_steps, full.frames, full.frame_steps, strict=True))
    with pytest.raises(AdafuseError, match="portrait"):
        SynthConfig.resolve(preset="hallway", size=(640, 480))
    assert main(["synth", "--out", str(tmp_path / "x"), "--preset", "hallway",
                 "--size", "640x480"]) == 2
    assert "portrait" in capsys.readouterr().err


def _lit_evening() -> LightingTimeline:
    """The lamps on (300 lx) all along, dark outside."""
    return LightingTimeline("evening", 1e9, True, 300.0, 1.0, 2.0, 0.0, (0.0, 0.0, -1.0))


def _flow(frames) -> np.ndarray:
    return compute_flow(frames[0].rgb[..., ::-1].copy(), frames[1].rgb[..., ::-1].copy(), "dis")


def test_flow_of_a_fixed_sensor_is_zero_on_a_static_scene_and_not_on_a_walking_person():
    hall, _ = hallway_world(HallwaySpec("t", "train", "evening", (0, 1), 1, 2.4), 0)
    k = Intrinsics.kinect_portrait(120, 160)
    hall.people = []
    static = np.linalg.norm(_flow(list(capture_hallway(hall, _lit_evening(), 1, 2, 3, k,
                                                       noise_key=(1,)))), axis=2)
    assert static.mean() < 0.3  # sensor noise only
    # One person crossing 3 m in front of the centre sensor at 1.3 m/s, to the east.
    app = PersonAppearance.sample(np.random.default_rng(3))
    path = WalkPath(np.array([hall.rig_x - 3.0, 3.0]), np.array([hall.rig_x + 3.0, 3.0]), 1.3,
                    0.0, 2.0)
    hall.people = [Person(0, app, path, 0)]
    frames = list(capture_hallway(hall, _lit_evening(), 1, 2, 3, k, noise_key=(1,)))
    flow = _flow(frames)
    x0, y0, x1, y1 = frames[1].people[0]["bbox_xyxy"]
    box = np.zeros(flow.shape[:2], bool)
    box[y0:y1, x0:x1] = True
    # 0.13 m in 0.1 s at 3 m with f = 131 px: about 5.7 px to the right, less on the box's
    # background pixels; elsewhere still nearly nothing.
    assert np.median(flow[box][:, 0]) > 2.0
    assert np.linalg.norm(flow, axis=2)[~box].mean() < 0.5


def _near_sun_patch(k: Intrinsics):
    """The first day world and sensor of seed 0 with sun patches on 2% of the image within
    4 m (the sensor's reliable range): (hallway, camera, sun direction, render)."""
    for index in range(6):
        hall, timeline = hallway_world(HallwaySpec("t", "train", "day", (0, index), 1, 2.4), 0)
        for camera in range(3):
            pose = hall.sensor_pose(camera)
            geo = render(hall.objects_at(0.0, pose)[0], pose, RayGrid(k, 48, 64))
            lit, _ = illuminate_hallway(geo, _sunny(timeline.sun_direction).at(0.0), hall, [])
            if ((lit.ambient_ir >= 0.1) & (geo.depth < 4.0)).mean() > 0.02:
                return hall, camera, timeline.sun_direction, geo
    raise AssertionError("no day world of the first six has sun patches near the rig")


def _sunny(sun_direction) -> LightingTimeline:
    return LightingTimeline("day", 1e9, True, 0.0, 1.0, 12000.0, 60000.0, sun_direction)


def test_sun_through_the_windows_blinds_the_depth_sensor_not_the_shade():
    k = Intrinsics.kinect_portrait(96, 128)
    hall, camera, sun, geo = _near_sun_patch(k)
    frame = next(capture_hallway(hall, _sunny(sun), camera, 1, 3, k, noise_key=(2,)))
    assert frame.conditions["label"] == "sunlit" and frame.conditions["sun"]
    cloudy = LightingTimeline("day", -10.0, True, 0.0, 1.0, 12000.0, 60000.0, sun, ramp_s=0.1,
                              cloud_s=1e9)
    shade = next(capture_hallway(hall, cloudy, camera, 1, 3, k, noise_key=(2,)))
    assert shade.conditions["label"] == "bright_indoor" and not shade.conditions["sun"]
    # Where the sun falls within 4 m the depth sensor loses most readings; in the cloud's
    # shade it keeps most of them.
    valid = {}
    for name, light in (("sun", _sunny(sun)), ("shade", cloudy)):
        lit, _ = illuminate_hallway(geo, light.at(0.0), hall, [])
        if name == "sun":
            patch = (lit.ambient_ir >= 0.1) & (geo.depth < 4.0)
        depth = measure_depth(geo, lit.ambient_ir, DepthSensorModel(), (0.0, 0.0), k.fx,
                              np.random.default_rng(5))
        valid[name] = (depth[patch] > 0).mean()
    assert valid["sun"] < 0.25 and valid["shade"] > 0.5


def test_lighting_timelines_change_once_per_sequence():
    day = LightingTimeline("day", 0.6, True, 300.0, 1.0, 10000.0, 50000.0, (1.0, 0.0, 0.0),
                           ramp_s=0.3, cloud_s=0.5)
    assert [round(day.at(t).sun_lux) for t in (0.0, 0.75, 1.0, 1.55, 2.0)] == [50000, 25000, 0,
                                                                               25000, 50000]
    evening = LightingTimeline("evening", 1.0, False, 300.0, 1.0, 2.0, 0.0, (0.0, 0.0, -1.0))
    assert (evening.at(0.9).lamp_lux, evening.at(1.1).lamp_lux) == (0.0, 300.0)


def test_lighting_table_in_the_docs_matches_the_code():
    doc = (Path(__file__).resolve().parents[1] / "docs" / "dataset.md").read_text()
    rows = dict(re.findall(r"^\| `(\w+)` \| ([^|]+) \|", doc, flags=re.M))
    for f in fields(HallwayLightingModel):
        assert float(rows[f.name]) == pytest.approx(float(f.default)), f.name
