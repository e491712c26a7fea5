"""Stage 2 from cached expert maps: the frozen experts' backbones run once per training frame.

Stage 2 trains only the gate (or late fusion's head); the experts never change, yet running
their backbones on every step's frames (and decoding those frames) is most of a step's cost.
`ExpertMapCache` computes each training frame's backbone output maps once, in memory, and
serves them with the frame's boxes as a dataset; `collate_cached` batches them for
`adafuse.engine.train_fusion.fusion_training_step`, which then runs only the region sampler,
the experts' heads on the sampled regions and the fusion head. For RoI Align experts with
linear heads the cache also keeps every window's hard-negative score (the mean of the
experts' person probabilities, from the window table), which the sampler otherwise gets by
pooling 512 windows per image and expert on every step.

What changes against running the backbones every step: stage 2's dropout of the experts
(``relu_dropout`` after every ReLU, as augmentation for the gate) is applied to the cached
output maps, i.e. after the backbones' last ReLU, and not inside their earlier layers. With
``relu_dropout`` 0 both give the same steps (tests/test_train_fusion.py; up to float
rounding, and to the table's rounding of the hard-negative scores, which can swap two
near-equal candidates). Hard negatives are then chosen by the experts' scores on the maps
without dropout. The head's own
dropout (``fc_dropout``) is unchanged. A dataset has one frame size; frames of other sizes in
one batch would be zero padded after the backbone instead of before it.

Memory: (C, H', W') floats per expert and frame: 64 x 30 x 40 for CifarNet-BN at 320x240,
0.3 MB, so about 120 MB for the 192 val frames of InOutDoor-Sim's default preset and two
experts.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor
from torch.utils.data import Dataset
from tqdm.auto import tqdm

from adafuse.data.multimodal import stack_padded
from adafuse.detector import uses_table
from adafuse.detector.tables import AlignPrefilter
from adafuse.models.expert import FastRCNNExpert
from adafuse.ops import SlidingWindowProposals
from adafuse.ops.align_table import AlignWindowTable

__all__ = ["MEMO_LIMIT_BYTES", "CachedBatch", "CachedFrame", "DecodedFrames", "ExpertMapCache",
           "collate_cached"]

# Decoded training frames are kept in memory up to this size (`DecodedFrames`).
MEMO_LIMIT_BYTES = 2 * 2**30


@dataclass
class CachedFrame:
    """One training frame: each expert's backbone map (C, H', W') and the frame's ground truth
    (boxes (N, 4) input pixels, ignore (N,) bool, size (H, W)) and image id; with
    ``window_scores`` (R,) the mean of the experts' person probabilities of each of the
    frame's sliding windows (the hard-negative scores), where every expert has a window
    table."""

    feature_maps: tuple[Tensor, ...]
    boxes: Tensor
    ignore: Tensor
    size: tuple[int, int]
    image_id: int
    window_scores: Tensor | None = None


@dataclass
class CachedBatch:
    """`CachedFrame`s stacked: ``feature_maps`` M tensors (B, C, H', W'), one per expert
    (zero padded to the batch's largest map), and per frame boxes, ignore, size and image id,
    as in `adafuse.data.multimodal.MultiModalBatch`."""

    feature_maps: tuple[Tensor, ...]
    boxes: list[Tensor]
    ignore: list[Tensor]
    sizes: list[tuple[int, int]]
    image_ids: list[int]
    window_scores: list[Tensor | None]


class ExpertMapCache(Dataset):
    """The experts' backbone maps of every frame of ``dataset``, computed once (eval mode: no
    dropout, batch norm frozen).

    Args:
        dataset: frames with one image per expert (`MultiModalDataset` or a concatenation).
        experts: the M frozen experts, in the images' order.
        device: where the backbones run; the maps are kept on the CPU.
        proposals: the sliding windows; given, and where every expert has a linear RoI Align
            head, each frame also keeps its windows' hard-negative scores (the mean of the
            experts' person probabilities), computed once from the window table
            (`adafuse.detector.tables.AlignPrefilter`) instead of pooling 512 windows per
            image and step.
        progress: a progress bar over the frames.
    """

    def __init__(self, *, dataset: Dataset, experts: Sequence[FastRCNNExpert],
                 device: torch.device, proposals: SlidingWindowProposals | None = None,
                 progress: bool = False) -> None:
        self.frames: list[CachedFrame] = []
        modes = [e.training for e in experts]
        for e in experts:
            e.eval()
        scorers = ([AlignPrefilter.from_head(e.head).to(device) for e in experts]
                   if proposals is not None and all(uses_table(e) for e in experts) else None)
        tables: dict[tuple, tuple[Tensor, AlignWindowTable]] = {}
        try:
            with torch.no_grad():
                for i in tqdm(range(len(dataset)), desc="stage 2: expert maps",
                              disable=not progress, leave=False):
                    s = dataset[i]
                    maps = [e.backbone(x[None].to(device))
                            for e, x in zip(experts, s.images, strict=True)]
                    scores = None
                    if scorers is not None:
                        key = (tuple(s.size), tuple(maps[0].shape[-2:]))
                        if key not in tables:
                            windows = proposals(s.size).to(device)
                            tables[key] = (windows, scorers[0].table(windows, key[1]))
                        table = tables[key][1]
                        scores = torch.stack([torch.sigmoid(f.logits(m, table))
                                              for f, m in zip(scorers, maps, strict=True)]
                                             ).mean(0).cpu()
                    self.frames.append(CachedFrame(
                        feature_maps=tuple(m[0].cpu() for m in maps), boxes=s.boxes,
                        ignore=s.ignore, size=tuple(s.size), image_id=s.image_id,
                        window_scores=scores))
        finally:
            for e, mode in zip(experts, modes, strict=True):
                e.train(mode)

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> CachedFrame:
        return self.frames[index]

    @property
    def nbytes(self) -> int:
        return sum(f.element_size() * f.numel() for fr in self.frames for f in fr.feature_maps)


def collate_cached(frames: Sequence[CachedFrame]) -> CachedBatch:
    """Stack cached frames per expert (zero padding at the bottom and right)."""
    if not frames:
        raise ValueError("cannot collate an empty list of frames")
    maps = tuple(stack_padded([f.feature_maps[k] for f in frames])
                 for k in range(len(frames[0].feature_maps)))
    return CachedBatch(feature_maps=maps, boxes=[f.boxes for f in frames],
                       ignore=[f.ignore for f in frames], sizes=[f.size for f in frames],
                       image_ids=[f.image_id for f in frames],
                       window_scores=[f.window_scores for f in frames])


class DecodedFrames(Dataset):
    """A dataset's frames decoded and encoded once, then served from memory: stage 2 reads the
    same few hundred val frames every epoch (1500 steps of 2 frames are 15 passes over the
    192 of the default preset), and decoding them is most of an uncached step's data work.
    The samples are the dataset's own, so training is unchanged, bit for bit.

    Decoding happens on first access, in the process that reads (the training loop runs it
    without loader workers, whose copies would be lost). `fits` says whether a dataset's
    frames stay under ``limit`` bytes.
    """

    def __init__(self, dataset: Dataset) -> None:
        self.dataset = dataset
        self.frames: dict[int, object] = {}

    @staticmethod
    def fits(dataset: Dataset, limit: int = MEMO_LIMIT_BYTES) -> bool:
        if len(dataset) == 0:
            return False
        first = dataset[0]
        per_frame = sum(x.element_size() * x.numel() for x in first.images)
        return per_frame * len(dataset) <= limit

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int):
        if index not in self.frames:
            self.frames[index] = self.dataset[index]
        return self.frames[index]
