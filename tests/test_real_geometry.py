"""Hand-computed numbers of the conversions: box scaling, clipping, 90-degree rotations that
match the rotated images, the Kinect disparity formula, the distance estimate."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from adafuse.core.errors import AdafuseError
from adafuse.data.real.geometry import (
    box_distance_m,
    clip_box,
    parse_size,
    rotate_box,
    rotate_image,
    scale_box,
)
from adafuse.data.real.rgbd_people import disparity_to_mm


def test_scaling_1920x1080_to_960x540_halves_the_box():
    assert scale_box((100, 200, 300, 600), 960 / 1920, 540 / 1080) == (50, 100, 150, 300)
    # To 96x54 (the fixtures): a twentieth.
    assert scale_box((200, 200, 500, 900), 96 / 1920, 54 / 1080) == pytest.approx(
        (10, 10, 25, 45))


def test_clipping():
    assert clip_box((-5, 10, 30, 70), 64, 48) == (0, 10, 30, 48)
    assert clip_box((60, -3, 90, 20), 64, 48) == (60, 0, 64, 20)
    assert clip_box((70, 10, 90, 20), 64, 48) is None  # nothing inside
    assert clip_box((64, 10, 90, 20), 64, 48) is None  # touching the edge only


def test_parse_size():
    assert parse_size("960x540") == (960, 540)
    with pytest.raises(AdafuseError, match="--size must look like 960x540"):
        parse_size("960")


def test_rotation_by_hand():
    # A 640x480 landscape image; a person lying along x: (100, 50) - (400, 150).
    assert rotate_box((100, 50, 400, 150), 640, 480, "cw") == (330, 100, 430, 400)
    assert rotate_box((100, 50, 400, 150), 640, 480, "ccw") == (50, 240, 150, 540)
    assert rotate_box((100, 50, 400, 150), 640, 480, "none") == (100, 50, 400, 150)


def _marked(w, h, box):
    img = np.zeros((h, w), np.uint8)
    x1, y1, x2, y2 = box
    img[y1:y2, x1:x2] = 255
    return img


def _bbox_of(img):
    ys, xs = np.nonzero(img)
    return (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)


@settings(max_examples=50, deadline=None)
@given(st.integers(2, 40), st.integers(2, 30), st.data(), st.sampled_from(["cw", "ccw"]))
def test_property_rotated_box_matches_rotated_pixels(w, h, data, direction):
    x1 = data.draw(st.integers(0, w - 1))
    y1 = data.draw(st.integers(0, h - 1))
    x2 = data.draw(st.integers(x1 + 1, w))
    y2 = data.draw(st.integers(y1 + 1, h))
    rotated = rotate_image(_marked(w, h, (x1, y1, x2, y2)), direction)
    assert rotated.shape == (w, h)
    assert rotate_box((x1, y1, x2, y2), w, h, direction) == _bbox_of(rotated)
    back = "ccw" if direction == "cw" else "cw"
    assert rotate_box(rotate_box((x1, y1, x2, y2), w, h, direction), h, w, back) == (
        x1, y1, x2, y2)


def test_disparity_formula_by_hand():
    # metres = 8 * 0.075 * 594.21 / (1084 - d) = 356.526 / (1084 - d)
    d = np.array([[1000, 900, 500, 1],
                  [0, 1084, 1100, 2047],
                  [1083, 1077, 1078, 700]], np.uint16)
    mm = disparity_to_mm(d)
    assert mm.dtype == np.uint16
    assert mm[0].tolist() == [4244, 1938, 610, 329]  # 4.24436, 1.93764, 0.61049, 0.32923 m
    assert mm[1].tolist() == [0, 0, 0, 0]  # invalid readings: d = 0 or d >= 1084
    # 356.5 m and 50.93 m: beyond 16 bits of millimetres -> no reading; 59.42 m fits.
    assert mm[2].tolist() == [0, 50932, 59421, 928]


def test_distance_is_the_median_depth_of_the_torso():
    depth = np.full((100, 100), 6000, np.uint16)
    depth[20:90, 40:60] = 2000  # the person
    depth[20:30, 40:60] = 0  # some missing readings
    # Box (40, 20)-(60, 90): torso rows 34..62, columns 45..55: all 2000 mm.
    assert box_distance_m(depth, (40, 20, 60, 90)) == 2.0
    assert box_distance_m(np.zeros((10, 10), np.uint16), (0, 0, 10, 10)) == 0.0
