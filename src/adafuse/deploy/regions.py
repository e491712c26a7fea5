"""Exact RoI max pooling by table look-up, and a linear pre-filter for CifarNet heads.

Why: torchvision's CPU ``roi_pool`` loops over every region, channel and bin; for the ~35.8k
sliding windows of a 640x480 frame it takes about 0.65 s per expert on 2 threads, 95% of the
detector's time. Two facts make the same numbers much cheaper:

1. A bin of ``roi_pool`` is the maximum over a rectangle of feature cells, and the rectangles
   depend only on the proposals and the feature-map size, which are fixed for a camera. The
   maximum over every ``a x b`` rectangle of the map is one ``max_pool2d`` with kernel
   ``(a, b)`` and stride 1, and a frame needs only a few distinct sizes (about 20). So the
   pooled features are rows of a small table of sliding maxima, gathered by precomputed
   indices: the same values as ``roi_pool``, bit for bit (a maximum is exact), when the bin
   rectangles are computed with the kernel's own float32 arithmetic, as `RoIPoolPlan` does.
2. A CifarNet expert's class layer reads the pooled maps directly (no hidden layer), so the
   person-vs-background logit difference of a region is a sum over its 36 bins of
   ``w_bin . table_row``: project the table once onto the 36 bin weight vectors (a
   (rows, C) x (C, 36) matrix product) and every region's logit is a sum of 36 looked-up
   numbers. Regions whose logit is clearly below the score threshold cannot be detections
   (nor enter MoDE's gate, see `adafuse.engine.fused_eval`), so only the few others get the
   exact head; the filter keeps a margin far above float32 rounding, so it never drops a
   region the exact head would keep.
3. The same holds for RoI Align experts (`adafuse.detector.tables.AlignPrefilter`, used by
   `adafuse.detector.RegionPipeline`, the evaluation's and the detector's path for them).

Boxes are (R, 4) float32 ``(x1, y1, x2, y2)`` input pixels; feature maps (1, C, H', W').
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from adafuse.detector.tables import AlignPrefilter, head_is_linear
from adafuse.models.fast_rcnn import FastRCNNHead

__all__ = ["AlignPrefilter", "FlatHeads", "LinearPrefilter", "RoIPoolPlan",
           "bins_last_weight", "head_is_linear"]

# (AlignPrefilter and head_is_linear live with the evaluation's region path, which both
# the evaluation and `adafuse.Detector` run; imported here for the max-pooling path.)


def _round_half_away(x: np.ndarray) -> np.ndarray:
    """C's ``round`` (half away from zero) of float32 values, as int64. ``np.round`` rounds
    half to even, and ``floor(x + 0.5)`` in float32 can round up at 0.49999997."""
    x64 = x.astype(np.float64)  # exact for float32 inputs; x + 0.5 is then exact too
    return (np.sign(x64) * np.floor(np.abs(x64) + 0.5)).astype(np.int64)


def _bin_edges(start: np.ndarray, end: np.ndarray, pooled: int, limit: int
               ) -> tuple[np.ndarray, np.ndarray]:
    """(R, pooled) bin starts and ends along one axis, clipped to [0, limit], exactly as
    torchvision's CPU kernel computes them (float32 bin size, floor / ceil)."""
    length = np.maximum(end - start + 1, 1).astype(np.float32)
    bin_size = length / np.float32(pooled)  # float32 division, like static_cast<T>
    p = np.arange(pooled, dtype=np.float32)
    lo = np.floor(p[None, :] * bin_size[:, None]).astype(np.int64)
    hi = np.ceil((p[None, :] + np.float32(1)) * bin_size[:, None]).astype(np.int64)
    lo = np.clip(lo + start[:, None], 0, limit)
    hi = np.clip(hi + start[:, None], 0, limit)
    return lo, hi


class RoIPoolPlan:
    """The bins of ``roi_pool(feature_map, [boxes], pool_size, spatial_scale)`` as look-ups.

    Built once per (proposals, feature-map size); `pool` then gives exactly what ``roi_pool``
    gives for any feature map of that size. Boxes whose corners round to the same feature
    cells pool identically, so the plan keeps one entry per distinct rounded box (10k of the
    35.8k windows of a 640x480 frame) and ``inverse`` maps each box to its entry.

    Args:
        boxes: (R, 4) float32 (x1, y1, x2, y2) input pixels.
        feature_size: (H', W') of the feature map.
        pool_size: P (6).
        spatial_scale: feature cells per input pixel (1/16).

    Attributes:
        num_distinct: U, the distinct rounded boxes.
        inverse: (R,) int64, the distinct entry of every box.
        first: (U,) int64, the first box of every distinct entry (a representative).
        sizes: the distinct nonempty bin sizes (a, b), rows x columns of cells.
        index: (U, P*P) int64 row of each bin in the table `table` builds (empty bins point
            at a final all-zero row, as ``roi_pool`` defines an empty bin to be 0).
        bin_index: (U, P*P) int64 element (row, bin) of a (table_rows, P*P) matrix.
    """

    def __init__(self, *, boxes: Tensor, feature_size: tuple[int, int], pool_size: int,
                 spatial_scale: float) -> None:
        h, w = int(feature_size[0]), int(feature_size[1])
        self.feature_size = (h, w)
        self.pool_size = int(pool_size)
        self.num_regions = int(boxes.shape[0])
        b = boxes.detach().to(torch.float32).cpu().numpy().reshape(-1, 4)
        s = np.float32(spatial_scale)
        corners = np.stack([_round_half_away(b[:, k] * s) for k in range(4)], axis=1)
        distinct, first, inverse = np.unique(corners, axis=0, return_index=True,
                                             return_inverse=True)
        self.num_distinct = int(distinct.shape[0])
        self.inverse = torch.from_numpy(inverse.reshape(-1).astype(np.int64))
        self.first = torch.from_numpy(first.astype(np.int64))
        x1, y1, x2, y2 = (distinct[:, k] for k in range(4))
        hs, he = _bin_edges(y1, y2, self.pool_size, h)  # (U, P) rows
        ws, we = _bin_edges(x1, x2, self.pool_size, w)  # (U, P) columns
        # Every bin (u, ph, pw): rows hs[u, ph]:he[u, ph], columns ws[u, pw]:we[u, pw].
        top = np.repeat(hs, self.pool_size, axis=1)
        a = np.repeat(he - hs, self.pool_size, axis=1)
        left = np.tile(ws, (1, self.pool_size))
        bw = np.tile(we - ws, (1, self.pool_size))
        empty = (a <= 0) | (bw <= 0)
        sizes = sorted({(int(i), int(j)) for i, j in zip(a[~empty], bw[~empty], strict=True)})
        self.sizes = tuple(sizes)
        offsets, base = {}, 0
        for i, j in sizes:
            offsets[(i, j)] = base
            base += (h - i + 1) * (w - j + 1)
        self.table_rows = base + 1  # + the zero row
        index = np.full(a.shape, base, dtype=np.int64)
        for (i, j), off in offsets.items():
            m = (a == i) & (bw == j)
            index[m] = off + top[m] * (w - j + 1) + left[m]
        self.index = torch.from_numpy(index)
        q = self.pool_size * self.pool_size
        # Element (table row, bin) of a (table_rows, P*P) matrix, for `LinearPrefilter`.
        self.bin_index = self.index * q + torch.arange(q)

    def to(self, device: torch.device) -> RoIPoolPlan:
        """Move the index tensors to ``device`` (in place; returns self)."""
        self.index = self.index.to(device)
        self.bin_index = self.bin_index.to(device)
        self.inverse = self.inverse.to(device)
        self.first = self.first.to(device)
        return self

    def table(self, feature_map: Tensor) -> Tensor:
        """(table_rows, C) float32: every needed sliding maximum of the (1, C, H', W') map,
        one row per (size, position), then a zero row.

        Built from running maxima of shifted slices in (H', W', C) layout: ``max_pool2d``
        with stride 1 is ~100x slower for these small maps, and this layout makes the rows
        the table's rows without a transpose."""
        if feature_map.ndim != 4 or feature_map.shape[0] != 1:
            raise ValueError(f"expected a (1, C, H', W') feature map, got "
                             f"{tuple(feature_map.shape)}")
        if tuple(feature_map.shape[-2:]) != self.feature_size:
            raise ValueError(f"plan is for feature maps {self.feature_size}, got "
                             f"{tuple(feature_map.shape[-2:])}")
        x = feature_map[0].float().permute(1, 2, 0).contiguous()  # (H', W', C)
        if x.device.type != "cpu":
            return self._table(x, torch.maximum, torch.empty)
        # On the CPU the ~35 small element-wise maxima run single-threaded in numpy: torch
        # spreads each over its threads, and the synchronisation costs more than the work.
        out = self._table(x.numpy(), np.maximum, np.empty)
        return torch.from_numpy(out)

    def _table(self, x, maximum, empty):
        """`table` for an (H', W', C) array ``x`` of either library."""
        h, w, c = x.shape
        table = empty((self.table_rows, c), dtype=x.dtype)
        table[-1] = 0
        by_height: dict[int, list[int]] = {}
        for i, j in self.sizes:
            by_height.setdefault(i, []).append(j)
        offset = 0
        rows_max, a_done = x, 1  # maximum over a_done rows: (H' - a_done + 1, W', C)
        for i in sorted(by_height):
            while a_done < i:
                rows_max = maximum(rows_max[:-1], x[a_done:])
                a_done += 1
            cols_max, b_done = rows_max, 1
            for j in sorted(by_height[i]):
                while b_done < j:
                    cols_max = maximum(cols_max[:, :-1], rows_max[:, b_done:])
                    b_done += 1
                n = (h - i + 1) * (w - j + 1)
                table[offset:offset + n] = cols_max.reshape(n, c)
                offset += n
        return table

    def pool(self, table: Tensor, rows: Tensor | None = None) -> Tensor:
        """Pooled features (U', C, P, P) of all distinct boxes or of the distinct boxes
        ``rows`` (indices), from a `table` of this plan; box r's maps are those of entry
        ``inverse[r]``, equal to what ``roi_pool`` gives for box r."""
        r, p = (self.num_distinct if rows is None else rows.shape[0]), self.pool_size
        return self.gather(table, rows).view(r, p, p, -1).permute(0, 3, 1, 2).contiguous()

    def gather(self, table: Tensor, rows: Tensor | None = None) -> Tensor:
        """Pooled features in bins-first layout: (U', P*P*C), bin (ph, pw) then channel (the
        layout the table gives without a copy; `bins_last_weight` adapts a layer to it)."""
        index = self.index if rows is None else self.index[rows]
        return table.index_select(0, index.reshape(-1)).view(index.shape[0], -1)


@dataclass
class LinearPrefilter:
    """Per-region person-minus-background logits of a linear head from a pooling table.

    Args:
        weight: (C, P*P) the class layer's person row minus its background row, reshaped to
            (C, P, P) bins and flattened over bins.
        bias: the bias difference.
    """

    weight: Tensor
    bias: float

    @classmethod
    def from_head(cls, head: FastRCNNHead, person: int = 1) -> LinearPrefilter:
        if not head_is_linear(head):
            raise ValueError("the pre-filter needs a head whose class layer reads the pooled "
                             "maps directly (CifarNet)")
        w = head.cls_score.weight.detach().float()
        b = head.cls_score.bias.detach().float()
        c, p, _ = head.feature_shape
        diff = (w[person] - w[1 - person]).reshape(c, p * p)
        return cls(weight=diff.contiguous(), bias=float(b[person] - b[1 - person]))

    def logits(self, plan: RoIPoolPlan, table: Tensor) -> Tensor:
        """(U,) float32 logit differences of the plan's distinct boxes. The summation order
        differs from the head's, so they match its logits to float32 rounding (~1e-5)."""
        proj = table @ self.weight  # (rows, P*P): each table row seen through each bin
        # embedding_bag sums the 36 looked-up numbers per box, ~3x faster than indexing.
        return (F.embedding_bag(plan.bin_index, proj.reshape(-1, 1), mode="sum")[:, 0]
                + self.bias)



def bins_last_weight(weight: Tensor, channels: int, pool: int) -> Tensor:
    """A linear layer's (K, C*P*P) weight, reading flattened (C, P, P) maps, reordered to read
    `RoIPoolPlan.gather`'s (P*P*C) layout: the same products, summed in another order."""
    k = weight.shape[0]
    return weight.detach().reshape(k, channels, pool * pool).permute(0, 2, 1).reshape(k, -1)


class FlatHeads:
    """The CifarNet heads and gate on bins-first pooled features (`RoIPoolPlan.gather`).

    A CifarNet head is two linear layers on the flattened pooled maps, and the CifarNet gate
    (and the late-fusion head) starts with one linear layer on the experts' concatenated
    maps. Reordering those weights once lets every expert's features stay in the gathered
    layout: no transposed copy per region, no concatenation, no multiplication by the
    presence mask (a missing expert's block of the gate's first layer is skipped, which is
    what multiplying its features by zero does). Each expert's class, box and gate-block
    rows are stacked into one matrix, so its features are read once. A gate with frame context
    adds each present expert's context block of its first layer once per frame. Everything
    after (the softmax, the gate's later layers, the mixture) is the original modules and
    functions.

    Args:
        experts: the experts (all `head_is_linear`).
        fusion_head: the gate or late-fusion head (see `applies`), or None (average fusion,
            a single expert).
    """

    def __init__(self, *, experts: list[nn.Module], fusion_head: nn.Module | None) -> None:
        c, p, _ = experts[0].head.feature_shape
        self.num_classes = experts[0].head.num_classes
        block = c * p * p
        first = fusion_head.layers[1] if fusion_head is not None else None
        self.hidden = 0 if first is None else int(first.out_features)
        self.weight, self.bias = [], []
        for k, e in enumerate(experts):
            rows = [e.head.cls_score.weight, e.head.bbox_pred.weight]
            bias = [e.head.cls_score.bias, e.head.bbox_pred.bias]
            if first is not None:
                rows.append(first.weight[:, k * block:(k + 1) * block])
                bias.append(torch.zeros(self.hidden))  # the gate's bias is added once
            self.weight.append(bins_last_weight(torch.cat(rows), c, p).contiguous())
            self.bias.append(torch.cat([b.detach() for b in bias]))
        self.gate_bias = None if first is None else first.bias.detach()
        # The frame-context columns follow the M region blocks (CifarNetGate's layout).
        start = len(experts) * block
        self.context_weight = ([first.weight[:, start + k * c:start + (k + 1) * c].detach()
                                for k in range(len(experts))]
                               if getattr(fusion_head, "frame_context", False) else None)
        self.gate_rest = None if fusion_head is None else nn.Sequential(
            *list(fusion_head.layers)[2:])

    @staticmethod
    def applies(experts: list[nn.Module], fusion_head: nn.Module | None) -> bool:
        """Whether the experts' heads are linear and the fusion head starts with
        flatten -> linear (CifarNet gate, late fusion) or is absent."""
        if not all(head_is_linear(e.head) for e in experts):
            return False
        if fusion_head is None:
            return True
        if getattr(fusion_head, "expert_scores", False):
            return False  # its first layer also reads the experts' outputs, not maps alone
        layers = getattr(fusion_head, "layers", None)
        return (isinstance(layers, nn.Sequential) and len(layers) >= 2
                and isinstance(layers[0], nn.Flatten) and isinstance(layers[1], nn.Linear))

    def to(self, device: torch.device) -> FlatHeads:
        self.weight = [w.to(device) for w in self.weight]
        if self.context_weight is not None:
            self.context_weight = [w.to(device) for w in self.context_weight]
        self.bias = [b.to(device) for b in self.bias]
        if self.gate_bias is not None:
            self.gate_bias = self.gate_bias.to(device)
        return self

    def run(self, k: int, features: Tensor) -> tuple[Tensor, Tensor, Tensor | None]:
        """Expert k on (N, P*P*C) features: class logits (N, K), box deltas (N, 4K) and its
        block's term of the fusion head's first layer (N, hidden) (None without one)."""
        out = torch.addmm(self.bias[k], features, self.weight[k].t())
        k_cls = self.num_classes
        gate = out[:, 5 * k_cls:] if self.hidden else None
        return out[:, :k_cls], out[:, k_cls:5 * k_cls], gate

    def fusion_logits(self, terms: list[Tensor], context: dict[int, Tensor] | None = None
                      ) -> Tensor:
        """The fusion head's output (N, M or classes) from the present experts' first-layer
        terms (`run`); a missing expert contributes nothing (its maps are zeros). A gate with
        frame context also needs ``context`` {expert k: its (1, C) frame features}, present
        experts only."""
        hidden = terms[0]
        for t in terms[1:]:
            hidden = hidden + t
        bias = self.gate_bias
        if self.context_weight is not None:
            if context is None:
                raise ValueError("this gate reads the experts' frame context; pass context")
            for k, f in context.items():
                bias = bias + f @ self.context_weight[k].t()
        return self.gate_rest(hidden + bias)
