"""The renderer and the sensor models on hand-built scenes with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from adafuse.data.encoders import depth_to_jet
from adafuse.data.synth.frames import GroundTruthPolicy, annotate_people
from adafuse.data.synth.geometry import (
    AxisBox,
    AxisRect,
    Intrinsics,
    Pose,
    RayGrid,
    camera_rotation,
)
from adafuse.data.synth.materials import Material
from adafuse.data.synth.people import Person, PersonAppearance, WalkPath
from adafuse.data.synth.render import ZONE_SKY, SceneObject, render
from adafuse.data.synth.sensors import (
    DepthSensorModel,
    ExposureState,
    Lighting,
    RGBCameraModel,
    capture_rgb,
    illuminate,
    measure_depth,
)

K = Intrinsics.kinect_like(160, 120)
GRID = RayGrid(K, margin_x=80, margin_y=60)
POSE = Pose(camera_rotation(0.0, 0.0, 0.0), np.array([0.0, 0.0, 1.0]))  # looking north


def wall(y: float, ir: float = 0.6, albedo: float = 0.5) -> SceneObject:
    """A wall facing the camera, ``y`` metres ahead, wider than the view."""
    return SceneObject(AxisRect(1, y, (-50.0, -10.0), (50.0, 40.0)),
                       Material(albedo=(albedo,) * 3, ir=ir, grain=0.0))


def standing_person(pid: int, x: float, y: float, height: float = 1.75) -> Person:
    app = PersonAppearance.sample(np.random.default_rng(pid))
    app.height = height
    path = WalkPath(start=np.array([x, y]), end=np.array([x, y - 0.01]), speed=0.0,
                    phase0=0.0, time0=0.0)
    return Person(person_id=pid, appearance=app, path=path, zone=0)


def indoor_light(lux: float) -> Lighting:
    return Lighting(indoor_lux=lux, sky_lux=0.0, sun_lux=0.0, sun_direction=np.array([0, 0, 1.0]),
                    indoor_tint=np.ones(3, np.float32), outdoor_tint=np.ones(3, np.float32),
                    door_y=float("inf"), lamp_spacing=4.0)


def test_depth_of_a_wall_is_its_distance_along_the_optical_axis():
    geo = render([wall(3.0)], POSE, GRID)
    assert np.allclose(geo.depth, 3.0, atol=1e-4)  # depth, not range: flat for a frontal wall
    assert np.allclose(geo.normal[..., 1], -1.0)  # facing the camera


def test_nothing_hit_is_sky():
    geo = render([], POSE, GRID)
    assert np.isinf(geo.depth).all() and (geo.zone == ZONE_SKY).all()


def test_person_box_matches_pinhole_projection():
    person = standing_person(0, 0.0, 4.0)
    geo = render(person.parts(0.0), POSE, GRID)
    anns = annotate_people(geo, [person], K, GroundTruthPolicy())
    assert len(anns) == 1
    x0, y0, x1, y1 = anns[0]["bbox_xyxy"]
    # Stature 1.75 m at ~4 m with f = 131.25 px: about 57 px tall; feet below the horizon.
    expected = K.fy * 1.75 / 4.0
    assert abs((y1 - y0) - expected) < 0.12 * expected
    assert y1 > K.cy + K.fy * 1.0 / 4.3  # feet on the ground, 1 m below the camera
    assert anns[0]["visible_fraction"] == pytest.approx(1.0, abs=0.01)
    assert not anns[0]["ignore"] and not anns[0]["truncated"]
    assert anns[0]["distance_m"] == pytest.approx(4.0, abs=0.25)


def test_occluded_and_truncated_people_are_flagged_ignore():
    person = standing_person(0, 0.0, 5.0)
    # A box hiding the person's left half (x < 0) in front of them.
    blocker = SceneObject(AxisBox(np.array([-3.0, 3.0, 0.0]), np.array([0.0, 3.2, 3.0])),
                          Material(albedo=(0.5,) * 3))
    geo = render([blocker, *person.parts(0.0)], POSE, GRID)
    ann = annotate_people(geo, [person], K, GroundTruthPolicy())[0]
    assert 0.3 < ann["visible_fraction"] < 0.7
    assert ann["occluded"] and ann["ignore"]

    # Far to the right at the image border: partly outside the view.
    edge = standing_person(1, 4.0 * (K.width - K.cx) / K.fx, 4.0)
    geo = render(edge.parts(0.0), POSE, GRID)
    ann = annotate_people(geo, [edge], K, GroundTruthPolicy())[0]
    assert ann["truncated"] and ann["ignore"]
    assert ann["bbox_xyxy"][2] == K.width


def _depth(objects, ambient=0.0, seed=0, model=None):
    geo = render(objects, POSE, GRID)
    amb = np.full(geo.depth.shape, ambient, np.float32)
    return measure_depth(geo, amb, model or DepthSensorModel(), (0.0, 0.0), K.fx,
                         np.random.default_rng(seed))


def test_depth_sensor_units_noise_and_range():
    near = _depth([wall(2.0)])
    valid = near[near > 0]
    assert near.dtype == np.uint16
    assert (near > 0).mean() > 0.97  # a matte wall at 2 m is almost complete
    assert abs(np.median(valid) - 2000) < 15  # millimetres
    far = _depth([wall(6.5)])
    assert 0.05 < (far > 0).mean() < 0.9  # increasingly missing past 4.5 m
    # Noise grows with distance (quadratically in the model).
    assert np.std(far[far > 0]) > 5 * np.std(valid)
    assert (_depth([wall(9.0)]) == 0).all()  # nothing beyond 8 m
    assert (_depth([]) == 0).all()  # the sky gives no reading


def test_depth_holes_on_glass_and_in_sunlight_not_in_darkness():
    assert (_depth([wall(2.5, ir=0.01)]) > 0).mean() < 0.2  # glass
    matte = (_depth([wall(3.5)]) > 0).mean()
    sunny = (_depth([wall(3.5)], ambient=1.0) > 0).mean()
    assert sunny < 0.5 * matte
    # The depth sensor is active: the scene's visible light plays no part in it.
    assert matte > 0.9


def _capture(lux, rate=(0.0, 0.0), seed=0):
    geo = render([wall(3.0)], POSE, GRID)
    lit = illuminate(geo, indoor_light(lux), [], [])
    return capture_rgb(lit.radiance, RGBCameraModel(), ExposureState(), rate, K.fx,
                       np.random.default_rng(seed))


def test_camera_in_the_dark_is_darker_noisier_and_blurs_more():
    bright, dark = _capture(400.0), _capture(1.0)
    assert dark.exposure_s > bright.exposure_s
    assert dark.gain == pytest.approx(RGBCameraModel().gain_max)  # at its limit
    assert dark.image.mean() < 0.6 * bright.image.mean()
    rel_noise = lambda c: c.image.std() / c.image.mean()  # noqa: E731
    assert rel_noise(dark) > 2 * rel_noise(bright)
    # Blur = focal length * angular rate * exposure time: 131.25 px * 1 rad/s * 1/30 s.
    turning_dark, turning_bright = _capture(1.0, rate=(1.0, 0.0)), _capture(400.0, rate=(1.0, 0.0))
    assert turning_dark.blur_px == pytest.approx(131.25 / 30.0)
    assert turning_bright.blur_px == pytest.approx(131.25 * turning_bright.exposure_s)
    assert turning_dark.blur_px > 2 * turning_bright.blur_px  # 33 ms against about 15 ms


def test_camera_over_exposes_in_sun_and_is_deterministic():
    a, b = _capture(400.0, seed=3), _capture(400.0, seed=3)
    assert np.array_equal(a.image, b.image)
    geo = render([wall(3.0)], POSE, GRID)
    lit = illuminate(geo, indoor_light(400.0), [], [])
    radiance = lit.radiance.copy()
    # A small sunlit patch: auto-exposure meters the whole frame, so the patch saturates.
    radiance[50:60, 50:60] *= 200.0
    shot = capture_rgb(radiance, RGBCameraModel(), ExposureState(), (0, 0), K.fx,
                       np.random.default_rng(0))
    assert (shot.image[50:60, 50:60] == 255).all()
    assert shot.image[:40].mean() < 200


def test_depth_jet_keeps_missing_distinguishable():
    depth = np.array([[0, 500, 8000, 20000]], np.uint16)
    rgb = depth_to_jet(depth)
    assert rgb.dtype == np.uint8 and rgb.shape == (1, 4, 3)
    assert (rgb[0, 0] == 0).all()  # missing: black
    assert rgb[0, 1, 2] > 100 and rgb[0, 1, 0] < 50  # near: blue
    assert rgb[0, 2, 0] > 100 and rgb[0, 2, 2] < 50  # far: red
    assert (rgb[0, 3] == rgb[0, 2]).all()  # clipped at the far end
    with pytest.raises(ValueError):
        depth_to_jet(np.zeros((2, 2, 3), np.uint16))
