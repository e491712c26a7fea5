import json
import shutil

import numpy as np
import pytest

from adafuse.core.errors import AdafuseError
from adafuse.data.encoders import depth_to_jet
from adafuse.data.flow import FlowCache, FlowSettings
from adafuse.data.modalities import (
    MODALITIES,
    PIXEL_MEANS_BGR,
    FrameContext,
    Modality,
    get_modality,
    pixel_means,
    read_depth_mm,
)


def _ctx(root, index=0, tmp_path=None):
    data = json.loads((root / "annotations.json").read_text())
    image = data["images"][index]
    cache = (FlowCache(cache_root=tmp_path, settings=FlowSettings(method="dis"))
             if tmp_path else None)
    return FrameContext(root=root, image=image, previous=None, flow_cache=cache)


@pytest.mark.parametrize("name,channels", [("rgb", 3), ("depth", 3), ("flow", 3),
                                           ("rgb+depth", 6), ("rgb+depth+flow", 9)])
def test_encoders_shapes_and_dtypes(tiny_data, tmp_path, name, channels):
    mod = get_modality(name)
    out = mod.encode(_ctx(tiny_data, 0, tmp_path))
    assert out.dtype == np.uint8
    assert out.shape == (120, 160, mod.channels)
    assert mod.channels == channels


def test_depth_encoding_is_fixed_range_jet_with_missing_black(tiny_data):
    ctx = _ctx(tiny_data)
    depth = read_depth_mm(ctx.path("depth"))
    enc = MODALITIES["depth"].encode(ctx)
    np.testing.assert_array_equal(enc, depth_to_jet(depth)[..., ::-1])
    assert (depth == 0).any(), "the tiny frame should have missing depth"
    assert (enc[depth == 0] == 0).all()
    # Valid readings are never pure black.
    assert (enc[depth > 0].max(axis=1) > 0).all()


def test_rgb_depth_stacks_both(tiny_data):
    ctx = _ctx(tiny_data)
    both = MODALITIES["rgb+depth"].encode(ctx)
    np.testing.assert_array_equal(both[..., :3], MODALITIES["rgb"].encode(ctx))
    np.testing.assert_array_equal(both[..., 3:], MODALITIES["depth"].encode(ctx))


def test_rgb_depth_flow_stacks_all_three(tiny_data, tmp_path):
    ctx = _ctx(tiny_data, 1, tmp_path)
    three = MODALITIES["rgb+depth+flow"].encode(ctx)
    np.testing.assert_array_equal(three[..., :6], MODALITIES["rgb+depth"].encode(ctx))
    np.testing.assert_array_equal(three[..., 6:], MODALITIES["flow"].encode(ctx))


def test_pixel_means_per_three_channel_group():
    np.testing.assert_allclose(pixel_means(3), PIXEL_MEANS_BGR)
    np.testing.assert_allclose(pixel_means(6), PIXEL_MEANS_BGR * 2)


def test_unknown_modality_lists_the_valid_ones():
    with pytest.raises(AdafuseError, match="lidar.*rgb, depth, flow, rgb\\+depth"):
        get_modality("lidar")  # thermal is registered (issue 19)


def test_adding_a_modality_is_one_function_and_one_entry(tiny_data, monkeypatch):
    def encode_grey(ctx):
        rgb = MODALITIES["rgb"].encode(ctx)
        return np.repeat(rgb.mean(axis=2, keepdims=True).astype(np.uint8), 3, axis=2)

    monkeypatch.setitem(MODALITIES, "grey", Modality(encode=encode_grey, sources=("rgb",)))
    from adafuse.data.loader import DetectionDataset

    ds = DetectionDataset(root=tiny_data, split="train", modality="grey")
    assert ds[0].image.shape == (3, 120, 160)


def test_missing_file_names_it(tiny_data, tmp_path):
    root = tmp_path / "data"
    shutil.copytree(tiny_data, root)
    ctx = _ctx(root)
    ctx.path("depth").unlink()
    with pytest.raises(AdafuseError, match="depth"):
        MODALITIES["depth"].encode(ctx)
