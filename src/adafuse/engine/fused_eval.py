"""Detect with several fused detectors (and their experts alone) in one pass over a dataset.

Every fusion method of one expert set reads the same expert outputs, so each frame's
backbones run once and `adafuse.detector.RegionPipeline` gives every method's detections
from them (the same computation as `adafuse detect`): candidates from the window tables,
exact heads and fusion on those only.

A missing sensor is simulated per frame by ``present_fn(frame_position, sample) -> (M_all,)
bool`` over the dataset's modalities; experts whose sensor is missing do not run (their
output would not be used). A method that cannot work without the missing sensor (that expert alone,
late fusion, boxes taken from that expert) gets no detections on the frame, so every method's
AP is over the same frames and people; ``skipped`` counts those frames.

Per-frame weights are the mean over the frame's detections; with none, over the regions some
present expert scores above the threshold (the candidates), NaN if there are none.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor
from tqdm.auto import tqdm

from adafuse.data.multimodal import MultiModalDataset, MultiModalSample
from adafuse.detector import FusedDetector, RegionPipeline
from adafuse.engine.matching import ImageResult
from adafuse.models import FastRCNNExpert
from adafuse.ops import SlidingWindowProposals

__all__ = ["SCORE_THRESHOLD", "FrameRecord", "MethodResults", "detect_all"]

# Detections keep regions scoring above this (Fast R-CNN's test setting).
SCORE_THRESHOLD = 0.05


@dataclass
class FrameRecord:
    """One frame's detections by one method, with what the timeline figure needs.

    ``det_weights`` (D, M) and ``frame_weights`` (M,) are over the method's experts (in its
    modality order); empty for a single expert."""

    image_id: int
    sequence: str
    frame_index: int
    condition: str
    present: tuple[bool, ...]
    result: ImageResult
    det_weights: np.ndarray
    frame_weights: np.ndarray


@dataclass
class MethodResults:
    """Per-frame records of one method; frames it could not process are counted in
    ``skipped`` with the reason."""

    modalities: tuple[str, ...]
    frames: list[FrameRecord] = field(default_factory=list)
    skipped: int = 0
    skip_reason: str = ""

    def image_results(self) -> list[ImageResult]:
        return [f.result for f in self.frames]


def _image_result(sample: MultiModalSample, boxes, scores) -> ImageResult:
    return ImageResult(det_boxes=boxes.cpu().numpy(), det_scores=scores.cpu().numpy(),
                       gt_boxes=sample.boxes.numpy(), gt_ignore=sample.ignore.numpy(),
                       condition=sample.condition, gt_distances=sample.distances.numpy())


@torch.no_grad()
def detect_all(
    dataset: MultiModalDataset,
    proposals: SlidingWindowProposals,
    *,
    fused: dict[str, FusedDetector],
    experts: dict[str, FastRCNNExpert] | None = None,
    device: torch.device,
    present_fn: Callable[[int, MultiModalSample], Sequence[bool]] | None = None,
    max_images: int | None = None,
    progress: bool = False,
    score_threshold: float = SCORE_THRESHOLD,
    reference: bool = False,
    timings: dict[str, float] | None = None,
) -> dict[str, MethodResults]:
    """Detections of every method on (evenly spaced ``max_images`` frames of) ``dataset``.

    Args:
        dataset: frames with every modality any method needs.
        proposals: the sliding windows the experts were trained with.
        fused: name -> fused detector; the experts of all of them, by modality, must be the
            same modules as in ``experts`` (or as in the first detector naming a modality).
        experts: modality -> expert, also reported alone under the name ``"expert:<mod>"``.
        present_fn: per-frame sensor availability over ``dataset.modalities`` (default all).
        reference: score every window with every expert (`RegionPipeline`'s reference path)
            instead of the candidates; the same detections, slower.
        timings: seconds per stage are added to it (``decode``, ``backbones`` and
            `adafuse.detector.PIPELINE_STAGES`) when given.
    """
    pipeline = RegionPipeline(experts=experts or {}, detectors=fused,
                              singles=tuple(experts or {}), score_threshold=score_threshold,
                              candidates=not reference)
    pool = pipeline.experts
    missing = [m for m in pool if m not in dataset.modalities]
    if missing:
        raise ValueError(f"dataset lacks modalities {missing}")
    for e in pool.values():
        e.eval()
    for det in fused.values():
        det.eval()
    results = {name: MethodResults(modalities=det.modalities) for name, det in fused.items()}
    for mod in experts or {}:
        results[f"expert:{mod}"] = MethodResults(modalities=(mod,))
    n = len(dataset) if max_images is None else min(len(dataset), max_images)
    positions = np.linspace(0, len(dataset) - 1, n).round().astype(int) if n else []
    windows: dict[tuple[int, int], Tensor] = {}
    for pos in tqdm(positions, desc="detect", disable=not progress, leave=False):
        t0 = time.perf_counter()
        sample = dataset[int(pos)]
        present_all = (tuple(bool(p) for p in present_fn(int(pos), sample))
                       if present_fn is not None else (True,) * len(dataset.modalities))
        available = dict(zip(dataset.modalities, present_all, strict=True))
        if sample.size not in windows:
            # One tensor per image size: the pipeline keeps its window tables for it.
            windows[sample.size] = proposals(sample.size).to(device)
        t1 = time.perf_counter()
        # A missing sensor's expert does not run: its output would never be read.
        fmaps = {mod: e.backbone(sample.images[dataset.modalities.index(mod)][None]
                                 .to(device))
                 for mod, e in pool.items() if available[mod]}
        if timings is not None:
            t2 = time.perf_counter()
            timings["decode"] = timings.get("decode", 0.0) + t1 - t0
            timings["backbones"] = timings.get("backbones", 0.0) + t2 - t1
        frame = pipeline(fmaps, windows[sample.size], sample.size, available, timings)
        for key, out in frame.items():
            name = key if key in fused else f"expert:{key}"
            mods = results[name].modalities
            if out.skipped is not None:
                # Counted as a frame without detections, so AP stays over the same frames.
                results[name].skipped += 1
                results[name].skip_reason = out.skipped
            results[name].frames.append(FrameRecord(
                image_id=sample.image_id, sequence=sample.sequence,
                frame_index=sample.frame_index, condition=sample.condition,
                present=tuple(available[m] for m in mods),
                result=_image_result(sample, out.boxes, out.scores),
                det_weights=out.weights.cpu().numpy(),
                frame_weights=out.frame_weights.cpu().numpy()))
    return results
