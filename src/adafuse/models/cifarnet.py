"""CifarNet backbone (the paper's baseline expert, reference ``rgb-cifarnet`` prototxt).

Layers, as METHOD.md states them (Caffe pooling rounds output sizes up -> ``ceil_mode=True``)::

    conv 5x5/32 stride 2 pad 2 -> max pool 3/2 -> ReLU -> LRN(3)
    conv 5x5/32 stride 2 pad 2 -> ReLU -> avg pool 3/2 -> LRN(3)
    conv 5x5/64 stride 1 pad 2 -> ReLU

Overall stride: 2 (conv1) * 2 (pool1) * 2 (conv2) * 2 (pool2) * 1 (conv3) = 16, so the stated
RoI pooling scale 1/16 is consistent with the layers. The feature map is ``H/16`` when H is a
multiple of 16 (480 -> 30, 640 -> 40) and ``ceil(H/16)`` or one more otherwise (see
`CifarNetBackbone.output_size`); the pixel at feature (i, j) is centred near input (16 i, 16 j).
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["CIFARNET_STRIDE", "CifarNetBNBackbone", "CifarNetBackbone", "WithinChannelLRN"]

CIFARNET_STRIDE = 16
LrnRegion = Literal["within_channel", "across_channels"]


class WithinChannelLRN(nn.Module):
    """Caffe's ``LRN`` with ``norm_region: WITHIN_CHANNEL``.

    ``y = x / (k + alpha / n**2 * sum_{n x n window} x**2) ** beta`` over a spatial window of each
    channel (zero padded). PyTorch only has the across-channel variant. Shape is preserved:
    (B, C, H, W) -> (B, C, H, W).
    """

    def __init__(
        self, size: int = 3, alpha: float = 5e-5, beta: float = 0.75, k: float = 1.0
    ) -> None:
        super().__init__()
        if size < 1 or size % 2 == 0:
            raise ValueError(f"LRN size must be a positive odd number, got {size}")
        self.size = size
        self.alpha = alpha
        self.beta = beta
        self.k = k

    def forward(self, x: Tensor) -> Tensor:
        # avg_pool with count_include_pad divides by n**2 even at the border, as Caffe does.
        mean_sq = F.avg_pool2d(
            x * x, self.size, stride=1, padding=self.size // 2, count_include_pad=True
        )
        return x / (self.k + self.alpha * mean_sq).pow(self.beta)

    def extra_repr(self) -> str:
        return f"size={self.size}, alpha={self.alpha}, beta={self.beta}, k={self.k}"


def _lrn(region: LrnRegion, size: int, alpha: float, beta: float) -> nn.Module:
    if region == "within_channel":
        return WithinChannelLRN(size, alpha=alpha, beta=beta)
    if region == "across_channels":
        # PyTorch divides alpha by size like Caffe's ACROSS_CHANNELS.
        return nn.LocalResponseNorm(size, alpha=alpha, beta=beta, k=1.0)
    raise ValueError(f"lrn_region must be 'within_channel' or 'across_channels', got {region!r}")


class CifarNetBackbone(nn.Module):
    """CifarNet convolutional layers: (B, in_channels, H, W) -> (B, 64, ~H/16, ~W/16).

    Args:
        in_channels: input channels (3 for RGB / jet depth / flow image, 6 for channel fusion).
        lrn_size: LRN window (3 in the reference).
        lrn_alpha, lrn_beta: LRN parameters; default to Caffe's CIFAR-10 "full" model
            (5e-5, 0.75), from which CifarNet derives.
        lrn_region: ``"within_channel"`` (Caffe CIFAR-10 full model: spatial normalisation) or
            ``"across_channels"``.
        relu_dropout: dropout probability after every ReLU. 0 (identity) for the expert's own
            training; the second training stage sets it (0.1 in the release) as augmentation
            for the gate, see `FastRCNNExpert.set_dropout`.
        input_std: typical standard deviation of the input values. The convolutions get He
            initialisation, conv1's divided by ``input_std``, so that activations (and the
            initial class scores) start at unit scale. The default 64 fits the Caffe convention
            this project follows: mean-subtracted pixel values in 0-255 units (Caffe's CIFAR-10
            model does the same with a 100x smaller conv1 std). Pass 1.0 for unit-variance
            inputs.

    Attributes:
        out_channels: 64.
        stride: 16.
    """

    out_channels = 64
    stride = CIFARNET_STRIDE

    def __init__(
        self,
        in_channels: int = 3,
        lrn_size: int = 3,
        lrn_alpha: float = 5e-5,
        lrn_beta: float = 0.75,
        lrn_region: LrnRegion = "within_channel",
        relu_dropout: float = 0.0,
        input_std: float = 64.0,
    ) -> None:
        super().__init__()
        if in_channels < 1:
            raise ValueError(f"in_channels must be positive, got {in_channels}")
        if input_std <= 0:
            raise ValueError(f"input_std must be positive, got {input_std}")
        self.in_channels = in_channels
        self.conv1 = nn.Conv2d(in_channels, 32, 5, stride=2, padding=2)
        self.pool1 = nn.MaxPool2d(3, stride=2, ceil_mode=True)
        self.relu1 = nn.ReLU(inplace=True)
        self.drop1 = nn.Dropout(relu_dropout)
        self.norm1 = _lrn(lrn_region, lrn_size, lrn_alpha, lrn_beta)
        self.conv2 = nn.Conv2d(32, 32, 5, stride=2, padding=2)
        self.relu2 = nn.ReLU(inplace=True)
        self.drop2 = nn.Dropout(relu_dropout)
        self.pool2 = nn.AvgPool2d(3, stride=2, ceil_mode=True)
        self.norm2 = _lrn(lrn_region, lrn_size, lrn_alpha, lrn_beta)
        self.conv3 = nn.Conv2d(32, 64, 5, stride=1, padding=2)
        self.relu3 = nn.ReLU(inplace=True)
        self.drop3 = nn.Dropout(relu_dropout)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                # He init (trained from scratch with ReLUs) rather than Caffe's fixed Gaussian
                # stds, which need the CIFAR solver's exact schedule to get going.
                nn.init.kaiming_normal_(m.weight, mode="fan_in", nonlinearity="relu")
                nn.init.zeros_(m.bias)
        with torch.no_grad():
            self.conv1.weight /= input_std

    def forward(self, x: Tensor) -> Tensor:
        """(B, in_channels, H, W) float -> (B, 64, H', W') with H' ~= H/16."""
        x = self.norm1(self.drop1(self.relu1(self.pool1(self.conv1(x)))))
        x = self.norm2(self.pool2(self.drop2(self.relu2(self.conv2(x)))))
        return self.drop3(self.relu3(self.conv3(x)))

    @staticmethod
    def output_size(height: int, width: int) -> tuple[int, int]:
        """Feature-map size for an input of (height, width), by the layers' size formulas."""

        def conv(n: int, k: int, s: int, p: int) -> int:
            return (n + 2 * p - k) // s + 1

        def pool(n: int) -> int:
            return -(-(n - 3) // 2) + 1  # ceil((n - 3) / 2) + 1

        def f(n: int) -> int:
            return conv(pool(conv(pool(conv(n, 5, 2, 2)), 5, 2, 2)), 5, 1, 2)

        return f(height), f(width)


class CifarNetBNBackbone(nn.Module):
    """A CifarNet-sized backbone for training from scratch on a CPU budget: batch
    normalisation after every convolution and an overall stride of 8 (one pooling less).

    (B, in_channels, H, W) -> (B, 64, ~H/8, ~W/8)::

        conv 5x5/32 stride 2 pad 2 -> BN -> ReLU -> max pool 3/2
        conv 5x5/64 stride 2 pad 2 -> BN -> ReLU
        conv 3x3/64 stride 1 pad 1 -> BN -> ReLU

    Why these changes (measured in docs/results.md, "Expert recipes"): normalised layers train
    at a large learning rate without the paper's per-layer learning-rate factors, and a stride-8
    map puts two feature cells across a 48 px person where stride 16 has one.
    Args as `CifarNetBackbone` (``relu_dropout``: dropout after every ReLU, stage 2 sets it).
    Batch normalisation also makes the input scale irrelevant, so there is no ``input_std``.

    Attributes:
        out_channels: 64.
        stride: 8.
    """

    out_channels = 64
    stride = 8

    def __init__(self, in_channels: int = 3, relu_dropout: float = 0.0) -> None:
        super().__init__()
        if in_channels < 1:
            raise ValueError(f"in_channels must be positive, got {in_channels}")
        self.in_channels = in_channels

        def block(c_in: int, c_out: int, k: int, s: int) -> list[nn.Module]:
            return [nn.Conv2d(c_in, c_out, k, stride=s, padding=k // 2, bias=False),
                    nn.BatchNorm2d(c_out), nn.ReLU(inplace=True), nn.Dropout(relu_dropout)]

        self.layers = nn.Sequential(
            *block(in_channels, 32, 5, 2), nn.MaxPool2d(3, stride=2, ceil_mode=True),
            *block(32, 64, 5, 2), *block(64, 64, 3, 1))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_in", nonlinearity="relu")

    def forward(self, x: Tensor) -> Tensor:
        """(B, in_channels, H, W) float -> (B, 64, H', W') with H' ~= H/8."""
        return self.layers(x)

    @staticmethod
    def output_size(height: int, width: int) -> tuple[int, int]:
        """Feature-map size for an input of (height, width), by the layers' size formulas."""

        def f(n: int) -> int:
            n = (n + 4 - 5) // 2 + 1  # conv1
            n = -(-(n - 3) // 2) + 1  # max pool, ceil mode
            return (n + 4 - 5) // 2 + 1  # conv2 (conv3 keeps the size)

        return f(height), f(width)
