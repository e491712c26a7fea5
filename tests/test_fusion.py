"""Fusion arithmetic on hand numbers, gate shapes, missing sensors, gradients."""

from __future__ import annotations

import math

import pytest
import torch

from adafuse.fusion import (
    CifarNetGate,
    GoogLeNetGate,
    LateFusionHead,
    average_probs,
    box_weights,
    build_gate,
    gate_weights,
    mixture_nll,
    mixture_probs,
    person_log_odds,
    switching_probs,
)


def test_fused_probability_matches_the_method_sheet_example():
    # g = (0.55, 0.35, 0.10), p(c) = (0.25, 0.6, 0.8) -> 0.55*0.25 + 0.35*0.6 + 0.1*0.8 = 0.4275
    g = torch.tensor([[0.55, 0.35, 0.10]])
    p_c = torch.tensor([0.25, 0.6, 0.8])
    probs = torch.stack([1 - p_c, p_c], dim=1).unsqueeze(0)  # (1, 3, 2)
    fused = mixture_probs(g, probs)
    assert fused[0, 1].item() == pytest.approx(0.4275)
    assert fused.sum().item() == pytest.approx(1.0)
    assert mixture_nll(g, probs, torch.tensor([1])).item() == pytest.approx(-math.log(0.4275))


def test_gate_weights_renormalise_over_present_experts():
    logits = torch.log(torch.tensor([[0.5, 0.3, 0.2]]))
    assert torch.allclose(gate_weights(logits), torch.tensor([[0.5, 0.3, 0.2]]))
    w = gate_weights(logits, present=torch.tensor([True, False, True]))
    assert torch.allclose(w, torch.tensor([[0.5 / 0.7, 0.0, 0.2 / 0.7]]))
    with pytest.raises(ValueError):
        gate_weights(logits, present=torch.tensor([False, False, False]))


def test_average_and_switching_baselines():
    probs = torch.tensor([[[0.9, 0.1], [0.3, 0.7], [0.6, 0.4]]])  # one region, three experts
    assert torch.allclose(average_probs(probs), torch.tensor([[0.6, 0.4]]))
    # Without the second expert: (0.9 + 0.6) / 2, (0.1 + 0.4) / 2.
    avg = average_probs(probs, present=torch.tensor([True, False, True]))
    assert torch.allclose(avg, torch.tensor([[0.75, 0.25]]))
    w = torch.tensor([[0.2, 0.5, 0.3]])
    assert torch.equal(switching_probs(w, probs), torch.tensor([[0.3, 0.7]]))


def test_mixture_loss_lets_one_confident_expert_carry_the_region():
    # Expert 0 is confidently right, expert 1 confidently wrong; a gate trusting expert 0
    # makes the mixture likelihood high, which the loss rewards.
    probs = torch.tensor([[[0.01, 0.99], [0.99, 0.01]]])
    label = torch.tensor([1])
    good = mixture_nll(torch.tensor([[0.9, 0.1]]), probs, label)
    bad = mixture_nll(torch.tensor([[0.1, 0.9]]), probs, label)
    assert good < bad


@pytest.mark.parametrize("gate_cls, channels", [(CifarNetGate, 64), (GoogLeNetGate, 128)])
@pytest.mark.parametrize("experts", [2, 3])
def test_gates_give_one_logit_per_expert_and_learn(gate_cls, channels, experts):
    torch.manual_seed(0)
    gate = gate_cls(num_experts=experts, feature_channels=channels)
    feats = [torch.randn(5, channels, 6, 6) for _ in range(experts)]
    logits = gate(feats)
    assert logits.shape == (5, experts)
    # Expert 0 always right, the others always wrong: training the gate must raise g_0.
    probs = torch.zeros(5, experts, 2)
    probs[:, 0, 1] = 0.95
    probs[:, 0, 0] = 0.05
    probs[:, 1:, 0] = 0.95
    probs[:, 1:, 1] = 0.05
    labels = torch.ones(5, dtype=torch.long)
    opt = torch.optim.SGD(gate.parameters(), lr=0.05)
    before = gate_weights(gate(feats))[:, 0].mean().item()
    for _ in range(30):
        opt.zero_grad()
        mixture_nll(gate_weights(gate(feats)), probs, labels).backward()
        opt.step()
    assert gate_weights(gate(feats))[:, 0].mean().item() > before + 0.2


def test_googlenet_gate_and_its_mixture_by_hand():
    # Two experts, one channel, 3x3 regions: the 3x3 conv leaves 1x1. The conv sums expert 0's
    # map and ignores expert 1's; FC 1 passes the sum on; FC 2 gives logits (h, -h).
    gate = GoogLeNetGate(num_experts=2, feature_channels=1, pool_size=3, conv_channels=1,
                         hidden=1)
    conv, fc1, fc2 = gate.layers[0], gate.layers[3], gate.layers[5]
    assert conv.weight.shape == (1, 2, 3, 3) and fc1.weight.shape == (1, 1)
    with torch.no_grad():
        conv.weight.zero_()
        conv.weight[0, 0] = 1.0
        fc1.weight.fill_(1.0)
        fc2.weight.copy_(torch.tensor([[1.0], [-1.0]]))
        for layer in (conv, fc1, fc2):
            layer.bias.zero_()
    feats = [torch.full((1, 1, 3, 3), 1 / 18), torch.full((1, 1, 3, 3), 5.0)]
    logits = gate(feats)
    assert logits[0].tolist() == pytest.approx([0.5, -0.5])  # h = 9 * 1/18
    g = gate_weights(logits)
    g0 = 1 / (1 + math.exp(-1.0))  # softmax of (0.5, -0.5)
    assert g[0, 0].item() == pytest.approx(g0)
    probs = torch.tensor([[[0.1, 0.9], [0.8, 0.2]]])  # (R=1, M=2, 2)
    fused = mixture_probs(g, probs)
    assert fused[0, 1].item() == pytest.approx(g0 * 0.9 + (1 - g0) * 0.2)
    assert fused[0, 1].item() == pytest.approx(0.7118, abs=1e-4)
    # Expert 0 missing: its maps count as zeros, so h = 0 and the weights renormalise to (0, 1).
    present = torch.tensor([False, True])
    assert gate(feats, present)[0].tolist() == pytest.approx([0.0, 0.0])
    assert gate_weights(gate(feats, present), present)[0].tolist() == pytest.approx([0.0, 1.0])


def test_missing_expert_features_are_zeros_for_the_gate_and_late_fusion_refuses():
    torch.manual_seed(0)
    gate = CifarNetGate(num_experts=2, feature_channels=4)
    feats = [torch.randn(3, 4, 6, 6), torch.randn(3, 4, 6, 6)]
    present = torch.tensor([True, False])
    zeroed = [feats[0], torch.zeros_like(feats[1])]
    assert torch.allclose(gate(feats, present), gate(zeroed))
    late = LateFusionHead(num_experts=2, feature_channels=4)
    assert late(feats).shape == (3, 2)
    with pytest.raises(ValueError, match="late fusion needs every expert"):
        late(feats, present)


def _half_informative_regions(n: int, gen: torch.Generator, directions: torch.Tensor
                              ) -> tuple[list[torch.Tensor], torch.Tensor]:
    """Two experts' (n, 8, 6, 6) post-ReLU region features and labels (25% people): expert 0
    sees the person signal in the "bright" half of the regions only, expert 1 in the other."""
    y = (torch.rand(n, generator=gen) < 0.25).long()
    bright = torch.rand(n, generator=gen) < 0.5
    feats = []
    for k, sees in enumerate((bright, ~bright)):
        signal = (y * sees).float().view(-1, 1, 1, 1) * directions[k] * 0.5
        feats.append(torch.relu(torch.randn(n, 8, 6, 6, generator=gen) + signal))
    return feats, y


@pytest.mark.parametrize("blind", [None, 1])
def test_late_fusion_learns_what_neither_expert_knows_alone(blind):
    """The late-fusion head with stage 2's optimiser settings must combine the experts: with
    each expert informative on half the regions, one expert alone is right on at most
    0.5 * 1 + 0.5 * 0.75 = 0.875 of them (background elsewhere); the head on both must do far
    better. A head that collapses to background (0.75) or follows one expert fails. With
    ``blind`` (expert 1's features zeroed) the same training must stay at that bound, so the
    bound is real."""
    from adafuse.engine.benchmark import BenchmarkConfig, stage2_settings
    from adafuse.engine.train_fusion import TrainFusionConfig

    gen = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    directions = torch.randn(2, 8, 6, 6, generator=gen)
    train, y = _half_informative_regions(4096, gen, directions)
    test, y_test = _half_informative_regions(2048, gen, directions)
    if blind is not None:
        train[blind], test[blind] = torch.zeros_like(train[blind]), torch.zeros_like(test[blind])
    defaults = TrainFusionConfig(data="", method="late", experts=(), out="")
    head = LateFusionHead(num_experts=2, feature_channels=8)
    # The benchmark's stage 2 of late fusion.
    stage2 = stage2_settings(BenchmarkConfig(data="", out=""), "late")
    assert stage2["optimizer"] == "sgd"
    opt = torch.optim.SGD(head.parameters(), lr=stage2["lr"],
                          momentum=defaults.momentum, weight_decay=defaults.weight_decay)
    for _ in range(300):
        idx = torch.randint(len(y), (128,), generator=gen)  # 2 images x 64 regions
        loss = torch.nn.functional.cross_entropy(head([f[idx] for f in train]), y[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        accuracy = float((head(test).argmax(1) == y_test).float().mean())
    if blind is None:
        assert accuracy > 0.97
    else:
        assert 0.8 < accuracy < 0.89


def test_build_gate_choices():
    assert isinstance(build_gate("cifarnet", 2, 64), CifarNetGate)
    assert isinstance(build_gate("googlenet-xxs", 3, 128), GoogLeNetGate)
    with pytest.raises(ValueError, match="cifarnet"):
        build_gate("resnet", 2, 64)
    with pytest.raises(ValueError, match="at least 2"):
        CifarNetGate(num_experts=1)


def test_a_scores_gate_reads_each_experts_person_log_odds_after_the_regions():
    gate = build_gate("cifarnet-bn", 2, 4, pool_size=2, gate_input="regions+scores")
    assert gate.expert_scores and not gate.frame_context
    assert gate.layers[1].in_features == 2 * 4 * 4 + 2
    regions = [torch.zeros(3, 4, 2, 2), torch.zeros(3, 4, 2, 2)]
    # p_person 0.5, 0.8, 0.2 for expert 0: log-odds 0, log 4, -log 4; expert 1 saturated.
    probs = torch.tensor([[[0.5, 0.5], [0.0, 1.0]], [[0.2, 0.8], [1.0, 0.0]],
                          [[0.8, 0.2], [0.5, 0.5]]])
    scores = person_log_odds(probs)
    log4 = float(torch.log(torch.tensor(4.0)))
    torch.testing.assert_close(scores, torch.tensor([[0.0, 10.0], [log4, -10.0],
                                                     [-log4, 0.0]]))
    with torch.no_grad():
        for param in gate.parameters():
            param.zero_()
        gate.layers[1].weight[0, 32] = 1.0   # hidden 0 = relu(score of expert 0)
        gate.layers[1].weight[1, 33] = -1.0  # hidden 1 = relu(-score of expert 1)
        gate.layers[3].weight[0, 0] = 1.0
        gate.layers[3].weight[1, 1] = 1.0
        torch.testing.assert_close(gate(regions, scores=scores),
                                   torch.tensor([[0.0, 0.0], [log4, 10.0], [0.0, 0.0]]))
        # A missing expert's score is zero, as its maps are.
        logits = gate(regions, torch.tensor([True, False]), scores=scores)
        torch.testing.assert_close(logits[:, 1], torch.zeros(3))
    with pytest.raises(ValueError, match="log-odds"):
        gate(regions)
    with pytest.raises(ValueError, match="no expert scores"):
        build_gate("cifarnet", 2, 4, pool_size=2)(regions, scores=scores)
    with pytest.raises(ValueError, match="CifarNet experts only"):
        build_gate("googlenet-xxs", 2, 128, gate_input="regions+scores")


def test_a_frame_context_gate_reads_each_experts_context_after_the_regions():
    gate = build_gate("cifarnet-bn", 2, 4, pool_size=2, gate_input="regions+frame")
    assert gate.frame_context and gate.layers[1].in_features == 2 * 4 * 4 + 2 * 4
    regions = [torch.zeros(3, 4, 2, 2), torch.zeros(3, 4, 2, 2)]
    context = [torch.arange(12.0).view(3, 4), -torch.ones(3, 4)]
    with torch.no_grad():
        # Hidden unit 0 = the sum of expert 0's context, unit 1 = expert 1's; logits = hidden.
        first, last = gate.layers[1], gate.layers[3]
        for param in gate.parameters():
            param.zero_()
        first.weight[0, 32:36] = 1.0
        first.weight[1, 36:40] = -1.0
        last.weight[0, 0] = 1.0
        last.weight[1, 1] = 1.0
        logits = gate(regions, context=context)
        torch.testing.assert_close(logits, torch.tensor([[6.0, 4.0], [22.0, 4.0],
                                                         [38.0, 4.0]]))
        # A missing expert's context is zeros, as its maps are.
        logits = gate(regions, torch.tensor([True, False]), context=context)
        torch.testing.assert_close(logits[:, 1], torch.zeros(3))
    with pytest.raises(ValueError, match="frame context"):
        gate(regions)
    with pytest.raises(ValueError, match="no frame context"):
        build_gate("cifarnet", 2, 4, pool_size=2)(regions, context=context)
    with pytest.raises(ValueError, match="CifarNet experts only"):
        build_gate("googlenet-xxs", 2, 128, gate_input="regions+frame")
    with pytest.raises(ValueError, match="unknown gate input"):
        build_gate("cifarnet", 2, 64, gate_input="frame")


def test_posterior_box_weights_follow_the_expert_that_sees_the_person():
    weights = torch.tensor([[0.6, 0.4], [0.5, 0.5], [0.3, 0.7]])
    person = torch.tensor([[0.1, 0.9], [0.0, 0.0], [0.5, 0.5]])
    got = box_weights(weights, person, "posterior")
    # Row 0: 0.06 and 0.36 of the fused 0.42; row 1: nobody sees a person, the gate's weights
    # stay; row 2: equal probabilities leave the gate's weights.
    want = torch.tensor([[0.06 / 0.42, 0.36 / 0.42], [0.5, 0.5], [0.3, 0.7]])
    torch.testing.assert_close(got, want)
    assert box_weights(weights, person, "gated") is weights
    with pytest.raises(ValueError, match="unknown box rule"):
        box_weights(weights, person, "median")
