"""The fused detector: fusion rules, boxes, missing sensors, M = 3, gradients."""

import pytest
import torch

from adafuse.core.errors import AdafuseError
from adafuse.detector import FusedDetector, MissingSensorError, build_fusion_head
from adafuse.models import build_expert
from adafuse.models.expert import ExpertOutput


def _experts(m: int, seed: int = 0) -> list:
    torch.manual_seed(seed)
    return [build_expert("cifarnet").eval() for _ in range(m)]


def _detector(method: str, m: int = 2, box_source: str = "gated",
              gate_input: str = "regions") -> FusedDetector:
    mods = ["rgb", "depth", "flow"][:m]
    head = build_fusion_head(method, "cifarnet", m, 64, gate_input=gate_input)
    return FusedDetector(experts=_experts(m), modalities=mods, method=method, fusion_head=head,
                         box_source=box_source)


def _inputs(m: int, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    images = [torch.randn(1, 3, 96, 128, generator=g) * 50 for _ in range(m)]
    boxes = [torch.tensor([[10.0, 10.0, 40.0, 90.0], [50.0, 5.0, 70.0, 60.0],
                           [0.0, 0.0, 128.0, 96.0]])]
    return images, boxes


def _fake_output(probs: list[float], deltas: torch.Tensor | None = None) -> ExpertOutput:
    """One region whose person probability is given; features constant."""
    r = len(probs)
    p = torch.tensor(probs)
    return ExpertOutput(distinct_features=torch.ones(r, 64, 6, 6),
                        class_logits=torch.stack((torch.log1p(-p), torch.log(p)), 1),
                        class_probs=torch.stack((1 - p, p), 1),
                        box_deltas=deltas if deltas is not None else torch.zeros(r, 8),
                        regions_per_image=(r,))


def test_mode_fuses_with_the_gate_on_hand_numbers():
    det = _detector("mode", m=3)
    # Force the gate's output: a last layer with zero weights and biases log(g).
    last = det.fusion_head.layers[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.log(torch.tensor([0.55, 0.35, 0.10])))
    outs = [_fake_output([0.25]), _fake_output([0.6]), _fake_output([0.8])]
    fused = det.fuse(outs, [torch.tensor([[0.0, 0.0, 10.0, 20.0]])])
    assert fused.fused_probs[0, 1].item() == pytest.approx(0.4275, abs=1e-6)
    assert fused.weights.sum(1).item() == pytest.approx(1.0, abs=1e-6)


def test_average_and_switching_rules():
    outs = [_fake_output([0.2, 0.9]), _fake_output([0.6, 0.1])]
    props = [torch.tensor([[0.0, 0.0, 10.0, 20.0], [5.0, 5.0, 15.0, 30.0]])]
    avg = FusedDetector(experts=_experts(2), modalities=["rgb", "depth"], method="average",
                        fusion_head=None).fuse(outs, props)
    assert torch.allclose(avg.fused_probs[:, 1], torch.tensor([0.4, 0.5]))
    sw = _detector("switching")
    out = sw.fuse(outs, props)
    # Exactly one expert per region, and its probability is the fused one.
    assert torch.equal(out.weights.sum(1), torch.ones(2))
    assert set(out.weights.unique().tolist()) <= {0.0, 1.0}
    chosen = out.weights.argmax(1)
    expected = torch.stack([o.class_probs[:, 1] for o in outs], 1)[torch.arange(2), chosen]
    assert torch.allclose(out.fused_probs[:, 1], expected)


def test_missing_sensor_renormalises_mode_and_average_and_late_refuses():
    images, boxes = _inputs(3)
    for method in ("mode", "average"):
        det = (_detector(method, m=3) if method != "average" else
               FusedDetector(experts=_experts(3), modalities=["rgb", "depth", "flow"],
                             method="average", fusion_head=None))
        out = det(images, boxes, present=torch.tensor([True, False, True]))
        assert torch.all(out.weights[:, 1] == 0)
        assert torch.allclose(out.weights.sum(1), torch.ones(3))
    two = FusedDetector(experts=_experts(2), modalities=["rgb", "depth"], method="average",
                        fusion_head=None)
    only_rgb = two(images[:2], boxes, present=torch.tensor([True, False]))
    # With depth gone the fused probability is the RGB expert's own.
    assert torch.allclose(only_rgb.fused_probs, only_rgb.expert_probs[:, 0])
    late = _detector("late")
    with pytest.raises(MissingSensorError, match="depth is missing"):
        late(images[:2], boxes, present=torch.tensor([True, False]))
    rgb_boxes = _detector("mode", box_source="rgb")
    with pytest.raises(MissingSensorError, match="rgb expert"):
        rgb_boxes(images[:2], boxes, present=torch.tensor([False, True]))


def test_gated_boxes_are_the_weighted_mean_of_the_experts_boxes():
    det = _detector("mode", m=3)
    images, boxes = _inputs(3)
    out = det(images, boxes)
    expected = (out.weights[:, :, None] * out.expert_boxes).sum(1)
    assert torch.allclose(out.boxes, expected)
    rgb = FusedDetector(experts=list(det.experts), modalities=det.modalities, method="mode",
                        fusion_head=det.fusion_head, box_source="rgb")
    assert torch.allclose(rgb(images, boxes).boxes, out.expert_boxes[:, 0])
    posterior = FusedDetector(experts=list(det.experts), modalities=det.modalities,
                              method="mode", fusion_head=det.fusion_head,
                              box_source="posterior")
    post = posterior(images, boxes)
    share = out.weights * out.expert_probs[:, :, 1]
    share = share / share.sum(1, keepdim=True)
    assert torch.allclose(post.boxes, (share[:, :, None] * out.expert_boxes).sum(1), atol=1e-5)
    assert torch.equal(post.fused_probs, out.fused_probs)  # only the boxes change
    assert not torch.allclose(post.boxes, out.boxes)


@pytest.mark.parametrize("method", ["mode", "late"])
def test_a_gradient_reaches_every_fusion_parameter_and_none_the_experts(method):
    det = _detector(method, m=3)
    det.freeze_experts()
    images, boxes = _inputs(3)
    out = det(images, boxes)
    loss = -torch.log(out.fused_probs[:, 1]).mean()
    loss.backward()
    for name, p in det.fusion_head.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert all(p.grad is None for p in det.experts.parameters())


def test_detect_returns_per_detection_and_per_frame_weights():
    det = _detector("mode", m=2)
    images, boxes = _inputs(2)
    res = det.detect(images, boxes, score_threshold=0.0)[0]
    assert res.weights.shape == (len(res.scores), 2)
    assert torch.allclose(res.frame_weights, res.weights.mean(0))
    assert res.frame_weights.sum().item() == pytest.approx(1.0, abs=1e-5)


def test_bad_configurations_are_refused():
    with pytest.raises(AdafuseError, match="box source"):
        FusedDetector(experts=_experts(2), modalities=["rgb", "depth"], method="average",
                      fusion_head=None, box_source="thermal")
    with pytest.raises(AdafuseError, match="needs a fusion head"):
        FusedDetector(experts=_experts(2), modalities=["rgb", "depth"], method="mode",
                      fusion_head=None)
    with pytest.raises(AdafuseError, match="M >= 2"):
        FusedDetector(experts=_experts(1), modalities=["rgb"], method="average",
                      fusion_head=None)
    googlenet = build_expert("googlenet-xxs")
    with pytest.raises(AdafuseError, match="feature shapes"):
        FusedDetector(experts=[_experts(1)[0], googlenet], modalities=["rgb", "depth"],
                      method="average", fusion_head=None)


@pytest.mark.parametrize("method", ["mode", "late", "mode+frame", "mode+scores"])
@pytest.mark.parametrize("present", [None, [True, False]])
def test_head_on_distinct_rois_matches_the_head_on_every_region(method, present):
    if method == "late" and present is not None:
        pytest.skip("late fusion refuses a missing sensor")
    method, _, extra = method.partition("+")
    det = _detector(method, gate_input=f"regions+{extra}" if extra else "regions").eval()
    g = torch.Generator().manual_seed(3)
    # Two frames: with frame context each distinct RoI must read its own frame's context.
    images = [torch.randn(2, 3, 96, 128, generator=g) * 50 for _ in range(2)]
    boxes = []
    for _ in range(2):
        xy = torch.rand(3000, 2, generator=g) * torch.tensor([100.0, 70.0])
        boxes.append(torch.cat((xy, xy + torch.rand(3000, 2, generator=g) * 30 + 4), 1))
    mask = None if present is None else torch.tensor(present)
    with torch.no_grad():
        outs = det.expert_outputs(images, boxes)
        assert all(o.feature_rows is not None for o in outs)
        fast = det.fuse(outs, boxes, mask)
        # The same outputs with one map per region: the head runs on every region.
        dense = [ExpertOutput(distinct_features=o.features, class_logits=o.class_logits,
                              class_probs=o.class_probs, box_deltas=o.box_deltas,
                              regions_per_image=o.regions_per_image,
                              frame_features=o.frame_features) for o in outs]
        slow = det.fuse(dense, boxes, mask)
    torch.testing.assert_close(fast.fused_probs, slow.fused_probs, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(fast.weights, slow.weights, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(fast.boxes, slow.boxes, rtol=1e-5, atol=1e-4)


def test_a_frame_context_gate_sees_the_frame_not_only_the_region():
    """The same windows on two frames that differ outside them: the paper's gate gives them
    the same weights, a gate with frame context does not."""
    g = torch.Generator().manual_seed(5)
    frame = torch.randn(1, 3, 96, 256, generator=g) * 50
    other = frame.clone()  # the same left half: the windows' receptive fields
    other[:, :, :, 160:] = torch.randn(1, 3, 96, 96, generator=g) * 50
    boxes = [torch.tensor([[4.0, 4.0, 40.0, 90.0], [10.0, 20.0, 50.0, 80.0]])] * 2
    for gate_input, differ in (("regions", False), ("regions+frame", True)):
        det = _detector("mode", gate_input=gate_input).eval()
        with torch.no_grad():
            out = det([torch.cat((frame, other))] * 2, boxes)
        a, b = out.weights.split([2, 2])
        assert (not torch.allclose(a, b, atol=1e-6)) == differ
    with pytest.raises(AdafuseError, match="for a gate"):
        build_fusion_head("late", "cifarnet", 2, 64, gate_input="regions+frame")
