"""RoI Align of many windows by separable bilinear weights (`AlignWindowTable`).

Why: torchvision's CPU ``roi_align`` samples every window, channel and bin on its own; for
the ~24k sliding windows of a 320x240 input it takes most of a second per expert and frame.
But ``roi_align(aligned=True)``'s bilinear weights are separable: bin (i, j) of a window on
map M is ``r_i . M . c_j``, where the row weights ``r_i`` (over the map's H' rows) depend only
on the window's y interval and the column weights ``c_j`` (over W' columns) only on its x
interval (the bin's mean over its sample grid factors too). A camera's sliding windows have
few distinct y intervals (~190 at 320x240) and x intervals (~1400), so:

* all windows' pooled maps are one small product per y interval (`pool`), and
* a sum over bins of one map per bin (a linear head's logit: `sum_over_bins`) is two matrix
  products for every pair of a y and an x interval, gathered per window.

Both equal ``roi_align`` up to float32 rounding (the sums are in another order). Boxes are
(R, 4) float ``(x1, y1, x2, y2)`` input pixels; feature maps (C, H', W') of one image.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["AlignWindowTable", "align_axis_weights"]


def align_axis_weights(start: Tensor, end: Tensor, pooled: int, size: int,
                       spatial_scale: float, sampling_ratio: int,
                       dtype: torch.dtype = torch.float32) -> Tensor:
    """(N, pooled, size): for N intervals [start, end] of input pixels along one axis, the
    weight of each feature-map cell in each bin of ``roi_align(aligned=True)``: the mean over
    the bin's ``sampling_ratio`` sample points of their 1-d bilinear weights.

    The sample positions and the border rules are torchvision's CPU kernel's, in ``dtype``
    arithmetic (the kernel computes in the map's dtype): a sample beyond [-1, size]
    contributes nothing, one in [-1, 0] reads cell 0, one at or past cell size-1 reads cell
    size-1 alone."""
    s = torch.tensor(spatial_scale, dtype=dtype)
    roi_start = start.to(dtype) * s - 0.5
    bin_size = ((end.to(dtype) * s - 0.5) - roi_start) / pooled
    p = torch.arange(pooled, dtype=dtype)
    g = torch.arange(sampling_ratio, dtype=dtype) + 0.5
    pos = (roi_start[:, None, None] + p[None, :, None] * bin_size[:, None, None]
           + g[None, None, :] * bin_size[:, None, None] / sampling_ratio)  # (N, pooled, g)
    valid = ((pos >= -1.0) & (pos <= size)).to(dtype)
    pos = pos.clamp(min=0.0)
    low = pos.floor().long()
    at_end = low >= size - 1
    low = torch.where(at_end, torch.full_like(low, size - 1), low)
    high = torch.where(at_end, low, low + 1)
    frac = torch.where(at_end, torch.zeros_like(pos), pos - low.to(dtype))
    weights = torch.zeros((*pos.shape, size), dtype=dtype)
    weights.scatter_add_(-1, low[..., None], ((1.0 - frac) * valid)[..., None])
    weights.scatter_add_(-1, high[..., None], (frac * valid)[..., None])
    return weights.sum(dim=2) / sampling_ratio


@dataclass
class AlignWindowTable:
    """The separable RoI Align weights of a fixed set of windows on a fixed map size.

    Build it once per window tensor and feature-map size (`build`); then `pool` gives every
    window's RoI Align maps and `sum_over_bins` every window's sum over bins of per-bin maps.

    Attributes:
        rows: (Ny, P, H') per distinct y interval, its P bins' row weights.
        cols: (Nx, W', P) per distinct x interval, its P bins' column weights.
        y_index, x_index: (R,) int64, each window's y interval and x interval.
        order: (R,) int64, the windows sorted by y interval (the order `pool` computes in).
        rows_of_windows: (R,) int64, window r's row in `pool`'s output (`order`'s inverse).
        group_sizes: windows per y interval, in `order`.
    """

    rows: Tensor
    cols: Tensor
    y_index: Tensor
    x_index: Tensor
    order: Tensor
    rows_of_windows: Tensor
    group_sizes: list[int]
    pool_size: int
    feature_size: tuple[int, int]
    _window_cols: Tensor | None = None

    @classmethod
    def build(cls, *, boxes: Tensor, feature_size: tuple[int, int], pool_size: int,
              spatial_scale: float, sampling_ratio: int, dtype: torch.dtype = torch.float32
              ) -> AlignWindowTable:
        """Args: boxes (R, 4); feature_size (H', W'); pool_size P; spatial_scale 1 / the
        backbone's stride; sampling_ratio (samples per bin and axis); dtype of the maps."""
        device = boxes.device
        boxes = boxes.detach().cpu().to(dtype)
        h, w = (int(v) for v in feature_size)
        ys, y_index = torch.unique(boxes[:, [1, 3]], dim=0, return_inverse=True)
        xs, x_index = torch.unique(boxes[:, [0, 2]], dim=0, return_inverse=True)
        rows = align_axis_weights(ys[:, 0], ys[:, 1], pool_size, h, spatial_scale,
                                  sampling_ratio, dtype)
        cols = align_axis_weights(xs[:, 0], xs[:, 1], pool_size, w, spatial_scale,
                                  sampling_ratio, dtype)
        order = torch.argsort(y_index, stable=True)
        table = cls(rows=rows, cols=cols.transpose(1, 2).contiguous(), y_index=y_index,
                    x_index=x_index, order=order, rows_of_windows=torch.argsort(order),
                    group_sizes=torch.bincount(y_index, minlength=len(ys)).tolist(),
                    pool_size=pool_size, feature_size=(h, w))
        return table.to(device)

    def to(self, device: torch.device) -> AlignWindowTable:
        for name in ("rows", "cols", "y_index", "x_index", "order", "rows_of_windows"):
            setattr(self, name, getattr(self, name).to(device))
        self._window_cols = None
        return self

    def pool(self, feature_map: Tensor) -> Tensor:
        """(R, C, P, P) RoI Align maps of a (C, H', W') map, in `order` (window r's maps are
        row ``rows_of_windows[r]``): copying them back into window order would cost as much
        as computing them."""
        c, (h, w), p = feature_map.shape[0], self.feature_size, self.pool_size
        if tuple(feature_map.shape[1:]) != (h, w):
            raise ValueError(f"a table for {h}x{w} maps got a {tuple(feature_map.shape)} map")
        # (Ny, C*P, W'): each y interval's bin rows applied to every channel, once.
        per_row = torch.einsum("yih,chw->yciw", self.rows, feature_map).reshape(-1, c * p, w)
        cols = self.cols[self.x_index[self.order]]  # (R, W', P)
        out = torch.empty((len(self.order), c * p, p), dtype=feature_map.dtype,
                          device=feature_map.device)
        # Each y interval's windows in one product (C*P, W') x (W', n*P), several intervals
        # batched with their windows padded to the widest: ~1.7x faster than one broadcast
        # product per interval.
        sizes = torch.tensor(self.group_sizes, device=cols.device)
        starts = torch.cumsum(sizes, 0) - sizes
        widest = max(self.group_sizes, default=0)
        slot = torch.arange(widest, device=cols.device)
        step = max(1, self.BATCH_ELEMENTS // max(1, widest * c * p * p))
        for first in range(0, len(sizes), step):
            n, s0 = sizes[first:first + step], starts[first:first + step]
            valid = slot[None, :] < n[:, None]  # (G, widest)
            index = (s0[:, None] + slot[None, :]).clamp(max=max(len(self.order) - 1, 0))
            g = len(n)
            right = cols[index].permute(0, 2, 1, 3).reshape(g, w, widest * p)
            products = torch.bmm(per_row[first:first + step], right)  # (G, C*P, widest*P)
            products = products.reshape(g, c * p, widest, p).permute(0, 2, 1, 3)
            out[index[valid]] = products[valid]
        return out.reshape(-1, c, p, p)

    def sum_over_bins_channels(self, bin_maps: Tensor) -> Tensor:
        """(R, K): for every window r and channel k, the sum over bins (i, j) of window r's
        RoI Align of ``bin_maps[k, i * P + j]``, ``bin_maps`` (K, P*P, H', W'), in window
        order: K linear functions of the pooled maps (a layer's K outputs) for every window.

        Rows first (one product for all y intervals), then each y interval's windows times its
        (P*W', K) row products: one batched product over the y intervals, their windows
        padded to the largest group (many small products are ~3x slower on a CPU), in slices
        of intervals that keep the padded output near `BATCH_ELEMENTS`."""
        k, (h, w), p = bin_maps.shape[0], self.feature_size, self.pool_size
        # [(i, y), (k, j, x)] = S[k, i * P + j, y, x]
        stacked = bin_maps.reshape(k, p, p, h, w).permute(1, 3, 0, 2, 4).reshape(p * h, -1)
        per_row = (self.rows.reshape(len(self.rows), p * h) @ stacked).reshape(-1, k, p * w)
        cols = self.window_cols()
        sizes = torch.tensor(self.group_sizes, device=cols.device)
        starts = torch.cumsum(sizes, 0) - sizes
        widest = max(self.group_sizes, default=0)
        out = torch.empty((len(self.order), k), dtype=bin_maps.dtype, device=bin_maps.device)
        step = max(1, self.BATCH_ELEMENTS // max(1, widest * k))
        slot = torch.arange(widest, device=cols.device)
        for first in range(0, len(sizes), step):
            n, s0 = sizes[first:first + step], starts[first:first + step]
            valid = slot[None, :] < n[:, None]  # (G, widest)
            index = (s0[:, None] + slot[None, :]).clamp(max=max(len(self.order) - 1, 0))
            products = torch.bmm(cols[index], per_row[first:first + step].transpose(1, 2))
            out[index[valid]] = products[valid]
        return out[self.rows_of_windows]

    # Padded output elements per batched product in `sum_over_bins_channels` (64 MB float32).
    BATCH_ELEMENTS = 1 << 24

    def window_cols(self) -> Tensor:
        """(R, P*W') every window's column weights [(j, x)], in `order` (built on first use
        and kept: ~23 MB for the 24k windows of a 320x240 frame at stride 8)."""
        if self._window_cols is None:
            p, w = self.pool_size, self.feature_size[1]
            cols = self.cols.permute(0, 2, 1).reshape(len(self.cols), p * w)
            self._window_cols = cols[self.x_index[self.order]].contiguous()
        return self._window_cols

    def sum_over_bins(self, bin_maps: Tensor) -> Tensor:
        """(R,) sum over bins (i, j) of window r's RoI Align of ``bin_maps[i * P + j]``,
        ``bin_maps`` (P*P, H', W'), in window order."""
        p, (h, w) = self.pool_size, self.feature_size
        # Rows (i, y) and columns (j, x) of [(i, y), (j, x)] = S_ij[y, x].
        stacked = bin_maps.reshape(p, p, h, w).permute(0, 2, 1, 3).reshape(p * h, p * w)
        rows = self.rows.reshape(len(self.rows), p * h)
        cols = self.cols.permute(2, 1, 0).reshape(p * w, -1)  # [(j, x), interval]
        pairs = (rows @ stacked) @ cols  # (Ny, Nx)
        return pairs[self.y_index, self.x_index]
