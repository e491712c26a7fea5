"""GoogLeNet-xxs backbone: Inception v1 (Caffe ``bvlc_googlenet``) cut after inception 4a.

These are the layers before the first auxiliary classifier ("softmax0")::

    conv 7x7/64 stride 2 pad 3 -> ReLU -> max pool 3/2 -> LRN(5)
    conv 1x1/64 -> ReLU -> conv 3x3/192 pad 1 -> ReLU -> LRN(5) -> max pool 3/2
    inception 3a (64 | 96->128 | 16->32 | pool->32 = 256)
    inception 3b (128 | 128->192 | 32->96 | pool->64 = 480)
    max pool 3/2
    inception 4a (192 | 96->208 | 16->48 | pool->64 = 512)

Pooling rounds sizes up as Caffe does (``ceil_mode=True``). Overall stride 2*2*2*2 = 16; an
input of 480 x 640 gives a 30 x 40 map. The 5x5 branch really is 5x5 (torchvision's GoogLeNet
uses 3x3 there; the Caffe model the paper used does not).

`GoogLeNetXXSBNBackbone` is the same network with batch normalisation after every convolution
(conv without bias -> BN -> ReLU, as torchvision's GoogLeNet builds its layers) and without
the stem's two LRN layers, which normalisation replaces: the default recipe's variant, as
CifarNet-BN is CifarNet's. It also ends in the head's 1x1/128 conv (``reduce``), applied to
the whole map before RoI pooling instead of to each pooled region; see there why.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .cifarnet import CIFARNET_STRIDE

__all__ = [
    "GOOGLENET_XXS_BN_STRIDES",
    "GOOGLENET_XXS_STRIDE",
    "ConvReLU",
    "GoogLeNetXXSBNBackbone",
    "GoogLeNetXXSBackbone",
    "Inception",
]

# torchvision's GoogLeNet uses eps 0.001 (the TensorFlow value its weights were trained with).
BN_EPS = 0.001

GOOGLENET_XXS_STRIDE = CIFARNET_STRIDE
# The strides GoogLeNetXXSBNBackbone can be built with.
GOOGLENET_XXS_BN_STRIDES = (16, 8)


class ConvReLU(nn.Sequential):
    """Conv2d -> [BatchNorm2d] -> ReLU -> Dropout(relu_dropout) (identity at p = 0; used in
    training stage 2). With ``batch_norm`` the convolution has no bias (BN's shift is one)."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        stride: int = 1,
        padding: int = 0,
        relu_dropout: float = 0.0,
        batch_norm: bool = False,
    ) -> None:
        conv = nn.Conv2d(in_channels, out_channels, kernel_size, stride=stride,
                         padding=padding, bias=not batch_norm)
        norm = [nn.BatchNorm2d(out_channels, eps=BN_EPS)] if batch_norm else []
        super().__init__(conv, *norm, nn.ReLU(inplace=True), nn.Dropout(relu_dropout))


class Inception(nn.Module):
    """Inception v1 module: (B, in, H, W) -> (B, c1 + c3 + c5 + pool_proj, H, W).

    Branches: 1x1 | 1x1 (c3_reduce) -> 3x3 | 1x1 (c5_reduce) -> 5x5 | max pool 3/1 -> 1x1,
    concatenated along channels in that order, as in Caffe.
    """

    def __init__(
        self,
        in_channels: int,
        c1: int,
        c3_reduce: int,
        c3: int,
        c5_reduce: int,
        c5: int,
        pool_proj: int,
        relu_dropout: float = 0.0,
        batch_norm: bool = False,
    ) -> None:
        super().__init__()
        kw = {"relu_dropout": relu_dropout, "batch_norm": batch_norm}
        self.branch1 = ConvReLU(in_channels, c1, 1, **kw)
        self.branch3 = nn.Sequential(
            ConvReLU(in_channels, c3_reduce, 1, **kw),
            ConvReLU(c3_reduce, c3, 3, padding=1, **kw),
        )
        self.branch5 = nn.Sequential(
            ConvReLU(in_channels, c5_reduce, 1, **kw),
            ConvReLU(c5_reduce, c5, 5, padding=2, **kw),
        )
        self.branch_pool = nn.Sequential(
            nn.MaxPool2d(3, stride=1, padding=1, ceil_mode=True),
            ConvReLU(in_channels, pool_proj, 1, **kw),
        )
        self.out_channels = c1 + c3 + c5 + pool_proj

    def forward(self, x: Tensor) -> Tensor:
        return torch.cat(
            (self.branch1(x), self.branch3(x), self.branch5(x), self.branch_pool(x)), dim=1
        )


class GoogLeNetXXSBackbone(nn.Module):
    """GoogLeNet-xxs: (B, in_channels, H, W) -> (B, 512, ~H/16, ~W/16) (inception 4a output).

    Args:
        in_channels: input channels (3, or 6 for RGB + jet-depth channel fusion).
        lrn_size, lrn_alpha, lrn_beta: LRN of the stem; Caffe GoogLeNet uses (5, 1e-4, 0.75),
            across channels (PyTorch's `nn.LocalResponseNorm` matches Caffe's formula).
        relu_dropout: dropout probability after every ReLU (0 = identity; stage 2 sets 0.1).

    Attributes:
        out_channels: 512.
        stride: 16.
    """

    out_channels = 512
    stride = GOOGLENET_XXS_STRIDE

    def __init__(
        self,
        in_channels: int = 3,
        lrn_size: int = 5,
        lrn_alpha: float = 1e-4,
        lrn_beta: float = 0.75,
        relu_dropout: float = 0.0,
    ) -> None:
        super().__init__()
        if in_channels < 1:
            raise ValueError(f"in_channels must be positive, got {in_channels}")
        p = relu_dropout
        self.in_channels = in_channels
        self.conv1 = ConvReLU(in_channels, 64, 7, stride=2, padding=3, relu_dropout=p)
        self.pool1 = nn.MaxPool2d(3, stride=2, ceil_mode=True)
        self.norm1 = nn.LocalResponseNorm(lrn_size, alpha=lrn_alpha, beta=lrn_beta, k=1.0)
        self.conv2_reduce = ConvReLU(64, 64, 1, relu_dropout=p)
        self.conv2 = ConvReLU(64, 192, 3, padding=1, relu_dropout=p)
        self.norm2 = nn.LocalResponseNorm(lrn_size, alpha=lrn_alpha, beta=lrn_beta, k=1.0)
        self.pool2 = nn.MaxPool2d(3, stride=2, ceil_mode=True)
        self.inception3a = Inception(192, 64, 96, 128, 16, 32, 32, relu_dropout=p)
        self.inception3b = Inception(256, 128, 128, 192, 32, 96, 64, relu_dropout=p)
        self.pool3 = nn.MaxPool2d(3, stride=2, ceil_mode=True)
        self.inception4a = Inception(480, 192, 96, 208, 16, 48, 64, relu_dropout=p)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                # Caffe's "xavier" filler: U(-a, a), a = sqrt(3 / fan_in); bias 0.2 as in
                # bvlc_googlenet, which keeps ReLUs alive at the start of training.
                nn.init.kaiming_uniform_(m.weight, nonlinearity="linear")
                nn.init.constant_(m.bias, 0.2)

    def forward(self, x: Tensor) -> Tensor:
        """(B, in_channels, H, W) float -> (B, 512, H', W') with H' ~= H/16."""
        x = self.norm1(self.pool1(self.conv1(x)))
        x = self.pool2(self.norm2(self.conv2(self.conv2_reduce(x))))
        x = self.inception3b(self.inception3a(x))
        return self.inception4a(self.pool3(x))


class GoogLeNetXXSBNBackbone(nn.Module):
    """GoogLeNet-xxs with batch normalisation: (B, in_channels, H, W) -> (B, 128, ~H/s, ~W/s)
    at stride s = 16 or 8.

    The layers of `GoogLeNetXXSBackbone` (the same names, kernels and widths, the 5x5 branch
    5x5), each convolution followed by BN (eps 0.001); no LRN. Normalised layers train from
    scratch at AdamW's learning rates without Caffe's bias 0.2 trick, and BN makes the input
    scale irrelevant. Module names follow the paper variant's, so that a mapping from
    torchvision's ImageNet GoogLeNet (whose layers are conv -> BN -> ReLU too) is one table.

    Then ``reduce``, the paper head's conv 1x1/128 (+ BN) + ReLU, on the whole inception-4a map
    rather than on each region's pooled maps. Why: on a map it costs what it costs on ~300
    cells instead of 36 cells of each of ~24k windows, and the head's FC 1024 then reads RoI
    Align maps of a fixed map, a linear function of it, which `FastRCNNHead` evaluates for all
    windows at once through separable tables (the same numbers, ~20x fewer multiply-adds).
    The gate reads the same (128, 6, 6) maps per region as the paper's.

    ``stride=8`` drops the max pool before inception 4a (``pool3`` becomes the identity; no
    weight changes, so ImageNet weights map the same way), as CifarNet-BN is CifarNet with one
    pooling less: at the default recipe's half-scale frames a 48 px person spans three cells
    of a stride-16 map, six at stride 8 (`GOOGLENET_XXS_BN_STRIDES`).

    Args:
        in_channels: input channels.
        relu_dropout: dropout after every ReLU (stage 2 sets 0.1).
        stride: 16 (the paper's layers) or 8.

    Attributes:
        out_channels: 128.
        stride: 16 or 8.
    """

    out_channels = 128

    def __init__(self, in_channels: int = 3, relu_dropout: float = 0.0,
                 stride: int = GOOGLENET_XXS_STRIDE) -> None:
        super().__init__()
        if in_channels < 1:
            raise ValueError(f"in_channels must be positive, got {in_channels}")
        if stride not in GOOGLENET_XXS_BN_STRIDES:
            raise ValueError(f"stride must be one of {GOOGLENET_XXS_BN_STRIDES}, got {stride}")
        self.stride = stride
        kw = {"relu_dropout": relu_dropout, "batch_norm": True}
        self.in_channels = in_channels
        self.conv1 = ConvReLU(in_channels, 64, 7, stride=2, padding=3, **kw)
        self.pool1 = nn.MaxPool2d(3, stride=2, ceil_mode=True)
        self.conv2_reduce = ConvReLU(64, 64, 1, **kw)
        self.conv2 = ConvReLU(64, 192, 3, padding=1, **kw)
        self.pool2 = nn.MaxPool2d(3, stride=2, ceil_mode=True)
        self.inception3a = Inception(192, 64, 96, 128, 16, 32, 32, **kw)
        self.inception3b = Inception(256, 128, 128, 192, 32, 96, 64, **kw)
        self.pool3 = (nn.MaxPool2d(3, stride=2, ceil_mode=True) if stride == 16
                      else nn.Identity())
        self.inception4a = Inception(480, 192, 96, 208, 16, 48, 64, **kw)
        self.reduce = ConvReLU(512, 128, 1, **kw)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_in", nonlinearity="relu")

    def forward(self, x: Tensor) -> Tensor:
        """(B, in_channels, H, W) float -> (B, 128, H', W') with H' ~= H / stride."""
        x = self.pool1(self.conv1(x))
        x = self.pool2(self.conv2(self.conv2_reduce(x)))
        x = self.inception3b(self.inception3a(x))
        return self.reduce(self.inception4a(self.pool3(x)))
