"""Fast R-CNN region sampling for training: label proposals and draw a minibatch of regions.

Boxes are (N, 4) float ``(x1, y1, x2, y2)`` pixels. Labels: 1 = person, 0 = background.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor
from torchvision.ops import box_iou

from .boxes import BoxCoder

__all__ = ["RegionSampler", "SampledRegions", "label_regions", "sample_regions", "IGNORE",
           "BACKGROUND", "PERSON"]

BACKGROUND = 0
PERSON = 1
# Label for regions that are neither foreground nor background; they are never sampled.
IGNORE = -1


@dataclass
class SampledRegions:
    """The regions drawn from one image.

    Attributes:
        boxes: (S, 4) float32 region boxes, (x1, y1, x2, y2) pixels (proposals and, in training,
            ground-truth boxes), foreground regions first.
        labels: (S,) int64, 1 person / 0 background.
        matched_gt_boxes: (S, 4) float32, the labelled ground-truth box of highest IoU with each
            region (meaningful for foreground regions; background regions get their best match
            too, or zeros in an image without labelled people).
        regression_targets: (S, 4) float32 ``BoxCoder.encode(boxes, matched_gt_boxes)``; zeros
            for background regions (the loss ignores them).
        max_iou: (S,) float32, each region's IoU with its matched ground truth.
    """

    boxes: Tensor
    labels: Tensor
    matched_gt_boxes: Tensor
    regression_targets: Tensor
    max_iou: Tensor

    @property
    def num_foreground(self) -> int:
        return int((self.labels == PERSON).sum())

    def __len__(self) -> int:
        return int(self.labels.shape[0])


def label_regions(
    boxes: Tensor,
    gt_boxes: Tensor,
    ignored_gt_boxes: Tensor | None = None,
    fg_iou_threshold: float = 0.6,
    bg_iou_high: float = 0.4,
    bg_iou_low: float = 0.0,
    ignore_iou_threshold: float = 0.4,
) -> tuple[Tensor, Tensor, Tensor]:
    """Label every region as person (1), background (0) or excluded (-1).

    Rules (Fast R-CNN thresholds from the release):

    * foreground: IoU >= ``fg_iou_threshold`` with some labelled person. This holds even if the
      region also overlaps an ignored person: it does cover a real one well.
    * background: max IoU with labelled people in ``[bg_iou_low, bg_iou_high)`` *and* IoU below
      ``ignore_iou_threshold`` with every ignored person.
    * everything else is excluded (-1): the gap between the thresholds, and any non-foreground
      region that overlaps an ignored person at IoU >= ``ignore_iou_threshold``.

    Why 0.4 (the background bound) for ignored people rather than the foreground threshold: a
    region at IoU 0.5 with an ignored person would be excluded by the gap rule if that person
    were labelled, so excluding everything that would not be clean background relative to the
    ignored person is exactly "treat them as neither person nor background" (the
    no-reward-no-penalty policy of the evaluation).

    Args:
        boxes: (N, 4) regions.
        gt_boxes: (M, 4) labelled people (M may be 0).
        ignored_gt_boxes: (K, 4) people to ignore (e.g. partially visible), or None.

    Returns:
        labels (N,) int64 in {-1, 0, 1}, matched ground-truth boxes (N, 4) float32 (zeros when
        M == 0) and the max IoU with labelled people (N,) float32.
    """
    n = boxes.shape[0]
    boxes = boxes.to(torch.float32)
    if gt_boxes.numel() > 0:
        gt = gt_boxes.to(torch.float32).reshape(-1, 4)
        iou = box_iou(boxes, gt)
        max_iou, argmax = iou.max(dim=1)
        matched = gt[argmax]
    else:
        max_iou = torch.zeros(n, dtype=torch.float32, device=boxes.device)
        matched = torch.zeros((n, 4), dtype=torch.float32, device=boxes.device)
    labels = torch.full((n,), IGNORE, dtype=torch.int64, device=boxes.device)
    labels[(max_iou >= bg_iou_low) & (max_iou < bg_iou_high)] = BACKGROUND
    if ignored_gt_boxes is not None and ignored_gt_boxes.numel() > 0:
        ign = ignored_gt_boxes.to(torch.float32).reshape(-1, 4)
        near_ignored = box_iou(boxes, ign).max(dim=1).values >= ignore_iou_threshold
        labels[near_ignored] = IGNORE
    labels[max_iou >= fg_iou_threshold] = PERSON
    return labels, matched, max_iou


class RegionSampler:
    """Draw Fast R-CNN training regions from one image's proposals.

    Fast R-CNN release settings: 128 regions per batch of 2 images (64 per image), at most 25%
    foreground (16 per image); if an image has fewer foreground regions the rest is filled with
    background, and if it has too few background regions too, fewer than 64 are returned (as in
    Fast R-CNN, sampling is without replacement).

    Hard negatives (beyond the release): with ``hard_negative_fraction > 0`` and a ``score_fn``
    passed to the call, that fraction of the background regions are the highest-scoring of
    ``hard_negative_pool`` background regions drawn at random; the rest are drawn uniformly from
    the remaining background. Dense sliding windows are mostly small (their count grows as
    1/height**2), so uniform draws are mostly small, easy windows; the detector's false
    positives are the rare background windows that look like people, which this shows it.

    Args:
        regions_per_image: regions drawn per image.
        fg_fraction: largest fraction of foreground regions (rounded to the nearest count).
        fg_iou_threshold, bg_iou_high, bg_iou_low, ignore_iou_threshold: see `label_regions`.
        add_gt_boxes: add the labelled ground-truth boxes to the proposals (training), which
            guarantees foreground regions in every image with people.
        hard_negative_fraction: fraction of the background regions chosen by score (0: all
            uniform, as in the release).
        hard_negative_pool: random background regions scored to find the hard ones.
        box_coder: encodes the regression targets.
    """

    def __init__(
        self,
        regions_per_image: int = 64,
        fg_fraction: float = 0.25,
        fg_iou_threshold: float = 0.6,
        bg_iou_high: float = 0.4,
        bg_iou_low: float = 0.0,
        ignore_iou_threshold: float = 0.4,
        add_gt_boxes: bool = True,
        hard_negative_fraction: float = 0.0,
        hard_negative_pool: int = 512,
        box_coder: BoxCoder | None = None,
    ) -> None:
        if regions_per_image <= 0:
            raise ValueError(f"regions_per_image must be positive, got {regions_per_image}")
        if not 0.0 <= fg_fraction <= 1.0:
            raise ValueError(f"fg_fraction must be in [0, 1], got {fg_fraction}")
        if not bg_iou_low <= bg_iou_high <= fg_iou_threshold:
            raise ValueError(
                "need bg_iou_low <= bg_iou_high <= fg_iou_threshold, got "
                f"{bg_iou_low}, {bg_iou_high}, {fg_iou_threshold}"
            )
        if not 0.0 <= hard_negative_fraction <= 1.0:
            raise ValueError(
                f"hard_negative_fraction must be in [0, 1], got {hard_negative_fraction}"
            )
        if hard_negative_pool < 1:
            raise ValueError(f"hard_negative_pool must be positive, got {hard_negative_pool}")
        self.regions_per_image = int(regions_per_image)
        self.fg_fraction = float(fg_fraction)
        self.fg_iou_threshold = float(fg_iou_threshold)
        self.bg_iou_high = float(bg_iou_high)
        self.bg_iou_low = float(bg_iou_low)
        self.ignore_iou_threshold = float(ignore_iou_threshold)
        self.add_gt_boxes = bool(add_gt_boxes)
        self.hard_negative_fraction = float(hard_negative_fraction)
        self.hard_negative_pool = int(hard_negative_pool)
        self.box_coder = box_coder if box_coder is not None else BoxCoder()

    @property
    def max_foreground(self) -> int:
        return int(round(self.fg_fraction * self.regions_per_image))

    def __call__(
        self,
        proposals: Tensor,
        gt_boxes: Tensor,
        ignored_gt_boxes: Tensor | None = None,
        generator: torch.Generator | None = None,
        score_fn: Callable[[Tensor], Tensor] | None = None,
        proposal_scores: Tensor | None = None,
    ) -> SampledRegions:
        """Sample regions for one image.

        Args:
            proposals: (N, 4) region proposals.
            gt_boxes: (M, 4) labelled people, M >= 0.
            ignored_gt_boxes: (K, 4) people that must be neither foreground nor background.
            generator: source of randomness; equal generator states give equal samples.
            score_fn: maps (K, 4) boxes to (K,) person scores (higher = more person-like) for
                hard-negative selection; None draws all background uniformly.
            proposal_scores: instead of ``score_fn``, (N,) scores of the proposals computed
                beforehand (stage 2 from cached expert maps).
        """
        if score_fn is not None and proposal_scores is not None:
            raise ValueError("pass score_fn or proposal_scores, not both")
        if proposal_scores is not None:
            if proposal_scores.shape != (proposals.reshape(-1, 4).shape[0],):
                raise ValueError(f"proposal_scores {tuple(proposal_scores.shape)} do not match "
                                 f"{proposals.reshape(-1, 4).shape[0]} proposals")
            known = proposal_scores.detach().reshape(-1)
        boxes = proposals.to(torch.float32).reshape(-1, 4)
        gt = gt_boxes.to(torch.float32).reshape(-1, 4)
        # A degenerate (zero-area) box has undefined IoU and an infinite log-size target.
        gt = gt[(gt[:, 2] > gt[:, 0]) & (gt[:, 3] > gt[:, 1])]
        if self.add_gt_boxes and gt.shape[0] > 0:
            boxes = torch.cat((boxes, gt.to(boxes.device)))
        labels, matched, max_iou = label_regions(
            boxes,
            gt,
            ignored_gt_boxes,
            fg_iou_threshold=self.fg_iou_threshold,
            bg_iou_high=self.bg_iou_high,
            bg_iou_low=self.bg_iou_low,
            ignore_iou_threshold=self.ignore_iou_threshold,
        )
        fg_idx = torch.nonzero(labels == PERSON).flatten()
        bg_idx = torch.nonzero(labels == BACKGROUND).flatten()
        n_fg = min(self.max_foreground, int(fg_idx.numel()))
        n_bg = min(self.regions_per_image - n_fg, int(bg_idx.numel()))
        fg_idx = _choose(fg_idx, n_fg, generator)
        scored = score_fn is not None or proposal_scores is not None
        n_hard = int(round(self.hard_negative_fraction * n_bg)) if scored else 0
        if n_hard > 0:
            pool = _choose(bg_idx, self.hard_negative_pool, generator)
            # Background never includes the appended ground-truth boxes (IoU 1 with a
            # person), so a pool index is a proposal's.
            scores = (known[pool.to(known.device)] if proposal_scores is not None
                      else score_fn(boxes[pool])).detach().reshape(-1)
            hard = pool[torch.argsort(scores.to(pool.device), descending=True)[:n_hard]]
            rest = bg_idx[~torch.isin(bg_idx, hard)]
            bg_idx = torch.cat((hard, _choose(rest, n_bg - hard.numel(), generator)))
        else:
            bg_idx = _choose(bg_idx, n_bg, generator)
        keep = torch.cat((fg_idx, bg_idx))
        out_boxes = boxes[keep]
        out_labels = labels[keep]
        out_matched = matched[keep]
        targets = torch.zeros_like(out_boxes)
        if n_fg > 0:
            targets[:n_fg] = self.box_coder.encode(out_boxes[:n_fg], out_matched[:n_fg])
        return SampledRegions(
            boxes=out_boxes,
            labels=out_labels,
            matched_gt_boxes=out_matched,
            regression_targets=targets,
            max_iou=max_iou[keep],
        )


def sample_regions(
    sampler: RegionSampler,
    proposals: Callable[[tuple[int, int]], Tensor],
    boxes: Sequence[Tensor],
    ignore: Sequence[Tensor],
    sizes: Sequence[tuple[int, int]],
    *,
    generator: torch.Generator | None,
    score_fn: Callable[[int, Tensor], Tensor] | None = None,
    window_scores: Sequence[Tensor | None] | None = None,
) -> Iterator[SampledRegions]:
    """The regions of each image of a batch, in image order: ``sampler`` on the sliding
    windows of its size, its labelled people as ground truth and its ignored people excluded.

    Args:
        proposals: image size (H, W) -> (N, 4) windows.
        boxes: per image (P_i, 4) people boxes, (x1, y1, x2, y2) pixels; ignore: (P_i,) bool.
        sizes: per image its unpadded (H, W).
        score_fn: (image index, (K, 4) boxes) -> (K,) person scores, for hard negatives.
        window_scores: per image the (N,) scores of its windows computed beforehand (used
            instead of ``score_fn`` where given).

    Scores are asked for only when the sampler mines hard negatives. A generator: image i is
    sampled when the caller takes it, so draws the caller makes between images from the same
    ``generator`` keep their place in its sequence.
    """
    hard = sampler.hard_negative_fraction > 0
    for i, (b, ig, size) in enumerate(zip(boxes, ignore, sizes, strict=True)):
        known = window_scores[i] if window_scores is not None and hard else None

        def score(regions: Tensor, i: int = i) -> Tensor:
            return score_fn(i, regions)

        yield sampler(proposals(size), b[~ig], b[ig], generator=generator,
                      score_fn=score if hard and known is None and score_fn else None,
                      proposal_scores=known)


def _choose(indices: Tensor, k: int, generator: torch.Generator | None) -> Tensor:
    """``k`` of ``indices`` drawn uniformly without replacement."""
    if k >= indices.numel():
        return indices
    # randperm on the CPU so that a CPU generator works for regions on any device.
    perm = torch.randperm(indices.numel(), generator=generator)[:k]
    return indices[perm.to(indices.device)]
