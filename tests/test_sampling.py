import pytest
import torch
from torchvision.ops import box_iou

from adafuse.ops.boxes import BoxCoder
from adafuse.ops.sampling import IGNORE, RegionSampler, label_regions

GT = torch.tensor([[0.0, 0.0, 10.0, 10.0]])


def test_label_regions_hand_made_ious():
    boxes = torch.tensor(
        [
            [0.0, 0.0, 10.0, 10.0],  # IoU 1.0 -> person
            [0.0, 0.0, 10.0, 7.0],  # IoU 0.7 -> person
            [0.0, 0.0, 10.0, 5.0],  # IoU 0.5 -> between thresholds, excluded
            [0.0, 0.0, 10.0, 3.0],  # IoU 0.3 -> background
            [50.0, 50.0, 60.0, 60.0],  # IoU 0 -> background
        ]
    )
    labels, matched, max_iou = label_regions(boxes, GT)
    assert labels.tolist() == [1, 1, IGNORE, 0, 0]
    torch.testing.assert_close(max_iou, torch.tensor([1.0, 0.7, 0.5, 0.3, 0.0]))
    torch.testing.assert_close(matched, GT.expand(5, 4))


def test_ignored_people_are_neither_person_nor_background():
    ignored = torch.tensor([[100.0, 100.0, 110.0, 110.0]])
    boxes = torch.tensor(
        [
            [100.0, 100.0, 110.0, 110.0],  # the ignored person itself
            [100.0, 100.0, 110.0, 105.0],  # IoU 0.5 with the ignored person
            [100.0, 100.0, 110.0, 104.5],  # IoU 0.45
            [100.0, 100.0, 110.0, 103.0],  # IoU 0.3 -> still background
            [300.0, 300.0, 310.0, 310.0],  # far from everything -> background
            [0.0, 0.0, 10.0, 10.0],  # the labelled person -> person
        ]
    )
    labels, _, _ = label_regions(boxes, GT, ignored)
    assert labels.tolist() == [IGNORE, IGNORE, IGNORE, 0, 0, 1]


def test_foreground_of_a_labelled_person_stays_foreground_next_to_an_ignored_one():
    gt = torch.tensor([[0.0, 0.0, 10.0, 10.0]])
    ignored = torch.tensor([[0.0, 0.0, 10.0, 8.0]])  # IoU 0.8 with the labelled person
    labels, _, _ = label_regions(torch.tensor([[0.0, 0.0, 10.0, 9.0]]), gt, ignored)
    assert labels.tolist() == [1]


def test_no_people_all_background():
    boxes = torch.tensor([[0.0, 0.0, 10.0, 10.0], [5.0, 5.0, 20.0, 30.0]])
    labels, matched, max_iou = label_regions(boxes, torch.zeros(0, 4))
    assert labels.tolist() == [0, 0]
    assert (matched == 0).all() and (max_iou == 0).all()


def _grid_proposals():
    """25 boxes 10x10 shifted by <= 1 px from GT (IoU >= 0.68) plus 240 far-away ones."""
    shifts = (-1.0, -0.5, 0.0, 0.5, 1.0)
    near = [[x, y, x + 10.0, y + 10.0] for x in shifts for y in shifts]
    far = [[x, y, x + 10.0, y + 10.0] for x in range(40, 240, 5) for y in range(40, 100, 10)]
    return torch.tensor(near + far)


def test_sampler_caps_foreground_at_a_quarter():
    props = _grid_proposals()
    labels, _, _ = label_regions(props, GT)
    assert int((labels == 1).sum()) > 16 and int((labels == 0).sum()) > 48
    s = RegionSampler()(props, GT, generator=torch.Generator().manual_seed(0))
    assert len(s) == 64
    assert s.num_foreground == 16  # round(0.25 * 64)
    assert s.labels[:16].eq(1).all() and s.labels[16:].eq(0).all()
    iou = box_iou(s.boxes, GT).flatten()
    assert (iou[:16] >= 0.6).all() and (iou[16:] < 0.4).all()


def test_sampler_fills_with_background_when_few_people():
    props = torch.tensor([[0.0, 0.0, 10.0, 9.0]] + _grid_proposals()[25:].tolist())
    s = RegionSampler()(props, GT, generator=torch.Generator().manual_seed(0))
    # One foreground proposal plus the added ground-truth box.
    assert s.num_foreground == 2
    assert len(s) == 64
    assert any(torch.equal(b, GT[0]) for b in s.boxes[:2])


def test_sampler_without_gt_boxes_added_and_too_few_background():
    props = torch.tensor([[0.0, 0.0, 10.0, 9.0], [50.0, 50.0, 60.0, 60.0]])
    s = RegionSampler(add_gt_boxes=False)(props, GT)
    assert s.labels.tolist() == [1, 0]


def test_sampler_image_without_people():
    props = _grid_proposals()
    s = RegionSampler()(props, torch.zeros(0, 4), generator=torch.Generator().manual_seed(0))
    assert len(s) == 64 and s.num_foreground == 0
    assert (s.regression_targets == 0).all()


def test_sampler_never_draws_regions_near_ignored_people():
    props = _grid_proposals()
    ignored = torch.tensor([[40.0, 40.0, 50.0, 50.0], [100.0, 60.0, 110.0, 70.0]])
    s = RegionSampler(regions_per_image=400)(
        props, GT, ignored, generator=torch.Generator().manual_seed(0)
    )
    bg = s.boxes[s.labels == 0]
    assert len(bg) > 0
    assert box_iou(bg, ignored).max() < 0.4
    # The ignored boxes are not added as regions.
    assert not any(torch.equal(b, ignored[0]) for b in s.boxes)


def test_regression_targets_encode_matched_ground_truth():
    props = _grid_proposals()
    s = RegionSampler()(props, GT, generator=torch.Generator().manual_seed(0))
    fg = s.labels == 1
    expected = BoxCoder().encode(s.boxes[fg], GT.expand(int(fg.sum()), 4))
    torch.testing.assert_close(s.regression_targets[fg], expected)
    assert (s.regression_targets[~fg] == 0).all()
    torch.testing.assert_close(s.matched_gt_boxes[fg], GT.expand(int(fg.sum()), 4))


def test_sampler_is_deterministic_given_a_generator():
    props = _grid_proposals()
    sampler = RegionSampler()
    a = sampler(props, GT, generator=torch.Generator().manual_seed(7))
    b = sampler(props, GT, generator=torch.Generator().manual_seed(7))
    c = sampler(props, GT, generator=torch.Generator().manual_seed(8))
    assert torch.equal(a.boxes, b.boxes) and torch.equal(a.labels, b.labels)
    assert not torch.equal(a.boxes, c.boxes)


def test_degenerate_ground_truth_is_dropped():
    gt = torch.tensor([[5.0, 5.0, 5.0, 20.0], [0.0, 0.0, 10.0, 10.0]])
    s = RegionSampler()(_grid_proposals(), gt, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(s.regression_targets).all()
    assert torch.isfinite(s.max_iou).all()


def _background_grid(n: int) -> torch.Tensor:
    """n disjoint 10x10 windows far from any person, x1 = 20 * i."""
    x = 20.0 * torch.arange(n, dtype=torch.float32)
    return torch.stack((x, torch.full_like(x, 500.0), x + 10, torch.full_like(x, 510.0)), 1)


def test_hard_negatives_are_the_top_scored_of_the_pool():
    windows = _background_grid(200)
    sampler = RegionSampler(regions_per_image=40, fg_fraction=0.0, add_gt_boxes=False,
                            hard_negative_fraction=0.5, hard_negative_pool=200)
    # Score = x1: with the whole background as the pool the 20 hard ones are the 20 right-most.
    s = sampler(windows, torch.zeros(0, 4), score_fn=lambda b: b[:, 0],
                generator=torch.Generator().manual_seed(0))
    assert len(s) == 40 and (s.labels == 0).all()
    x1 = s.boxes[:, 0]
    assert torch.equal(x1[:20].sort().values, 20.0 * torch.arange(180, 200, dtype=torch.float32))
    # The other 20 are uniform over the rest: no duplicates, none of the hard ones.
    assert x1[20:].unique().numel() == 20 and (x1[20:] < 20.0 * 180).all()


def test_hard_negatives_only_come_from_the_random_pool():
    windows = _background_grid(200)
    sampler = RegionSampler(regions_per_image=8, fg_fraction=0.0, add_gt_boxes=False,
                            hard_negative_fraction=1.0, hard_negative_pool=16)
    seen = []

    def score(b: torch.Tensor) -> torch.Tensor:
        seen.append(b.clone())
        return b[:, 0]

    s = sampler(windows, torch.zeros(0, 4), score_fn=score,
                generator=torch.Generator().manual_seed(3))
    assert seen[0].shape == (16, 4)
    top8 = seen[0][:, 0].sort(descending=True).values[:8]
    assert torch.equal(s.boxes[:, 0].sort(descending=True).values, top8)


def test_no_score_fn_means_uniform_background():
    windows = _background_grid(50)
    sampler = RegionSampler(regions_per_image=10, fg_fraction=0.0, add_gt_boxes=False,
                            hard_negative_fraction=0.5)
    a = sampler(windows, torch.zeros(0, 4), generator=torch.Generator().manual_seed(1))
    b = RegionSampler(regions_per_image=10, fg_fraction=0.0, add_gt_boxes=False)(
        windows, torch.zeros(0, 4), generator=torch.Generator().manual_seed(1))
    assert torch.equal(a.boxes, b.boxes)


def test_precomputed_proposal_scores_pick_the_same_hard_negatives_as_a_score_function():
    g = torch.Generator().manual_seed(0)
    xy = torch.rand((400, 2), generator=g) * 200
    proposals = torch.cat((xy, xy + 20 + torch.rand((400, 2), generator=g) * 40), 1)
    gt = torch.tensor([[50.0, 50.0, 80.0, 120.0]])
    scores = torch.rand(400, generator=g)
    lookup = {tuple(b.tolist()): s for b, s in zip(proposals, scores, strict=True)}
    sampler = RegionSampler(regions_per_image=64, hard_negative_fraction=0.5,
                            hard_negative_pool=128)
    by_fn = sampler(proposals, gt, generator=torch.Generator().manual_seed(1),
                    score_fn=lambda b: torch.stack([lookup[tuple(x.tolist())] for x in b]))
    by_table = sampler(proposals, gt, generator=torch.Generator().manual_seed(1),
                       proposal_scores=scores)
    assert torch.equal(by_fn.boxes, by_table.boxes)
    with pytest.raises(ValueError, match="do not match"):
        sampler(proposals, gt, proposal_scores=scores[:10])
