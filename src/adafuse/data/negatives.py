"""People-free photographs as negative-only training frames (``train-expert
--negative-images DIR``, RGB experts only).

`scan_negative_images` reads the folder once: every file directly in DIR (not its subfolders;
names starting with "." are skipped) whose suffix is one OpenCV reads (`IMAGE_SUFFIXES`) must
decode with ``cv2.imdecode`` as a colour image, else an `AdafuseError` names it; files of
other suffixes are skipped and counted. It records each file's sha256 and one digest over the
sorted names and contents, which the run's config keeps (``negative_images_sha256``) so that a
run says what it was trained on and ``--resume`` refuses other contents.

`NegativeMix` wraps the training `DetectionDataset`: indexed with ``(index, seed)`` (what the
trainer's step batches give), a draw from ``seed`` replaces the frame by a negative with
probability ``fraction``, so over a run that fraction of the training images drawn is people
free, each decided by (run seed, step, image) and so the same on ``--resume``. A negative is
a random photograph of DIR, a crop of it at the replaced frame's aspect ratio (a uniform
fraction in [0.5, 1] of the side of the largest such crop, at a uniform position), resized
to that frame's training size (area averaging when shrinking, linear otherwise), then the
dataset's own augmentation (flip, colour jitter) and mean subtraction. It has no people: every
region the sampler draws from it is background (no box-regression target), and it takes part
in hard-negative mining like any other frame.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from adafuse.core.errors import AdafuseError
from adafuse.data.loader import DetectionDataset, Sample

__all__ = ["DEFAULT_NEGATIVE_FRACTION", "IMAGE_SUFFIXES", "NEGATIVE_CONDITION",
           "NegativeImages", "NegativeMix", "crop_to_size", "scan_negative_images"]

# File suffixes taken as images (those cv2.imread decodes in a stock OpenCV build).
IMAGE_SUFFIXES = frozenset({".png", ".jpg", ".jpeg", ".jpe", ".bmp", ".dib", ".tif", ".tiff",
                            ".webp", ".ppm", ".pgm", ".pbm", ".pnm", ".jp2", ".sr", ".ras"})
# The fraction of training frames drawn that negatives replace when the folder is given. 0.1:
# the largest measured whose simulator test AP stayed within 2 points of the recipe without
# negatives on average over two training seeds; 0.25 cut more real false positives but cost
# 2.5-4.6 AP (docs/lab/2026-12-21-dr-negatives.md).
DEFAULT_NEGATIVE_FRACTION = 0.1
# The condition label of a negative frame (image ids are negative too: -1 - file index).
NEGATIVE_CONDITION = "negative"
# The crop's side as a fraction of the largest crop of the frame's aspect ratio.
MIN_CROP_FRACTION = 0.5
# Keys a frame seed's negatives stream apart from its augmentation's (which is the seed's own).
NEGATIVE_STREAM = 0x4E4547


@dataclass(frozen=True)
class NegativeImages:
    """The readable images of a negatives folder (`scan_negative_images`).

    Attributes:
        root: the folder.
        files: file names in DIR, sorted.
        sha256: each file's sha256, in ``files``' order.
        digest: sha256 over the sorted (name, file sha256) pairs: what the run records.
        skipped: files of DIR with other suffixes, not used.
    """

    root: Path
    files: tuple[str, ...]
    sha256: tuple[str, ...]
    digest: str
    skipped: tuple[str, ...] = ()

    def read(self, k: int) -> np.ndarray:
        """Image ``k`` as (H, W, 3) uint8 BGR."""
        path = self.root / self.files[k]
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise AdafuseError(f"{path}: negative image no longer readable")
        return image

    def record(self) -> dict[str, object]:
        """What the run's config.json records."""
        return {"negative_images_sha256": self.digest,
                "negative_images_files": [[n, h] for n, h in zip(self.files, self.sha256,
                                                                 strict=True)]}


def scan_negative_images(root: str | Path) -> NegativeImages:
    """Check and hash the images directly in ``root`` (see the module docstring); AdafuseError
    naming the folder when it is missing or holds no image, or naming an unreadable one."""
    root = Path(root)
    what = f"--negative-images {root}"
    if not root.is_dir():
        raise AdafuseError(f"{what}: no such folder")
    names, hashes, skipped = [], [], []
    for path in sorted(root.iterdir()):
        if path.name.startswith(".") or not path.is_file():
            continue
        if path.suffix.lower() not in IMAGE_SUFFIXES:
            skipped.append(path.name)
            continue
        data = path.read_bytes()
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if image is None or image.size == 0:
            raise AdafuseError(f"{what}: {path} is not a readable image (OpenCV cannot decode "
                               "it); remove it or replace it")
        names.append(path.name)
        hashes.append(hashlib.sha256(data).hexdigest())
    if not names:
        found = f" (only {', '.join(skipped[:5])}{' ...' if len(skipped) > 5 else ''})" \
            if skipped else ""
        raise AdafuseError(f"{what}: holds no image{found}; give a folder of people-free "
                           f"photographs ({', '.join(sorted(IMAGE_SUFFIXES))})")
    digest = hashlib.sha256("".join(f"{n}\0{h}\n" for n, h in zip(names, hashes, strict=True))
                            .encode()).hexdigest()
    return NegativeImages(root=root, files=tuple(names), sha256=tuple(hashes), digest=digest,
                          skipped=tuple(skipped))


def crop_to_size(image: np.ndarray, size: tuple[int, int], rng: np.random.Generator
                 ) -> np.ndarray:
    """A random crop of ``image`` at the aspect ratio of ``size`` = (H, W), its side a uniform
    fraction in [`MIN_CROP_FRACTION`, 1] of the largest such crop, at a uniform position,
    resized to ``size``."""
    h, w = size
    ih, iw = image.shape[:2]
    # The largest crop of aspect w / h inside the image, then a fraction of it.
    ch, cw = (ih, ih * w / h) if ih * w / h <= iw else (iw * h / w, iw)
    f = rng.uniform(MIN_CROP_FRACTION, 1.0)
    ch, cw = max(1, int(round(ch * f))), max(1, int(round(cw * f)))
    y = int(rng.integers(0, ih - ch + 1))
    x = int(rng.integers(0, iw - cw + 1))
    crop = np.ascontiguousarray(image[y : y + ch, x : x + cw])
    interp = cv2.INTER_AREA if ch > h else cv2.INTER_LINEAR
    return cv2.resize(crop, (w, h), interpolation=interp)


class NegativeMix(Dataset):
    """``dataset`` with a ``fraction`` of its ``(index, seed)`` draws replaced by negatives
    from ``negatives`` (see the module docstring); a plain index is the dataset's frame."""

    def __init__(self, dataset: DetectionDataset, negatives: NegativeImages, fraction: float
                 ) -> None:
        if not 0.0 < fraction < 1.0:
            raise AdafuseError(f"--negative-fraction must be in (0, 1), got {fraction}")
        if dataset.channels != 3 or not dataset.modality.camera_groups:
            raise AdafuseError(f"--negative-images: negatives are RGB photographs, and modality "
                               f"{dataset.modality_name!r} is not RGB")
        self.dataset = dataset
        self.negatives = negatives
        self.fraction = float(fraction)

    def __len__(self) -> int:
        return len(self.dataset)

    def describe(self) -> str:
        neg = self.negatives
        skipped = f" ({len(neg.skipped)} other files skipped)" if neg.skipped else ""
        return (f"negatives: {len(neg.files)} people-free images of {neg.root}{skipped} replace "
                f"{self.fraction:.0%} of the training frames drawn (sha256 {neg.digest[:12]})")

    def draw(self, seed: int) -> tuple[int | None, np.random.Generator]:
        """The negative (a file index) that replaces the frame drawn with ``seed``, or None;
        and the generator its crop draws from."""
        rng = np.random.default_rng(np.random.SeedSequence([seed, NEGATIVE_STREAM]))
        if rng.random() >= self.fraction:
            return None, rng
        return int(rng.integers(len(self.negatives.files))), rng

    def frame_size(self, index: int) -> tuple[int, int]:
        """(H, W) of frame ``index`` as the dataset returns it (after ``scale``)."""
        img = self.dataset.images[index]
        if "width" not in img or "height" not in img:
            return self.dataset[index].size
        w0, h0, s = int(img["width"]), int(img["height"]), self.dataset.scale
        return (h0, w0) if s == 1.0 else (max(1, round(h0 * s)), max(1, round(w0 * s)))

    def __getitem__(self, key: int | tuple[int, int]) -> Sample:
        if not isinstance(key, tuple):
            return self.dataset[key]
        index, seed = key
        k, rng = self.draw(seed)
        if k is None:
            return self.dataset[key]
        return self.negative(k, self.frame_size(index), seed, rng)

    def negative(self, k: int, size: tuple[int, int], seed: int, rng: np.random.Generator
                 ) -> Sample:
        """Negative ``k`` cropped to ``size`` by draws from ``rng``, augmented as a frame
        drawn with ``seed``."""
        ds = self.dataset
        pixels = crop_to_size(self.negatives.read(k), size, rng)
        boxes = np.zeros((0, 4), np.float32)
        if ds.augmentation is not None:
            pixels, boxes = ds.augmentation(
                pixels, boxes, np.random.default_rng(seed), camera_groups=ds.modality.camera_groups,
                horizontal_motion_channels=ds.modality.horizontal_motion_channels)
        image = torch.from_numpy(pixels.astype(np.float32) - ds.means).permute(2, 0, 1)
        return Sample(image=image.contiguous(), boxes=torch.from_numpy(boxes),
                      ignore=torch.zeros(0, dtype=torch.bool),
                      distances=torch.zeros(0, dtype=torch.float32), image_id=-1 - k,
                      condition=NEGATIVE_CONDITION, size=size, scale=(1.0, 1.0))
