"""Training augmentation: flips, colour jitter, which channels each touches, determinism."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from adafuse.data.augment import TrainAugmentation, flip_horizontal, jitter_colour

RNG = np.random.default_rng(0)


def _image(channels: int = 3, h: int = 12, w: int = 20) -> np.ndarray:
    return RNG.integers(0, 256, size=(h, w, channels), dtype=np.uint8)


def test_flip_mirrors_pixels_and_boxes_by_hand():
    img = np.zeros((4, 10, 3), np.uint8)
    img[:, 1] = 200  # column 1 -> column 8 after the flip
    boxes = np.array([[1.0, 0.0, 3.0, 4.0]], np.float32)  # covers columns 1 and 2
    out, flipped = flip_horizontal(img, boxes)
    assert (out[:, 8] == 200).all() and out[:, 1].max() == 0
    np.testing.assert_array_equal(flipped, [[7.0, 0.0, 9.0, 4.0]])  # columns 7 and 8
    twice, back = flip_horizontal(out, flipped)
    np.testing.assert_array_equal(twice, img)
    np.testing.assert_array_equal(back, boxes)


def test_flip_negates_horizontal_motion_only():
    flow = np.zeros((2, 3, 3), np.uint8)
    flow[..., 0] = [[128, 200, 1], [255, 60, 128]]  # u: 128 = no motion
    flow[..., 1] = 90  # v stays
    flow[..., 2] = 40  # magnitude stays
    out, _ = flip_horizontal(flow, np.zeros((0, 4), np.float32), horizontal_motion_channels=(0,))
    # Mirrored columns, then 256 - u: 128 stays 128, 200 <-> 56, 1 -> 255, 255 -> 1.
    np.testing.assert_array_equal(out[..., 0], [[255, 56, 128], [128, 196, 1]])
    assert (out[..., 1] == 90).all() and (out[..., 2] == 40).all()


def test_identity_jitter_returns_the_image():
    img = _image()
    np.testing.assert_array_equal(jitter_colour(img), img)


def test_hue_shift_of_a_pure_colour_by_hand():
    red = np.zeros((2, 2, 3), np.uint8)
    red[..., 2] = 255  # BGR red, hue 0
    green = jitter_colour(red, hue_shift_degrees=120.0)
    np.testing.assert_array_equal(green[0, 0], [0, 255, 0])
    blue = jitter_colour(red, hue_shift_degrees=-120.0)
    np.testing.assert_array_equal(blue[0, 0], [255, 0, 0])


def test_brightness_and_contrast_by_hand():
    img = np.full((2, 2, 3), 100, np.uint8)
    np.testing.assert_array_equal(jitter_colour(img, brightness_factor=1.5), 150)
    two = np.zeros((1, 2, 3), np.uint8)
    two[0, 1] = 200  # mean grey 100
    out = jitter_colour(two, contrast_factor=0.5)
    np.testing.assert_array_equal(out[0, 0], 50)
    np.testing.assert_array_equal(out[0, 1], 150)


def test_jitter_rejects_wrong_input():
    with pytest.raises(ValueError, match="uint8 BGR"):
        jitter_colour(np.zeros((4, 4, 3), np.float32))


def test_only_camera_groups_change_colour():
    aug = TrainAugmentation(flip_probability=0.0, hue_degrees=90.0, saturation=0.5,
                            brightness=0.5, contrast=0.5)
    img = _image(channels=6)
    out, boxes = aug(img, np.zeros((0, 4)), np.random.default_rng(3), camera_groups=(0,))
    assert not np.array_equal(out[..., :3], img[..., :3])
    np.testing.assert_array_equal(out[..., 3:], img[..., 3:])  # jet depth untouched
    assert out.dtype == np.uint8 and out.shape == img.shape and boxes.shape == (0, 4)


def test_same_seed_same_result_other_seed_differs():
    aug = TrainAugmentation()
    img = _image()
    boxes = np.array([[2.0, 1.0, 8.0, 10.0]], np.float32)
    a = aug(img, boxes, np.random.default_rng(7), camera_groups=(0,))
    b = aug(img, boxes, np.random.default_rng(7), camera_groups=(0,))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    others = [aug(img, boxes, np.random.default_rng(s), camera_groups=(0,))[0]
              for s in range(8, 12)]
    assert any(not np.array_equal(a[0], o) for o in others)


def test_flip_probability_is_respected():
    aug = TrainAugmentation(flip_probability=0.5, hue_degrees=0.0, saturation=0.0,
                            brightness=0.0, contrast=0.0)
    img = _image(w=9)
    rng = np.random.default_rng(0)
    flips = sum(not np.array_equal(aug(img, np.zeros((0, 4)), rng)[0], img) for _ in range(400))
    assert 160 < flips < 240


@pytest.mark.parametrize("field,value", [("flip_probability", 1.5), ("hue_degrees", -1.0),
                                         ("brightness", 1.0), ("contrast", -0.1)])
def test_bad_settings_are_refused(field, value):
    with pytest.raises(ValueError, match=field):
        TrainAugmentation(**{field: value})


def test_loader_augments_only_keys_with_a_seed(tiny_data):
    from adafuse.data.loader import DetectionDataset

    aug = TrainAugmentation(flip_probability=1.0, hue_degrees=0.0, saturation=0.0,
                            brightness=0.0, contrast=0.0)
    ds = DetectionDataset(root=tiny_data, split="train", modality="rgb+depth",
                          augmentation=aug)
    plain, flipped = ds[0], ds[(0, 5)]
    # Always flipped (p = 1), no colour change: exactly the mirror image, boxes x -> W - x.
    np.testing.assert_array_equal(flipped.image.numpy(), plain.image.flip(-1).numpy())
    w = plain.size[1]
    np.testing.assert_array_equal(flipped.boxes[:, 0].numpy(), w - plain.boxes[:, 2].numpy())
    np.testing.assert_array_equal(flipped.boxes[:, 2].numpy(), w - plain.boxes[:, 0].numpy())
    assert flipped.image_id == plain.image_id
    unaugmented = DetectionDataset(root=tiny_data, split="train", modality="rgb")
    np.testing.assert_array_equal(unaugmented[(0, 5)].image.numpy(), unaugmented[0].image.numpy())


def test_loader_colour_jitter_leaves_depth_channels(tiny_data):
    from adafuse.data.loader import DetectionDataset

    aug = TrainAugmentation(flip_probability=0.0, hue_degrees=60.0, saturation=0.5,
                            brightness=0.5, contrast=0.5)
    ds = DetectionDataset(root=tiny_data, split="train", modality="rgb+depth",
                          augmentation=aug)
    plain, jittered = ds[1], ds[(1, 3)]
    assert not torch.equal(jittered.image[:3], plain.image[:3])
    assert torch.equal(jittered.image[3:], plain.image[3:])
    assert torch.equal(jittered.boxes, plain.boxes)
    depth = DetectionDataset(root=tiny_data, split="train", modality="depth", augmentation=aug)
    assert torch.equal(depth[(1, 3)].image, depth[1].image)


def test_step_batches_give_seeds_that_depend_on_step_and_image():
    from torch.utils.data import DistributedSampler

    from adafuse.engine.common import StepBatches, augment_seed

    sampler = DistributedSampler(range(8), num_replicas=1, rank=0, shuffle=True, seed=0)
    plain = iter(StepBatches(sampler, 2, start=0))
    seeded = iter(StepBatches(sampler, 2, start=0, augment_seed=4))
    for step in range(6):
        batch, keyed = next(plain), next(seeded)
        assert [i for i, _ in keyed] == batch
        assert [s for _, s in keyed] == [augment_seed(4, step, i) for i in batch]
    # A resumed run (start = 3) sees the same keys as the uninterrupted one at step 3.
    first = list(zip(range(4), iter(StepBatches(sampler, 2, 0, augment_seed=4)), strict=False))
    resumed = next(iter(StepBatches(sampler, 2, 3, augment_seed=4)))
    assert resumed == first[3][1]
    assert augment_seed(4, 1, 2) != augment_seed(4, 2, 1)
