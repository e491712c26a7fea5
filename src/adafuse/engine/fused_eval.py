"""Detect with several fused detectors (and their experts alone) in one pass over a dataset.

Running the experts is nearly all the cost (every expert scores ~36k sliding windows per
640x480 frame), and every fusion method of one expert set reads the same expert outputs, so
each frame's expert outputs are computed once and every detector fuses them.

A missing sensor is simulated per frame by ``present_fn(frame_position, sample) -> (M_all,)
bool`` over the dataset's modalities; experts whose sensor is missing still run (their output
is simply not used). A method that cannot work without the missing sensor (that expert alone,
late fusion, boxes taken from that expert) gets no detections on the frame, so every method's
AP is over the same frames and people; ``skipped`` counts those frames.

Per-frame weights are the mean over the frame's detections; with none, over the regions some
present expert scores above the threshold (the candidates), NaN if there are none.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor
from tqdm.auto import tqdm

from adafuse.data.multimodal import MultiModalDataset, MultiModalSample
from adafuse.detector import FusedDetector, MissingSensorError, detections_from_output
from adafuse.engine.metrics import ImageResult
from adafuse.models import FastRCNNExpert
from adafuse.ops import SlidingWindowProposals
from adafuse.ops.boxes import postprocess_detections
from adafuse.ops.sampling import PERSON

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
) -> dict[str, MethodResults]:
    """Detections of every method on (evenly spaced ``max_images`` frames of) ``dataset``.

    Args:
        dataset: frames with every modality any method needs.
        proposals: the sliding windows the experts were trained with.
        fused: name -> fused detector; the experts of all of them, by modality, must be the
            same modules as in ``experts`` (or as in the first detector naming a modality).
        experts: modality -> expert, also reported alone under the name ``"expert:<mod>"``.
        present_fn: per-frame sensor availability over ``dataset.modalities`` (default all).
    """
    pool: dict[str, FastRCNNExpert] = dict(experts or {})
    for name, det in fused.items():
        for mod, e in zip(det.modalities, det.experts, strict=True):
            if pool.setdefault(mod, e) is not e:
                raise ValueError(f"detector {name!r} has another {mod} expert than the others; "
                                 "one pass shares one expert per modality")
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
        sample = dataset[int(pos)]
        present_all = (tuple(bool(p) for p in present_fn(int(pos), sample))
                       if present_fn is not None else (True,) * len(dataset.modalities))
        available = dict(zip(dataset.modalities, present_all, strict=True))
        if sample.size not in windows:
            # One tensor per image size: the experts' heads then reuse their distinct-RoI
            # bookkeeping for it (`FastRCNNHead` memoises on the tensor) across frames.
            windows[sample.size] = proposals(sample.size).to(device)
        regions = [windows[sample.size]]
        outputs = {
            mod: e(sample.images[dataset.modalities.index(mod)][None].to(device), regions)
            for mod, e in pool.items()
        }

        def record(name: str, mods: tuple[str, ...], boxes, scores, det_w, frame_w,
                   sample: MultiModalSample = sample, available: dict = available) -> None:
            results[name].frames.append(FrameRecord(
                image_id=sample.image_id, sequence=sample.sequence,
                frame_index=sample.frame_index, condition=sample.condition,
                present=tuple(available[m] for m in mods),
                result=_image_result(sample, boxes, scores),
                det_weights=det_w.cpu().numpy(), frame_weights=frame_w.cpu().numpy()))

        empty = (torch.zeros((0, 4)), torch.zeros(0))
        for mod, e in (experts or {}).items():
            name = f"expert:{mod}"
            if not available[mod]:
                # A detector without its sensor sees nothing: no detections, people still count.
                results[name].skipped += 1
                results[name].skip_reason = f"the {mod} sensor is missing"
                record(name, (mod,), *empty, torch.zeros((0, 0)), torch.zeros(0))
                continue
            out = outputs[mod]
            det = postprocess_detections(e.person_boxes(out.box_deltas, regions),
                                         out.class_probs[:, PERSON], sample.size,
                                         score_threshold)
            record(name, (mod,), det.boxes, det.scores, torch.zeros((len(det), 0)),
                   torch.zeros(0))
        pruned: dict[tuple, tuple[list, list]] = {}
        for name, fd in fused.items():
            m = fd.num_experts
            present = torch.tensor([available[k] for k in fd.modalities], device=device)
            outs, regs = [outputs[k] for k in fd.modalities], regions
            if fd.method != "late" and present.any():
                # Exact pruning: a convex combination of the present experts' probabilities
                # cannot exceed their maximum, so regions where every present expert is at or
                # below the score threshold cannot become detections. Skips most of the
                # gate's work (it reads ~36k regions' features per frame otherwise).
                best = torch.stack([o.class_probs[:, PERSON] for o, p in
                                    zip(outs, present, strict=True) if p]).amax(0)
                keep = best > score_threshold
                if not bool(keep.any()):
                    record(name, fd.modalities, *empty, torch.zeros((0, m)),
                           torch.full((m,), float("nan")))
                    continue
                # Methods over the same experts and sensors prune the same regions.
                key = (fd.modalities, tuple(bool(p) for p in present))
                if key not in pruned:
                    pruned[key] = ([o.select(keep) for o in outs], [regions[0][keep]])
                outs, regs = pruned[key]
            try:
                out = fd.fuse(outs, regs, present)
            except MissingSensorError as exc:
                # Counted as a frame without detections, so AP stays over the same frames.
                results[name].skipped += 1
                results[name].skip_reason = str(exc)
                record(name, fd.modalities, *empty, torch.zeros((0, m)),
                       torch.full((m,), float("nan")))
                continue
            d = detections_from_output(out, sample.size, [sample.size], score_threshold)[0]
            record(name, fd.modalities, d.boxes, d.scores, d.weights, d.frame_weights)
    return results
