import pytest
import torch
from torch import nn
from torchvision.ops import box_iou

from adafuse.core.errors import AdafuseError
from adafuse.models import (
    ARCHITECTURES,
    CifarNetBackbone,
    CifarNetBNBackbone,
    FastRCNNExpert,
    FastRCNNHead,
    GoogLeNetXXSBNBackbone,
    UnknownArchitectureError,
    WithinChannelLRN,
    build_expert,
)

torch.set_num_threads(2)


def _shapes(module: nn.Module, names: list[str], x: torch.Tensor) -> dict[str, tuple]:
    """Output shape of each named submodule for input x."""
    shapes: dict[str, tuple] = {}
    subs = dict(module.named_modules())
    hooks = [
        subs[n].register_forward_hook(lambda m, i, o, n=n: shapes.__setitem__(n, tuple(o.shape)))
        for n in names
    ]
    try:
        with torch.no_grad():
            module(x)
    finally:
        for h in hooks:
            h.remove()
    return shapes


# Sizes worked out by hand from the layer formulas: conv out = (n + 2p - k) // s + 1,
# ceil-mode pool 3/2 out = ceil((n - 3) / 2) + 1.
CIFARNET_LAYERS = ["conv1", "pool1", "norm1", "conv2", "pool2", "norm2", "conv3"]
CIFARNET_EXPECTED = {
    (97, 131): [(32, 49, 66), (32, 24, 33), (32, 24, 33), (32, 12, 17), (32, 6, 8), (32, 6, 8),
                (64, 6, 8)],
    (480, 640): [(32, 240, 320), (32, 120, 160), (32, 120, 160), (32, 60, 80), (32, 30, 40),
                 (32, 30, 40), (64, 30, 40)],
}  # fmt: skip


@pytest.mark.parametrize("size", list(CIFARNET_EXPECTED))
def test_cifarnet_layer_shapes(size):
    h, w = size
    batch = 2 if h < 200 else 1
    net = CifarNetBackbone()
    shapes = _shapes(net, CIFARNET_LAYERS, torch.zeros(batch, 3, h, w))
    for name, chw in zip(CIFARNET_LAYERS, CIFARNET_EXPECTED[size], strict=True):
        assert shapes[name] == (batch, *chw), name
    assert CifarNetBackbone.output_size(h, w) == CIFARNET_EXPECTED[size][-1][1:]


@pytest.mark.parametrize("size", [(97, 131), (480, 640), (240, 320)])
def test_cifarnet_bn_shapes_and_stride_8(size):
    h, w = size
    net = CifarNetBNBackbone(in_channels=6).eval()
    out = net(torch.zeros(1, 6, h, w))
    assert out.shape[1:] == (64, *CifarNetBNBackbone.output_size(h, w))
    assert CifarNetBNBackbone.stride == 8
    if h % 8 == 0 and w % 8 == 0:
        assert out.shape[2:] == (h // 8, w // 8)
    # Conv (no bias) + batch norm + ReLU, three times; the CifarNet head reads 64 x 6 x 6.
    assert sum(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules()) == 3
    model = build_expert("cifarnet-bn")
    assert model.head.spatial_scale == 1 / 8 and model.feature_shape == (64, 6, 6)
    conv = 3 * 32 * 25 + 32 * 64 * 25 + 64 * 64 * 9
    bn = 2 * (32 + 64 + 64)
    head = (64 * 36 * 2 + 2) + (64 * 36 * 8 + 8)
    assert sum(p.numel() for p in model.parameters()) == conv + bn + head


def test_cifarnet_overall_stride_is_16():
    assert CifarNetBackbone.stride == 16
    for h in (160, 320, 480, 96):
        assert CifarNetBackbone.output_size(h, h) == (h // 16, h // 16)


GOOGLENET_LAYERS = ["conv1", "pool1", "conv2", "pool2", "inception3a", "inception3b",
                    "pool3", "inception4a"]  # fmt: skip
GOOGLENET_EXPECTED = {
    (97, 131): [(64, 49, 66), (64, 24, 33), (192, 24, 33), (192, 12, 16), (256, 12, 16),
                (480, 12, 16), (480, 6, 8), (512, 6, 8)],
    (480, 640): [(64, 240, 320), (64, 120, 160), (192, 120, 160), (192, 60, 80),
                 (256, 60, 80), (480, 60, 80), (480, 30, 40), (512, 30, 40)],
}  # fmt: skip


@pytest.mark.parametrize("arch", ["googlenet-xxs", "googlenet-xxs-bn-align"])
@pytest.mark.parametrize("size", list(GOOGLENET_EXPECTED))
def test_googlenet_xxs_layer_shapes(size, arch):
    h, w = size
    net = build_expert(arch).backbone
    shapes = _shapes(net, GOOGLENET_LAYERS, torch.zeros(1, 3, h, w))
    for name, chw in zip(GOOGLENET_LAYERS, GOOGLENET_EXPECTED[size], strict=True):
        assert shapes[name] == (1, *chw), name


@pytest.mark.parametrize("size", list(GOOGLENET_EXPECTED))
def test_googlenet_xxs_bn_stride_8_keeps_inception_4a_at_pool2s_size(size):
    # No max pool before inception 4a: its map and reduce's are inception 3b's size.
    h, w = size
    net = build_expert("googlenet-xxs-bn-align-s8").backbone
    shapes = _shapes(net, GOOGLENET_LAYERS, torch.zeros(1, 3, h, w))
    expected = GOOGLENET_EXPECTED[size][:6] + [GOOGLENET_EXPECTED[size][5],
                                               (512, *GOOGLENET_EXPECTED[size][5][1:])]
    for name, chw in zip(GOOGLENET_LAYERS, expected, strict=True):
        assert shapes[name] == (1, *chw), name
    assert net.stride == 8
    assert net(torch.zeros(1, 3, h, w)).shape == (1, 128, *GOOGLENET_EXPECTED[size][5][1:])


def test_googlenet_xxs_bn_strides_share_their_weights_layout():
    s16 = build_expert("googlenet-xxs-bn-align")
    s8 = build_expert("googlenet-xxs-bn-align-s8")
    assert {k: v.shape for k, v in s16.state_dict().items()} == \
        {k: v.shape for k, v in s8.state_dict().items()}
    assert (s16.head.spatial_scale, s8.head.spatial_scale) == (1 / 16, 1 / 8)
    # A stride-16 expert's weights load into the stride-8 network (the same names).
    s8.load_state_dict(s16.state_dict(), strict=True)
    with pytest.raises(ValueError, match="stride must be one of"):
        GoogLeNetXXSBNBackbone(stride=4)


@pytest.mark.parametrize("arch", ["googlenet-xxs", "googlenet-xxs-bn-align"])
def test_inception_branch_widths_and_true_5x5(arch):
    net = build_expert(arch).backbone
    assert net.inception3a.branch5[1][0].kernel_size == (5, 5)
    m = net.inception4a
    assert m.branch1[0].out_channels == 192
    assert m.branch3[1][0].out_channels == 208
    assert m.branch5[1][0].out_channels == 48
    assert m.branch_pool[1][0].out_channels == 64
    assert m.out_channels == 512


@pytest.mark.parametrize(("size", "out"), [((97, 131), (7, 9)), ((240, 320), (15, 20)),
                                           ((480, 640), (30, 40))])
def test_resnet18_backbone_is_torchvisions_up_to_layer3_at_stride_16(size, out):
    # Every stride-2 layer rounds up: ceil(97 / 16) = 7, ceil(131 / 16) = 9.
    model = build_expert("resnet18-align", in_channels=6)
    net = model.backbone.eval()
    with torch.no_grad():
        assert net(torch.zeros(1, 6, *size)).shape == (1, 128, *out)
    assert net.stride == 16 and model.head.spatial_scale == 1 / 16
    assert model.head.pooling == "align" and model.feature_shape == (128, 6, 6)
    # torchvision's names and layers, layer4 and fc left out; only conv1 follows in_channels;
    # then GoogLeNet-xxs-BN's reduce (1x1/128 + BN + ReLU), so the head is that expert's.
    names = {n.split(".")[0] for n in net.state_dict()}
    assert names == {"conv1", "bn1", "layer1", "layer2", "layer3", "reduce"}
    assert net.conv1.weight.shape == (64, 6, 7, 7) and net.conv1.bias is None
    assert [len(layer) for layer in (net.layer1, net.layer2, net.layer3)] == [2, 2, 2]
    assert net.reduce[0].weight.shape == (128, 256, 1, 1) and net.reduce[0].bias is None
    assert isinstance(model.head.conv, torch.nn.Identity)
    assert model.head._hidden_layer_on_maps() is model.head.fc[1]  # the separable path
    # Stage 2's dropout reaches the backbone: one module after every block, reduce's own.
    model.set_dropout(relu_p=0.1)
    assert net.dropout.p == 0.1 and net.reduce[3].p == 0.1
    # The GoogLeNet-xxs gate reads two such experts' (128, 6, 6) maps.
    from adafuse.fusion.gating import GoogLeNetGate, build_gate

    gate = build_gate("resnet18-align", num_experts=2, feature_channels=128)
    assert isinstance(gate, GoogLeNetGate)
    assert gate([torch.rand(5, 128, 6, 6)] * 2).shape == (5, 2)


def test_cifarnet_parameter_count_by_hand():
    model = build_expert("cifarnet")
    conv = (3 * 32 * 25 + 32) + (32 * 32 * 25 + 32) + (32 * 64 * 25 + 64)
    head = (64 * 36 * 2 + 2) + (64 * 36 * 8 + 8)
    assert sum(p.numel() for p in model.parameters()) == conv + head


def _proposals(h: int, w: int, n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    xy = torch.rand(n, 2, generator=g) * torch.tensor([w * 0.8, h * 0.8])
    wh = 8 + torch.rand(n, 2, generator=g) * torch.tensor([w * 0.2, h * 0.2])
    return torch.cat((xy, xy + wh), dim=1)


@pytest.mark.parametrize(
    ("arch", "feature_shape"),
    [("cifarnet", (64, 6, 6)), ("cifarnet-bn", (64, 6, 6)), ("cifarnet-bn-align", (64, 6, 6)),
     ("googlenet-xxs", (128, 6, 6)), ("googlenet-xxs-bn-align", (128, 6, 6)),
     ("resnet18-align", (128, 6, 6))]
)
@pytest.mark.parametrize("in_channels", [3, 6])
def test_expert_outputs(arch, feature_shape, in_channels):
    model = build_expert(arch, in_channels=in_channels).eval()
    images = torch.randn(2, in_channels, 97, 131)
    props = [_proposals(97, 131, 5, 0), _proposals(97, 131, 3, 1)]
    with torch.no_grad():
        out = model(images, props)
    assert model.feature_shape == feature_shape
    assert out.features.shape == (8, *feature_shape)
    assert out.class_logits.shape == (8, 2)
    assert out.box_deltas.shape == (8, 8)
    assert out.regions_per_image == (5, 3)
    for t in (out.features, out.class_logits, out.class_probs, out.box_deltas):
        assert t.dtype == torch.float32
        assert torch.isfinite(t).all()
    torch.testing.assert_close(out.class_probs.sum(1), torch.ones(8))
    torch.testing.assert_close(out.class_probs, torch.softmax(out.class_logits, 1))
    assert [t.shape[0] for t in out.split(out.class_probs)] == [5, 3]
    # Both feature kinds come after a ReLU.
    assert (out.features >= 0).all()


def test_features_of_a_region_depend_on_its_image_only():
    model = build_expert("cifarnet").eval()
    images = torch.randn(2, 3, 96, 128)
    box = torch.tensor([[10.0, 10.0, 60.0, 80.0]])
    with torch.no_grad():
        a = model(images, [box, box])
        images[1] += 5.0
        b = model(images, [box, box])
    torch.testing.assert_close(a.features[0], b.features[0])
    assert not torch.allclose(a.features[1], b.features[1])


def test_roi_pooling_reads_the_region_at_one_sixteenth():
    # A constant feature map except one cell: only regions covering that cell see it.
    head = FastRCNNHead(1, spatial_scale=1 / 16, fc_dims=())
    fmap = torch.zeros(1, 1, 30, 40)
    fmap[0, 0, 10, 20] = 7.0  # input pixels around (x, y) = (320, 160)
    inside = torch.tensor([[300.0, 140.0, 340.0, 180.0]])
    outside = torch.tensor([[0.0, 0.0, 100.0, 100.0]])
    pooled = head.pool(fmap, [torch.cat((inside, outside))])
    assert pooled.shape == (2, 1, 6, 6)
    assert pooled[0].max() == 7.0 and pooled[1].max() == 0.0


@pytest.mark.parametrize("arch", ["cifarnet", "cifarnet-bn", "googlenet-xxs"])
def test_distinct_roi_path_gives_the_same_numbers(arch):
    # Many windows, with exact duplicates, half-pixel cases (x * 1/16 = k + 0.5 rounds up, as
    # torchvision's std::round does, not to even) and boxes on two images.
    torch.manual_seed(0)
    model = build_expert(arch).eval()
    images = torch.randn(2, 3, 96, 128) * 50
    xy = torch.rand(3000, 2) * torch.tensor([100.0, 70.0])
    wh = torch.rand(3000, 2) * 40 + 4
    boxes = torch.cat((xy, xy + wh), 1).clamp(max=127)
    boxes[:8] = torch.tensor([8.0, 24.0, 40.0, 56.0])  # duplicates; 8/16 = 0.5, 24/16 = 1.5
    per_image = [boxes[:1700], boxes[1700:]]
    with torch.no_grad():
        fast = model(images, per_image)
        assert fast.feature_rows is not None, "the distinct path should run on 3000 regions"
        assert len(fast.distinct_features) < 3000
        model.head.DEDUP_MIN_REGIONS = 10**9
        slow = model(images, per_image)
    assert slow.feature_rows is None
    assert torch.equal(fast.features, slow.features)
    assert torch.equal(fast.class_logits, slow.class_logits)
    assert torch.equal(fast.box_deltas, slow.box_deltas)
    single = model(images[:1], [boxes[:2500]])
    keep = torch.zeros(2500, dtype=torch.bool)
    keep[::7] = True
    torch.testing.assert_close(single.select(keep).features, single.features[keep], rtol=0,
                               atol=0)


def _bilinear(fmap: torch.Tensor, y: float, x: float) -> torch.Tensor:
    """(C, H, W) map sampled at (y, x) the way RoI Align does: clamped to the map, zero more
    than one cell outside it."""
    h, w = fmap.shape[1:]
    if y < -1 or y > h or x < -1 or x > w:
        return torch.zeros(fmap.shape[0], dtype=fmap.dtype)
    y, x = min(max(y, 0.0), h - 1), min(max(x, 0.0), w - 1)
    y0, x0 = int(y), int(x)
    y1, x1 = min(y0 + 1, h - 1), min(x0 + 1, w - 1)
    ly, lx = y - y0, x - x0
    return ((1 - ly) * (1 - lx) * fmap[:, y0, x0] + (1 - ly) * lx * fmap[:, y0, x1]
            + ly * (1 - lx) * fmap[:, y1, x0] + ly * lx * fmap[:, y1, x1])


def test_roi_align_pools_like_a_slow_reference():
    """Each of the 6x6 bins is the mean of 2x2 bilinear samples at the box's exact, half-pixel
    aligned coordinates (Mask R-CNN's RoI Align)."""
    head = FastRCNNHead(3, spatial_scale=1 / 8, fc_dims=(), pooling="align")
    g = torch.Generator().manual_seed(0)
    fmap = torch.randn(2, 3, 12, 16, generator=g, dtype=torch.float64)
    boxes = [torch.tensor([[5.0, 9.0, 70.0, 90.0]], dtype=torch.float64),
             torch.tensor([[-6.0, 3.3, 40.7, 120.0], [100.0, 20.0, 127.0, 40.0]],
                          dtype=torch.float64)]
    got = head.pool(fmap, boxes)
    assert got.shape == (3, 3, 6, 6)
    k = 0
    for image, per_image in enumerate(boxes):
        for box in per_image.tolist():
            x1, y1, x2, y2 = (v / 8 - 0.5 for v in box)
            bw, bh = (x2 - x1) / 6, (y2 - y1) / 6
            for i in range(6):
                for j in range(6):
                    samples = [_bilinear(fmap[image], y1 + (i + (a + 0.5) / 2) * bh,
                                         x1 + (j + (b + 0.5) / 2) * bw)
                               for a in range(2) for b in range(2)]
                    torch.testing.assert_close(got[k, :, i, j], sum(samples) / 4)
            k += 1
    # Sub-cell shifts change RoI Align's maps; RoI max pooling rounds them away.
    shifted = [b + 2.0 for b in boxes]
    assert not torch.allclose(head.pool(fmap, shifted), got)
    maxpool = FastRCNNHead(3, spatial_scale=1 / 8, fc_dims=())
    assert torch.equal(maxpool.pool(fmap, [boxes[0] + 1.0]), maxpool.pool(fmap, [boxes[0]]))
    with pytest.raises(ValueError, match="pooling"):
        FastRCNNHead(3, pooling="average")


def test_roi_align_experts_score_every_window_in_eval_mode():
    model = build_expert("cifarnet-bn-align").eval()
    assert model.head.pooling == "align"
    boxes = _proposals(96, 128, 3000, 0)
    image = torch.randn(1, 3, 96, 128)
    with torch.no_grad():
        out = model(image, [boxes])
        # Many windows take the separable path: every window's maps, in the table's order.
        assert out.distinct_features.shape == (3000, 64, 6, 6) and out.feature_rows is not None
        fmap = model.backbone(image)
        pooled = model.head.pool(fmap, [boxes])
        logits = model.head.cls_score(model.head.fc(pooled))
        few = model(image, [boxes[:100]])
    torch.testing.assert_close(out.features, pooled, rtol=0, atol=1e-5)
    torch.testing.assert_close(out.class_logits, logits, rtol=0, atol=1e-4)
    assert few.feature_rows is None  # few windows: roi_align itself
    torch.testing.assert_close(few.class_logits, logits[:100], rtol=0, atol=1e-4)


def test_wrong_input_channels_raise():
    model = build_expert("cifarnet", in_channels=6)
    with pytest.raises(ValueError, match="6"):
        model(torch.zeros(1, 3, 96, 128), [torch.tensor([[0.0, 0.0, 10.0, 10.0]])])


def test_head_scale_must_match_backbone_stride():
    with pytest.raises(ValueError, match="stride"):
        FastRCNNExpert(CifarNetBackbone(), FastRCNNHead(64, spatial_scale=1 / 8, fc_dims=()))


def test_unknown_architecture_names_the_choices():
    with pytest.raises(ValueError, match="'cifarnet', 'cifarnet-bn', 'cifarnet-bn-align', "
                       "'googlenet-xxs', 'googlenet-xxs-bn-align', 'googlenet-xxs-bn-align-s8', "
                       "'resnet18-align'") as err:
        build_expert("resnet")
    assert "resnet" in str(err.value)
    assert isinstance(err.value, UnknownArchitectureError)
    assert isinstance(err.value, AdafuseError)
    assert set(ARCHITECTURES) == {"cifarnet", "cifarnet-bn", "cifarnet-bn-align", "googlenet-xxs",
                                  "googlenet-xxs-bn-align", "googlenet-xxs-bn-align-s8",
                                  "resnet18-align"}


def test_detect_limits_and_nms():
    torch.manual_seed(0)
    model = build_expert("cifarnet")
    model.train()
    images = torch.randn(2, 3, 96, 128)
    props = [_proposals(96, 128, 300, 2), _proposals(96, 128, 50, 3)]
    dets = model.detect(images, props, score_threshold=0.0, max_detections=100)
    assert model.training  # mode restored
    assert len(dets) == 2
    for det, p in zip(dets, props, strict=True):
        assert 0 < len(det) <= 100
        assert det.boxes.shape == (len(det), 4)
        assert (det.boxes[:, 0::2] <= 128).all() and (det.boxes[:, 1::2] <= 96).all()
        assert (det.boxes >= 0).all()
        assert (det.scores[:-1] >= det.scores[1:]).all()
        iou = box_iou(det.boxes, det.boxes) - torch.eye(len(det))
        assert iou.max() <= 0.3 + 1e-6
        assert int(det.region_indices.max()) < p.shape[0]
    assert len(model.detect(images, props, score_threshold=1.0)[0]) == 0


def test_detect_applies_person_box_regression():
    model = build_expert("cifarnet").eval()
    nn.init.zeros_(model.head.bbox_pred.weight)
    with torch.no_grad():
        # Person dx = 10 * 0.5 -> shift right by half a box width; background deltas unused.
        model.head.bbox_pred.bias.copy_(torch.tensor([9.0, 9.0, 0.0, 0.0, 5.0, 0.0, 0.0, 0.0]))
    box = torch.tensor([[20.0, 10.0, 40.0, 50.0]])
    det = model.detect(torch.randn(1, 3, 96, 128), [box], score_threshold=0.0)[0]
    torch.testing.assert_close(det.boxes, torch.tensor([[30.0, 10.0, 50.0, 50.0]]))


def test_set_dropout_reaches_every_layer_and_eval_ignores_it():
    model = build_expert("googlenet-xxs").eval()
    images = torch.randn(1, 3, 96, 128)
    props = [torch.tensor([[10.0, 10.0, 60.0, 80.0]])]
    with torch.no_grad():
        before = model(images, props).class_logits
        model.set_dropout(relu_p=0.1, fc_p=0.5)
        after = model(images, props).class_logits
    torch.testing.assert_close(before, after)
    drops = [m.p for m in model.modules() if isinstance(m, nn.Dropout)]
    # 1 stem conv + 2 more stem convs + 3 inception modules x 6 convs + head conv = 22 at 0.1.
    assert drops.count(0.1) == 22 and drops.count(0.5) == 1


def test_within_channel_lrn_hand_computed():
    lrn = WithinChannelLRN(size=3, alpha=1.0, beta=1.0)
    x = torch.zeros(1, 1, 3, 3)
    x[0, 0, 1, 1] = 3.0
    y = lrn(x)
    # Centre: 3 / (1 + 1 * 9 / 9) = 1.5; zeros stay zero.
    assert y[0, 0, 1, 1].item() == pytest.approx(1.5)
    assert y.sum().item() == pytest.approx(1.5)


def test_gradients_reach_the_first_layer():
    for arch in ARCHITECTURES:
        model = build_expert(arch)
        out = model(torch.randn(1, 3, 96, 128), [torch.tensor([[0.0, 0.0, 50.0, 90.0]])])
        (out.class_logits.sum() + out.box_deltas.sum()).backward()
        first = next(model.backbone.parameters())
        assert first.grad is not None and first.grad.abs().sum() > 0, arch


def test_roi_pooling_keeps_box_coordinates_exact_in_half_precision():
    head = FastRCNNHead(1, spatial_scale=1 / 16, fc_dims=())
    fmap = torch.arange(30 * 40, dtype=torch.float32).reshape(1, 1, 30, 40)
    # bfloat16 would round x1 = 503 to 504, i.e. feature column round(31.4) = 31 to 32.
    box = [torch.tensor([[503.0, 97.0, 601.0, 301.0]])]
    expected = head.pool(fmap, box)
    got = head.pool(fmap.to(torch.bfloat16), box)
    assert got.dtype == torch.bfloat16
    torch.testing.assert_close(got.float(), expected.to(torch.bfloat16).float())


def test_detect_clips_to_each_images_own_size():
    model = build_expert("cifarnet").eval()
    nn.init.zeros_(model.head.bbox_pred.weight)
    images = torch.randn(2, 3, 96, 128)
    box = torch.tensor([[60.0, 40.0, 120.0, 90.0]])
    dets = model.detect(images, [box, box], score_threshold=0.0, image_sizes=[(96, 128), (80, 100)])
    torch.testing.assert_close(dets[0].boxes, box)
    torch.testing.assert_close(dets[1].boxes, torch.tensor([[60.0, 40.0, 100.0, 80.0]]))


def test_googlenet_xxs_bn_variant_layers():
    """Every conv of the BN variant is bias-free and followed by BN (eps 0.001); no LRN; the
    head's 1x1/128 conv sits at the end of the backbone; the same parameters as the paper
    variant less the conv biases plus the BN affines."""
    bn = build_expert("googlenet-xxs-bn-align")
    paper = build_expert("googlenet-xxs")
    convs = [m for m in bn.modules() if isinstance(m, torch.nn.Conv2d)]
    norms = [m for m in bn.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    assert len(convs) == len(norms) == 3 + 3 * 6 + 1  # stem, 6 per inception, reduce
    assert all(c.bias is None for c in convs) and all(n.eps == 0.001 for n in norms)
    assert not any(isinstance(m, torch.nn.LocalResponseNorm) for m in bn.modules())
    assert bn.backbone.reduce[0].out_channels == 128 and bn.backbone.out_channels == 128
    assert isinstance(bn.head.conv, torch.nn.Identity)
    assert bn.head.pooling == "align" and paper.head.pooling == "max"
    count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    assert count(bn) == count(paper) + sum(c.out_channels for c in convs)


@pytest.mark.parametrize("arch", ["googlenet-xxs-bn-align", "resnet18-align"])
def test_hidden_layer_on_align_maps_matches_pooling_then_fc(arch):
    """Above DEDUP_MIN_REGIONS windows, eval mode computes GoogLeNet-xxs-BN's (and
    ResNet-18's, the same head) FC 1024 through the separable table; it must give the logits
    and deltas of pooling then the FC."""
    torch.manual_seed(0)
    model = build_expert(arch).eval()
    fmap = torch.rand(1, 128, 9, 12)
    boxes = _proposals(144, 192, 3000, 5)
    head = model.head
    assert head._hidden_layer_on_maps() is head.fc[1]
    with torch.no_grad():
        fast = head(fmap, [boxes])
        parts = [head(fmap, [boxes[i:i + 1000]]) for i in range(0, 3000, 1000)]
    assert fast.feature_rows is not None
    torch.testing.assert_close(fast.class_logits, torch.cat([o.class_logits for o in parts]),
                               rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(fast.box_deltas, torch.cat([o.box_deltas for o in parts]),
                               rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(fast.features[fast.feature_rows],
                               torch.cat([o.features for o in parts]), rtol=1e-4, atol=1e-4)
    # The paper variant (conv after pooling) keeps the generic path.
    assert build_expert("googlenet-xxs").head._hidden_layer_on_maps() is None


def test_window_scores_give_the_heads_outputs_without_pooled_maps():
    """`FastRCNNHead.window_scores` (the evaluation's every-window pass of GoogLeNet-xxs-BN)
    gives the eval-mode logits and deltas of pooling then the FC, in box order."""
    torch.manual_seed(1)
    head = build_expert("googlenet-xxs-bn-align").head.eval()
    fmap = torch.rand(1, 128, 9, 12)
    boxes = _proposals(144, 192, 300, 6)
    assert head.scores_without_maps
    logits, deltas = head.window_scores(fmap, [boxes])
    with torch.no_grad():  # below DEDUP_MIN_REGIONS: RoI Align, then the layers
        direct = head(fmap, [boxes])
    assert logits.shape == (300, 2) and deltas.shape == (300, 8)
    torch.testing.assert_close(logits, direct.class_logits, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(deltas, direct.box_deltas, rtol=1e-4, atol=1e-4)
    # Heads that need each region's maps, and a head in training mode, are refused.
    for arch in ("googlenet-xxs", "cifarnet-bn-align"):
        other = build_expert(arch).head.eval()
        assert not other.scores_without_maps
        with pytest.raises(ValueError, match="one hidden FC layer; this head has RoI"):
            other.window_scores(torch.rand(1, other.in_channels, 9, 12), [boxes])
    with pytest.raises(ValueError, match="2 box tensors for a batch of 1"):
        head.window_scores(fmap, [boxes, boxes])
    with pytest.raises(ValueError, match="eval"):
        head.train().window_scores(fmap, [boxes])
