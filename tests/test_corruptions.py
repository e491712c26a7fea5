"""Sensor corruptions (adafuse.data.corruptions) and the data layer's corruption hook."""

import json
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from adafuse.core.errors import AdafuseError
from adafuse.data.corruptions import (
    CORRUPTIONS,
    DEFAULT_CORRUPTIONS,
    QUICK_CORRUPTIONS,
    FrameCorruption,
    corrupt,
    get_corruption,
    motion_kernel,
)
from adafuse.data.encoders import depth_to_jet
from adafuse.data.flow import FlowSettings, compute_flow, encode_flow
from adafuse.data.loader import DetectionDataset
from adafuse.data.multimodal import MultiModalDataset

# Corruptions without randomness (the seed changes nothing).
DETERMINISTIC = {"defocus_blur", "brightness", "contrast", "jpeg_compression", "pixelate",
                 "range_truncation", "quantization"}


@pytest.fixture(scope="module")
def frames(tiny_data):
    """(image id, BGR uint8, depth uint16 mm) of every frame of the tiny dataset."""
    ann = json.loads((tiny_data / "annotations.json").read_text())
    out = []
    for im in ann["images"]:
        rgb = cv2.imread(str(tiny_data / im["modalities"]["rgb"]), cv2.IMREAD_COLOR)
        depth = cv2.imread(str(tiny_data / im["modalities"]["depth"]), cv2.IMREAD_UNCHANGED)
        out.append((im["id"], rgb, depth))
    return out


def _raw(spec, frame):
    return frame[1] if spec.source == "rgb" else frame[2]


@pytest.mark.parametrize("name", list(CORRUPTIONS))
def test_shape_dtype_and_units_are_kept(name, frames):
    spec = CORRUPTIONS[name]
    for frame in frames[:3]:
        raw = _raw(spec, frame)
        before = raw.copy()
        for severity in range(1, 6):
            out = corrupt(raw, name=name, severity=severity, image_id=frame[0])
            assert out.shape == raw.shape and out.dtype == raw.dtype
            assert np.array_equal(raw, before), "the input must not be modified"
            if spec.source == "depth":
                # 0 stays missing: no corruption invents a reading.
                assert not out[raw == 0].any()
        if spec.source == "depth":
            # Still millimetres: at severity 1 the typical reading keeps its magnitude.
            out = corrupt(raw, name=name, severity=1, image_id=frame[0])
            kept = (out > 0) & (raw > 0)
            if kept.sum() > 100:
                ratio = np.median(out[kept].astype(float)) / np.median(raw[kept].astype(float))
                assert 0.8 < ratio < 1.25, (name, ratio)


@pytest.mark.parametrize("name", list(CORRUPTIONS))
def test_severity_zero_is_the_identity(name, frames):
    spec = CORRUPTIONS[name]
    raw = _raw(spec, frames[0])
    assert corrupt(raw, name=name, severity=0, image_id=frames[0][0]) is raw
    hook = FrameCorruption(name=name, severity=0)
    assert hook(spec.source, raw, frames[0][0]) is raw


@pytest.mark.parametrize("name", list(CORRUPTIONS))
def test_higher_severity_changes_more(name, frames):
    spec = CORRUPTIONS[name]
    if name == "fog":
        # Fog on normally exposed frames: a frame of a 1 lx corridor is mostly noise near
        # black, and fog's contrast rescaling then changes it as much at severity 1 as at 5.
        frames = [f for f in frames if f[1].mean() > 60]
        assert len(frames) >= 4
    change = []
    for severity in range(1, 6):
        total = 0.0
        for frame in frames:
            raw = _raw(spec, frame)
            out = corrupt(raw, name=name, severity=severity, image_id=frame[0])
            total += float(np.abs(out.astype(np.float64) - raw).mean())
        change.append(total / len(frames))
    assert change[0] > 0
    assert change[4] > 1.1 * change[0], change
    # Each step changes at least about as much as the one before (fog's severities 3-4 keep
    # imagecorruptions' haze strength and only roughen it; pixelate rounds at 160 px).
    for a, b in zip(change, change[1:], strict=False):
        assert b >= 0.95 * a, change


@pytest.mark.parametrize("name", list(CORRUPTIONS))
def test_deterministic_by_seed(name, frames):
    spec = CORRUPTIONS[name]
    iid, raw = frames[0][0], _raw(spec, frames[0])
    a = corrupt(raw, name=name, severity=3, seed=5, image_id=iid)
    b = corrupt(raw, name=name, severity=3, seed=5, image_id=iid)
    assert np.array_equal(a, b)
    other_seed = corrupt(raw, name=name, severity=3, seed=6, image_id=iid)
    other_frame = corrupt(raw, name=name, severity=3, seed=5, image_id=iid + 1)
    if name in DETERMINISTIC:
        assert np.array_equal(a, other_seed) and np.array_equal(a, other_frame)
    else:
        assert not np.array_equal(a, other_seed)
        assert not np.array_equal(a, other_frame)


def test_registry_and_errors(frames):
    assert set(DEFAULT_CORRUPTIONS) <= set(CORRUPTIONS) and set(QUICK_CORRUPTIONS) <= set(
        DEFAULT_CORRUPTIONS)
    assert {c.source for c in CORRUPTIONS.values()} == {"rgb", "depth"}
    assert all(len(c.params) == 5 for c in CORRUPTIONS.values())
    with pytest.raises(AdafuseError, match="unknown corruption"):
        get_corruption("snow")
    with pytest.raises(AdafuseError, match="severity must be 0-5"):
        corrupt(frames[0][1], name="fog", severity=6)
    with pytest.raises(AdafuseError, match="uint16 depth"):
        corrupt(frames[0][1], name="depth_noise", severity=1)
    with pytest.raises(AdafuseError, match="uint8 RGB"):
        corrupt(frames[0][2], name="fog", severity=1)
    with pytest.raises(AdafuseError, match="severity"):
        FrameCorruption(name="fog", severity=9)


def test_motion_kernel_is_a_normalised_line():
    k = motion_kernel(9.0, 0.0)
    assert k.sum() == pytest.approx(1.0)
    c = k.shape[0] // 2
    assert k[c].sum() == pytest.approx(1.0)  # horizontal: all weight on the centre row
    assert (k[c] > 0).sum() >= 9


def test_frame_corruption_applies_to_its_sensor_only(frames):
    iid, rgb, depth = frames[0]
    hook = FrameCorruption(name="holes_random", severity=3, seed=1)
    assert hook.applies_to("depth") and not hook.applies_to("rgb")
    assert hook("rgb", rgb, iid) is rgb
    out = hook("depth", depth, iid)
    assert np.array_equal(out, corrupt(depth, name="holes_random", severity=3, seed=1,
                                       image_id=iid))
    assert not out.flags.writeable
    assert hook("depth", depth, iid) is out  # kept: several modalities read the same frame


def _files(folder):
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())


def test_loader_hook_rgb_depth_and_flow(tiny_data, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(tiny_data, data)
    settings = FlowSettings(method="farneback")
    clean_flow = DetectionDataset(root=data, split="train", modality="flow", flow=settings)
    clean = [clean_flow.encoded(i) for i in range(len(clean_flow))]  # fills the clean cache
    before = {p: (data / p).read_bytes() for p in _files(data)}

    noise = FrameCorruption(name="gaussian_noise", severity=2, seed=3)
    rgb_ds = DetectionDataset(root=data, split="train", modality="rgb", corruption=noise)
    flow_ds = DetectionDataset(root=data, split="train", modality="flow", flow=settings,
                               corruption=noise)
    for i, img in enumerate(rgb_ds.images):
        raw = cv2.imread(str(data / img["modalities"]["rgb"]), cv2.IMREAD_COLOR)
        expected = corrupt(raw, name="gaussian_noise", severity=2, seed=3, image_id=img["id"])
        assert np.array_equal(rgb_ds.encoded(i), expected)
        prev = flow_ds.previous[i]
        if prev is None:
            assert np.array_equal(flow_ds.encoded(i), clean[i])  # zero flow, first frame
            continue
        # Flow from the corrupted previous and current frames, the previous one corrupted as
        # it is when it is the current frame.
        p_raw = cv2.imread(str(data / prev["modalities"]["rgb"]), cv2.IMREAD_COLOR)
        p_cor = corrupt(p_raw, name="gaussian_noise", severity=2, seed=3, image_id=prev["id"])
        want = encode_flow(compute_flow(p_cor, expected, "farneback"),
                           settings.max_flow_fraction * raw.shape[1])
        got = flow_ds.encoded(i)
        assert np.array_equal(got, want)
        assert not np.array_equal(got, clean[i])
    # A depth corruption leaves flow clean, served from the clean cache.
    depth_only = DetectionDataset(root=data, split="train", modality="flow", flow=settings,
                                  corruption=FrameCorruption(name="holes_random", severity=5))
    for i in range(len(depth_only)):
        assert np.array_equal(depth_only.encoded(i), clean[i])
    assert depth_only.flow_cache.hits > 0 and depth_only.flow_cache.computed == 0

    holes = FrameCorruption(name="holes_edges", severity=4)
    depth_ds = DetectionDataset(root=data, split="train", modality="depth", corruption=holes)
    img = depth_ds.images[0]
    raw = cv2.imread(str(data / img["modalities"]["depth"]), cv2.IMREAD_UNCHANGED)
    jet = depth_to_jet(corrupt(raw, name="holes_edges", severity=4, image_id=img["id"]),
                       0.5, 8.0)[..., ::-1]
    assert np.array_equal(depth_ds.encoded(0), jet)

    # Nothing in the dataset folder was written or changed, the clean flow cache included.
    after = {p: (data / p).read_bytes() for p in _files(data)}
    assert after == before


def test_multimodal_dataset_passes_the_hook(tiny_data):
    hook = FrameCorruption(name="range_truncation", severity=5)
    clean = MultiModalDataset(root=tiny_data, split="test", modalities=["rgb", "rgb+depth"])
    bad = MultiModalDataset(root=tiny_data, split="test", modalities=["rgb", "rgb+depth"],
                            corruption=hook)
    a, b = clean[0], bad[0]
    assert np.array_equal(a.images[0].numpy(), b.images[0].numpy())  # rgb untouched
    assert np.array_equal(a.images[1][:3].numpy(), b.images[1][:3].numpy())
    assert not np.array_equal(a.images[1][3:].numpy(), b.images[1][3:].numpy())


def test_docs_table_matches_the_parameters():
    doc = Path(__file__).resolve().parents[1] / "docs" / "robustness.md"
    rows = {m[0]: m[1:] for m in re.findall(
        r"^\| `(\w+)` \| (\w+) \| ([^|]+) \| ([^|]+) \| ([^|]+) \| ([^|]+) \| ([^|]+) \|",
        doc.read_text(), flags=re.M)}
    for name, spec in CORRUPTIONS.items():
        assert name in rows, f"{name} is not in {doc.name}'s corruption table"
        source, *params = (x.strip() for x in rows[name])
        assert source == spec.source, name
        assert params == [str(p).replace(" ", "") for p in spec.params], name
