"""The thermal modality: `thermal_to_8bit`'s values, the encoders, the registry entries and the
loader on a converted KAIST fixture."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from adafuse.data.encoders import thermal_to_8bit
from adafuse.data.loader import DetectionDataset
from adafuse.data.modalities import MODALITIES, FrameContext, encode_thermal, pixel_means
from adafuse.data.real.kaist import KaistOptions, convert_kaist
from adafuse.data.real.problems import ProblemLog
from thermal_fixtures import PERSON_WARM, build_kaist


def test_8bit_is_kept():
    img = np.arange(256, dtype=np.uint8).reshape(16, 16)
    assert thermal_to_8bit(img) is img


def test_16bit_percentile_stretch_by_hand():
    # 100 pixels 0..99 (x 100 counts): the 1st percentile is 99 counts, the 99th 9801
    # (numpy's linear interpolation: 0.99 * 100 and 98.01 * 100), so 99 -> 0, 9801 -> 255,
    # 4950 (the middle) -> (4950 - 99) * 255 / 9702 = 127.5 -> 128 (rounded half up).
    img = (np.arange(100, dtype=np.uint16) * 100).reshape(10, 10)
    out = thermal_to_8bit(img)
    assert out.dtype == np.uint8
    assert out.flat[0] == 0  # below the 1st percentile: clipped
    assert out.flat[1] == 0  # 100: (100 - 99) * 255 / 9702 = 0.03 -> 0
    assert out.flat[50] == 129  # 5000: 4901 * 255 / 9702 = 128.8 -> 129
    assert out.flat[99] == 255  # 9900 above the 99th percentile: clipped
    lo, hi = 99.0, 9801.0
    expected = np.clip((img.astype(np.float64) - lo) * 255.0 / (hi - lo), 0, 255)
    np.testing.assert_array_equal(out, np.floor(expected + 0.5).astype(np.uint8))


def test_uniform_16bit_frame_is_mid_grey():
    assert (thermal_to_8bit(np.full((4, 5), 7000, np.uint16)) == 128).all()


def test_rejects_other_types():
    with pytest.raises(ValueError):
        thermal_to_8bit(np.zeros((4, 4), np.float32))
    with pytest.raises(ValueError):
        thermal_to_8bit(np.zeros((4, 4, 3), np.uint8))


def test_registry_entries():
    t, rt = MODALITIES["thermal"], MODALITIES["rgb+thermal"]
    assert (t.sources, t.channels, t.camera_groups) == (("thermal",), 3, ())
    assert (rt.sources, rt.channels, rt.camera_groups) == (("rgb", "thermal"), 6, (0,))
    assert not t.needs_flow and t.horizontal_motion_channels == ()


def test_encoder_16bit_png(tmp_path):
    raw = np.array([[1000, 2000], [3000, 4000]], np.uint16)
    cv2.imwrite(str(tmp_path / "t.png"), raw)
    ctx = FrameContext(root=tmp_path, image={"id": 1, "modalities": {"thermal": "t.png"}})
    out = encode_thermal(ctx)
    assert out.shape == (2, 2, 3) and out.dtype == np.uint8
    assert (out[..., 0] == out[..., 1]).all() and (out[..., 1] == out[..., 2]).all()
    np.testing.assert_array_equal(out[..., 0], thermal_to_8bit(raw))
    assert out[0, 0, 0] == 0 and out[1, 1, 0] == 255


@pytest.fixture(scope="module")
def kaist_data(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("kaist-loader")
    fx = build_kaist(root / "src")
    convert_kaist(fx.root, root / "data", options=KaistOptions(test_every=20), overwrite=False,
                  problems=ProblemLog(skip_bad=False), progress=False)
    return root / "data"


def test_loader_thermal_and_rgb_thermal(kaist_data):
    thermal = DetectionDataset(root=kaist_data, split="test", modality="thermal", scale=0.5)
    sample = thermal[0]
    assert tuple(sample.image.shape) == (3, 256, 320)
    assert sample.condition == "day"
    box = sample.boxes[0].numpy()  # (100, 120)-(140, 220) at full size, halved
    np.testing.assert_allclose(box, [50, 60, 70, 110])
    means = pixel_means(3)
    x1, y1, x2, y2 = (int(v) for v in box)
    warm = sample.image[:, y1 + 3:y2 - 3, x1 + 3:x2 - 3].mean(dim=(1, 2)).numpy()
    np.testing.assert_allclose(warm + means, PERSON_WARM, atol=3)
    fused = DetectionDataset(root=kaist_data, split="test", modality="rgb+thermal", scale=0.5)
    s = fused[0]
    assert tuple(s.image.shape) == (6, 256, 320)
    np.testing.assert_allclose(s.image[3:].numpy(), sample.image.numpy())
