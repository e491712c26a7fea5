import json
import shutil

import numpy as np
import pytest
import torch

from adafuse.core.errors import AdafuseError
from adafuse.data.loader import DetectionDataset, collate_samples
from adafuse.data.modalities import PIXEL_MEANS_BGR


@pytest.mark.parametrize("modality,channels", [("rgb", 3), ("depth", 3), ("rgb+depth", 6)])
def test_sample_shapes_and_types(tiny_data, modality, channels):
    ds = DetectionDataset(root=tiny_data, split="train", modality=modality)
    assert len(ds) == 4
    s = ds[0]
    assert s.image.shape == (channels, 120, 160) and s.image.dtype == torch.float32
    assert s.boxes.dtype == torch.float32 and s.boxes.shape[1] == 4
    assert s.ignore.dtype == torch.bool and s.ignore.shape == (s.boxes.shape[0],)
    assert s.distances.shape == (s.boxes.shape[0],)
    assert s.size == (120, 160) and s.scale == (1.0, 1.0)
    assert s.condition in {"bright_indoor", "dark_indoor", "outdoor", "motion_blur"}
    assert (s.boxes[:, 2:] > s.boxes[:, :2]).all()


def test_boxes_follow_the_coco_convention_and_means_are_subtracted(tiny_data):
    data = json.loads((tiny_data / "annotations.json").read_text())
    ds = DetectionDataset(root=tiny_data, split="train", modality="rgb")
    s = ds[0]
    anns = [a for a in data["annotations"] if a["image_id"] == s.image_id]
    x, y, w, h = anns[0]["bbox"]
    assert s.boxes[0].tolist() == [x, y, x + w, y + h]
    assert s.ignore.tolist() == [a["ignore"] for a in anns]
    raw = ds.encoded(0).astype(np.float32)
    np.testing.assert_allclose(s.image.permute(1, 2, 0).numpy(), raw - np.float32(PIXEL_MEANS_BGR))


def test_scale_resizes_image_and_boxes(tiny_data):
    full = DetectionDataset(root=tiny_data, split="train", modality="rgb+depth")
    half = DetectionDataset(root=tiny_data, split="train", modality="rgb+depth", scale=0.5)
    a, b = full[1], half[1]
    assert b.image.shape == (6, 60, 80) and b.size == (60, 80) and b.scale == (0.5, 0.5)
    torch.testing.assert_close(b.boxes, a.boxes * 0.5)


def test_collate_pads_and_keeps_lists(tiny_data):
    ds = DetectionDataset(root=tiny_data, split="train", modality="rgb")
    small = DetectionDataset(root=tiny_data, split="train", modality="rgb", scale=0.5)
    batch = collate_samples([ds[0], small[1]])
    assert batch.images.shape == (2, 3, 120, 160)
    assert (batch.images[1, :, 60:, :] == 0).all() and (batch.images[1, :, :, 80:] == 0).all()
    assert len(batch) == 2 and batch.sizes == [(120, 160), (60, 80)]
    assert len(batch.boxes) == 2 and batch.boxes[1].shape[1] == 4


def test_previous_frame_is_within_the_sequence(tiny_data):
    ds = DetectionDataset(root=tiny_data, split="train", modality="rgb")
    for img, prev in zip(ds.images, ds.previous, strict=True):
        if prev is not None:
            assert prev["sequence"] == img["sequence"]
            assert prev["frame_index"] == img["frame_index"] - 1


def test_recorded_previous_frame_wins_across_splits(tiny_data, tmp_path):
    # Converted real data with random splits records each frame's true predecessor, which
    # may sit in another split; the loader must use it (for flow), not the split's order.
    data = tmp_path / "data"
    shutil.copytree(tiny_data, data)
    ann = json.loads((data / "annotations.json").read_text())
    val = [im for im in ann["images"] if im["split"] == "val"]
    train = [im for im in ann["images"] if im["split"] == "train"]
    val[1]["previous_image_id"] = train[0]["id"]
    val[0]["previous_image_id"] = None
    (data / "annotations.json").write_text(json.dumps(ann))
    ds = DetectionDataset(root=data, split="val", modality="rgb")
    by_id = {im["id"]: p for im, p in zip(ds.images, ds.previous, strict=True)}
    assert by_id[val[1]["id"]]["id"] == train[0]["id"]
    assert by_id[val[0]["id"]] is None


def test_errors_name_the_problem(tiny_data, tmp_path):
    with pytest.raises(AdafuseError, match="no split 'bogus'"):
        DetectionDataset(root=tiny_data, split="bogus", modality="rgb")
    with pytest.raises(AdafuseError, match="unknown modality 'sonar'"):
        DetectionDataset(root=tiny_data, split="train", modality="sonar")
    with pytest.raises(AdafuseError, match="no such dataset folder"):
        DetectionDataset(root=tmp_path / "nowhere", split="train", modality="rgb")
    # A dataset without depth files: 'depth' and 'rgb+depth' must say so.
    root = tmp_path / "rgb_only"
    shutil.copytree(tiny_data, root)
    data = json.loads((root / "annotations.json").read_text())
    del data["modalities"]["depth"]
    (root / "annotations.json").write_text(json.dumps(data))
    for modality in ("depth", "rgb+depth"):
        with pytest.raises(AdafuseError, match="needs 'depth' files"):
            DetectionDataset(root=root, split="train", modality=modality)
    # Listed but the files are gone.
    root2 = tmp_path / "no_depth_files"
    shutil.copytree(tiny_data, root2)
    shutil.rmtree(root2 / "depth")
    with pytest.raises(AdafuseError, match="missing 'depth' file"):
        DetectionDataset(root=root2, split="train", modality="depth")
