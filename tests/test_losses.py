import math

import torch

from adafuse.models import build_expert, fast_rcnn_loss
from adafuse.ops import RegionSampler


def test_hand_computed_loss():
    logits = torch.zeros(4, 2)
    labels = torch.tensor([1, 0, 0, 0])
    deltas = torch.zeros(4, 8)
    # Background-class deltas of the foreground row and all deltas of background rows must be
    # ignored.
    deltas[0, :4] = 100.0
    deltas[1:] = 100.0
    targets = torch.zeros(4, 4)
    targets[0] = torch.tensor([1.0, 0.0, 0.0, 2.0])
    targets[1:] = 5.0
    loss = fast_rcnn_loss(logits, deltas, labels, targets)
    torch.testing.assert_close(loss.classification, torch.tensor(math.log(2.0)))
    # smooth L1 (beta 1): |1| -> 0.5 * 1**2 = 0.5, |2| -> 2 - 0.5 = 1.5; sum 2.0 over 4 regions.
    torch.testing.assert_close(loss.box_regression, torch.tensor(0.5))
    torch.testing.assert_close(loss.total, torch.tensor(math.log(2.0) + 0.5))


def test_no_people_gives_zero_box_loss():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(10, 2, generator=g, requires_grad=True)
    deltas = torch.randn(10, 8, generator=g, requires_grad=True)
    loss = fast_rcnn_loss(logits, deltas, torch.zeros(10, dtype=torch.int64), torch.ones(10, 4))
    assert loss.box_regression.item() == 0.0
    assert loss.classification.item() > 0
    loss.total.backward()
    assert (deltas.grad == 0).all()


def test_empty_batch_is_zero_with_gradient():
    logits = torch.zeros(0, 2, requires_grad=True)
    deltas = torch.zeros(0, 8, requires_grad=True)
    loss = fast_rcnn_loss(logits, deltas, torch.zeros(0, dtype=torch.int64), torch.zeros(0, 4))
    assert loss.total.item() == 0.0
    loss.total.backward()


def _tiny_batch(height: int, width: int):
    """Two noisy images (mean-subtracted 0-255 scale, the experts' input convention) with one
    bright "person" each, and 64 sampled regions per image from random person-like boxes."""
    g = torch.Generator().manual_seed(0)
    images = torch.rand(2, 3, height, width, generator=g) * 100 - 50
    sy, sx = height / 96, width / 128
    gt = [
        torch.tensor([[20.0 * sx, 10.0 * sy, 44.0 * sx, 70.0 * sy]]),
        torch.tensor([[70.0 * sx, 30.0 * sy, 90.0 * sx, 80.0 * sy]]),
    ]
    for img, boxes in zip(images, gt, strict=True):
        x1, y1, x2, y2 = boxes[0].round().int().tolist()
        img[:, y1:y2, x1:x2] += 80.0
    xy = torch.rand(300, 2, generator=g) * torch.tensor([110.0 * sx, 70.0 * sy])
    wh = torch.tensor([20.0 * sx, 45.0 * sy]) * (0.7 + 0.6 * torch.rand(300, 2, generator=g))
    props = torch.cat((xy, xy + wh), 1)
    samples = [RegionSampler()(props, b, generator=g) for b in gt]
    assert all(s.num_foreground > 0 for s in samples)
    labels = torch.cat([s.labels for s in samples])
    targets = torch.cat([s.regression_targets for s in samples])
    return images, [s.boxes for s in samples], labels, targets


def _overfit(arch: str, steps: int, height: int, width: int):
    torch.manual_seed(0)
    images, boxes, labels, targets = _tiny_batch(height, width)
    model = build_expert(arch)
    model.train()
    # The paper's solver: SGD, lr 0.001, momentum 0.9.
    opt = torch.optim.SGD(model.parameters(), lr=0.001, momentum=0.9)
    losses = []
    for _ in range(steps):
        out = model(images, boxes)
        loss = fast_rcnn_loss(out.class_logits, out.box_deltas, labels, targets)
        opt.zero_grad()
        loss.total.backward()
        opt.step()
        losses.append(loss)
    return losses[0], losses[-1]


def test_cifarnet_loss_decreases_when_overfitting_a_tiny_batch():
    torch.set_num_threads(2)
    first, last = _overfit("cifarnet", steps=30, height=96, width=128)
    # Initial class loss near log 2 (Fast R-CNN's output initialisation).
    assert 0.5 < first.classification.item() < 1.2
    assert last.total.item() < 0.3 * first.total.item()
    assert last.classification.item() < 0.5 * first.classification.item()
    assert last.box_regression.item() < first.box_regression.item()


def test_googlenet_xxs_loss_decreases_on_a_tiny_batch():
    torch.set_num_threads(2)
    first, last = _overfit("googlenet-xxs", steps=8, height=64, width=80)
    assert last.total.item() < 0.7 * first.total.item()
