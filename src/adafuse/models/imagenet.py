"""ImageNet initialisation: torchvision's ImageNet weights mapped onto adafuse's backbones.

The paper fine-tunes its RGB experts from ImageNet weights. Two architectures have a mapping
(`IMAGENET_SOURCES`); only the backbone is initialised, and only up to its last layer: both
backbones end in ``reduce`` (a 1x1/128 conv + BN + ReLU, the GoogLeNet-xxs head's conv moved
before RoI pooling), which has no counterpart in torchvision's networks and, like the region
head, keeps its seeded initialisation (`ImageNetSource.no_counterpart`; `load_imagenet_weights`
reports what was loaded and what was not):

* ``googlenet-xxs-bn-align`` (and its stride-8 ``-s8``) from torchvision's GoogLeNet,
  ``GoogLeNet_Weights.IMAGENET1K_V1``.
  Its layers up to inception 4a are GoogLeNet-xxs's, each a ``BasicConv2d`` (bias-free conv,
  BN eps 0.001) as each of `GoogLeNetXXSBNBackbone`'s ``ConvReLU`` (conv ``.0``, BN ``.1``).
  Module by module (`GOOGLENET_MODULES`), in each of inception 3a, 3b and 4a::

      torchvision            adafuse
      conv1                  conv1
      conv2 (1x1/64)         conv2_reduce
      conv3 (3x3/192)        conv2
      branch1                branch1
      branch2.0, branch2.1   branch3.0, branch3.1      (1x1 -> 3x3)
      branch3.0, branch3.1   branch5.0, branch5.1      (1x1 -> "5x5")
      branch4.1              branch_pool.1             (pool -> 1x1)

  torchvision's "5x5" branch is 3x3 (a known slip of its port); ours is a true 5x5, so the 3x3
  kernel goes into the centre of a zero 5x5 kernel, which with padding 2 instead of 1
  computes the same function. inception 4b-5b, the auxiliary classifiers and fc are dropped;
  ``reduce`` stays as initialised.
* ``resnet18-align`` from ``ResNet18_Weights.IMAGENET1K_V1``: `ResNet18Backbone` is built from
  torchvision's own modules, so conv1, bn1 and layer1-3 keep their names; layer4 and fc are
  dropped; ``reduce`` stays as initialised.

Input convention. adafuse's experts read BGR in 0-255 units less the pixel means (the data
layer's ``PIXEL_MEANS_BGR``, passed in as ``pixel_means_bgr``: models never import data code);
zero padding is therefore the mean colour. The weights expect RGB in [0, 1] normalised per
channel, ``u = (p / 255 - mean) / std``: ImageNet's mean (0.485, 0.456, 0.406) and std
(0.229, 0.224, 0.225) for ResNet-18, and (0.5, 0.5, 0.5) for both for GoogLeNet (torchvision
builds its ImageNet GoogLeNet with ``transform_input=True``, which turns ImageNet-normalised
input back into ``p / 127.5 - 1``, the range its weights were trained on).
`fold_input_normalisation` folds the difference into the first conv: its input channels
reversed (BGR -> RGB) and divided by 255 std, and the constant the mean difference adds
(``sum W * (m - 255 mean) / (255 std)`` per output channel) subtracted from the following BN's
running mean (the conv is bias-free; in training mode BN subtracts the batch mean, so the
constant has no effect there). The folded layer then computes on our input exactly what
torchvision's computes on its input, except within 3 pixels of the image border, where the
two zero paddings are different colours. Batch normalisation would absorb a common scale in
training mode but not the channel order, nor the running statistics used in eval mode: hence
the fold.

Weights come through torchvision's weights API (``torchvision.models.get_weight(name)
.get_state_dict``): read from ``$TORCH_HOME/hub/checkpoints`` (default
``~/.cache/torch/hub/checkpoints``), downloaded there when missing, hash-checked on download
and unpickled with ``weights_only=True``. When that fails (no network, no cached file) the
error (`ImageNetWeightsUnavailable`) says which file is needed, where, and how to train from
scratch instead; nothing falls back to scratch silently.
"""

from __future__ import annotations

import hashlib
import socket
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import torch
import torch.nn.functional as F
import torchvision
from torch import Tensor, nn

from ..core.errors import AdafuseError

__all__ = [
    "GOOGLENET_MODULES",
    "NO_COUNTERPART",
    "IMAGENET_MEAN",
    "IMAGENET_SOURCES",
    "IMAGENET_STD",
    "ImageNetSource",
    "ImageNetWeightsUnavailable",
    "fetch_imagenet_state",
    "fold_input_normalisation",
    "format_imagenet_report",
    "googlenet_to_xxs",
    "imagenet_backbone_state",
    "imagenet_cache_file",
    "imagenet_source",
    "load_imagenet_weights",
    "resnet18_to_s16",
]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# A read that stalls this long fails instead of hanging (a firewall that drops packets).
DOWNLOAD_TIMEOUT_S = 60.0

_INCEPTION_BRANCHES = {"branch1": "branch1", "branch2.0": "branch3.0", "branch2.1": "branch3.1",
                       "branch3.0": "branch5.0", "branch3.1": "branch5.1",
                       "branch4.1": "branch_pool.1"}
# torchvision GoogLeNet module (a BasicConv2d) -> our ConvReLU, for every layer we have.
GOOGLENET_MODULES: dict[str, str] = {
    "conv1": "conv1", "conv2": "conv2_reduce", "conv3": "conv2",
    **{f"{block}.{theirs}": f"{block}.{ours}"
       for block in ("inception3a", "inception3b", "inception4a")
       for theirs, ours in _INCEPTION_BRANCHES.items()},
}
# Our backbones' layers with no torchvision counterpart: the 1x1/128 conv both end in.
NO_COUNTERPART = ("reduce",)
# A BasicConv2d's parts -> their index in our ConvReLU Sequential (conv, bn, relu, dropout).
_BASIC_CONV_PARTS = {"conv": "0", "bn": "1"}


def googlenet_to_xxs(state: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """torchvision GoogLeNet state dict -> `GoogLeNetXXSBNBackbone` state dict (its names, the
    3x3 kernels of the "5x5" branches centred in zero 5x5 kernels), still for torchvision's
    input convention (see `fold_input_normalisation`). Tensors of other layers are dropped."""
    out: dict[str, Tensor] = {}
    for name, value in state.items():
        module, _, leaf = name.rpartition(".")  # "inception3a.branch2.0.conv", "weight"
        theirs, _, part = module.rpartition(".")  # "inception3a.branch2.0", "conv"
        if theirs in GOOGLENET_MODULES and part in _BASIC_CONV_PARTS:
            out[f"{GOOGLENET_MODULES[theirs]}.{_BASIC_CONV_PARTS[part]}.{leaf}"] = value
    for block in ("inception3a", "inception3b", "inception4a"):
        key = f"{block}.branch5.1.0.weight"
        if key in out and out[key].shape[-2:] == (3, 3):
            out[key] = F.pad(out[key], (1, 1, 1, 1))  # zeros around: the same function
    return out


_RESNET18_KEPT = ("conv1.", "bn1.", "layer1.", "layer2.", "layer3.")


def resnet18_to_s16(state: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """torchvision ResNet-18 state dict -> `ResNet18Backbone` state dict: conv1, bn1 and
    layer1-3 under their own names (layer4 and fc dropped), for torchvision's input
    convention."""
    return {name: value for name, value in state.items() if name.startswith(_RESNET18_KEPT)}


@dataclass(frozen=True)
class ImageNetSource:
    """Where an architecture's ImageNet backbone comes from and how it maps.

    Attributes:
        weights: torchvision weights name (``torchvision.models.get_weight``).
        mean, std: the RGB normalisation (in [0, 1] units) the weights expect.
        convert: torchvision state dict -> our backbone's state dict (unfolded).
        first_conv: our backbone's first conv weight (3 input channels, bias-free).
        first_norm: the BatchNorm2d after it (its ``running_mean`` takes the fold's constant).
        no_counterpart: our backbone's top-level modules that ``convert`` gives nothing for;
            they keep their initialisation (every other backbone tensor must come from the
            file).
    """

    weights: str
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    convert: Callable[[Mapping[str, Tensor]], dict[str, Tensor]]
    first_conv: str
    first_norm: str
    no_counterpart: tuple[str, ...] = NO_COUNTERPART


IMAGENET_SOURCES: dict[str, ImageNetSource] = {
    "googlenet-xxs-bn-align": ImageNetSource(
        "GoogLeNet_Weights.IMAGENET1K_V1", (0.5, 0.5, 0.5), (0.5, 0.5, 0.5), googlenet_to_xxs,
        first_conv="conv1.0.weight", first_norm="conv1.1"),
    # Stride 8 drops a pooling layer, which has no weights: the same mapping.
    "googlenet-xxs-bn-align-s8": ImageNetSource(
        "GoogLeNet_Weights.IMAGENET1K_V1", (0.5, 0.5, 0.5), (0.5, 0.5, 0.5), googlenet_to_xxs,
        first_conv="conv1.0.weight", first_norm="conv1.1"),
    "resnet18-align": ImageNetSource(
        "ResNet18_Weights.IMAGENET1K_V1", IMAGENET_MEAN, IMAGENET_STD, resnet18_to_s16,
        first_conv="conv1.weight", first_norm="bn1"),
}


class ImageNetWeightsUnavailable(AdafuseError):
    """ImageNet weights were asked for and could not be read or downloaded."""


def imagenet_source(arch: str) -> ImageNetSource:
    """The `ImageNetSource` of ``arch``; AdafuseError naming the architectures that have one."""
    try:
        return IMAGENET_SOURCES[arch]
    except KeyError:
        raise AdafuseError(
            f"no ImageNet initialisation for expert architecture {arch!r}; there is one for "
            f"{', '.join(IMAGENET_SOURCES)} (or start from a weights file, or from scratch)"
        ) from None


def fold_input_normalisation(
    weight: Tensor,
    running_mean: Tensor,
    *,
    mean: Sequence[float],
    std: Sequence[float],
    pixel_means_bgr: Sequence[float],
) -> tuple[Tensor, Tensor]:
    """A first conv for RGB input ``(p / 255 - mean) / std`` -> the same layer for BGR input
    ``p - pixel_means_bgr`` (p in 0-255).

    Args:
        weight: (C_out, 3, k, k) bias-free conv weight, input channels R, G, B.
        running_mean: (C_out,) the running mean of the BatchNorm after it.
        mean, std: the weights' RGB normalisation, [0, 1] units.
        pixel_means_bgr: the means our input has had subtracted, B, G, R, 0-255 units.

    Returns:
        (C_out, 3, k, k) weight with input channels B, G, R, each divided by 255 std; (C_out,)
        running mean less the response of the old conv to the constant input our zero maps to,
        ``(m - 255 mean) / (255 std)`` (m: the pixel means in RGB order). Exact wherever the
        kernel does not reach the zero padding.
    """
    if weight.ndim != 4 or weight.shape[1] != 3:
        raise ValueError(f"expected a (C_out, 3, k, k) conv weight, got {tuple(weight.shape)}")
    w = weight.double()
    mu = torch.tensor(mean, dtype=torch.float64)
    sd = torch.tensor(std, dtype=torch.float64)
    means_rgb = torch.tensor(pixel_means_bgr, dtype=torch.float64).flip(0)
    scaled = w / (255.0 * sd)[None, :, None, None]
    zero_input = (means_rgb - 255.0 * mu) / (255.0 * sd)  # (3,) what our 0 is in theirs
    constant = (w.sum(dim=(2, 3)) * zero_input).sum(dim=1)  # (C_out,)
    return (scaled.flip(1).to(weight.dtype),
            (running_mean.double() - constant).to(running_mean.dtype))


def imagenet_backbone_state(arch: str, state: Mapping[str, Tensor], *,
                            pixel_means_bgr: Sequence[float]) -> dict[str, Tensor]:
    """torchvision's ImageNet state dict -> ``arch``'s backbone state dict for adafuse's input
    (BGR, 0-255, ``pixel_means_bgr`` subtracted): `ImageNetSource.convert`, then
    `fold_input_normalisation` on the first conv and its BatchNorm."""
    source = imagenet_source(arch)
    out = source.convert(state)
    norm = f"{source.first_norm}.running_mean"
    if source.first_conv not in out or norm not in out:
        raise AdafuseError(f"torchvision's {source.weights} state dict lacks the first conv "
                           f"or its BatchNorm ({len(state)} tensors given)")
    out[source.first_conv], out[norm] = fold_input_normalisation(
        out[source.first_conv], out[norm], mean=source.mean, std=source.std,
        pixel_means_bgr=pixel_means_bgr)
    return out


def imagenet_cache_file(arch: str) -> Path:
    """The file torchvision reads ``arch``'s ImageNet weights from (and downloads to):
    ``torch.hub.get_dir()/checkpoints/<the URL's file name>``; ``torch.hub.get_dir()`` is
    ``$TORCH_HOME/hub``, by default ``~/.cache/torch/hub``."""
    url = torchvision.models.get_weight(imagenet_source(arch).weights).url
    return Path(torch.hub.get_dir()) / "checkpoints" / Path(urlparse(url).path).name


@contextmanager
def _read_timeout(seconds: float) -> Iterator[None]:
    """Sockets opened inside time out after ``seconds`` without data (urllib's default is to
    wait forever), unless the process has set its own default."""
    before = socket.getdefaulttimeout()
    if before is None:
        socket.setdefaulttimeout(seconds)
    try:
        yield
    finally:
        socket.setdefaulttimeout(before)


def fetch_imagenet_state(arch: str, *, progress: bool = False) -> tuple[dict[str, Tensor], Path]:
    """torchvision's ImageNet state dict for ``arch`` (its names) and the cache file it came
    from, through torchvision's weights API (the cache, else a download into it).

    Raises `ImageNetWeightsUnavailable` saying what was asked, why it failed, which file
    torchvision expects where, and how to train from scratch instead.
    """
    source = imagenet_source(arch)
    weights = torchvision.models.get_weight(source.weights)
    file = imagenet_cache_file(arch)
    try:
        with _read_timeout(DOWNLOAD_TIMEOUT_S):
            state = weights.get_state_dict(progress=progress, check_hash=True,
                                           weights_only=True)
    except Exception as exc:  # urllib, hash, unpickling errors: all mean "not available"
        raise ImageNetWeightsUnavailable(
            f"ImageNet initialisation of {arch} asked for torchvision's {source.weights}, "
            f"which could not be had ({type(exc).__name__}: {exc}). torchvision reads it "
            f"from {file} and, when that file is missing, downloads it there from "
            f"{weights.url}. Without internet access, copy {file.name} from a machine that "
            f"has it into {file.parent} (or point TORCH_HOME at a folder holding "
            f"hub/checkpoints/{file.name}). To train from scratch instead, leave out "
            "--init-weights imagenet."
        ) from exc
    return dict(state), file


def load_imagenet_weights(model: nn.Module, arch: str, *, pixel_means_bgr: Sequence[float],
                          progress: bool = False) -> dict[str, Any]:
    """Initialise ``model.backbone`` (an expert of architecture ``arch`` on 3-channel input)
    from torchvision's ImageNet weights, mapped and folded (`imagenet_backbone_state`); the
    backbone's layers without a counterpart (``reduce``) and the head keep their values.

    Returns a report like `adafuse.engine.checkpoint.load_matching_weights`'s: ``file`` (the
    cache file), ``sha256``, ``source`` (the torchvision weights name and URL), ``loaded``
    and ``kept`` (the expert's tensor names, sorted), and ``backbone_kept`` (the backbone's
    tensors among ``kept``); `format_imagenet_report` makes one line of it. AdafuseError for
    an architecture without a mapping, an input that is not 3-channel, unavailable weights
    (`ImageNetWeightsUnavailable`), or a state dict that does not give every other backbone
    tensor with its shape.
    """
    source = imagenet_source(arch)
    if int(model.in_channels) != 3:
        raise AdafuseError(f"ImageNet weights take 3-channel colour images; this {arch} "
                           f"expert reads {model.in_channels} channels")
    state, file = fetch_imagenet_state(arch, progress=progress)
    mapped = imagenet_backbone_state(arch, state, pixel_means_bgr=pixel_means_bgr)
    ours = model.backbone.state_dict()
    own = {k for k in ours if k.split(".")[0] in source.no_counterpart}
    missing = sorted(set(ours) - own - set(mapped))
    extra = sorted((set(mapped) - set(ours)) | (set(mapped) & own))
    misfit = sorted(k for k in set(mapped) & set(ours) if mapped[k].shape != ours[k].shape)
    if missing or extra or misfit:
        raise AdafuseError(
            f"{file}: torchvision's {source.weights} does not fit the {arch} backbone "
            f"(missing: {', '.join(missing) or 'none'}; unexpected: {', '.join(extra) or 'none'}"
            f"; other shapes: {', '.join(misfit) or 'none'})")
    model.backbone.load_state_dict({**ours, **mapped}, strict=True)
    loaded = sorted(f"backbone.{name}" for name in mapped)
    url = torchvision.models.get_weight(source.weights).url
    return {"file": str(file), "sha256": hashlib.sha256(file.read_bytes()).hexdigest(),
            "source": f"torchvision {source.weights} ({url})", "loaded": loaded,
            "kept": sorted(set(model.state_dict()) - set(loaded)),
            "backbone_kept": sorted(f"backbone.{name}" for name in own)}


def format_imagenet_report(report: Mapping[str, Any]) -> str:
    """One line of a `load_imagenet_weights` report: how many backbone tensors came from
    which file, and which were not loaded (by module), the head's count."""
    kept = report["backbone_kept"]
    modules = sorted({".".join(k.split(".")[:2]) for k in kept})
    head = len(report["kept"]) - len(kept)
    total = len(report["loaded"]) + len(kept)
    return (f"initialised {len(report['loaded'])} of {total} backbone tensors from "
            f"{report['file']}, {report['source']}; not loaded (no ImageNet counterpart, "
            f"from scratch): {', '.join(modules) or 'none'} ({len(kept)} tensors) and the "
            f"head ({head} tensors)")
