"""A torch Dataset over an InOutDoor-Sim-format ``annotations.json`` (docs/dataset.md): one split,
one modality, images encoded, optionally resized and mean-subtracted, with their people boxes.

Conventions: images are (C, H, W) float32 on the 0-255 scale minus the per-channel pixel means
(`adafuse.data.modalities.pixel_means`), channel order as the modality encoder gives it (BGR for
colour-like images). Boxes are (M, 4) float32 ``(x1, y1, x2, y2)`` in pixels of the returned
(resized) image, no "+1" convention: a COCO box ``[x, y, w, h]`` covering pixels x .. x + w - 1
becomes ``(x, y, x + w, y + h)``, times the resize factors.
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from adafuse.core.errors import AdafuseError
from adafuse.data.annotations import load_dataset_index
from adafuse.data.augment import TrainAugmentation
from adafuse.data.flow import FlowCache, FlowSettings
from adafuse.data.modalities import FrameContext, get_modality, pixel_means

__all__ = ["Batch", "DetectionDataset", "RawCorruption", "Sample", "collate_samples"]

# A corruption of raw sensor data (`adafuse.data.corruptions.FrameCorruption`):
# ``(source, raw, image_id) -> raw`` with ``source`` a dataset modality (``rgb``: (H, W, 3)
# uint8 BGR as OpenCV reads it, ``depth``: (H, W) uint16 mm), returning an array of the same
# shape and dtype, or ``raw`` itself where it changes nothing. It may have an
# ``applies_to(source) -> bool`` method: sources it declines are not read for it.
RawCorruption = Callable[[str, np.ndarray, int], np.ndarray]


@dataclass
class Sample:
    """One frame.

    Attributes:
        image: (C, H, W) float32, mean-subtracted, H and W after resizing.
        boxes: (M, 4) float32 (x1, y1, x2, y2) pixels of ``image``; every annotated person.
        ignore: (M,) bool, True for people that are neither positives nor negatives
            (no-reward-no-penalty: partially visible or too small).
        distances: (M,) float32 metres (median true depth of the person's visible pixels).
        image_id: the COCO image id.
        condition: the frame's condition label (e.g. "dark_indoor").
        size: (H, W) of ``image``.
        scale: (sy, sx) resize factors from the dataset's pixels to ``image``'s.
    """

    image: Tensor
    boxes: Tensor
    ignore: Tensor
    distances: Tensor
    image_id: int
    condition: str
    size: tuple[int, int]
    scale: tuple[float, float]


@dataclass
class Batch:
    """Samples collated by `collate_samples`.

    Attributes:
        images: (B, C, H, W) float32; images smaller than the largest are zero padded at the
            bottom and right (zero = the mean colour after mean subtraction).
        boxes, ignore, distances: B tensors as in `Sample`.
        image_ids, conditions, sizes, scales: per image, as in `Sample` (sizes before padding).
    """

    images: Tensor
    boxes: list[Tensor]
    ignore: list[Tensor]
    distances: list[Tensor]
    image_ids: list[int]
    conditions: list[str]
    sizes: list[tuple[int, int]]
    scales: list[tuple[float, float]]

    def __len__(self) -> int:
        return len(self.image_ids)


def collate_samples(samples: Sequence[Sample]) -> Batch:
    """Stack `Sample`s into a `Batch` (padding images to the largest H and W)."""
    if not samples:
        raise ValueError("cannot collate an empty list of samples")
    c = samples[0].image.shape[0]
    h = max(s.image.shape[1] for s in samples)
    w = max(s.image.shape[2] for s in samples)
    images = torch.zeros((len(samples), c, h, w), dtype=samples[0].image.dtype)
    for i, s in enumerate(samples):
        images[i, :, : s.image.shape[1], : s.image.shape[2]] = s.image
    return Batch(
        images=images,
        boxes=[s.boxes for s in samples],
        ignore=[s.ignore for s in samples],
        distances=[s.distances for s in samples],
        image_ids=[s.image_id for s in samples],
        conditions=[s.condition for s in samples],
        sizes=[s.size for s in samples],
        scales=[s.scale for s in samples],
    )


class DetectionDataset(Dataset):
    """Frames of one split of a dataset, encoded for one modality.

    Args:
        root: dataset folder holding ``annotations.json``.
        split: a key of ``annotations.json``'s ``splits`` (``train``, ``val``, ``test``).
        modality: a key of `adafuse.data.modalities.MODALITIES`.
        scale: resize factor applied to every image (1.0 = the dataset's size); boxes follow.
            Downscaling uses area averaging.
        flow: flow settings (used by modalities that need flow).
        cache_root: folder for derived inputs (default ``root/cache``).
        annotations: an already loaded annotations dict (skips reading the file again).
        corruption: corrupts the raw sensor files a frame's encoding reads (see
            `RawCorruption`; None = clean). Flow is then computed from the corrupted current
            and previous RGB frames. The corrupted files are written to a private temporary
            folder that the modality's encoder reads instead of the dataset (so every
            registered modality works unchanged); flow of corrupted frames is cached only
            there, never in ``cache_root``. The dataset is never written.
        augmentation: training augmentation (flips, colour jitter of the camera channels),
            applied when the dataset is indexed with ``(index, seed)``: the seed fixes the
            draws, so a resumed run sees the same images. A plain ``index`` is never
            augmented.

    Raises AdafuseError for an unknown split or modality, and for a dataset that lacks the
    modality's files (naming the first missing file).
    """

    def __init__(
        self,
        *,
        root: str | Path,
        split: str,
        modality: str,
        scale: float = 1.0,
        flow: FlowSettings | None = None,
        cache_root: str | Path | None = None,
        annotations: dict[str, Any] | None = None,
        corruption: RawCorruption | None = None,
        augmentation: TrainAugmentation | None = None,
    ) -> None:
        self.root = Path(root)
        self.split = split
        self.corruption = corruption
        self.augmentation = augmentation
        self.modality_name = modality
        self.modality = get_modality(modality)
        if not 0 < scale <= 4:
            raise AdafuseError(f"--scale must be in (0, 4], got {scale}")
        self.scale = float(scale)
        data = annotations if annotations is not None else load_dataset_index(self.root)
        ann_file = self.root / "annotations.json"
        splits = data.get("splits", {})
        if split not in splits:
            raise AdafuseError(
                f"{ann_file}: no split {split!r}; it has {', '.join(splits) or 'none'}"
            )
        listed = data.get("modalities", {})
        for source in self.modality.sources:
            if source not in listed:
                raise AdafuseError(
                    f"{self.root}: modality {modality!r} needs {source!r} files, but this "
                    f"dataset has only {', '.join(listed) or 'none'} (annotations.json "
                    "'modalities')"
                )
        images = [img for img in data["images"] if img.get("split") == split]
        if not images:
            raise AdafuseError(f"{ann_file}: split {split!r} has no images")
        images.sort(key=lambda im: (str(im.get("sequence", "")), int(im.get("frame_index", 0))))
        for img in images:
            for source in self.modality.sources:
                rel = img.get("modalities", {}).get(source)
                if rel is None or not (self.root / rel).is_file():
                    missing = self.root / rel if rel else f"image {img['id']}"
                    raise AdafuseError(
                        f"{missing}: missing {source!r} file needed by modality {modality!r} "
                        f"(dataset {self.root})"
                    )
        self.images = images
        # The previous frame (for flow): ``previous_image_id`` where the dataset records it
        # (converted real data, whose random splits take frames out of order: the previous
        # frame may be in another split, or null at a sequence start); otherwise the previous
        # kept frame of the same sequence in this split (synthetic data: one sequence, one
        # split).
        by_id = {im["id"]: im for im in data["images"]}
        self.previous: list[dict[str, Any] | None] = []
        for i, img in enumerate(images):
            if "previous_image_id" in img:
                pid = img["previous_image_id"]
                self.previous.append(by_id.get(pid) if pid is not None else None)
                continue
            prev = images[i - 1] if i > 0 else None
            same = prev is not None and prev.get("sequence") == img.get("sequence")
            self.previous.append(prev if same else None)
        by_image: dict[int, list[dict[str, Any]]] = {img["id"]: [] for img in images}
        for ann in data["annotations"]:
            if ann["image_id"] in by_image:
                by_image[ann["image_id"]].append(ann)
        self.annotations = by_image
        self.flow_settings = (flow or FlowSettings()).resolved()
        self.cache_root = Path(cache_root) if cache_root is not None else self.root / "cache"
        self.flow_cache = (
            FlowCache(cache_root=self.cache_root, settings=self.flow_settings)
            if self.modality.needs_flow
            else None
        )
        self.means = pixel_means(self.modality.channels)

    @property
    def channels(self) -> int:
        return self.modality.channels

    def __len__(self) -> int:
        return len(self.images)

    def encoded(self, index: int) -> np.ndarray:
        """(H, W, C) uint8 encoded image of frame ``index`` at the dataset's size."""
        ctx = FrameContext(
            root=self.root,
            image=self.images[index],
            previous=self.previous[index],
            flow_cache=self.flow_cache,
        )
        if self.corruption is not None:
            return self._encoded_corrupted(ctx)
        return self.modality.encode(ctx)

    def _encoded_corrupted(self, ctx: FrameContext) -> np.ndarray:
        """`encoded` with ``self.corruption`` applied to the raw files it reads (the current
        frame's sources, and the previous frame's for modalities that need flow)."""
        corruption = self.corruption
        assert corruption is not None
        applies = getattr(corruption, "applies_to", None)
        sources = [s for s in self.modality.sources if applies is None or applies(s)]
        # The previous frame is read (and so corrupted) only for flow.
        records = [ctx.image] if ctx.previous is None else [ctx.image, ctx.previous]
        changed: dict[tuple[int, str], np.ndarray] = {}
        for k, rec in enumerate(records[: 2 if self.modality.needs_flow else 1]):
            for source in sources:
                path = ctx.path(source, rec)
                raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
                if raw is None:
                    raise AdafuseError(f"{path}: missing or unreadable {source!r} image")
                out = corruption(source, raw, int(rec["id"]))
                if out is raw:
                    continue
                if out.shape != raw.shape or out.dtype != raw.dtype:
                    raise AdafuseError(f"corruption {corruption} of {path} changed its shape or "
                                       f"type: {raw.dtype} {raw.shape} -> {out.dtype} {out.shape}")
                changed[(k, source)] = out
        if not changed:
            return self.modality.encode(ctx)
        # Lossless PNGs of the corrupted inputs in a scratch folder, with records pointing at
        # them; unchanged sources keep pointing into the dataset.
        scratch = Path(tempfile.mkdtemp(prefix="adafuse-corrupt-"))
        try:
            new_records = []
            for k, rec in enumerate(records):
                files = {src: str(self.root / rel) for src, rel in rec["modalities"].items()}
                for source in sources:
                    if (k, source) in changed:
                        target = scratch / source / f"{k}-{rec['id']}.png"
                        target.parent.mkdir(parents=True, exist_ok=True)
                        if not cv2.imwrite(str(target), changed[(k, source)],
                                           [cv2.IMWRITE_PNG_COMPRESSION, 0]):
                            raise AdafuseError(f"{target}: cannot write a corrupted input")
                        files[source] = str(target)
                new_records.append({**rec, "modalities": files})
            flow_cache = (FlowCache(cache_root=scratch / "cache", settings=self.flow_settings)
                          if self.modality.needs_flow else None)
            corrupted = FrameContext(
                root=scratch, image=new_records[0],
                previous=new_records[1] if len(new_records) > 1 else None,
                flow_cache=flow_cache)
            return self.modality.encode(corrupted)
        finally:
            shutil.rmtree(scratch, ignore_errors=True)

    def __getitem__(self, key: int | tuple[int, int]) -> Sample:
        """Frame ``key`` (an index), or ``(index, seed)``: the frame augmented with
        ``self.augmentation`` drawn from ``seed`` (unaugmented when it is None)."""
        index, seed = key if isinstance(key, tuple) else (key, None)
        img = self.images[index]
        pixels = self.encoded(index)
        h0, w0 = pixels.shape[:2]
        if self.scale != 1.0:
            w1, h1 = max(1, round(w0 * self.scale)), max(1, round(h0 * self.scale))
            interp = cv2.INTER_AREA if self.scale < 1 else cv2.INTER_LINEAR
            # cv2.resize handles at most 4 channels at once with INTER_AREA; resize 3-channel
            # groups separately so 6-channel stacks work too.
            groups = [
                cv2.resize(np.ascontiguousarray(pixels[..., k : k + 3]), (w1, h1),
                           interpolation=interp)
                for k in range(0, pixels.shape[2], 3)
            ]
            pixels = np.concatenate(groups, axis=2)
        else:
            w1, h1 = w0, h0
        sx, sy = w1 / w0, h1 / h0
        anns = self.annotations[img["id"]]
        boxes = np.array(
            [[a["bbox"][0], a["bbox"][1], a["bbox"][0] + a["bbox"][2], a["bbox"][1] + a["bbox"][3]]
             for a in anns],
            dtype=np.float32,
        ).reshape(-1, 4) * np.array([sx, sy, sx, sy], dtype=np.float32)
        if seed is not None and self.augmentation is not None:
            pixels, boxes = self.augmentation(
                pixels, boxes, np.random.default_rng(seed),
                camera_groups=self.modality.camera_groups,
                horizontal_motion_channels=self.modality.horizontal_motion_channels)
        image = torch.from_numpy(pixels.astype(np.float32) - self.means).permute(2, 0, 1)
        return Sample(
            image=image.contiguous(),
            boxes=torch.from_numpy(boxes),
            ignore=torch.tensor([bool(a.get("ignore", False)) for a in anns], dtype=torch.bool),
            distances=torch.tensor([float(a.get("distance_m", 0.0)) for a in anns],
                                   dtype=torch.float32),
            image_id=int(img["id"]),
            condition=str(img.get("conditions", {}).get("label", "unknown")),
            size=(h1, w1),
            scale=(sy, sx),
        )
