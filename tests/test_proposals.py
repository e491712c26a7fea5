import pytest
import torch

from adafuse.ops.proposals import SlidingWindowProposals, geometric_heights, proposal_recall


def _people(n: int, seed: int, truncated: bool = False) -> torch.Tensor:
    """Random standing-person boxes in a 640x480 image: height 30-400 px, width/height 0.3-0.5;
    with ``truncated`` their centres may lie anywhere, boxes clipped at the borders."""
    g = torch.Generator().manual_seed(seed)
    h = 30 + 370 * torch.rand(n, generator=g)
    w = (0.3 + 0.2 * torch.rand(n, generator=g)) * h
    if truncated:
        x1 = -w / 2 + 640 * torch.rand(n, generator=g)
        y1 = (480 - h) * torch.rand(n, generator=g)
    else:
        x1 = (640 - w) * torch.rand(n, generator=g)
        y1 = (480 - h) * torch.rand(n, generator=g)
    boxes = torch.stack((x1, y1, x1 + w, y1 + h), dim=1)
    boxes[:, 0::2] = boxes[:, 0::2].clamp(0, 640)
    return boxes


def test_small_grid_counted_by_hand():
    gen = SlidingWindowProposals(
        heights=(10.0,), aspect_ratios=(1.0,), stride_fraction=0.5, stagger=False, overhang=0.0
    )
    boxes = gen((20, 30))
    # x1 in {0, 5, 10, 15, 20} (last window ends at 30), y1 in {0, 5, 10}.
    expected = {(x, y, x + 10.0, y + 10.0) for x in (0, 5, 10, 15, 20) for y in (0, 5, 10)}
    assert boxes.dtype == torch.float32 and boxes.shape == (15, 4)
    assert {tuple(b) for b in boxes.tolist()} == expected


def test_stagger_shifts_odd_rows_by_half_a_step():
    gen = SlidingWindowProposals(
        heights=(10.0,),
        aspect_ratios=(1.0,),
        stride_fraction=0.5,
        stagger=True,
        overhang=0.0,
        dedup_precision=0.5,
    )
    boxes = gen((20, 30))
    row = sorted(b[0] for b in boxes.tolist() if b[1] == 5.0)
    assert row == [2.5, 7.5, 12.5, 17.5, 22.5]
    # The last one, (22.5, 5, 32.5, 15), is clipped at the right border.
    assert [b for b in boxes.tolist() if b[:2] == [22.5, 5.0]] == [[22.5, 5.0, 30.0, 15.0]]


def test_windows_larger_than_the_image_are_centred_and_clipped():
    # 100 x 70 window in a 50 x 60 image: one position per axis, (-5, -25, 65, 75), clipped.
    gen = SlidingWindowProposals(heights=(100.0,), aspect_ratios=(0.7,), overhang=0.0)
    assert gen((50, 60)).tolist() == [[0.0, 0.0, 60.0, 50.0]]
    # 100 x 50: fits horizontally with 10 px to spare -> x1 in {0, 10}.
    gen = SlidingWindowProposals(heights=(100.0,), aspect_ratios=(0.5,), overhang=0.0)
    assert gen((50, 60)).tolist() == [[0.0, 0.0, 50.0, 50.0], [10.0, 0.0, 60.0, 50.0]]


@pytest.mark.parametrize("size", [(480, 640), (97, 131)])
def test_default_proposals_are_clipped_unique_and_valid(size):
    h, w = size
    boxes = SlidingWindowProposals()(size)
    assert boxes.dtype == torch.float32 and boxes.ndim == 2 and boxes.shape[1] == 4
    assert (boxes[:, 0] >= 0).all() and (boxes[:, 1] >= 0).all()
    assert (boxes[:, 2] <= w).all() and (boxes[:, 3] <= h).all()
    assert ((boxes[:, 2:] - boxes[:, :2]) >= 4).all()
    assert torch.unique(boxes, dim=0).shape[0] == boxes.shape[0]


def test_cached_proposals_are_copies():
    gen = SlidingWindowProposals()
    a = gen((97, 131))
    a += 1000
    assert (gen((97, 131))[:, 2] <= 131).all()


def test_default_recall_and_count_on_640x480():
    boxes = SlidingWindowProposals()((480, 640))
    # ~36k windows for >= 0.95 recall at IoU 0.6 of people down to 24 px (class docstring).
    assert 30_000 <= boxes.shape[0] <= 40_000
    assert proposal_recall(boxes, _people(1000, seed=0), iou=0.6) >= 0.95
    assert proposal_recall(boxes, _people(1000, seed=1, truncated=True), iou=0.6) >= 0.95
    assert proposal_recall(boxes, _people(1000, seed=2), iou=0.4) == 1.0


def test_hand_made_people_are_found():
    # Recall at IoU 0.6 is ~0.97, not 1 (the second box's best window has IoU 0.58), so the
    # hand-made check is at 0.5; test_default_recall_and_count_on_640x480 measures 0.6.
    boxes = SlidingWindowProposals()((480, 640))
    people = torch.tensor(
        [
            [300.0, 200.0, 312.0, 232.0],  # 32 px tall, far away
            [10.0, 100.0, 40.0, 180.0],
            [500.0, 50.0, 580.0, 250.0],
            [0.0, 100.0, 60.0, 400.0],  # cut by the left border
            [400.0, 0.0, 600.0, 480.0],  # full image height
        ]
    )
    assert proposal_recall(boxes, people, iou=0.5) == 1.0
    assert proposal_recall(boxes, people, iou=0.6) >= 0.8


def test_proposal_recall_hand_computed():
    gt = torch.tensor([[0.0, 0.0, 10.0, 10.0], [100.0, 100.0, 110.0, 120.0]])
    props = torch.tensor([[0.0, 0.0, 10.0, 5.0]])  # IoU 0.5 with the first box, 0 with the other
    assert proposal_recall(props, gt, iou=0.6) == 0.0
    assert proposal_recall(props, gt, iou=0.5) == 0.5
    assert proposal_recall(props, torch.zeros(0, 4)) == 1.0
    assert proposal_recall(torch.zeros(0, 4), gt) == 0.0


def test_geometric_heights():
    assert geometric_heights(10.0, 40.0, 2.0) == (10.0, 20.0, 40.0)
    # Ratio at most 1.5 -> 4 intervals of sqrt(2) between 10 and 40.
    assert geometric_heights(10.0, 40.0, 1.5) == (10.0, 14.1, 20.0, 28.3, 40.0)
    with pytest.raises(ValueError):
        geometric_heights(10.0, 5.0, 1.5)


def test_bad_settings_raise():
    with pytest.raises(ValueError):
        SlidingWindowProposals(stride_fraction=0.0)
    with pytest.raises(ValueError):
        SlidingWindowProposals(aspect_ratios=())
    with pytest.raises(ValueError):
        SlidingWindowProposals()((0, 10))
