"""ImageNet initialisation (adafuse.models.imagenet): the layer mapping from torchvision's
GoogLeNet and ResNet-18, the input fold into conv1, reading torchvision's cache, the error
when the weights cannot be had, and training from the mapped weights.

Nothing downloads here: the state dicts are torchvision's networks built with weights=None
(random), written into a temporary TORCH_HOME where a test needs the cache, and every test
that could reach the network has torch.hub's download replaced by a function that raises."""

from __future__ import annotations

import hashlib
import json
import urllib.error

import pytest
import torch
import torchvision
from torch import Tensor, nn

from adafuse.cli import main as cli_main
from adafuse.core.errors import AdafuseError
from adafuse.data.modalities import PIXEL_MEANS_BGR
from adafuse.engine.checkpoint import load_weights
from adafuse.engine.train_expert import build_train_config, train_expert
from adafuse.models import GoogLeNetXXSBNBackbone, ResNet18Backbone, build_expert
from adafuse.models.imagenet import (
    IMAGENET_MEAN,
    IMAGENET_SOURCES,
    IMAGENET_STD,
    ImageNetWeightsUnavailable,
    fetch_imagenet_state,
    format_imagenet_report,
    googlenet_to_xxs,
    imagenet_backbone_state,
    imagenet_cache_file,
    load_imagenet_weights,
    resnet18_to_s16,
)

torch.set_num_threads(2)


def _random_stats(net: nn.Module, seed: int) -> nn.Module:
    """Non-trivial BN running statistics (fresh ones are 0 and 1, which would hide a swap)."""
    g = torch.Generator().manual_seed(seed)
    for m in net.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.running_mean.copy_(torch.randn(m.num_features, generator=g) * 0.1)
            m.running_var.copy_(torch.rand(m.num_features, generator=g) + 0.5)
            m.weight.data.copy_(torch.rand(m.num_features, generator=g) + 0.5)
            m.bias.data.copy_(torch.randn(m.num_features, generator=g) * 0.1)
    return net.eval()


@pytest.fixture(scope="module")
def tv_googlenet() -> nn.Module:
    # transform_input=True: how torchvision builds the ImageNet GoogLeNet (see the fold test).
    torch.manual_seed(0)
    net = torchvision.models.googlenet(weights=None, aux_logits=False, init_weights=True,
                                       transform_input=True)
    return _random_stats(net, 1)


@pytest.fixture(scope="module")
def tv_resnet18() -> nn.Module:
    torch.manual_seed(0)
    return _random_stats(torchvision.models.resnet18(weights=None), 2)


def _shapes(state: dict[str, Tensor]) -> dict[str, tuple[int, ...]]:
    return {k: tuple(v.shape) for k, v in state.items()}


def _without_reduce(state: dict[str, Tensor]) -> dict[str, Tensor]:
    """A backbone state dict less ``reduce``, the 1x1/128 conv torchvision has no layer for."""
    return {k: v for k, v in state.items() if not k.startswith("reduce.")}


def test_googlenet_mapping_gives_every_tensor_of_ours_with_its_shape(tv_googlenet):
    mapped = googlenet_to_xxs(tv_googlenet.state_dict())
    ours = GoogLeNetXXSBNBackbone().state_dict()
    assert _shapes(mapped) == _shapes(_without_reduce(ours))
    assert {k for k in ours if k not in mapped} == {
        f"reduce.{i}.{leaf}" for i, leaf in [(0, "weight"), (1, "weight"), (1, "bias"),
                                             (1, "running_mean"), (1, "running_var"),
                                             (1, "num_batches_tracked")]}


def test_googlenet_tensors_land_where_they_should(tv_googlenet):
    tv = tv_googlenet.state_dict()
    mapped = googlenet_to_xxs(tv)
    # The stem: torchvision's conv2 (1x1/64) and conv3 (3x3/192) are our conv2_reduce, conv2.
    assert torch.equal(mapped["conv2_reduce.0.weight"], tv["conv2.conv.weight"])
    assert torch.equal(mapped["conv2.0.weight"], tv["conv3.conv.weight"])
    assert torch.equal(mapped["conv2.1.running_var"], tv["conv3.bn.running_var"])
    # Branches: torchvision's branch2 (3x3) is our branch3, its branch4 our branch_pool.
    assert torch.equal(mapped["inception3b.branch3.1.0.weight"],
                       tv["inception3b.branch2.1.conv.weight"])
    assert torch.equal(mapped["inception4a.branch_pool.1.1.running_mean"],
                       tv["inception4a.branch4.1.bn.running_mean"])
    assert torch.equal(mapped["inception4a.branch1.1.weight"],
                       tv["inception4a.branch1.bn.weight"])
    # Its "5x5" branch is 3x3: centred in our 5x5 kernel, zeros around.
    theirs = tv["inception3a.branch3.1.conv.weight"]
    ours = mapped["inception3a.branch5.1.0.weight"]
    assert theirs.shape == (32, 16, 3, 3) and ours.shape == (32, 16, 5, 5)
    assert torch.equal(ours[..., 1:4, 1:4], theirs)
    border = torch.ones(5, 5, dtype=torch.bool)
    border[1:4, 1:4] = False
    assert torch.count_nonzero(ours[..., border]) == 0
    assert torch.equal(mapped["inception3a.branch5.0.1.running_mean"],
                       tv["inception3a.branch3.0.bn.running_mean"])
    # Layers beyond inception 4a, the auxiliary heads and fc are not carried over.
    assert not any(k.startswith(("inception4b", "inception5", "aux", "fc")) for k in mapped)


def _googlenet_features(tv: nn.Module, x: Tensor) -> Tensor:
    """torchvision GoogLeNet's layers up to inception 4a (no input transform)."""
    x = tv.maxpool1(tv.conv1(x))
    x = tv.maxpool2(tv.conv3(tv.conv2(x)))
    x = tv.maxpool3(tv.inception3b(tv.inception3a(x)))
    return tv.inception4a(x)


def _resnet_features(tv: nn.Module, x: Tensor) -> Tensor:
    x = tv.maxpool(tv.relu(tv.bn1(tv.conv1(x))))
    return tv.layer3(tv.layer2(tv.layer1(x)))


@pytest.mark.parametrize("arch", ["googlenet-xxs-bn-align", "resnet18-align"])
def test_mapped_backbone_computes_torchvisions_features(arch, tv_googlenet, tv_resnet18):
    """Before the input fold the mapped backbone up to ``reduce`` is torchvision's network,
    number for number (this checks the 5x5 embedding and every branch's place in the
    concatenation)."""
    tv, convert, features = ((tv_googlenet, googlenet_to_xxs, _googlenet_features)
                             if arch.startswith("googlenet")
                             else (tv_resnet18, resnet18_to_s16, _resnet_features))
    ours = build_expert(arch).backbone
    ours.reduce = nn.Identity()  # torchvision's features are those before it
    ours.load_state_dict(convert(tv.state_dict()), strict=True)
    ours.eval()
    x = torch.randn(1, 3, 97, 131, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        expected = features(tv, x)
        got = ours(x)
    assert got.shape == expected.shape
    torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-4)


def test_resnet18_mapping_keeps_names_and_drops_layer4(tv_resnet18):
    mapped = resnet18_to_s16(tv_resnet18.state_dict())
    assert _shapes(mapped) == _shapes(_without_reduce(ResNet18Backbone().state_dict()))
    assert torch.equal(mapped["layer3.1.bn2.running_var"],
                       tv_resnet18.state_dict()["layer3.1.bn2.running_var"])


@pytest.mark.parametrize("arch", ["googlenet-xxs-bn-align", "resnet18-align"])
def test_folded_conv1_on_our_input_equals_torchvisions_on_its_input(
        arch, tv_googlenet, tv_resnet18):
    """One image two ways: ours BGR 0-255 less the pixel means; torchvision's RGB in [0, 1]
    normalised with ImageNet's mean and std (GoogLeNet's transform_input then turns that into
    p / 127.5 - 1). The folded conv1 + BN + ReLU (eval mode, so BN's running mean, which takes
    the fold's constant, is used) gives torchvision's output wherever the 7x7/2 kernel stays
    inside the image; near the border the two zero paddings are different colours."""
    google = arch.startswith("googlenet")
    tv = tv_googlenet if google else tv_resnet18
    ours = build_expert(arch).backbone
    missing, unexpected = ours.load_state_dict(
        imagenet_backbone_state(arch, tv.state_dict(), pixel_means_bgr=PIXEL_MEANS_BGR),
        strict=False)
    assert unexpected == [] and all(k.startswith("reduce.") for k in missing)
    ours.eval()
    h, w = 64, 80
    pixels_rgb = torch.randint(0, 256, (1, 3, h, w),
                               generator=torch.Generator().manual_seed(4)).float()
    mean = torch.tensor(IMAGENET_MEAN)[None, :, None, None]
    std = torch.tensor(IMAGENET_STD)[None, :, None, None]
    theirs_in = (pixels_rgb / 255.0 - mean) / std
    ours_in = pixels_rgb.flip(1) - torch.tensor(PIXEL_MEANS_BGR)[None, :, None, None]
    with torch.no_grad():
        if google:
            expected = tv.conv1(tv._transform_input(theirs_in))
            got = ours.conv1(ours_in)
        else:
            expected = tv.relu(tv.bn1(tv.conv1(theirs_in)))
            got = ours.relu(ours.bn1(ours.conv1(ours_in)))
    # Output i reads input rows 2i - 3 .. 2i + 3: inside for 2 <= i <= (h - 4) / 2.
    rows, cols = slice(2, (h - 4) // 2 + 1), slice(2, (w - 4) // 2 + 1)
    torch.testing.assert_close(got[..., rows, cols], expected[..., rows, cols],
                               rtol=1e-4, atol=1e-4)
    assert not torch.allclose(got, expected, rtol=1e-4, atol=1e-4)  # the border differs


@pytest.fixture
def offline(monkeypatch, tmp_path):
    """An empty TORCH_HOME and a torch.hub that raises instead of downloading."""
    calls: list[str] = []

    def no_download(url, dst, *args, **kwargs):
        calls.append(url)
        raise urllib.error.URLError("no network in this test")

    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch-home"))
    monkeypatch.setattr(torch.hub, "download_url_to_file", no_download)
    return calls


def _cache(arch: str, net: nn.Module) -> str:
    """Write ``net``'s state dict where torchvision looks for ``arch``'s ImageNet weights."""
    file = imagenet_cache_file(arch)
    file.parent.mkdir(parents=True, exist_ok=True)
    torch.save(net.state_dict(), file)
    return hashlib.sha256(file.read_bytes()).hexdigest()


@pytest.mark.parametrize("arch", ["googlenet-xxs-bn-align", "resnet18-align"])
def test_unavailable_weights_say_what_why_where_and_how_to_go_without(arch, offline):
    file = imagenet_cache_file(arch)
    assert str(file).startswith(str(torch.hub.get_dir()))  # under the test's TORCH_HOME
    with pytest.raises(ImageNetWeightsUnavailable) as err:
        fetch_imagenet_state(arch)
    message = str(err.value)
    weights = torchvision.models.get_weight(IMAGENET_SOURCES[arch].weights)
    for part in (arch, IMAGENET_SOURCES[arch].weights, "no network in this test", str(file),
                 weights.url, "TORCH_HOME", "leave out --init-weights imagenet"):
        assert part in message, part
    assert isinstance(err.value, AdafuseError)
    assert offline == [weights.url]  # one try at torchvision's own URL, no retries


@pytest.mark.parametrize("arch", ["googlenet-xxs-bn-align", "googlenet-xxs-bn-align-s8",
                                  "resnet18-align"])
def test_weights_are_read_from_torchvisions_cache(arch, offline, tv_googlenet, tv_resnet18):
    google = arch.startswith("googlenet")
    tv = (tv_googlenet if google else tv_resnet18).state_dict()
    digest = _cache(arch, tv_googlenet if google else tv_resnet18)
    torch.manual_seed(5)
    model = build_expert(arch)
    # The head and the backbone's reduce conv keep their seeded initialisation.
    own = {k: v.clone() for k, v in model.state_dict().items()
           if k.startswith(("head.", "backbone.reduce."))}
    report = load_imagenet_weights(model, arch, pixel_means_bgr=PIXEL_MEANS_BGR)
    assert offline == []  # the cache was read; nothing was downloaded
    assert report["sha256"] == digest
    assert IMAGENET_SOURCES[arch].weights in report["source"]
    assert report["kept"] == sorted(own)
    assert report["backbone_kept"] == sorted(k for k in own if k.startswith("backbone."))
    assert len(report["backbone_kept"]) == 6  # conv weight, BN affine and statistics
    backbone = [k for k in model.state_dict() if k.startswith("backbone.")]
    assert sorted(report["loaded"] + report["backbone_kept"]) == sorted(backbone)
    state = model.state_dict()
    assert all(torch.equal(state[k], v) for k, v in own.items())
    if google:
        assert torch.equal(state["backbone.inception4a.branch5.1.0.weight"][..., 1:4, 1:4],
                           tv["inception4a.branch3.1.conv.weight"])
        assert torch.equal(state["backbone.inception3b.branch_pool.1.1.running_var"],
                           tv["inception3b.branch4.1.bn.running_var"])
    else:
        assert torch.equal(state["backbone.layer2.0.downsample.0.weight"],
                           tv["layer2.0.downsample.0.weight"])
    line = format_imagenet_report(report)
    assert f"initialised {len(report['loaded'])} of {len(backbone)} backbone tensors" in line
    assert "backbone.reduce (6 tensors)" in line and report["file"] in line


def test_a_state_dict_that_does_not_fit_names_what_is_wrong(offline, tv_resnet18):
    state = tv_resnet18.state_dict()
    del state["layer3.1.bn2.running_var"]
    file = imagenet_cache_file("resnet18-align")
    file.parent.mkdir(parents=True)
    torch.save(state, file)
    model = build_expert("resnet18-align")
    with pytest.raises(AdafuseError, match="missing: layer3.1.bn2.running_var; unexpected: "
                       "none; other shapes: none"):
        load_imagenet_weights(model, "resnet18-align", pixel_means_bgr=PIXEL_MEANS_BGR)


def test_a_model_that_reads_other_than_3_channels_is_refused(offline):
    with pytest.raises(AdafuseError, match="3-channel"):
        load_imagenet_weights(build_expert("resnet18-align", in_channels=6), "resnet18-align",
                              pixel_means_bgr=PIXEL_MEANS_BGR)
    assert offline == []  # refused before anything was fetched


def test_config_refuses_imagenet_where_it_cannot_apply():
    base = dict(data="d", out="o", recipe="default", init_weights="imagenet")
    with pytest.raises(AdafuseError, match="no ImageNet mapping for --arch cifarnet-bn-align"):
        build_train_config(**base, modality="rgb", arch="cifarnet-bn-align")
    with pytest.raises(AdafuseError, match="--modality rgb\\+depth gives 6 channels"):
        build_train_config(**base, modality="rgb+depth", arch="resnet18-align")
    cfg = build_train_config(**base, modality="rgb", arch="googlenet-xxs-bn-align")
    assert cfg.init_weights == "imagenet"


def test_cli_error_is_one_line(tiny_data, tmp_path, capsys):
    rc = cli_main(["train-expert", "--data", str(tiny_data), "--modality", "rgb", "--arch",
                   "cifarnet", "--out", str(tmp_path / "run"), "--init-weights", "imagenet"])
    assert rc != 0
    assert "no ImageNet mapping for --arch cifarnet" in capsys.readouterr().err


def test_training_from_imagenet_weights_records_them_and_resumes(tiny_data, tmp_path, offline,
                                                                  tv_resnet18, capsys):
    digest = _cache("resnet18-align", tv_resnet18)
    settings = dict(data=str(tiny_data), modality="rgb", recipe="paper", arch="resnet18-align",
                    out=str(tmp_path / "run"), iters=1, init_weights="imagenet",
                    images_per_batch=1, regions_per_image=16, val_every=0, checkpoint_every=1,
                    log_every=1, workers=0, test_eval=False, max_eval_images=1, progress=False)
    result = train_expert(build_train_config(**settings))
    assert result.step == 1 and offline == []
    # The log says what was loaded and what was not.
    assert "not loaded (no ImageNet counterpart, from scratch): backbone.reduce (6 tensors)" \
        in capsys.readouterr().out
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["init_weights"] == "imagenet" and saved["init_weights_sha256"] == digest
    assert "ResNet18_Weights.IMAGENET1K_V1" in saved["init_weights_source"]
    assert saved["init_weights_kept"] and all(k.startswith(("head.", "backbone.reduce."))
                                              for k in saved["init_weights_kept"])
    step_row = (tmp_path / "run" / "log.csv").read_text().splitlines()[1]
    assert step_row.startswith("1,0,") and "nan" not in step_row
    # One step moved the mapped weights, and not far: they came from the cache.
    weights, _ = load_weights(tmp_path / "run" / "model.safetensors")
    mapped = imagenet_backbone_state("resnet18-align", tv_resnet18.state_dict(),
                                     pixel_means_bgr=PIXEL_MEANS_BGR)
    step = weights["backbone.layer3.1.conv2.weight"] - mapped["layer3.1.conv2.weight"]
    assert 0 < step.abs().max() < 0.01
    # A resumed run reads its checkpoint, not the cache ("imagenet" is no path to resolve).
    imagenet_cache_file("resnet18-align").unlink()
    again = train_expert(build_train_config(**{**settings, "iters": 2}), resume=True)
    assert again.step == 2 and offline == []
    assert json.loads((tmp_path / "run" / "config.json").read_text())[
        "init_weights_sha256"] == digest
