"""The deployment API: input encoding, the fast region path, missing sensors, shipped models."""

from __future__ import annotations

import json
import pickle
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torchvision.ops import roi_pool

from adafuse import Detector as LazyDetector
from adafuse.core.errors import AdafuseError
from adafuse.data.flow import FlowSettings, resolve_flow_method
from adafuse.data.loader import DetectionDataset
from adafuse.data.modalities import get_modality
from adafuse.data.multimodal import MultiModalDataset
from adafuse.deploy import (
    STAGES,
    Detector,
    MissingSensorError,
    ShippedModel,
    load_model,
    save_model,
)
from adafuse.deploy.inputs import FrameEncoder
from adafuse.deploy.regions import AlignPrefilter, LinearPrefilter, RoIPoolPlan
from adafuse.deploy.zoo import ProposalSettings, zoo_dir, zoo_names
from adafuse.detector import build_fusion_head
from adafuse.engine.checkpoint import save_weights
from adafuse.engine.fused_eval import detect_all
from adafuse.engine.train_expert import build_proposals, build_train_config
from adafuse.models import build_expert

README = Path(__file__).resolve().parents[1] / "README.md"
DEPLOYMENT_DOC = Path(__file__).resolve().parents[1] / "docs" / "deployment.md"


def random_model(modalities=("rgb", "depth"), method="mode", seed=0, box_source="gated",
                 scale=1.0, arch="cifarnet", gate_input="regions") -> ShippedModel:
    """Untrained experts whose person probabilities straddle the 0.05 threshold, so the
    pruning and the pre-filter both have work to do."""
    torch.manual_seed(seed)
    experts = []
    for m in modalities:
        e = build_expert(arch, in_channels=get_modality(m).channels)
        with torch.no_grad():
            # Batch-norm statistics of pixel-scale inputs, as training leaves them (the
            # initial mean 0, variance 1 would pass activations of ~100 through unscaled).
            for bn in (x for x in e.modules() if isinstance(x, torch.nn.BatchNorm2d)):
                bn.momentum = 1.0
            if any(isinstance(x, torch.nn.BatchNorm2d) for x in e.modules()):
                e.backbone.train()(torch.randn(2, e.in_channels, 120, 160) * 60)
            e.head.cls_score.weight.normal_(0.0, 0.02)
            e.head.cls_score.bias.copy_(torch.tensor([1.5, -1.5]))
            e.head.bbox_pred.weight.normal_(0.0, 0.01)
        experts.append(e.eval())
    c = experts[0].feature_shape[0]
    head = build_fusion_head(method, arch, len(experts), c, 6, gate_input) if method else None
    if head is not None:
        with torch.no_grad():
            for p in head.parameters():
                p.mul_(3.0)  # gate weights far from uniform
        head.eval()
    return ShippedModel(name=f"test-{method or modalities[0]}", arch=arch,
                        modalities=tuple(modalities), experts=experts, method=method,
                        fusion_head=head, box_source=box_source, scale=scale)


def read_frame(root: Path, record: dict) -> tuple[np.ndarray, np.ndarray]:
    rgb = cv2.imread(str(root / record["modalities"]["rgb"]), cv2.IMREAD_COLOR)
    depth = cv2.imread(str(root / record["modalities"]["depth"]), cv2.IMREAD_UNCHANGED)
    return rgb, depth


# -- inputs ----------------------------------------------------------------------------------

@pytest.mark.parametrize("modality,scale", [("rgb", 1.0), ("depth", 1.0), ("rgb+depth", 1.0),
                                            ("depth", 0.5), ("rgb", 1.5)])
def test_frame_encoder_gives_the_loaders_tensors(tiny_data, modality, scale):
    ds = DetectionDataset(root=tiny_data, split="test", modality=modality, scale=scale)
    enc = FrameEncoder(modalities=[modality], scale=scale, color_order="bgr")
    for i, rec in enumerate(ds.images):
        rgb, depth = read_frame(tiny_data, rec)
        frame = enc.encode({"rgb": rgb, "depth": depth})
        assert torch.equal(frame.images[modality][0], ds[i].image)
        assert frame.size == ds[i].size and frame.input_size == rgb.shape[:2]


def test_flow_follows_the_stream_and_restarts(tiny_data, tmp_path):
    ds = DetectionDataset(root=tiny_data, split="test", modality="flow",
                          flow=FlowSettings(method="farneback"), cache_root=tmp_path)
    enc = FrameEncoder(modalities=["flow"], flow=FlowSettings(method="farneback"),
                       color_order="bgr")
    frames = [read_frame(tiny_data, rec)[0] for rec in ds.images]  # one sequence, in order
    first = enc.encode({"rgb": frames[0]})
    assert torch.equal(first.images["flow"][0], ds[0].image)  # zero flow on the first frame
    second = enc.encode({"rgb": frames[1]})
    assert torch.equal(second.images["flow"][0], ds[1].image)
    assert second.flow_seconds > 0
    enc.reset()
    assert torch.equal(enc.encode({"rgb": frames[1]}).images["flow"], first.images["flow"])
    # A frame without RGB breaks the stream too: flow restarts from zero after it.
    enc.encode({"rgb": frames[0]})
    enc.encode({"rgb": None, "depth": np.zeros((120, 160), np.uint16)})
    assert torch.equal(enc.encode({"rgb": frames[1]}).images["flow"], first.images["flow"])


def test_inputs_accept_tensors_channel_orders_and_units(tiny_data):
    rec = next(im for im in json.loads((tiny_data / "annotations.json").read_text())["images"])
    bgr, depth = read_frame(tiny_data, rec)
    enc_bgr = FrameEncoder(modalities=["rgb", "depth"], color_order="bgr")
    ref = enc_bgr.encode({"rgb": bgr, "depth": depth}).images
    rgb = np.ascontiguousarray(bgr[..., ::-1])
    for given_rgb in (rgb, torch.from_numpy(rgb), torch.from_numpy(rgb).permute(2, 0, 1)):
        for given_depth in (depth, torch.from_numpy(depth.astype(np.int32))):
            got = FrameEncoder(modalities=["rgb", "depth"]).encode(
                {"rgb": given_rgb, "depth": given_depth}).images
            assert all(torch.equal(got[k], ref[k]) for k in ref)
    metres = FrameEncoder(modalities=["depth"], depth_unit="m").encode(
        {"depth": depth.astype(np.float32) / 1000.0}).images["depth"]
    assert torch.equal(metres, ref["depth"])
    enc = FrameEncoder(modalities=["rgb", "depth"])
    with pytest.raises(AdafuseError, match="uint8"):
        enc.encode({"rgb": rgb.astype(np.float32), "depth": depth})
    with pytest.raises(AdafuseError, match="differ in size"):
        enc.encode({"rgb": rgb, "depth": depth[:-1]})
    with pytest.raises(AdafuseError, match="every sensor is missing"):
        enc.encode({"rgb": None, "depth": None})
    with pytest.raises(AdafuseError, match="unknown sensor"):
        enc.encode({"rgb": rgb, "thermal": depth})


# -- the fast region path --------------------------------------------------------------------

@pytest.mark.parametrize("feature_size,image_size", [((8, 10), (120, 160)), ((30, 40), (480, 640))])
def test_roi_plan_pools_exactly_like_roi_pool(feature_size, image_size):
    g = torch.Generator().manual_seed(0)
    windows = ProposalSettings().build(image_size[0])(image_size)
    h, w = image_size
    xy = torch.rand((500, 2), generator=g) * torch.tensor([w * 1.2, h * 1.2]) - 10
    wh = torch.rand((500, 2), generator=g) * torch.tensor([w / 2, h]) + 0.2
    odd = torch.cat([xy, xy + wh], dim=1)  # partly outside, tiny, any rounding
    odd = torch.cat([odd, torch.tensor([[7.99, 8.0, 8.01, 24.5], [8.5, 7.5, 40.5, 23.5]])])
    boxes = torch.cat([windows, odd.clamp(min=0)])
    fmap = torch.relu(torch.randn((1, 64, *feature_size), generator=g))
    plan = RoIPoolPlan(boxes=boxes, feature_size=feature_size, pool_size=6,
                       spatial_scale=1 / 16)
    assert plan.num_distinct < boxes.shape[0]
    table = plan.table(fmap)
    expected = roi_pool(fmap, [boxes], 6, 1 / 16)
    assert torch.equal(plan.pool(table)[plan.inverse], expected)
    rows = torch.tensor([3, 0, plan.num_distinct - 1])
    assert torch.equal(plan.pool(table, rows), plan.pool(table)[rows])
    head = random_model(("rgb",), method=None).experts[0].head
    logits = head.cls_score(expected.flatten(1))
    approx = LinearPrefilter.from_head(head).logits(plan, table)[plan.inverse]
    assert torch.allclose(approx, logits[:, 1] - logits[:, 0], atol=1e-4)


def _compare(a, b, atol=1e-5):
    assert len(a) == len(b)
    np.testing.assert_allclose(a.scores, b.scores, atol=atol)
    np.testing.assert_allclose(a.boxes, b.boxes, atol=1e-3)
    np.testing.assert_allclose(a.weights, b.weights, atol=atol)
    np.testing.assert_allclose(a.frame_weights, b.frame_weights, atol=atol)


@pytest.mark.parametrize("method", ["mode", "switching", "average", "late", "mode-posterior"])
@pytest.mark.parametrize("arch", ["cifarnet", "cifarnet-bn"])
def test_fast_path_equals_the_evaluation(tiny_data, method, arch):
    # CifarNet-BN (stride 8) takes the same fast path: RoI max pooling and a linear head.
    method, _, rule = method.partition("-")
    model = random_model(method=method, arch=arch, box_source=rule or "gated")
    fast = Detector(model=model, color_order="bgr")
    ref = Detector(model=model, color_order="bgr", fast=False)
    ds = MultiModalDataset(root=tiny_data, split="test", modalities=["rgb", "depth"])
    proposals = model.proposals.build(ds[0].size[0])
    res = detect_all(ds, proposals, fused={"f": fast.fused}, device=torch.device("cpu"))
    for rec, frame in zip(ds.images, res["f"].frames, strict=True):
        rgb, depth = read_frame(tiny_data, rec)
        a, b = fast(rgb, depth), ref(rgb, depth)
        assert 0 < len(a) <= 100
        _compare(a, b)
        np.testing.assert_allclose(a.scores, frame.result.det_scores, atol=1e-5)
        np.testing.assert_allclose(a.boxes, frame.result.det_boxes, atol=1e-3)
        np.testing.assert_allclose(a.weights, frame.det_weights, atol=1e-5)
        assert set(a.timings) == set(STAGES)


def test_expert_threads_change_nothing_but_speed(tiny_data):
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        model = random_model(method="mode", seed=2)
        parallel = Detector(model=model, color_order="bgr")
        assert parallel._runner.pool is not None and torch.get_num_threads() == 2
        in_turn = Detector(model=model, color_order="bgr", expert_threads=1)
        assert in_turn._runner.pool is None
        rec = json.loads((tiny_data / "annotations.json").read_text())["images"][-1]
        rgb, depth = read_frame(tiny_data, rec)
        _compare(parallel(rgb, depth), in_turn(rgb, depth), atol=1e-6)
        _compare(parallel(None, depth), in_turn(None, depth), atol=1e-6)
        parallel.close()
        with pytest.raises(AdafuseError, match="expert_threads must be >= 1"):
            Detector(model=model, expert_threads=0)
    finally:
        torch.set_num_threads(threads)


def test_fast_path_of_other_heads_equals_the_evaluation(tiny_data):
    """GoogLeNet-xxs heads are not linear: no pre-filter, heads and gate as modules."""
    model = random_model(method="mode", arch="googlenet-xxs")
    # Coarser windows keep the 1024-wide FC layers of the reference path cheap.
    model.proposals = ProposalSettings(min_height=96.0, aspect_ratios=(0.4,))
    fast = Detector(model=model, color_order="bgr")
    assert fast._runner.flat is None and fast._runner.prefilters is None
    rec = json.loads((tiny_data / "annotations.json").read_text())["images"][-1]
    rgb, depth = read_frame(tiny_data, rec)
    for given in ((rgb, depth), (None, depth)):
        _compare(fast(*given), Detector(model=model, color_order="bgr", fast=False)(*given))


def _assert_fast_path_equals_evaluation(tiny_data, model, fast: Detector) -> None:
    """``fast`` against the slow path and against `detect_all` on every test frame, with
    both sensors and with RGB missing."""
    ds = MultiModalDataset(root=tiny_data, split="test", modalities=["rgb", "depth"])
    res = detect_all(ds, model.proposals.build(ds[0].size[0]), fused={"f": fast.fused},
                     device=torch.device("cpu"))
    ref = Detector(model=model, color_order="bgr", fast=False)
    for rec, frame in zip(ds.images, res["f"].frames, strict=True):
        rgb, depth = read_frame(tiny_data, rec)
        a = fast(rgb, depth)
        _compare(a, ref(rgb, depth))
        np.testing.assert_allclose(a.scores, frame.result.det_scores, atol=1e-5)
        np.testing.assert_allclose(a.weights, frame.det_weights, atol=1e-5)
        _compare(fast(None, depth), ref(None, depth))


def test_a_frame_context_gate_takes_the_fast_path_and_equals_the_evaluation(tiny_data):
    model = random_model(method="mode", seed=3, gate_input="regions+frame")
    fast = Detector(model=model, color_order="bgr")
    assert fast._runner.flat is not None and fast._runner.flat.context_weight is not None
    _assert_fast_path_equals_evaluation(tiny_data, model, fast)
    ds = MultiModalDataset(root=tiny_data, split="test", modalities=["rgb", "depth"])
    ref = Detector(model=model, color_order="bgr", fast=False)
    # Without its context block the gate's weights would differ: the context is used.
    flat = fast._runner.flat
    rgb, depth = read_frame(tiny_data, ds.images[0])
    kept = flat.context_weight
    flat.context_weight = [torch.zeros_like(w) for w in kept]
    try:
        assert not np.allclose(fast(rgb, depth).weights, ref(rgb, depth).weights, atol=1e-3)
    finally:
        flat.context_weight = kept


def test_a_scores_gate_runs_the_structured_fast_path_and_equals_the_evaluation(tiny_data):
    model = random_model(method="mode", seed=3, gate_input="regions+scores")
    fast = Detector(model=model, color_order="bgr")
    # The flat heads fold the gate's first layer into the experts' maps; this gate also reads
    # their scores, so the fast path keeps the heads as they are.
    assert fast._runner.flat is None
    _assert_fast_path_equals_evaluation(tiny_data, model, fast)


@pytest.mark.parametrize("method", ["mode", "late", None])
def test_the_fast_path_of_roi_align_experts_equals_the_evaluation(tiny_data, method):
    mods = ("rgb", "depth") if method else ("rgb",)
    model = random_model(mods, method=method, seed=1, arch="cifarnet-bn-align")
    fast = Detector(model=model, color_order="bgr")
    ref = Detector(model=model, color_order="bgr", fast=False)
    pipeline = fast._runner.pipelines[True]
    assert fast._runner.align and len(pipeline._prefilters) == len(mods)
    assert bool(pipeline._late_tables) == (method == "late")
    # The channels-last backbones round differently, and these untrained experts give many
    # equal scores, whose NMS order float rounding decides; with the model's own backbones
    # the pre-filter path must give the evaluation's detections exactly.
    fast._runner.backbones = [e.backbone for e in fast.experts]
    for rec in json.loads((tiny_data / "annotations.json").read_text())["images"][-3:]:
        rgb, depth = read_frame(tiny_data, rec)
        a = fast(rgb, depth)
        assert len(a) > 0
        _compare(a, ref(rgb, depth))
        if method == "mode":
            _compare(fast(None, depth), ref(None, depth))


def test_the_roi_align_prefilter_gives_the_heads_logits():
    torch.manual_seed(0)
    expert = build_expert("cifarnet-bn-align").eval()
    with torch.no_grad():
        expert.head.cls_score.weight.normal_(0.0, 0.05)
        fmap = torch.rand(1, 64, 30, 40)
        # Some windows reach past the map's borders (320x240 px at stride 8), where RoI
        # Align clamps or drops samples.
        xy = torch.rand(400, 2) * torch.tensor([330.0, 250.0]) - 12.0
        boxes = torch.cat((xy, xy + torch.rand(400, 2) * 80 + 2), 1)
        logits = expert.head(fmap, [boxes]).class_logits
        prefilter = AlignPrefilter.from_head(expert.head)
        got = prefilter.logits(fmap, prefilter.table(boxes, (30, 40)))
    torch.testing.assert_close(got, logits[:, 1] - logits[:, 0], rtol=0, atol=1e-4)
    with pytest.raises(ValueError, match="RoI Align"):
        AlignPrefilter.from_head(build_expert("cifarnet-bn").head)


def test_fast_path_equals_the_evaluation_without_a_sensor(tiny_data):
    model = random_model(method="mode")
    fast = Detector(model=model, color_order="bgr")
    ds = MultiModalDataset(root=tiny_data, split="test", modalities=["rgb", "depth"])
    res = detect_all(ds, model.proposals.build(120), fused={"f": fast.fused},
                     device=torch.device("cpu"), present_fn=lambda pos, s: [True, False])
    for rec, frame in zip(ds.images, res["f"].frames, strict=True):
        rgb, _ = read_frame(tiny_data, rec)
        a = fast(rgb, None)
        b = Detector(model=model, color_order="bgr", fast=False)(rgb, None)
        _compare(a, b)
        np.testing.assert_allclose(a.scores, frame.result.det_scores, atol=1e-5)
        assert a.present == (True, False)
        # Renormalised over the sensors present: RGB carries every detection.
        assert np.all(a.weights[:, 1] == 0) and np.allclose(a.weights[:, 0], 1)
        assert a.frame_gate_weights == {"rgb": 1.0, "depth": 0.0}


def test_a_flow_stream_matches_the_evaluation(tiny_data, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(tiny_data, data)  # the evaluation writes its flow cache into the dataset
    model = random_model(("rgb", "flow"), method="mode", seed=5)
    model.flow = FlowSettings(method="farneback")
    det = Detector(model=model, color_order="bgr")
    ds = MultiModalDataset(root=data, split="test", modalities=["rgb", "flow"],
                           flow=model.flow)
    res = detect_all(ds, model.proposals.build(120), fused={"f": det.fused},
                     device=torch.device("cpu"))
    # The first test sequence as one stream (a new stream starts with zero flow).
    first = [rec for rec in ds.images if rec["sequence"] == ds.images[0]["sequence"]]
    assert len(first) >= 2
    results = [det(read_frame(data, rec)[0], None) for rec in first]
    assert results[1].timings["flow"] > 0
    for got, frame in zip(results, res["f"].frames[:len(first)], strict=True):
        np.testing.assert_allclose(got.scores, frame.result.det_scores, atol=1e-5)
        np.testing.assert_allclose(got.weights, frame.det_weights, atol=1e-5)


def test_single_expert_matches_the_evaluation(tiny_data):
    model = random_model(("depth",), method=None)
    det = Detector(model=model, color_order="bgr")
    ds = MultiModalDataset(root=tiny_data, split="test", modalities=["depth"])
    res = detect_all(ds, model.proposals.build(120), fused={},
                     experts={"depth": model.experts[0]}, device=torch.device("cpu"))
    for rec, frame in zip(ds.images, res["expert:depth"].frames, strict=True):
        rgb, depth = read_frame(tiny_data, rec)
        a = det(rgb, depth)
        np.testing.assert_allclose(a.scores, frame.result.det_scores, atol=1e-5)
        np.testing.assert_allclose(a.boxes, frame.result.det_boxes, atol=1e-3)
        assert a.weights.shape == (len(a), 1)


def test_methods_that_need_every_sensor_say_so(tiny_data):
    rec = json.loads((tiny_data / "annotations.json").read_text())["images"][-1]
    rgb, depth = read_frame(tiny_data, rec)
    late = Detector(model=random_model(method="late"), color_order="bgr")
    with pytest.raises(MissingSensorError, match="late fusion needs every sensor.*depth"):
        late(rgb, None)
    depth_only = Detector(model=random_model(("depth",), method=None), color_order="bgr")
    with pytest.raises(MissingSensorError, match="depth expert.*needs the depth sensor"):
        depth_only(rgb, None)
    channel = Detector(model=random_model(("rgb+depth",), method=None), color_order="bgr")
    assert len(channel(rgb, depth)) > 0
    with pytest.raises(MissingSensorError, match=r"channel fusion \(rgb\+depth\).*rgb and "
                                                 r"depth sensors"):
        channel(rgb, None)
    boxes_rgb = Detector(model=random_model(method="mode", box_source="rgb"),
                         color_order="bgr")
    with pytest.raises(MissingSensorError, match="boxes come from the rgb expert"):
        boxes_rgb(None, depth)
    assert len(boxes_rgb(rgb, None)) > 0


def test_resized_models_report_boxes_in_the_frames_pixels(tiny_data):
    rec = json.loads((tiny_data / "annotations.json").read_text())["images"][-1]
    rgb, depth = read_frame(tiny_data, rec)
    half = Detector(model=random_model(method="mode", scale=2.0), color_order="bgr")
    res = half(rgb, depth)
    assert len(res) > 0
    assert res.boxes[:, [0, 2]].max() <= 160 + 1e-3 and res.boxes[:, [1, 3]].max() <= 120 + 1e-3
    coco = res.to_coco(image_id=7)
    assert coco[0]["image_id"] == 7 and coco[0]["category_id"] == 1
    x, y, w, h = coco[0]["bbox"]
    assert w > 0 and h > 0 and abs(x + w - res.boxes[0, 2]) < 0.02
    assert set(coco[0]["gate_weights"]) == {"rgb", "depth"}


# -- the README example ----------------------------------------------------------------------

EXAMPLE = '''\
import cv2
from adafuse import Detector

detector = Detector.load("mode-rgbd-cifarnet")  # shipped with the package, no training
rgb = cv2.imread("demo/inoutdoor-sim/rgb/test00/000000.png")[..., ::-1]  # (H, W, 3) RGB
depth = cv2.imread("demo/inoutdoor-sim/depth/test00/000000.png", cv2.IMREAD_UNCHANGED)  # mm
result = detector(rgb, depth)  # boxes (x1, y1, x2, y2) px, scores, gate weights
for box, score, w in zip(result.boxes[:3], result.scores, result.weights):
    print(box.round(1), f"{score:.2f}", dict(zip(result.modalities, w.round(2))))
print("frame:", result.frame_gate_weights, "| no depth:", len(detector(rgb, None)), "boxes")
'''


def test_the_readme_example_runs_and_is_in_the_readme(tiny_data, tmp_path, monkeypatch,
                                                      capsys):
    assert len(EXAMPLE.strip().splitlines()) == 10
    (tmp_path / "demo").mkdir()
    (tmp_path / "demo" / "inoutdoor-sim").symlink_to(tiny_data)
    monkeypatch.chdir(tmp_path)
    exec(compile(EXAMPLE, "README example", "exec"), {})
    out = capsys.readouterr().out
    assert "frame: {'rgb':" in out and "| no depth:" in out
    readme = README.read_text()
    section = readme[readme.index("## Python API and deployment"):readme.index(
        "## Documentation")]
    assert EXAMPLE in section
    assert EXAMPLE in DEPLOYMENT_DOC.read_text()


def test_detector_is_exported_lazily():
    assert LazyDetector is Detector


# -- shipped models --------------------------------------------------------------------------

EXPECTED_AP = {"mode-rgbd-cifarnet": 77.0, "cifarnet-rgb": 62.1, "cifarnet-depth": 67.5,
               "channel-rgbd-cifarnet": 75.7}
# Trained on the hallway preset (RGB-D People's set-up) by one `adafuse benchmark` run.
HALLWAY_AP = {"mode-rgbdof-hallway": 66.7, "hallway-depth": 60.0, "hallway-flow": 37.7,
              "hallway-rgb": 56.2}


def test_shipped_models_load_and_carry_their_cards(tiny_data):
    assert set(EXPECTED_AP) | set(HALLWAY_AP) == set(zoo_names())
    total = sum(p.stat().st_size for p in zoo_dir().rglob("*") if p.is_file())
    assert total < 10e6  # the installed package stays small: a CifarNet expert is 0.5 MB
    models = {}
    for name, ap in EXPECTED_AP.items():
        model = load_model(name)
        models[name] = model
        manifest = json.loads((zoo_dir() / name / "model.json").read_text())
        assert round(100 * manifest["metrics"]["ap_iou_0.6"]["all"], 1) == ap
        card = (zoo_dir() / name / "README.md").read_text()
        assert f"| all | {ap} |" in card and "--iters 6000" in card and "seed: 0" in card
        assert ("--iters 1500" in card) == (name == "mode-rgbd-cifarnet")  # its gate
        assert "/tmp" not in json.dumps(manifest)  # self-contained: no run paths
    mode = models["mode-rgbd-cifarnet"]
    assert mode.method == "mode" and mode.modalities == ("rgb", "depth")
    assert mode.arch == "cifarnet-bn-align" and mode.scale == 0.5  # the default recipe's experts
    for k, name in enumerate(("cifarnet-rgb", "cifarnet-depth")):
        a, b = mode.experts[k].state_dict(), models[name].experts[0].state_dict()
        assert all(torch.equal(a[t], b[t]) for t in a)
    rec = json.loads((tiny_data / "annotations.json").read_text())["images"][-1]
    rgb, depth = read_frame(tiny_data, rec)
    result = Detector(model=mode, color_order="bgr")(rgb, depth)
    assert np.allclose(result.weights.sum(axis=1), 1, atol=1e-5)


def test_shipped_hallway_models_are_one_benchmark_run_with_their_cards(tiny_data):
    models = {}
    for name, ap in HALLWAY_AP.items():
        models[name] = load_model(name)
        manifest = json.loads((zoo_dir() / name / "model.json").read_text())
        assert round(100 * manifest["metrics"]["ap_iou_0.6"]["all"], 1) == ap
        card = (zoo_dir() / name / "README.md").read_text()
        assert f"| all | {ap} |" in card and "--preset hallway --seed 0" in card
        assert "--expert-iters 6000" in card and "other dataset seeds" in card
        assert "/tmp" not in json.dumps(manifest) and "/work/" not in json.dumps(manifest)
        if name.startswith("hallway-"):  # stands in for its run (write_expert_run)
            assert manifest["training"]["config"]["iters"] == 6000
            assert manifest["training"]["config"]["modality"] == name.removeprefix("hallway-")
    mode = models["mode-rgbdof-hallway"]
    assert mode.method == "mode" and mode.modalities == ("depth", "flow", "rgb")
    # Trained on Farneback flow: read back as Farneback wherever auto would resolve otherwise.
    assert mode.flow.method == models["hallway-flow"].flow.method == "farneback"
    for k, modality in enumerate(mode.modalities):
        a = mode.experts[k].state_dict()
        b = models[f"hallway-{modality}"].experts[0].state_dict()
        assert all(torch.equal(a[t], b[t]) for t in a)
    # The mixture runs on a stream: the first frame's flow is zero, the next one's is computed.
    images = json.loads((tiny_data / "annotations.json").read_text())["images"][:2]
    detector = Detector(model=mode, color_order="bgr")
    for rec in images:
        result = detector(*read_frame(tiny_data, rec))
        assert result.weights.shape[1] == 3
        assert np.allclose(result.weights.sum(axis=1), 1, atol=1e-5)


def test_a_shipped_expert_becomes_a_run_that_stage_2_can_train_on(tmp_path):
    from adafuse.deploy.zoo import write_expert_run
    from adafuse.engine.demo import DEMO_SIZES
    from adafuse.engine.experts_io import load_expert_run

    run = write_expert_run("cifarnet-rgb", tmp_path / "rgb")
    loaded = load_expert_run(run)
    manifest = json.loads((zoo_dir() / "cifarnet-rgb" / "model.json").read_text())
    # The same bytes: a fusion trained on the run records the shipped file's sha256.
    assert loaded.weights_sha256 == manifest["experts"][0]["sha256"]
    assert loaded.config.modality == "rgb" and loaded.config.scale == manifest["scale"]
    assert loaded.config.iters == 6000 and loaded.config.recipe == "default"
    shipped = load_model("cifarnet-rgb").experts[0].state_dict()
    assert all(torch.equal(v, shipped[k]) for k, v in loaded.model.state_dict().items())
    assert write_expert_run("cifarnet-rgb", run) == run  # already there: reused
    with pytest.raises(AdafuseError, match="does not hold the run of shipped model "
                                           "cifarnet-depth"):
        write_expert_run("cifarnet-depth", run)
    with pytest.raises(AdafuseError, match="a mode fusion, not a single expert"):
        write_expert_run("mode-rgbd-cifarnet", tmp_path / "mode")
    copy = tmp_path / "no-config"
    shutil.copytree(zoo_dir() / "cifarnet-rgb", copy)
    del manifest["training"]["config"]
    (copy / "model.json").write_text(json.dumps(manifest))
    with pytest.raises(AdafuseError, match="records no training config"):
        write_expert_run(copy, tmp_path / "x")
    assert not (tmp_path / "x").exists()
    # Every expert the demo takes from the zoo is there and records its config.
    for size in DEMO_SIZES.values():
        for _modality, name in size.shipped:
            assert "config" in json.loads((zoo_dir() / name / "model.json").read_text())[
                "training"]


@pytest.fixture()
def shipped_copy(tmp_path) -> Path:
    dst = tmp_path / "model"
    shutil.copytree(zoo_dir() / "mode-rgbd-cifarnet", dst)
    return dst


def _rewrite_tensors(path: Path, edit) -> None:
    from safetensors.torch import load_file, save_file

    tensors = load_file(str(path))
    edit(tensors)
    save_file(tensors, str(path))


def test_a_pickle_renamed_safetensors_is_refused_without_unpickling(shipped_copy, monkeypatch):
    target = shipped_copy / "fusion-head.safetensors"
    target.write_bytes(pickle.dumps({"layers.1.weight": [0.0]}))

    def forbidden(*args, **kwargs):
        raise AssertionError("a model file was unpickled")

    monkeypatch.setattr(pickle, "loads", forbidden)
    monkeypatch.setattr(pickle, "load", forbidden)
    monkeypatch.setattr(torch, "load", forbidden)
    with pytest.raises(AdafuseError, match=r"fusion-head\.safetensors: not a safetensors file "
                                           r"but a Python pickle"):
        load_model(shipped_copy)
    target.write_bytes(b"PK\x03\x04 a zip archive")
    with pytest.raises(AdafuseError, match="zip archive"):
        load_model(shipped_copy)
    target.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json}")
    with pytest.raises(AdafuseError, match="fusion-head.safetensors: not a valid safetensors"):
        load_model(shipped_copy)


def test_wrong_shapes_missing_tensors_and_flipped_bytes_are_caught(shipped_copy):
    expert = shipped_copy / "expert-depth.safetensors"
    original = expert.read_bytes()
    _rewrite_tensors(expert, lambda t: t.__setitem__("head.cls_score.weight",
                                                     torch.zeros(3, 2304)))
    with pytest.raises(AdafuseError, match=r"expert-depth\.safetensors: tensor "
                                           r"head\.cls_score\.weight has shape \(3, 2304\)"):
        load_model(shipped_copy)
    expert.write_bytes(original)
    _rewrite_tensors(expert, lambda t: t.pop("backbone.layers.9.weight"))  # the third conv
    with pytest.raises(AdafuseError,
                       match=r"expert-depth.safetensors: missing tensors.*layers\.9"):
        load_model(shipped_copy)
    expert.write_bytes(original)
    _rewrite_tensors(expert, lambda t: t.__setitem__("extra", torch.zeros(1)))
    with pytest.raises(AdafuseError, match="unexpected tensors.*extra"):
        load_model(shipped_copy)
    flipped = bytearray(original)
    flipped[-3] ^= 0x40  # inside the last tensor's data: shapes still fit
    expert.write_bytes(bytes(flipped))
    with pytest.raises(AdafuseError, match="expert-depth.safetensors: contents do not match the "
                                           "sha256 in model.json"):
        load_model(shipped_copy)
    expert.write_bytes(original)
    (shipped_copy / "model.json").write_text("{ not json")
    with pytest.raises(AdafuseError, match="model.json: cannot read the model manifest"):
        load_model(shipped_copy)
    with pytest.raises(AdafuseError, match="no such model folder, and not a shipped model"):
        load_model("no-such-model")


def _fake_runs(root: Path) -> dict[str, Path]:
    """train-expert and train-fusion run folders written by hand (config + weights), as the
    training commands leave them."""
    model = random_model(method="mode", seed=3)
    runs = {}
    for m, expert in zip(model.modalities, model.experts, strict=True):
        cfg = build_train_config(data="data/sim", modality=m, arch="cifarnet",
                                 out=str(root / m)).to_dict()
        (root / m).mkdir(parents=True)
        (root / m / "config.json").write_text(json.dumps(cfg))
        save_weights(root / m / "model.safetensors", expert.state_dict(), cfg)
        runs[m] = root / m
    import hashlib

    digests = [hashlib.sha256((runs[m] / "model.safetensors").read_bytes()).hexdigest()
               for m in model.modalities]
    cfg = {"method": "mode", "experts": [str(runs[m]) for m in model.modalities],
           "box_source": "gated", "modalities": list(model.modalities),
           "expert_weights_sha256": digests, "arch": "cifarnet"}
    (root / "mode").mkdir()
    (root / "mode" / "config.json").write_text(json.dumps(cfg))
    save_weights(root / "mode" / "model.safetensors", model.fusion_head.state_dict(), cfg)
    runs["mode"] = root / "mode"
    return runs


def test_runs_reship_without_their_paths(tiny_data, tmp_path):
    runs = _fake_runs(tmp_path / "runs")
    from_run = load_model(runs["mode"])
    assert from_run.method == "mode" and from_run.modalities == ("rgb", "depth")
    assert from_run.proposals == ProposalSettings()
    assert build_proposals(build_train_config(data="x", modality="rgb", arch="cifarnet",
                                              out="y"), 120)((120, 160)).equal(
        from_run.proposals.build(120)((120, 160)))
    shipped = save_model(from_run, tmp_path / "shipped", name="mine",
                         metrics={"ap_iou_0.6": {"all": 0.5}, "eer_iou_0.4": 0.625,
                                  "other_worlds": [{"data": "data/s1", "frames": 12,
                                                    "ap_iou_0.6": 0.4375,
                                                    "command": "adafuse evaluate x"}]})
    assert str(tmp_path) not in (shipped / "model.json").read_text()
    card = (shipped / "README.md").read_text()
    assert "- eer iou 0.4: 62.5 %" in card and "| data/s1 | 12 | 43.8 |" in card
    assert "adafuse evaluate x\n```" in card
    # Commands given for the card keep an expert run's resolved config (write_expert_run).
    expert = save_model(load_model(runs["depth"]), tmp_path / "depth", training={"seed": 0})
    recorded = json.loads((expert / "model.json").read_text())["training"]
    assert recorded["seed"] == 0 and recorded["config"]["modality"] == "depth"
    with pytest.raises(AdafuseError, match="exists; pass --overwrite"):
        save_model(from_run, shipped)
    reloaded = load_model(shipped)
    assert reloaded.name == "mine"
    rec = json.loads((tiny_data / "annotations.json").read_text())["images"][-1]
    rgb, depth = read_frame(tiny_data, rec)
    _compare(Detector(model=from_run, color_order="bgr")(rgb, depth),
             Detector(model=reloaded, color_order="bgr")(rgb, depth), atol=0)
    single = load_model(runs["depth"])
    assert single.method is None and single.modalities == ("depth",)
    # The gate was trained with the recorded experts: a retrained expert is refused.
    weights = runs["rgb"] / "model.safetensors"
    state = build_expert("cifarnet").state_dict()
    save_weights(weights, state, json.loads((runs["rgb"] / "config.json").read_text()))
    with pytest.raises(AdafuseError, match="expert weights changed since this fusion"):
        load_model(runs["mode"])


def test_a_flow_model_keeps_its_flow_method_through_save_and_load(tmp_path):
    """A manifest records the resolved method; one that says ``auto`` was written before
    that, when auto meant DIS on a CPU, and must not follow auto to another method today."""
    model = random_model(("rgb", "flow"), method="mode", seed=2)
    model.flow = FlowSettings(method="auto")
    folder = save_model(model, tmp_path / "auto")
    assert load_model(folder).flow.method == resolve_flow_method("auto")
    manifest = json.loads((folder / "model.json").read_text())
    manifest["flow"]["method"] = "auto"
    (folder / "model.json").write_text(json.dumps(manifest))
    assert load_model(folder).flow.method == "dis"
    model.flow = FlowSettings(method="dis")
    assert load_model(save_model(model, tmp_path / "dis")).flow.method == "dis"
    model = random_model(("rgb", "depth"), method="mode", seed=2)  # no flow: left as it is
    assert load_model(save_model(model, tmp_path / "rgbd")).flow.method == "auto"
