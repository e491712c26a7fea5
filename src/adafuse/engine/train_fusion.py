"""Training stage 2: the gate (MoDE, switching) or the late-fusion head over frozen experts.

The experts come from ``adafuse train-expert`` runs and stay frozen (no gradients; a test checks
their weights are bit-identical afterwards). Training runs on the *validation* split
(``train_split`` "val", the paper's), so the gate learns where each expert is right on data the
experts never saw; "train+val" adds the experts' own training frames. During training dropout
runs after every expert layer (0.1 after each ReLU, 0.5 in the fully connected layers, as in
the authors' release) as augmentation for the gate; at test time it is off.

Regions are sampled as in stage 1 (64 per image, at most 25% foreground at IoU >= 0.6,
background below 0.4, ignored people neither); hard negatives are scored by the mean of the
experts' person probabilities. Loss: MoDE and switching train the gate with the mixture
negative log-likelihood ``-log sum_i g_i p_i(y)``; late fusion trains its classifier with
cross-entropy. ``average`` has nothing to train (``iters`` is 0) and is only evaluated.

``sensor_dropout`` (beyond the paper; default 0): the probability, per training image, that
one expert chosen at random is marked missing (features zeroed, weight removed), so the gate
also learns from frames with a sensor gone.

Seeding, atomic checkpoints, ``--resume`` to the same result, CSV/TensorBoard logs, periodic
validation AP and DistributedDataParallel (torchrun) are stage 1's: both stages train through
`adafuse.engine.trainer.Trainer`. Outputs in RUN_DIR: ``config.json``, ``log.csv``,
``checkpoint.safetensors``, ``model.safetensors`` (the fusion head; the experts stay in their
own runs, named with their weights' sha256 in the config), ``test_eval.json`` and
``test_frames.json`` (per frame: detections with their expert weights, and the frame's mean
gate weight per modality).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.utils.data import ConcatDataset, Dataset

from adafuse.core.errors import AdafuseError
from adafuse.core.files import tensor_digest, write_json
from adafuse.data.annotations import condition_order, load_dataset_index
from adafuse.data.multimodal import MultiModalBatch, MultiModalDataset, collate_multimodal
from adafuse.detector import FUSION_METHODS, FusedDetector, build_fusion_head, frame_context
from adafuse.engine import stages
from adafuse.engine.checkpoint import save_weights
from adafuse.engine.common import run_distributed
from adafuse.engine.experts_io import (
    ExpertRun,
    check_compatible,
    flow_settings_for,
    load_expert_run,
    shared_proposals,
)
from adafuse.engine.fused_eval import MethodResults, detect_all
from adafuse.engine.metrics import evaluate_by_condition
from adafuse.engine.stage2_cache import (
    CachedBatch,
    DecodedFrames,
    ExpertMapCache,
    collate_cached,
)
from adafuse.engine.trainer import (
    StepOutput,
    Trainer,
    TrainerResult,
    check_ranks_agree,
    restore_checkpoint,
)
from adafuse.fusion import (
    GATE_INPUTS,
    LateFusionRule,
    gate_weights,
    mixture_nll,
    run_fusion_head,
)
from adafuse.ops import RegionSampler, SlidingWindowProposals, sample_regions

__all__ = ["LOG_FIELDS", "TRAIN_SPLITS", "TrainFusionConfig", "TrainFusionResult",
           "build_fusion_config", "build_fused_detector", "build_fusion_optimizer",
           "frames_report", "fusion_training_step",
           "mean_weights_by_condition", "train_fusion"]

LOG_FIELDS = ("step", "epoch", "lr", "loss", "fg_fraction", "mean_gate_weights",
              "images_per_s", "val_ap")
TRAIN_SPLITS = ("val", "train+val", "train")


@dataclass(frozen=True, kw_only=True)
class TrainFusionConfig(stages.SolverSettings, stages.SamplingSettings, stages.LoopSettings):
    """The resolved settings of a stage-2 run (written to RUN_DIR/config.json and into every
    checkpoint): the fusion's own below, and the solver ("sgd", the paper's, or "adamw"),
    sampling and loop parts both stages share (`adafuse.engine.stages`). Build it with
    `build_fusion_config`."""

    data: str
    method: str
    experts: tuple[str, ...]
    out: str
    iters: int = 2500
    weight_decay: float = 0.0005
    lr_step: int = 100000
    relu_dropout: float = 0.1
    fc_dropout: float = 0.5
    sensor_dropout: float = 0.0
    # The frames stage 2 learns from: "val" (the paper's: the experts never saw them), or
    # "train+val" / "train" (more worlds, for heads that learn a classifier of their own, such
    # as late fusion, where the small val split is what limits them; docs/results.md).
    train_split: str = "val"
    # What the gate reads (adafuse.fusion.GATE_INPUTS): "regions", the paper's gate, or
    # "regions+frame", each expert's frame context too (CifarNet experts).
    gate_input: str = "regions"
    box_source: str = "gated"
    # Run the frozen experts' backbones on every step's frames, with stage-2 dropout after
    # every backbone ReLU, as the paper's release does (False), or once per training frame and
    # train from their cached maps (True: ~5x faster steps, but dropout then acts on the
    # backbones' output maps only, which changes what is learned; adafuse.engine.stage2_cache
    # and docs/results.md, "The region pipeline").
    expert_cache: bool = False

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def build_fusion_config(**settings: Any) -> TrainFusionConfig:
    """Validate settings (one-line `AdafuseError` naming the option); ``average`` gets 0
    iterations (nothing to train)."""
    settings = {k: v for k, v in settings.items() if v is not None}
    if "experts" in settings:
        settings["experts"] = tuple(str(e) for e in settings["experts"])
    if settings.get("method") == "average":
        settings["iters"] = 0
    try:
        cfg = TrainFusionConfig(**settings)
    except TypeError as exc:
        raise AdafuseError(f"bad fusion setting: {exc}") from None
    stages.check_settings(cfg, [
        (cfg.method in FUSION_METHODS,
         f"--method must be one of {', '.join(FUSION_METHODS)}, got {cfg.method!r}"),
        (len(cfg.experts) >= 2, f"--experts needs at least 2 expert runs, got {len(cfg.experts)}"),
        (cfg.iters >= (0 if cfg.method == "average" else 1), "--iters must be >= 1"),
        (0 <= cfg.relu_dropout < 1, "--relu-dropout must be in [0, 1)"),
        (0 <= cfg.fc_dropout < 1, "--fc-dropout must be in [0, 1)"),
        (0 <= cfg.sensor_dropout <= 1, "--sensor-dropout must be in [0, 1]"),
        (cfg.train_split in TRAIN_SPLITS,
         f"--train-split must be one of {', '.join(TRAIN_SPLITS)}, got {cfg.train_split!r}"),
        (cfg.gate_input in GATE_INPUTS,
         f"--gate-input must be one of {', '.join(GATE_INPUTS)}, got {cfg.gate_input!r}"),
        (cfg.gate_input == "regions" or cfg.method in ("mode", "switching"),
         f"--gate-input {cfg.gate_input} is for a gate (mode, switching), not {cfg.method}"),
    ])
    return cfg


def build_fusion_optimizer(head: nn.Module, cfg: TrainFusionConfig) -> torch.optim.Optimizer:
    """SGD with momentum and L2 weight decay on every parameter (the paper's), or AdamW
    with decoupled weight decay on the weights and none on the biases."""
    if cfg.optimizer == "sgd":
        return torch.optim.SGD(list(head.parameters()), lr=cfg.lr, momentum=cfg.momentum,
                               weight_decay=cfg.weight_decay)
    return torch.optim.AdamW(stages.adamw_groups(head.named_parameters(), cfg.weight_decay),
                             lr=cfg.lr, betas=(cfg.momentum, 0.999))


def build_fused_detector(method: str, runs: list[ExpertRun], box_source: str = "gated",
                         fusion_head: nn.Module | None = None, gate_input: str = "regions"
                         ) -> FusedDetector:
    """A `FusedDetector` over loaded expert runs with a fresh fusion head reading
    ``gate_input`` (or the given head)."""
    check_compatible(runs)
    experts = [r.model for r in runs]
    c, p, _ = experts[0].feature_shape
    head = fusion_head if fusion_head is not None else build_fusion_head(
        method, runs[0].config.arch, len(runs), c, p, gate_input)
    return FusedDetector(experts=experts, modalities=[r.modality for r in runs], method=method,
                         fusion_head=head, box_source=box_source)


@dataclass
class _Step:
    loss: Tensor
    num_foreground: int
    num_regions: int
    mean_weights: Tensor | None  # (M,) mean gate weight over the batch's regions


def fusion_training_step(
    detector: FusedDetector,
    head: nn.Module,
    batch: MultiModalBatch | CachedBatch,
    proposals: SlidingWindowProposals,
    sampler: RegionSampler,
    generator: torch.Generator,
    device: torch.device,
    sensor_dropout: float = 0.0,
    relu_dropout: float = 0.0,
) -> _Step:
    """One stage-2 forward (no backward). ``head`` is ``detector.fusion_head``, possibly
    DDP-wrapped. The experts run without gradients, in whatever mode they are in (train mode
    = stage-2 dropout). A `CachedBatch` holds the backbones' output maps already: stage-2
    dropout (``relu_dropout``) is applied to them here (`adafuse.engine.stage2_cache`)."""
    experts = list(detector.experts)
    m = len(experts)
    with torch.no_grad():
        if isinstance(batch, CachedBatch):
            fmaps = [nn.functional.dropout(f.to(device, non_blocking=True), relu_dropout,
                                           training=detector.training)
                     for f in batch.feature_maps]
        else:
            fmaps = [e.backbone(x.to(device, non_blocking=True))
                     for e, x in zip(experts, batch.images, strict=True)]
        def score(i: int, b: Tensor) -> Tensor:
            b = b.to(device)
            return torch.stack([e.score_regions(f[i : i + 1], b)
                                for e, f in zip(experts, fmaps, strict=True)]).mean(0)

        regions, labels, masks = [], [], []
        # Image by image: the sensor dropout draws below come between the images' samples.
        for s in sample_regions(
                sampler, proposals, batch.boxes, batch.ignore, batch.sizes, generator=generator,
                score_fn=score,
                window_scores=batch.window_scores if isinstance(batch, CachedBatch) else None):
            regions.append(s.boxes.to(device))
            labels.append(s.labels)
            present = torch.ones(m, dtype=torch.bool)
            if sensor_dropout > 0 and float(torch.rand(1, generator=generator)) < sensor_dropout:
                present[int(torch.randint(m, (1,), generator=generator))] = False
            masks.append(present.expand(len(s), m))
        outs = [e.score_feature_map(f, regions) for e, f in zip(experts, fmaps, strict=True)]
    y = torch.cat(labels).to(device)
    mask = torch.cat(masks).to(device)
    probs = torch.stack([o.class_probs for o in outs], dim=1)
    context = (frame_context(outs, outs[0].region_image())
               if getattr(detector.fusion_head, "frame_context", False) else None)
    # The head as the fused detector runs it (a missing sensor's maps are zeros, as at test
    # time), called through ``head`` so that a DDP wrapper sees the call.
    output = run_fusion_head(head, [o.features for o in outs], mask, probs, context)
    if isinstance(detector.rule, LateFusionRule):
        return _Step(loss=nn.functional.cross_entropy(output, y),
                     num_foreground=int((y > 0).sum()), num_regions=int(y.numel()),
                     mean_weights=None)
    # Every gated rule (MoDE, and switching, which uses the same gate hard at test time)
    # trains the gate with the mixture likelihood.
    w = gate_weights(output, mask)
    return _Step(loss=mixture_nll(w, probs, y), num_foreground=int((y > 0).sum()),
                 num_regions=int(y.numel()), mean_weights=w.detach().mean(dim=0))


@dataclass
class TrainFusionResult:
    """What `train_fusion` returns (on every rank)."""

    step: int
    head_digest: str
    expert_digests_before: list[str]
    expert_digests_after: list[str]
    val_history: list[tuple[int, float]] = field(default_factory=list)
    test: dict[str, Any] | None = None
    loss_history: list[tuple[int, float]] = field(default_factory=list)


def frames_report(res: MethodResults) -> list[dict[str, Any]]:
    """Per-frame JSON records: detections ``[x1, y1, x2, y2, score]`` with their expert
    weights (``detection_weights`` rows in ``modalities`` order), the frame's mean weight per
    modality, sensors present."""
    out = []
    for f in res.frames:
        out.append({
            "image_id": f.image_id, "sequence": f.sequence, "frame_index": f.frame_index,
            # The order of each detection_weights row (JSON objects are written key-sorted).
            "modalities": list(res.modalities),
            "condition": f.condition, "present": dict(zip(res.modalities, f.present,
                                                          strict=True)),
            "frame_weights": {m: (None if math.isnan(float(w)) else float(w))
                              for m, w in zip(res.modalities, f.frame_weights, strict=False)},
            "detections": [[*map(float, b), float(s)] for b, s in
                           zip(f.result.det_boxes, f.result.det_scores, strict=True)],
            "detection_weights": f.det_weights.round(4).tolist(),
        })
    return out


def train_fusion(cfg: TrainFusionConfig, *, resume: bool = False) -> TrainFusionResult:
    """Run (or continue) stage-2 training; see the module docstring."""
    return run_distributed(_train, cfg, resume)


def _train(cfg: TrainFusionConfig, resume: bool, device: torch.device, rank: int,
           world: int) -> TrainFusionResult:
    run_dir = Path(cfg.out)
    main = rank == 0
    ckpt_path = stages.check_run_folder(run_dir, resume=resume)
    runs = [load_expert_run(r) for r in cfg.experts]
    detector = build_fused_detector(cfg.method, runs, cfg.box_source,
                                    gate_input=cfg.gate_input)
    detector.freeze_experts()
    detector.to(device)
    digests_before = [tensor_digest(e.state_dict()) for e in detector.experts]
    data = load_dataset_index(Path(cfg.data))
    flow = flow_settings_for(runs)
    scale = runs[0].config.scale
    mods = list(detector.modalities)
    val_ds = MultiModalDataset(root=cfg.data, split="val", modalities=mods, scale=scale,
                               flow=flow, annotations=data)
    parts = [val_ds if split == "val" else
             MultiModalDataset(root=cfg.data, split=split, modalities=mods, scale=scale,
                               flow=flow, annotations=data)
             for split in cfg.train_split.split("+")]
    train_ds = parts[0] if len(parts) == 1 else ConcatDataset(parts)
    test_ds = (MultiModalDataset(root=cfg.data, split="test", modalities=mods, scale=scale,
                                 flow=flow, annotations=data) if cfg.test_eval else None)
    proposals = shared_proposals(runs, val_ds[0].size[0])
    resolved = stages.resolved_config(cfg, device=device, world=world, modalities=mods,
                               arch=runs[0].config.arch,
                               expert_weights_sha256=[r.weights_sha256 for r in runs])

    head = detector.fusion_head
    torch.manual_seed(cfg.seed)
    if head is not None:
        # Same initial weights on every rank and for every rerun of this seed.
        for mod in head.modules():
            if hasattr(mod, "reset_parameters"):
                mod.reset_parameters()
    optimizer = build_fusion_optimizer(head, cfg) if head is not None else None
    scheduler = (torch.optim.lr_scheduler.StepLR(optimizer, step_size=cfg.lr_step,
                                                 gamma=cfg.lr_gamma) if optimizer else None)
    start = 0
    if resume:
        start = restore_checkpoint(ckpt_path, settings=cfg.to_dict(),
                                   resumable=stages.RESUMABLE_KEYS,
                                   path_keys={"data", "out", "experts"}, model=head,
                                   optimizer=optimizer, scheduler=scheduler,
                                   what="fusion head").step
    if main:
        run_dir.mkdir(parents=True, exist_ok=True)
        write_json(run_dir / "config.json", resolved)

    result = TrainFusionResult(step=start, head_digest="", expert_digests_before=digests_before,
                               expert_digests_after=[])
    if cfg.iters > start:  # (average has nothing to train)
        loop = _train_head(cfg, detector, optimizer, scheduler, train_ds, val_ds, proposals,
                           device, rank, world, start, resolved)
        result.step = loop.step
        result.loss_history, result.val_history = loop.loss_history, loop.val_history
    detector.eval()
    result.expert_digests_after = [tensor_digest(e.state_dict()) for e in detector.experts]
    if result.expert_digests_after != digests_before:
        raise RuntimeError("stage 2 changed an expert's weights; experts must stay frozen")
    state = head.state_dict() if head is not None else {}
    result.head_digest = tensor_digest(state) if state else ""
    check_ranks_agree(result.head_digest, world=world, what="fusion heads")
    if main:
        save_weights(run_dir / "model.safetensors", state, resolved)
        if test_ds is not None:
            res = detect_all(test_ds, proposals, fused={cfg.method: detector}, device=device,
                             max_images=cfg.max_eval_images, progress=cfg.progress)[cfg.method]
            by_split, _ = stages.test_split_report(res.image_results(),
                                            condition_order(test_ds.parts[0].images))
            report: dict[str, Any] = {"step": result.step, "method": cfg.method,
                                      "modalities": mods, **by_split}
            if cfg.method != "late":  # late fusion has no per-expert weights
                report["mean_frame_weights_by_condition"] = mean_weights_by_condition(res)
            result.test = report
            write_json(run_dir / "test_eval.json", report)
            write_json(run_dir / "test_frames.json", frames_report(res))
        write_json(run_dir / "summary.json", {
            "step": result.step, "fusion_head_sha256": result.head_digest,
            "expert_weights_unchanged": True, "val_history": result.val_history})
    return result


def mean_weights_by_condition(res: MethodResults) -> dict[str, dict[str, float]]:
    """Mean per-frame expert weight per condition label and over all frames (``all``), over
    the frames where every sensor was present (a missing sensor's weight is 0 by
    construction and would say nothing about the gate's choice)."""
    groups: dict[str, list[np.ndarray]] = {}
    for f in res.frames:
        if (f.frame_weights.size and all(f.present)
                and not np.isnan(f.frame_weights).any()):
            groups.setdefault(f.condition, []).append(f.frame_weights)
            groups.setdefault("all", []).append(f.frame_weights)
    return {c: dict(zip(res.modalities, map(float, np.mean(ws, axis=0)), strict=True))
            for c, ws in groups.items()}


def _train_head(cfg: TrainFusionConfig, detector: FusedDetector,
                optimizer: torch.optim.Optimizer, scheduler: Any, train_ds: Dataset,
                val_ds: MultiModalDataset, proposals: SlidingWindowProposals,
                device: torch.device, rank: int, world: int, start: int,
                resolved: dict[str, Any]) -> TrainerResult:
    """The fusion head's steps from ``start`` to ``cfg.iters`` through `Trainer`: the frozen
    experts run in train mode (stage-2 dropout), the log adds the mean gate weights."""
    sampler = stages.build_region_sampler(cfg)
    loop_cfg, collate = cfg, collate_multimodal
    if cfg.expert_cache:
        train_ds = ExpertMapCache(dataset=train_ds, experts=list(detector.experts),
                                  device=device, proposals=proposals,
                                  progress=cfg.progress and rank == 0)
        # The maps are in this process's memory: no loader workers to copy them to.
        loop_cfg, collate = replace(cfg, workers=0), collate_cached
    elif DecodedFrames.fits(train_ds):
        # The same frames every epoch: decoded once, kept in this process (no workers).
        train_ds, loop_cfg = DecodedFrames(train_ds), replace(cfg, workers=0)
    for e in detector.experts:
        e.set_dropout(relu_p=cfg.relu_dropout, fc_p=cfg.fc_dropout)
    gate_window: list[Tensor] = []  # (M,) mean gate weights of the steps since the last row

    def step_loss(net: nn.Module, batch: MultiModalBatch,
                  generator: torch.Generator) -> StepOutput:
        detector.train()  # the experts' stage-2 dropout is on in train mode only
        out = fusion_training_step(detector, net, batch, proposals, sampler, generator, device,
                                   cfg.sensor_dropout, cfg.relu_dropout)
        if out.mean_weights is not None:
            gate_window.append(out.mean_weights.cpu())
        return StepOutput(loss=out.loss,
                          values={"fg_fraction": out.num_foreground / max(out.num_regions, 1)})

    def mean_gate_weights() -> dict[str, str]:
        text = (" ".join(f"{m}={float(w):.2f}" for m, w in
                         zip(detector.modalities, torch.stack(gate_window).mean(0), strict=True))
                if gate_window else "")
        gate_window.clear()
        return {"mean_gate_weights": text}

    def validation_ap() -> float:
        # Validation AP on the val split, which stage 2 trains on: there is no other
        # held-out split; it tracks fitting, not generalisation.
        res = detect_all(val_ds, proposals, fused={cfg.method: detector}, device=device,
                         max_images=cfg.max_eval_images)[cfg.method]
        return evaluate_by_condition(res.image_results(), 0.6)["all"].ap

    trainer = Trainer(config=loop_cfg, model=detector.fusion_head, optimizer=optimizer,
                      scheduler=scheduler, train_set=train_ds, collate_fn=collate,
                      step_fn=step_loss, evaluate=validation_ap, log_fields=LOG_FIELDS,
                      run_config=resolved, device=device, rank=rank, world=world,
                      name=f"train {cfg.method}/{'+'.join(detector.modalities)}",
                      train_set_name=f"{cfg.data}: the {cfg.train_split} split",
                      log_extra=mean_gate_weights)
    return trainer.run(start=start)
