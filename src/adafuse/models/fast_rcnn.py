"""Fast R-CNN region head: RoI pooling, per-region layers, class scores and box deltas.

Pooling (`POOLINGS`): ``"max"`` is Fast R-CNN's quantised RoI max pooling
(`torchvision.ops.roi_pool`, the paper's); ``"align"`` is Mask R-CNN's RoI Align
(`torchvision.ops.roi_align`, bilinear samples at exact box coordinates, half-pixel aligned,
2x2 samples per bin averaged), which does not round boxes onto the feature grid.

Region boxes are (R_i, 4) float ``(x1, y1, x2, y2)`` pixels of the network input, one tensor
per image. Class index 0 is background, 1 is person; box deltas are class specific, laid out
``[bg dx, dy, dw, dh, person dx, dy, dw, dh]`` (8 outputs for 2 classes) and encoded with
`adafuse.ops.boxes.BoxCoder`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn
from torchvision.ops import roi_align, roi_pool

from adafuse.ops.align_table import AlignWindowTable

__all__ = ["POOLINGS", "FastRCNNHead", "HeadOutput"]

POOLINGS = ("max", "align")
# RoI Align's bilinear samples per bin side (Mask R-CNN's and torchvision's detection models').
ALIGN_SAMPLING_RATIO = 2


@dataclass
class HeadOutput:
    """Per-region outputs of `FastRCNNHead` (R = regions of all images, in image order).

    Attributes:
        features: (R, C, P, P) the maps the gating network reads: the RoI-pooled maps, or the
            1x1-conv maps after pooling when the head has ``conv_channels``; with
            ``feature_rows`` set, (U, C, P, P) maps of the U distinct RoIs (max pooling) or
            the R regions' maps in another order (RoI Align) instead.
        class_logits: (R, num_classes).
        box_deltas: (R, 4 * num_classes).
        feature_rows: (R,) int64 or None: region r's maps are ``features[feature_rows[r]]``
            (kept unexpanded or unpermuted: copying 24k regions' maps costs about as much as
            pooling them).
    """

    features: Tensor
    class_logits: Tensor
    box_deltas: Tensor
    feature_rows: Tensor | None = None


class FastRCNNHead(nn.Module):
    """RoI pool -> [conv 1x1 + ReLU] -> (FC + ReLU + dropout)* -> class / box layers.

    Args:
        in_channels: channels of the backbone's feature map.
        spatial_scale: feature-map pixels per input pixel, i.e. 1 / backbone stride (1/16).
        pool_size: RoI pooling output size (6 -> 6x6 bins).
        conv_channels: channels of the 1x1 conv after pooling (GoogLeNet-xxs: 128), or None.
        fc_dims: sizes of the hidden fully connected layers (GoogLeNet-xxs: (1024,); CifarNet:
            none, the class and box layers read the pooled maps directly).
        fc_dropout: dropout after each hidden FC layer's ReLU, or on the flattened features
            when there is no hidden layer (0.7 GoogLeNet-xxs, as its auxiliary classifier;
            0.5 CifarNet, Fast R-CNN's usual value).
        relu_dropout: dropout after the 1x1 conv's ReLU (0 = identity; stage 2 sets 0.1).
        num_classes: 2 (background, person).
        pooling: ``"max"`` (RoI max pooling) or ``"align"`` (RoI Align); see `POOLINGS`.
    """

    def __init__(
        self,
        in_channels: int,
        spatial_scale: float = 1.0 / 16,
        pool_size: int = 6,
        conv_channels: int | None = None,
        fc_dims: Sequence[int] = (1024,),
        fc_dropout: float = 0.5,
        relu_dropout: float = 0.0,
        num_classes: int = 2,
        pooling: str = "max",
    ) -> None:
        super().__init__()
        if spatial_scale <= 0 or pool_size < 1 or num_classes < 2 or pooling not in POOLINGS:
            raise ValueError(
                f"bad head settings: spatial_scale={spatial_scale}, pool_size={pool_size}, "
                f"num_classes={num_classes}, pooling={pooling!r} (one of {POOLINGS})"
            )
        self.pooling = pooling
        self.in_channels = in_channels
        self.spatial_scale = float(spatial_scale)
        # Per-window bookkeeping kept across frames: kind -> (box tensors, key, result).
        self._memo: dict[str, tuple[list, Any, Any]] = {}
        self.pool_size = int(pool_size)
        self.num_classes = int(num_classes)
        if conv_channels is not None:
            self.conv: nn.Module = nn.Sequential(
                nn.Conv2d(in_channels, conv_channels, 1),
                nn.ReLU(inplace=True),
                nn.Dropout(relu_dropout),
            )
            self.feature_channels = int(conv_channels)
        else:
            self.conv = nn.Identity()
            self.feature_channels = int(in_channels)
        layers: list[nn.Module] = [nn.Flatten()]
        width = self.feature_channels * self.pool_size * self.pool_size
        for dim in fc_dims:
            layers += [nn.Linear(width, dim), nn.ReLU(inplace=True), nn.Dropout(fc_dropout)]
            width = dim
        if not fc_dims:
            # With no hidden FC layer (CifarNet: pool -> FC), dropout acts on the output
            # layers' input, which is what "dropout in the fully connected layers" leaves.
            layers.append(nn.Dropout(fc_dropout))
        self.fc = nn.Sequential(*layers)
        self.cls_score = nn.Linear(width, num_classes)
        self.bbox_pred = nn.Linear(width, 4 * num_classes)
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d | nn.Linear):
                nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
                nn.init.zeros_(m.bias)
        # Fast R-CNN's output initialisation: near-uniform class scores and near-zero deltas
        # (i.e. boxes start as the proposals).
        nn.init.normal_(self.cls_score.weight, std=0.01)
        nn.init.normal_(self.bbox_pred.weight, std=0.001)
        nn.init.zeros_(self.cls_score.bias)
        nn.init.zeros_(self.bbox_pred.bias)

    @property
    def feature_shape(self) -> tuple[int, int, int]:
        """(C, P, P) of `HeadOutput.features` per region."""
        return (self.feature_channels, self.pool_size, self.pool_size)

    def pool(self, feature_map: Tensor, boxes: Sequence[Tensor]) -> Tensor:
        """RoI pooling (``pooling``): (B, C, H', W') and B tensors (R_i, 4) -> (sum R_i, C, P,
        P)."""
        # Pool in float32: half precision cannot represent every pixel coordinate of a 640 px
        # image (bfloat16 rounds 257..512 to even numbers), and the CPU kernel has no bfloat16.
        fmap = feature_map if feature_map.dtype == torch.float64 else feature_map.float()
        rois = [b.to(dtype=fmap.dtype, device=fmap.device) for b in boxes]
        if self.pooling == "align":
            pooled = roi_align(fmap, rois, self.pool_size, self.spatial_scale,
                               sampling_ratio=ALIGN_SAMPLING_RATIO, aligned=True)
        else:
            pooled = roi_pool(fmap, rois, self.pool_size, self.spatial_scale)
        return pooled.to(feature_map.dtype)

    def forward(self, feature_map: Tensor, boxes: Sequence[Tensor]) -> HeadOutput:
        """Score the regions ``boxes`` (one (R_i, 4) tensor per image) on ``feature_map``."""
        if len(boxes) != feature_map.shape[0]:
            raise ValueError(
                f"got {len(boxes)} box tensors for a batch of {feature_map.shape[0]} images"
            )
        if not self.training and sum(len(b) for b in boxes) > self.DEDUP_MIN_REGIONS:
            # Only max pooling rounds boxes onto the grid, so only its windows coincide;
            # RoI Align's windows share their rows and columns instead.
            if self.pooling == "max":
                return self._forward_distinct(feature_map, boxes)
            return self._forward_separable(feature_map, boxes)
        features = self.conv(self.pool(feature_map, boxes))
        hidden = self.fc(features)
        return HeadOutput(
            features=features,
            class_logits=self.cls_score(hidden),
            box_deltas=self.bbox_pred(hidden),
        )

    # Dense sliding windows map onto few distinct feature-map cells (24k windows of a 320x240
    # image are 3k distinct RoIs at 1/16; 36k of a 640x480 image 10k), and RoI max pooling is
    # the CPU's bottleneck; below this many regions deduplicating does not pay.
    DEDUP_MIN_REGIONS = 2048

    def quantized_rois(self, boxes: Sequence[Tensor]) -> Tensor:
        """(sum R_i, 5) int64: image index and the box corners rounded onto the feature map
        exactly as `torchvision.ops.roi_pool` rounds them (half away from zero of
        ``coordinate * spatial_scale`` in float32), so that equal rows pool identically."""
        rows = []
        scale = torch.tensor(self.spatial_scale, dtype=torch.float32)
        for i, b in enumerate(boxes):
            v = b.detach().to(torch.float32) * scale.to(b.device)
            q = torch.where(v.abs() - v.abs().floor() >= 0.5, v.abs().ceil(), v.abs().floor())
            q = (q * v.sign()).to(torch.int64)
            rows.append(torch.cat([torch.full_like(q[:, :1], i), q], dim=1))
        return torch.cat(rows)

    def distinct_rois(self, boxes: Sequence[Tensor]) -> tuple[Tensor, Tensor]:
        """(U, 5) int64 distinct `quantized_rois` rows (sorted) and the (R,) row of each box.

        Memoised on the box tensors themselves (identity and in-place version): evaluation
        passes the same window tensor for every frame of a size."""
        return self._memoised("distinct", boxes, None, lambda: self._distinct_rois(boxes))

    def _memoised(self, kind: str, boxes: Sequence[Tensor], key: Any,
                  compute: Callable[[], Any]) -> Any:
        """``compute()``, kept for the same box tensors (identity and in-place version) and
        ``key``; one entry per kind."""
        if any(b.is_inference() for b in boxes):  # inference tensors have no version
            return compute()
        stamp = [(b, b._version) for b in boxes]
        memo = self._memo.get(kind)
        if memo is not None and memo[1] == key and len(memo[0]) == len(stamp) and all(
                a is b and va == vb for (a, va), (b, vb) in zip(memo[0], stamp, strict=True)):
            return memo[2]
        result = compute()
        self._memo[kind] = (stamp, key, result)
        return result

    def _distinct_rois(self, boxes: Sequence[Tensor]) -> tuple[Tensor, Tensor]:
        keys = self.quantized_rois(boxes)
        if keys.numel() and (keys.min() < 0 or keys[:, 1:].max() >= 1 << 12):
            distinct, inverse = torch.unique(keys, dim=0, return_inverse=True)
        else:
            # One int64 per row (12 bits per corner) sorts in the same order as the rows and
            # makes the unique ~20x faster than torch.unique(dim=0).
            packed = keys[:, 0]
            for c in range(1, 5):
                packed = (packed << 12) | keys[:, c]
            distinct_packed, inverse = torch.unique(packed, return_inverse=True)
            distinct = torch.stack([(distinct_packed >> (12 * (4 - c))) & 0xFFF if c else
                                    distinct_packed >> 48 for c in range(5)], dim=1)
        return distinct, inverse

    def _forward_distinct(self, feature_map: Tensor, boxes: Sequence[Tensor]) -> HeadOutput:
        """`forward` in eval mode computed once per distinct quantized RoI: the same numbers
        (pooling and every later layer see identical inputs), several times faster."""
        distinct, inverse = self.distinct_rois(boxes)
        # Boxes that round back to exactly those cells (q / scale * scale == q up to rounding).
        reps = distinct[:, 1:].to(torch.float32) / self.spatial_scale
        per_image = [reps[distinct[:, 0] == i] for i in range(len(boxes))]
        # torch.unique sorts rows, so rows of image i are contiguous and in image order.
        return self._outputs_of_rows(self.pool(feature_map, per_image), inverse)

    def _outputs_of_rows(self, maps: Tensor, rows: Tensor) -> HeadOutput:
        """The layers after pooling on (U, C, P, P) ``maps``, region r's being row rows[r]."""
        features = self.conv(maps)
        hidden = self.fc(features)
        return HeadOutput(
            features=features,
            class_logits=self.cls_score(hidden)[rows],
            box_deltas=self.bbox_pred(hidden)[rows],
            feature_rows=rows,
        )

    def _forward_separable(self, feature_map: Tensor, boxes: Sequence[Tensor]) -> HeadOutput:
        """`forward` in eval mode for RoI Align on many windows: every window's maps from the
        separable bilinear weights of `adafuse.ops.align_table.AlignWindowTable` (built once
        per window tensor and map size), ~2x faster than ``roi_align``, the same up to float32
        rounding. The maps stay in the table's order (``feature_rows``)."""
        fmap = feature_map if feature_map.dtype == torch.float64 else feature_map.float()
        tables = self._align_tables(fmap, boxes)
        pooled = [t.pool(fmap[i]) for i, t in enumerate(tables)]
        offsets = [0]
        for t in tables[:-1]:
            offsets.append(offsets[-1] + len(t.order))
        rows = torch.cat([t.rows_of_windows + o for t, o in zip(tables, offsets, strict=True)])
        # One image (evaluation's case) needs no copy of its maps.
        maps = (pooled[0] if len(pooled) == 1 else torch.cat(pooled)).to(feature_map.dtype)
        hidden_layer = self._hidden_layer_on_maps()
        if hidden_layer is None:
            return self._outputs_of_rows(maps, rows)
        hidden = self._hidden_of_windows(hidden_layer, fmap, tables).to(feature_map.dtype)
        return HeadOutput(features=maps, class_logits=self.cls_score(hidden),
                          box_deltas=self.bbox_pred(hidden), feature_rows=rows)

    def _align_tables(self, fmap: Tensor, boxes: Sequence[Tensor]) -> list[AlignWindowTable]:
        """One `AlignWindowTable` per image, kept for the same box tensors and map size."""

        def build() -> list[AlignWindowTable]:
            return [AlignWindowTable.build(boxes=b.to(fmap.device), feature_size=size,
                                           pool_size=self.pool_size,
                                           spatial_scale=self.spatial_scale,
                                           sampling_ratio=ALIGN_SAMPLING_RATIO,
                                           dtype=fmap.dtype) for b in boxes]

        size = tuple(fmap.shape[-2:])
        return self._memoised("align", boxes, (size, fmap.dtype), build)

    def _hidden_of_windows(self, layer: nn.Linear, fmap: Tensor,
                           tables: Sequence[AlignWindowTable]) -> Tensor:
        """(sum R_i, K) the hidden layer's ReLU outputs of every window, in window order,
        from per-bin maps summed over each window's bins (no pooled maps)."""
        return torch.relu(torch.cat([
            t.sum_over_bins_channels(self._bin_maps(layer, fmap[i:i + 1]))
            for i, t in enumerate(tables)]) + layer.bias.to(fmap.dtype))

    @property
    def scores_without_maps(self) -> bool:
        """Whether `window_scores` applies: RoI Align read by one hidden FC layer
        (GoogLeNet-xxs-BN-Align, ResNet-18-Align), so every window's outputs need no pooled
        maps."""
        return self.pooling == "align" and self._hidden_layer_on_maps() is not None

    @torch.no_grad()
    def window_scores(self, feature_map: Tensor, boxes: Sequence[Tensor]
                      ) -> tuple[Tensor, Tensor]:
        """Eval-mode class logits (R, num_classes) and box deltas (R, 4 * num_classes) of every
        box, in box order, without pooling any region's maps: what `forward` gives on many
        windows, for a head with `scores_without_maps`. The pooled maps (R x C x P x P floats,
        440 MB for GoogLeNet-xxs-BN's 24k windows at 320x240) are what costs most there; a
        caller that needs maps for a few of the windows pools those alone."""
        if not self.scores_without_maps:
            raise ValueError(f"window_scores needs RoI Align read by one hidden FC layer; this "
                             f"head has {self._layers_after_pooling()}")
        if len(boxes) != feature_map.shape[0]:
            raise ValueError(f"got {len(boxes)} box tensors for a batch of "
                             f"{feature_map.shape[0]} images")
        if self.training:
            raise ValueError("window_scores gives eval-mode outputs (no dropout); call "
                             "eval() on the head first")
        fmap = feature_map if feature_map.dtype == torch.float64 else feature_map.float()
        hidden_layer = self._hidden_layer_on_maps()
        hidden = self._hidden_of_windows(hidden_layer, fmap, self._align_tables(fmap, boxes))
        hidden = hidden.to(feature_map.dtype)
        return self.cls_score(hidden), self.bbox_pred(hidden)

    def _hidden_layer_on_maps(self) -> nn.Linear | None:
        """The hidden FC layer when it reads the pooled maps directly (no 1x1 conv after
        pooling, one hidden layer: flatten -> FC -> ReLU -> dropout), else None.

        Such a layer's pre-activations are linear in the feature map, so RoI Align and the
        layer swap: a 1x1 convolution of the map into K*P*P per-bin maps, then each window's
        sum over its bins (`AlignWindowTable.sum_over_bins_channels`): per window P*W'*K
        multiply-adds instead of C*P*P*K (GoogLeNet-xxs-BN at 320x240: 120 vs 4608 per
        output)."""
        layers = list(self.fc)
        if (not isinstance(self.conv, nn.Identity) or len(layers) != 4
                or not isinstance(layers[1], nn.Linear) or not isinstance(layers[2], nn.ReLU)):
            return None
        return layers[1]

    def _layers_after_pooling(self) -> str:
        """What follows pooling, in words (for errors)."""
        hidden = sum(isinstance(m, nn.Linear) for m in self.fc)
        conv = "" if isinstance(self.conv, nn.Identity) else "a 1x1 conv, then "
        pooling = {"max": "RoI max pooling", "align": "RoI Align"}[self.pooling]
        return f"{pooling}, then {conv}{hidden} hidden FC layer(s)"

    def _bin_maps(self, layer: nn.Linear, feature_map: Tensor) -> Tensor:
        """(K, P*P, H', W'): for each of the layer's K outputs and each bin (i, j), the 1x1
        convolution of a (1, C, H', W') map with the layer's weights of that bin."""
        c, p, _ = self.feature_shape
        k = layer.out_features
        filters = (layer.weight.detach().to(feature_map.dtype).reshape(k, c, p * p)
                   .permute(0, 2, 1).reshape(k * p * p, c, 1, 1))
        maps = nn.functional.conv2d(feature_map, filters)[0]
        return maps.reshape(k, p * p, *feature_map.shape[-2:])

    def set_dropout(self, relu_p: float | None = None, fc_p: float | None = None) -> None:
        """Change dropout probabilities in place (None leaves a kind unchanged)."""
        if relu_p is not None and isinstance(self.conv, nn.Sequential):
            for m in self.conv.modules():
                if isinstance(m, nn.Dropout):
                    m.p = float(relu_p)
        if fc_p is not None:
            for m in self.fc.modules():
                if isinstance(m, nn.Dropout):
                    m.p = float(fc_p)
