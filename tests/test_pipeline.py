"""The one region path: fusion rules, the window tables, candidates against the reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torchvision.ops import roi_align

from adafuse.data.multimodal import MultiModalDataset
from adafuse.detector import FusedDetector, RegionPipeline, build_fusion_head, gate_input_of
from adafuse.detector.tables import LateFusionTable, build_align_table
from adafuse.engine.fused_eval import detect_all
from adafuse.fusion import (
    AverageRule,
    Fusion,
    FusionRule,
    LateFusionRule,
    MissingSensorError,
    MixtureRule,
    SwitchingRule,
    fuse_regions,
)
from adafuse.fusion.mixture import mixture_probs
from adafuse.models import build_expert
from adafuse.ops.align_table import AlignWindowTable
from test_deploy import random_model

# -- rules on hand numbers -------------------------------------------------------------------


def _probs(person: list[float]) -> torch.Tensor:
    p = torch.tensor([person])
    return torch.stack([1 - p, p], dim=2)  # (1, M, 2)


def test_each_rule_on_numbers_computed_by_hand():
    probs = _probs([0.25, 0.6, 0.8])
    present = torch.ones((1, 3), dtype=torch.bool)
    logits = torch.log(torch.tensor([[0.55, 0.35, 0.10]]))
    mode = MixtureRule().combine(probs, present, logits)
    assert mode.probs[0, 1].item() == pytest.approx(0.55 * 0.25 + 0.35 * 0.6 + 0.1 * 0.8)
    assert mode.probs[0, 1].item() == pytest.approx(0.4275)
    switching = SwitchingRule().combine(probs, present, logits)
    assert switching.weights.tolist() == [[1.0, 0.0, 0.0]]
    assert switching.probs[0, 1].item() == pytest.approx(0.25)
    average = AverageRule().combine(probs, present, None)
    assert average.probs[0, 1].item() == pytest.approx((0.25 + 0.6 + 0.8) / 3)
    late = LateFusionRule().combine(probs, present, torch.tensor([[0.0, math.log(3.0)]]))
    assert late.probs[0, 1].item() == pytest.approx(0.75)
    assert late.weights[0].tolist() == pytest.approx([1 / 3] * 3)
    # Without the first sensor MoDE renormalises: 0.35 / 0.45 and 0.10 / 0.45.
    partial = torch.tensor([[False, True, True]])
    mode = MixtureRule().combine(probs, partial, logits)
    assert mode.probs[0, 1].item() == pytest.approx((0.35 * 0.6 + 0.1 * 0.8) / 0.45)
    assert AverageRule().combine(probs, partial, None).probs[0, 1].item() == pytest.approx(0.7)


def test_fuse_regions_boxes_and_missing_sensors():
    probs = _probs([0.2, 0.8])
    boxes = torch.tensor([[[0.0, 0.0, 10.0, 20.0], [2.0, 4.0, 12.0, 24.0]]])
    present = torch.ones((1, 2), dtype=torch.bool)
    logits = torch.log(torch.tensor([[0.75, 0.25]]))
    gated = fuse_regions(MixtureRule(), probs, present, logits, boxes)
    assert gated.boxes[0].tolist() == pytest.approx([0.5, 1.0, 10.5, 21.0])
    # posterior: 0.75 * 0.2 = 0.15 against 0.25 * 0.8 = 0.2, shares 3/7 and 4/7.
    post = fuse_regions(MixtureRule(), probs, present, logits, boxes, box_source="posterior")
    assert post.boxes[0, 0].item() == pytest.approx(2.0 * 4 / 7)
    one = fuse_regions(MixtureRule(), probs, present, logits, boxes, box_source="depth",
                       modalities=("rgb", "depth"))
    assert one.boxes.tolist() == [[2.0, 4.0, 12.0, 24.0]]
    missing = torch.tensor([[True, False]])
    with pytest.raises(MissingSensorError, match="late fusion needs every sensor.*depth"):
        fuse_regions(LateFusionRule(), probs, missing, logits, boxes,
                     modalities=("rgb", "depth"))
    with pytest.raises(MissingSensorError, match="boxes come from the depth expert"):
        fuse_regions(MixtureRule(), probs, missing, logits, boxes, box_source="depth",
                     modalities=("rgb", "depth"))
    with pytest.raises(MissingSensorError, match="every sensor is missing"):
        fuse_regions(AverageRule(), probs, torch.zeros((1, 2), dtype=torch.bool), None, boxes)


# -- the window tables -------------------------------------------------------------------------


def _windows(n: int, seed: int = 0) -> torch.Tensor:
    """Windows of a 320x240 frame at stride 8, some reaching past the map's borders (where
    RoI Align clamps or drops samples), on a 4 px grid so that intervals repeat."""
    g = torch.Generator().manual_seed(seed)
    xy = torch.rand((n, 2), generator=g) * torch.tensor([340.0, 260.0]) - 16.0
    wh = torch.rand((n, 2), generator=g) * torch.tensor([60.0, 160.0]) + 8.0
    return (torch.cat((xy, xy + wh), 1) / 4).round() * 4


@pytest.mark.parametrize("dtype,atol", [(torch.float32, 1e-4), (torch.float64, 1e-10)])
def test_late_fusion_table_equals_the_head_on_pooled_maps(dtype, atol):
    torch.manual_seed(0)
    head = build_fusion_head("late", "cifarnet-bn-align", 2, 64, 6).to(dtype).eval()
    maps = [torch.rand((1, 64, 30, 40), dtype=dtype) for _ in range(2)]
    boxes = _windows(600).to(dtype)
    pooled = [roi_align(m, [boxes], 6, 1 / 8, sampling_ratio=2, aligned=True) for m in maps]
    with torch.no_grad():
        expected = head(pooled)
        table = AlignWindowTable.build(boxes=boxes, feature_size=(30, 40), pool_size=6,
                                       spatial_scale=1 / 8, sampling_ratio=2, dtype=dtype)
        got = LateFusionTable(head=head, feature_shape=(64, 6, 6)).logits(maps, table)
    assert got.dtype == dtype
    torch.testing.assert_close(got, expected, rtol=0, atol=atol)


def test_the_table_sums_many_channels_over_bins_like_roi_align():
    bins = torch.rand((5, 36, 30, 40), dtype=torch.float64)
    boxes = _windows(300, seed=1).double()
    table = AlignWindowTable.build(boxes=boxes, feature_size=(30, 40), pool_size=6,
                                   spatial_scale=1 / 8, sampling_ratio=2, dtype=torch.float64)
    pooled = roi_align(bins.reshape(1, 180, 30, 40), [boxes], 6, 1 / 8, sampling_ratio=2,
                       aligned=True).reshape(-1, 5, 36, 36)
    bin_index = torch.arange(36)
    expected = pooled[:, :, bin_index, bin_index].sum(-1)  # bin b of channel (k, b)
    torch.testing.assert_close(table.sum_over_bins_channels(bins), expected, rtol=0,
                               atol=1e-10)
    with pytest.raises(ValueError, match="flatten -> linear"):
        LateFusionTable(head=build_fusion_head("mode", "cifarnet-bn-align", 2, 64, 6,
                                               "regions+frame"), feature_shape=(64, 6, 6))


# -- the candidate path against the reference --------------------------------------------------


class MaxRule(FusionRule):
    """A rule of a user's: the larger of the present experts' person probabilities (bounded
    by them, so the evaluation may prune)."""

    name = "max"

    def combine(self, probs, present, head_output):
        person = (probs[:, :, 1] * present).amax(dim=1)
        weights = present.to(probs.dtype) / present.sum(dim=1, keepdim=True)
        return Fusion(probs=torch.stack([1 - person, person], dim=1), weights=weights)


class SharpenedRule(FusionRule):
    """An unbounded rule: the average's log-odds doubled, which can exceed every expert."""

    name = "sharpened"
    bounded_by_experts = False

    def combine(self, probs, present, head_output):
        avg = AverageRule().combine(probs, present, None)
        person = torch.sigmoid(2 * torch.logit(avg.probs[:, 1].clamp(1e-6, 1 - 1e-6)))
        return Fusion(probs=torch.stack([1 - person, person], dim=1), weights=avg.weights)


# Late fusion's output bias b (background +b, person -b) per architecture that puts the top
# percent of the random late head's windows above the 0.05 threshold (a logit difference of
# -2.94) on the tiny frames: its maps' scales differ by architecture.
LATE_BIAS = {"cifarnet-bn-align": 1.6, "cifarnet": 1.6, "googlenet-xxs": 2.5,
             "googlenet-xxs-bn-align": 1.0, "googlenet-xxs-bn-align-s8": 1.0,
             "resnet18-align": 1.7}


def _detectors(model, *, extra_rules: bool = False) -> dict[str, FusedDetector]:
    """Every method over one model's experts: MoDE (its gate) with every box source,
    switching (the same gate), average, late fusion (a head that straddles the threshold)."""
    experts, mods, arch = list(model.experts), model.modalities, model.arch
    c, p, _ = experts[0].feature_shape
    torch.manual_seed(7)
    late = build_fusion_head("late", arch, len(experts), c, p)
    bias = LATE_BIAS[arch]
    with torch.no_grad():
        late.layers[3].bias.copy_(torch.tensor([bias, -bias]))
    out = {}
    for source in ("gated", "posterior", mods[0]):
        out[f"mode-{source}"] = FusedDetector(experts=experts, modalities=mods, method="mode",
                                              fusion_head=model.fusion_head, box_source=source)
    out["switching"] = FusedDetector(experts=experts, modalities=mods, method="switching",
                                     fusion_head=model.fusion_head)
    out["average"] = FusedDetector(experts=experts, modalities=mods, method="average",
                                   fusion_head=None)
    if gate_input_of(model.fusion_head) == "regions":
        out["late"] = FusedDetector(experts=experts, modalities=mods, method="late",
                                    fusion_head=late.eval())
    if extra_rules:
        for rule in (MaxRule(), SharpenedRule()):
            out[rule.name] = FusedDetector(experts=experts, modalities=mods, method=rule.name,
                                           fusion_head=None, rule=rule)
    return out


def _assert_same(reference, candidates):
    for name, ref in reference.items():
        new = candidates[name]
        assert new.skipped == ref.skipped, name
        for a, b in zip(ref.frames, new.frames, strict=True):
            ra, rb = a.result, b.result
            assert len(ra.det_scores) == len(rb.det_scores), name
            # Scores: float32 rounding of the two paths' sums in another order (the stride-8
            # GoogLeNet's FC 1024 with 2 threads: 1.3e-6).
            np.testing.assert_allclose(rb.det_scores, ra.det_scores, atol=1e-5, err_msg=name)
            np.testing.assert_allclose(rb.det_boxes, ra.det_boxes, atol=1e-3, err_msg=name)
            # The gate reads the candidates' maps from roi_align and the reference's from the
            # table's products, equal up to float32 rounding; the random gate's large weights
            # make that ~1e-6 in its softmax (ResNet-18-Align with 2 threads: 1.1e-6).
            np.testing.assert_allclose(b.det_weights, a.det_weights, atol=1e-5, err_msg=name)
            np.testing.assert_allclose(b.frame_weights, a.frame_weights, atol=1e-5,
                                       err_msg=name)


@pytest.mark.parametrize("arch,gate_input", [
    ("cifarnet-bn-align", "regions"), ("cifarnet-bn-align", "regions+frame"),
    ("cifarnet-bn-align", "regions+scores"), ("cifarnet", "regions"),
    ("googlenet-xxs", "regions"), ("googlenet-xxs-bn-align", "regions"),
    ("googlenet-xxs-bn-align-s8", "regions"), ("resnet18-align", "regions")])
def test_every_method_on_the_candidates_equals_the_reference(tiny_data, arch, gate_input):
    model = random_model(seed=2, arch=arch, gate_input=gate_input)
    detectors = _detectors(model, extra_rules=arch == "cifarnet-bn-align")
    experts = dict(zip(model.modalities, model.experts, strict=True))
    ds = MultiModalDataset(root=tiny_data, split="test", modalities=list(model.modalities))
    windows = model.proposals.build(ds[0].size[0])

    def present(pos, sample):  # depth unplugged on every other frame
        return (True, pos % 2 == 0)

    runs = {ref: detect_all(ds, windows, fused=detectors, experts=experts,
                            device=torch.device("cpu"), present_fn=present, reference=ref)
            for ref in (True, False)}
    _assert_same(runs[True], runs[False])
    if "late" in detectors:  # no late fusion without depth: no detections on 2 frames
        assert runs[False]["late"].skipped == 2
        counts = [len(f.result.det_scores) for f in runs[False]["late"].frames]
        assert 0 < sum(counts) < 100 * len(counts), counts  # compared, and not all saturated
    assert sum(len(f.result.det_scores) for f in runs[False]["mode-gated"].frames) > 0


def _mask_and_every_window(pipeline, model, tiny_data):
    """The pipeline's candidate mask on the first test frame (every sensor present), the
    frame's windows, every expert's outputs on every window, its feature maps and size."""
    experts = pipeline.experts
    ds = MultiModalDataset(root=tiny_data, split="test", modalities=list(model.modalities))
    sample = ds[0]
    windows = model.proposals.build(sample.size[0])(sample.size)
    with torch.no_grad():
        fmaps = {m: e.backbone(x[None]) for (m, e), x in zip(experts.items(), sample.images,
                                                              strict=True)}
        mask = pipeline.candidate_mask(fmaps, windows, dict.fromkeys(experts, True))
        outs = {m: e.score_feature_map(fmaps[m], [windows]) for m, e in experts.items()}
    return mask, windows, outs, fmaps, sample.size


def test_no_window_outside_the_candidates_scores_above_the_threshold(tiny_data):
    model = random_model(seed=3, arch="cifarnet-bn-align")
    detectors = _detectors(model, extra_rules=False)
    experts = dict(zip(model.modalities, model.experts, strict=True))
    pipeline = RegionPipeline(experts=experts, detectors=detectors, singles=model.modalities)
    mask, windows, outs, _, _ = _mask_and_every_window(pipeline, model, tiny_data)
    with torch.no_grad():
        late = detectors["late"].fuse(list(outs.values()), [windows]).fused_probs[:, 1]
    assert 0 < int(mask.sum()) < len(windows)  # the test means something
    for m, out in outs.items():
        above = out.class_probs[:, 1] > 0.05
        assert bool(above.any()) and not bool((above & ~mask).any()), m
    assert not bool(((late > 0.05) & ~mask).any())
    # A mixture of the experts cannot exceed the largest of them: exact pruning holds.
    probs = torch.stack([o.class_probs for o in outs.values()], dim=1)
    w = torch.softmax(torch.randn(len(windows), 2), dim=1)
    fused = mixture_probs(w, probs)[:, 1]
    assert not bool(((fused > 0.05) & ~mask).any())


def test_an_unbounded_rule_scores_every_window():
    model = random_model(seed=2, arch="cifarnet-bn-align")
    experts = dict(zip(model.modalities, model.experts, strict=True))
    bounded = RegionPipeline(experts=experts, detectors=_detectors(model))
    sharpened = RegionPipeline(experts=experts,
                               detectors=_detectors(model, extra_rules=True))
    assert not bounded._score_all and sharpened._score_all


@pytest.mark.parametrize("arch,table", [("googlenet-xxs-bn-align", True),
                                        ("googlenet-xxs", False), ("cifarnet", False)])
def test_late_fusion_reads_the_table_where_the_features_are_aligned_maps(arch, table):
    # GoogLeNet-xxs-BN-Align's head is not linear (no candidates of its own from a table),
    # but its region features are RoI Align maps: late fusion still needs no window scored
    # by its head, so the pipeline is not sent down the reference path.
    model = random_model(seed=2, arch=arch)
    experts = dict(zip(model.modalities, model.experts, strict=True))
    pipeline = RegionPipeline(experts=experts, detectors=_detectors(model))
    assert ("late" in pipeline._late_tables) is table
    assert pipeline._score_all is not table
    assert not pipeline._prefilters


def test_googlenet_bn_candidates_come_without_every_windows_pooled_maps(tiny_data,
                                                                         monkeypatch):
    # GoogLeNet-xxs-BN-Align scores every window from per-bin maps (no window's pooled maps);
    # only its candidates are pooled, and no window outside them scores above the threshold.
    model = random_model(seed=3, arch="googlenet-xxs-bn-align")
    experts = dict(zip(model.modalities, model.experts, strict=True))
    pipeline = RegionPipeline(experts=experts, detectors=_detectors(model),
                              singles=model.modalities)
    assert pipeline._map_free == set(model.modalities)
    assert RegionPipeline(experts=experts, detectors={}, candidates=False)._map_free == set()
    mask, windows, outs, fmaps, size = _mask_and_every_window(pipeline, model, tiny_data)
    above = {m: out.class_probs[:, 1] > 0.05 for m, out in outs.items()}
    assert 0 < int(mask.sum()) < len(windows) and any(bool(a.any()) for a in above.values())
    for m, a in above.items():
        assert not bool((a & ~mask).any()), m

    def refuse(*args, **kwargs):
        raise AssertionError("every window's maps pooled")

    pooled: list[int] = []
    monkeypatch.setattr(AlignWindowTable, "pool", refuse)
    for e in experts.values():
        def counted(fmap, boxes, pool=e.head.pool):
            pooled.append(sum(len(b) for b in boxes))
            return pool(fmap, boxes)
        monkeypatch.setattr(e.head, "pool", counted)
    results = pipeline(fmaps, windows, size, dict.fromkeys(experts, True))
    assert pooled == [int(mask.sum())] * len(experts)  # each expert pools the candidates once
    assert sum(len(r.scores) for r in results.values()) > 0


def test_experts_alone_pool_no_candidate_maps(tiny_data, monkeypatch):
    # An expert that is only a method alone needs its candidates' scores and boxes: their maps
    # are never pooled, and its detections are those of the pipeline with the fused methods.
    model = random_model(seed=3, arch="googlenet-xxs-bn-align")
    experts = dict(zip(model.modalities, model.experts, strict=True))
    fused = RegionPipeline(experts=experts, detectors=_detectors(model),
                           singles=model.modalities)
    mask, windows, _, fmaps, size = _mask_and_every_window(fused, model, tiny_data)
    assert int(mask.sum()) > 0
    present = dict.fromkeys(experts, True)
    with_gates = fused(fmaps, windows, size, present)

    def refuse(*args, **kwargs):
        raise AssertionError("a candidate's maps pooled for an expert alone")

    for e in experts.values():
        monkeypatch.setattr(e.head, "pool", refuse)
    alone = RegionPipeline(experts=experts, detectors={}, singles=model.modalities)
    results = alone(fmaps, windows, size, present)
    for m in model.modalities:
        torch.testing.assert_close(results[m].scores, with_gates[m].scores)
        torch.testing.assert_close(results[m].boxes, with_gates[m].boxes)
    assert sum(len(r.scores) for r in results.values()) > 0


def test_the_pipeline_refuses_two_experts_for_one_modality():
    model = random_model(seed=2, arch="cifarnet-bn-align")
    other = build_expert("cifarnet-bn-align")
    fd = FusedDetector(experts=[other, model.experts[1]], modalities=model.modalities,
                       method="average", fusion_head=None)
    with pytest.raises(ValueError, match="another rgb expert"):
        RegionPipeline(experts=dict(zip(model.modalities, model.experts, strict=True)),
                       detectors={"a": fd})


def test_align_table_pools_like_roi_align_past_the_borders():
    fmap = torch.rand((64, 30, 40))
    boxes = _windows(200, seed=4)
    table = build_align_table(boxes, (30, 40), build_expert("cifarnet-bn-align").head)
    pooled = table.pool(fmap)[table.rows_of_windows]
    expected = roi_align(fmap[None], [boxes], 6, 1 / 8, sampling_ratio=2, aligned=True)
    torch.testing.assert_close(pooled, expected, rtol=0, atol=1e-4)
