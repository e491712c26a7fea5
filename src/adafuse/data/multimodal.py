"""Frames of one split with several modalities at once: the input of a fused detector.

One `DetectionDataset` per modality over the same ``annotations.json`` and split; they order
frames identically (by sequence, then frame index), so frame ``i`` of every one is the same
moment. Boxes and the other per-frame fields are shared; images are one tensor per modality,
each (C_m, H, W) float32 mean-subtracted as `DetectionDataset` gives them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torch import Tensor
from torch.utils.data import Dataset

from adafuse.core.errors import AdafuseError
from adafuse.data.annotations import load_dataset_index
from adafuse.data.flow import FlowSettings
from adafuse.data.loader import DetectionDataset, RawCorruption

__all__ = ["MultiModalBatch", "MultiModalDataset", "MultiModalSample", "collate_multimodal",
           "stack_padded"]


@dataclass
class MultiModalSample:
    """One frame in M modalities.

    Attributes:
        images: M tensors (C_m, H, W), in the dataset's modality order.
        boxes, ignore, distances, image_id, condition, size, scale: as in
            `adafuse.data.loader.Sample` (shared by all modalities).
        sequence: the frame's sequence name; frame_index: its index in the sequence.
    """

    images: tuple[Tensor, ...]
    boxes: Tensor
    ignore: Tensor
    distances: Tensor
    image_id: int
    condition: str
    size: tuple[int, int]
    scale: tuple[float, float]
    sequence: str
    frame_index: int


@dataclass
class MultiModalBatch:
    """`MultiModalSample`s collated: ``images`` holds M (B, C_m, H, W) tensors (zero padded
    like `adafuse.data.loader.collate_samples`); the other fields are per-frame lists."""

    images: tuple[Tensor, ...]
    boxes: list[Tensor]
    ignore: list[Tensor]
    distances: list[Tensor]
    image_ids: list[int]
    conditions: list[str]
    sizes: list[tuple[int, int]]

    def __len__(self) -> int:
        return len(self.image_ids)


class MultiModalDataset(Dataset):
    """Frames of ``split`` encoded for every modality in ``modalities``.

    Args:
        root: dataset folder holding ``annotations.json``.
        split: ``train``, ``val`` or ``test``.
        modalities: names of `adafuse.data.modalities.MODALITIES`, at least one, no repeats.
        scale: resize factor (the same for all modalities, so boxes and regions are shared).
        flow: optical-flow settings for modalities that need flow.
        annotations: an already loaded annotations dict.
        corruption: raw-sensor corruption applied by every modality's dataset (see
            `adafuse.data.loader.DetectionDataset`; None = clean).
    """

    def __init__(
        self,
        *,
        root: str | Path,
        split: str,
        modalities: Sequence[str],
        scale: float = 1.0,
        flow: FlowSettings | None = None,
        annotations: dict[str, Any] | None = None,
        corruption: RawCorruption | None = None,
    ) -> None:
        if not modalities:
            raise AdafuseError("a multimodal dataset needs at least one modality")
        if len(set(modalities)) != len(modalities):
            raise AdafuseError(f"modalities repeat: {', '.join(modalities)}")
        data = annotations if annotations is not None else load_dataset_index(Path(root))
        self.modalities = tuple(modalities)
        self.parts = tuple(
            DetectionDataset(root=root, split=split, modality=m, scale=scale, flow=flow,
                             annotations=data, corruption=corruption)
            for m in self.modalities
        )
        self.images = self.parts[0].images
        self.split = split

    @property
    def channels(self) -> tuple[int, ...]:
        return tuple(p.channels for p in self.parts)

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, index: int) -> MultiModalSample:
        samples = [p[index] for p in self.parts]
        first = samples[0]
        img = self.images[index]
        return MultiModalSample(
            images=tuple(s.image for s in samples),
            boxes=first.boxes,
            ignore=first.ignore,
            distances=first.distances,
            image_id=first.image_id,
            condition=first.condition,
            size=first.size,
            scale=first.scale,
            sequence=str(img.get("sequence", "")),
            frame_index=int(img.get("frame_index", index)),
        )


def stack_padded(tensors: Sequence[Tensor]) -> Tensor:
    """B tensors (C, H_i, W_i) -> (B, C, max H, max W), zero padded at the bottom and right."""
    c, h, w = (max(t.shape[k] for t in tensors) for k in range(3))
    stacked = tensors[0].new_zeros((len(tensors), c, h, w))
    for i, t in enumerate(tensors):
        stacked[i, :, : t.shape[1], : t.shape[2]] = t
    return stacked


def collate_multimodal(samples: Sequence[MultiModalSample]) -> MultiModalBatch:
    """Stack samples per modality (zero padding as `adafuse.data.loader.collate_samples`)."""
    if not samples:
        raise ValueError("cannot collate an empty list of samples")
    return MultiModalBatch(
        images=tuple(stack_padded([s.images[m] for s in samples])
                     for m in range(len(samples[0].images))),
        boxes=[s.boxes for s in samples],
        ignore=[s.ignore for s in samples],
        distances=[s.distances for s in samples],
        image_ids=[s.image_id for s in samples],
        conditions=[s.condition for s in samples],
        sizes=[s.size for s in samples],
    )
