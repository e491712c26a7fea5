"""ResNet-18 backbone cut at stride 16: torchvision's ``resnet18`` up to ``layer3``, then a
1x1/128 conv (``reduce``).

Layers (He et al. 2016, torchvision's build: every conv bias-free, then BatchNorm eps 1e-5)::

    conv 7x7/64 stride 2 pad 3 -> BN -> ReLU -> max pool 3/2 pad 1      (stride 4)
    layer1: 2 basic blocks, 64 channels                                  (stride 4)
    layer2: 2 basic blocks, 128 channels, the first with stride 2        (stride 8)
    layer3: 2 basic blocks, 256 channels, the first with stride 2        (stride 16)
    reduce: conv 1x1/128 (bias-free) -> BN -> ReLU                       (stride 16)

``layer4`` (stride 32) and the classifier are left out: a detector's 6x6 RoI grid needs the
finer map, and Faster R-CNN's ResNet "C4" backbones are cut at the same place. Each stride-2
layer rounds up (pad 1), so an H x W input gives a ceil(H/16) x ceil(W/16) map
(240 x 320 -> 15 x 20; 97 x 131 -> 7 x 9).

The submodules up to layer3 are torchvision's own, built by
``torchvision.models.resnet18(weights=None)`` and kept under the same names (``conv1``,
``bn1``, ``layer1.0.conv1``, ...), so that its ImageNet state dict loads by name
(`adafuse.models.imagenet`). ``reduce`` is `GoogLeNetXXSBNBackbone`'s last layer (the
GoogLeNet-xxs head's 1x1/128 conv, moved before RoI pooling): the two experts then share the
head, the gate reads the same (128, 6, 6) maps per region, and `FastRCNNHead` computes the
hidden FC on the whole map for all windows at once (its separable path). It has no
counterpart in torchvision's ResNet-18, so ImageNet initialisation leaves it at its seeded
initialisation.
"""

from __future__ import annotations

import torchvision
from torch import Tensor, nn

from .googlenet_xxs import ConvReLU

__all__ = ["RESNET18_STRIDE", "ResNet18Backbone"]

RESNET18_STRIDE = 16


class ResNet18Backbone(nn.Module):
    """ResNet-18 conv1 .. layer3, then ``reduce``: (B, in_channels, H, W) -> (B, 128,
    ceil(H/16), ceil(W/16)).

    Args:
        in_channels: input channels; 3 keeps torchvision's conv1, another count replaces it
            with a conv of the same shape otherwise, initialised as torchvision initialises it
            (Kaiming normal, fan out).
        relu_dropout: dropout after the stem's ReLU and after every residual block (whose last
            op is a ReLU): torchvision's blocks hold no dropout, and stage 2 sets 0.1 after
            every expert ReLU it can reach (`FastRCNNExpert.set_dropout`); ``reduce`` has its
            own dropout after its ReLU.

    Attributes:
        out_channels: 128.
        stride: 16.
    """

    out_channels = 128
    stride = RESNET18_STRIDE

    def __init__(self, in_channels: int = 3, relu_dropout: float = 0.0) -> None:
        super().__init__()
        if in_channels < 1:
            raise ValueError(f"in_channels must be positive, got {in_channels}")
        self.in_channels = in_channels
        # torchvision's whole network is built and its layer4 and fc dropped, so that structure
        # and initialisation (Kaiming normal convs, BN weight 1, bias 0) stay exactly its own.
        net = torchvision.models.resnet18(weights=None)
        if in_channels != 3:
            net.conv1 = nn.Conv2d(in_channels, 64, 7, stride=2, padding=3, bias=False)
            nn.init.kaiming_normal_(net.conv1.weight, mode="fan_out", nonlinearity="relu")
        self.conv1 = net.conv1
        self.bn1 = net.bn1
        self.relu = net.relu
        self.maxpool = net.maxpool
        self.layer1 = net.layer1
        self.layer2 = net.layer2
        self.layer3 = net.layer3
        # One parameter-free module applied at every place (set_dropout finds it once).
        self.dropout = nn.Dropout(relu_dropout)
        # Initialised as GoogLeNetXXSBNBackbone initialises its convs, reduce included.
        self.reduce = ConvReLU(256, 128, 1, relu_dropout=relu_dropout, batch_norm=True)
        nn.init.kaiming_normal_(self.reduce[0].weight, mode="fan_in", nonlinearity="relu")

    def forward(self, x: Tensor) -> Tensor:
        """(B, in_channels, H, W) float -> (B, 128, ceil(H/16), ceil(W/16))."""
        x = self.maxpool(self.dropout(self.relu(self.bn1(self.conv1(x)))))
        for layer in (self.layer1, self.layer2, self.layer3):
            for block in layer:
                x = self.dropout(block(x))
        return self.reduce(x)
