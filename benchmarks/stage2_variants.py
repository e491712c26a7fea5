"""Stage-2 variants beyond the paper's frozen-expert mixture, measured against it (issue 16).

The paper's stage 2 trains the gate alone: the experts' class probabilities p_i are fixed and
MoDE outputs F = sum_i g_i p_i, which always lies between the experts' own probabilities. This
script trains three departures from it in one small loop (AdamW at lr 0.001 for the gate, the
benchmark's MoDE settings: 1500 steps, 2 images x 64 regions, 25% foreground, half of the
background hard negatives, the paper's dropout 0.1 / 0.5 on the frozen experts), then
evaluates MoDE and the two experts as they are after it on every test frame:

* ``frozen``: the paper's stage 2 (the control, in this same loop);
* ``cls``: each expert's class layer (the linear layer on its pooled 64x6x6 maps) is trained
  jointly with the gate on the mixture likelihood (``--cls-lr``), so stage 2 can re-fit the
  experts on frames they never saw, as late fusion's classifier does;
* ``res``: each expert's logits get a zero-initialised residual MLP (FC 64 + ReLU -> FC 2) on
  its own maps, trained jointly (``--cls-lr``); at step 0 this is exactly the paper's MoDE;
* ``logodds``: the gate's outputs become unnormalised weights a_i = softplus(xi) of the
  experts' person log-odds l_i, F_person = sigmoid(sum_i a_i l_i + b), trained with
  cross-entropy: evidence from two experts can add up, which a mixture of probabilities
  cannot do (boxes are averaged with a_i / sum_j a_j).

Outputs in OUT: ``config.json`` (the resolved settings), ``test_eval.json`` (MoDE's AP per
condition at IoU 0.6 and 0.4, as `adafuse train-fusion` writes it, so that
`benchmarks/runs_over_seeds.py` reads it; ``experts`` holds the experts' AP at 0.6 after
stage 2). Nothing is written into the library's formats: these are experiments, not models.

    python benchmarks/stage2_variants.py --variant cls --data data/sim \\
        --experts demo/shipped/cifarnet-rgb demo/shipped/cifarnet-depth --out runs/exp/cls-s0
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch
from torch import Tensor, nn
from torch.utils.data import ConcatDataset, DataLoader
from tqdm import tqdm

from adafuse.core.errors import AdafuseError
from adafuse.data.annotations import condition_order, load_dataset_index
from adafuse.data.multimodal import MultiModalDataset, collate_multimodal
from adafuse.detector import FusedDetector
from adafuse.engine.experts_io import flow_settings_for, load_expert_run, shared_proposals
from adafuse.engine.fused_eval import detect_all
from adafuse.engine.metrics import evaluate_by_condition
from adafuse.engine.stages import build_region_sampler
from adafuse.engine.train_fusion import (
    build_fused_detector,
    build_fusion_config,
    build_fusion_optimizer,
)
from adafuse.fusion import Fusion, FusionRule, gate_weights, mixture_nll, person_log_odds
from adafuse.ops import sample_regions

VARIANTS = ("frozen", "cls", "res", "logodds")


class ResidualClassifier(nn.Module):
    """An expert's class layer plus a zero-initialised MLP on the same input (R, D) -> (R, 2)."""

    def __init__(self, linear: nn.Linear, hidden: int = 64) -> None:
        super().__init__()
        self.linear = linear
        self.mlp = nn.Sequential(nn.Linear(linear.in_features, hidden), nn.ReLU(),
                                 nn.Linear(hidden, linear.out_features))
        # Zero last layer: training starts from the expert's own logits.
        nn.init.zeros_(self.mlp[2].weight)
        nn.init.zeros_(self.mlp[2].bias)

    def forward(self, x: Tensor) -> Tensor:
        return self.linear(x) + self.mlp(x)


class LogOddsRule(FusionRule):
    """The ``logodds`` variant as a fusion rule: weights a_i = softplus(xi) (0 for a missing
    sensor), F_person = sigmoid(sum_i a_i l_i + bias); boxes averaged with a_i / sum_j a_j.
    Not bounded by the experts (evidence adds up), so the evaluation scores every window."""

    name = "logodds"
    bounded_by_experts = False

    def __init__(self, head: nn.Module, bias: Tensor) -> None:
        super().__init__(head)
        self.bias = bias

    def combine(self, probs: Tensor, present: Tensor, head_output: Tensor | None) -> Fusion:
        a = nn.functional.softplus(head_output) * present.to(probs.dtype)
        p = torch.sigmoid((a * person_log_odds(probs)).sum(1) + self.bias)
        return Fusion(probs=torch.stack([1 - p, p], dim=1),
                      weights=a / a.sum(1, keepdim=True).clamp_min(1e-12))


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--variant", choices=VARIANTS, required=True,
                    help="frozen (the paper's), cls, res or logodds; see the module docstring")
    ap.add_argument("--experts", nargs=2, required=True, metavar="RUN_DIR",
                    help="the RGB and depth expert runs (train-expert folders)")
    ap.add_argument("--data", required=True, help="dataset folder (its val and test splits)")
    ap.add_argument("--out", required=True, help="output folder (must not hold a result)")
    ap.add_argument("--iters", type=int, default=1500, help="stage-2 steps (default 1500)")
    ap.add_argument("--lr", type=float, default=0.001, help="the gate's AdamW lr (0.001)")
    ap.add_argument("--cls-lr", type=float, default=1e-4,
                    help="lr of the experts' class layers (cls) or residual MLPs (res)")
    ap.add_argument("--cls-wd", type=float, default=0.0005,
                    help="their weight decay (default 0.0005)")
    ap.add_argument("--seed", type=int, default=0, help="training seed (default 0)")
    ap.add_argument("--split", default="val", choices=("val", "train+val"),
                    help="the frames stage 2 learns from (default val, the paper's)")
    return ap.parse_args(argv)


def run(args: argparse.Namespace) -> dict:
    out = Path(args.out)
    if (out / "test_eval.json").exists():
        raise AdafuseError(f"{out}: already holds a result; choose another --out")
    index = load_dataset_index(Path(args.data))
    torch.manual_seed(args.seed)  # before the runs load: building a model draws from it
    runs = [load_expert_run(r) for r in args.experts]
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(vars(args), indent=1))
    device = torch.device("cpu")
    # The benchmark's MoDE settings (sampling, dropout, AdamW groups) from the library's
    # stage-2 config, so that the control is the library's stage 2 in all but the loop.
    cfg = build_fusion_config(data=args.data, method="mode", experts=args.experts,
                              out=args.out, iters=args.iters, optimizer="adamw", lr=args.lr,
                              seed=args.seed, train_split=args.split)
    det = build_fused_detector("mode", runs)
    det.freeze_experts()
    for mod in det.fusion_head.modules():
        if hasattr(mod, "reset_parameters"):
            mod.reset_parameters()
    expert_params: list[nn.Parameter] = []
    for e in det.experts:
        if args.variant == "cls":
            for p in e.head.cls_score.parameters():
                p.requires_grad_(True)
                expert_params.append(p)
        elif args.variant == "res":
            e.head.cls_score = ResidualClassifier(e.head.cls_score)
            expert_params += list(e.head.cls_score.mlp.parameters())
        e.set_dropout(relu_p=cfg.relu_dropout, fc_p=cfg.fc_dropout)
    optimizer = build_fusion_optimizer(det.fusion_head, cfg)
    if expert_params:
        optimizer.add_param_group({"params": expert_params, "lr": args.cls_lr,
                                   "weight_decay": args.cls_wd})
    bias = nn.Parameter(torch.zeros(()))
    if args.variant == "logodds":
        optimizer.add_param_group({"params": [bias], "weight_decay": 0.0})

    mods = list(det.modalities)
    flow, scale = flow_settings_for(runs), runs[0].config.scale
    parts = [MultiModalDataset(root=args.data, split=s, modalities=mods, scale=scale, flow=flow,
                               annotations=index) for s in args.split.split("+")]
    train_set = parts[0] if len(parts) == 1 else ConcatDataset(parts)
    proposals = shared_proposals(runs, parts[0][0].size[0])
    sampler = build_region_sampler(cfg)
    generator = torch.Generator().manual_seed(args.seed)
    loader_generator = torch.Generator().manual_seed(args.seed)
    experts = list(det.experts)
    step, start = 0, time.time()
    bar = tqdm(total=args.iters, desc=f"stage 2 ({args.variant})", unit="step")
    while step < args.iters:
        loader = DataLoader(train_set, batch_size=cfg.images_per_batch, shuffle=True,
                            generator=loader_generator, collate_fn=collate_multimodal,
                            num_workers=1)
        for batch in loader:
            if step >= args.iters:
                break
            det.train()  # stage-2 dropout on the experts; their batch norm stays frozen
            with torch.no_grad():
                fmaps = [e.backbone(x.to(device)) for e, x in zip(experts, batch.images,
                                                                  strict=True)]
                def score(i: int, b: Tensor, fmaps: list[Tensor] = fmaps) -> Tensor:
                    return torch.stack([e.score_regions(f[i:i + 1], b)
                                        for e, f in zip(experts, fmaps, strict=True)]).mean(0)

                sampled = list(sample_regions(sampler, proposals, batch.boxes, batch.ignore,
                                              batch.sizes, generator=generator, score_fn=score))
                regions = [s.boxes for s in sampled]
                labels = [s.labels for s in sampled]
                maps = [e.head.conv(e.head.pool(f, regions)) for e, f in zip(experts, fmaps,
                                                                             strict=True)]
            y = torch.cat(labels)
            # With grad: the class layers (or residual MLPs) that cls / res train.
            probs = torch.stack([torch.softmax(e.head.cls_score(e.head.fc(m)), dim=1)
                                 for e, m in zip(experts, maps, strict=True)], dim=1)
            logits = det.fusion_head(maps)
            if args.variant == "logodds":
                a = nn.functional.softplus(logits)
                fused = (a * person_log_odds(probs)).sum(1) + bias
                loss = nn.functional.binary_cross_entropy_with_logits(fused, y.float())
                weights = a / a.sum(1, keepdim=True)
            else:
                weights = gate_weights(logits)
                loss = mixture_nll(weights, probs, y)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            step += 1
            bar.update(1)
            if step % 100 == 0:
                bar.set_postfix(loss=f"{float(loss.detach()):.4f}", w=" ".join(
                    f"{float(v):.2f}" for v in weights.detach().mean(0)))
    bar.close()

    det.eval()
    if args.variant == "logodds":
        # The same experts and gate, fused by the variant's own rule (no library code patched).
        det = FusedDetector(experts=experts, modalities=mods, method="logodds",
                            fusion_head=det.fusion_head,
                            rule=LogOddsRule(det.fusion_head, bias.detach())).eval()
    test_set = MultiModalDataset(root=args.data, split="test", modalities=mods, scale=scale,
                                 flow=flow, annotations=index)
    results = detect_all(test_set, proposals, fused={"mode": det},
                         experts=dict(zip(mods, experts, strict=True)), device=device,
                         progress=True)
    conditions = condition_order(test_set.parts[0].images)
    report: dict = {"variant": args.variant, "train_seconds": round(time.time() - start),
                    "modalities": mods, "experts": {}}
    for iou in (0.6, 0.4):
        by = evaluate_by_condition(results["mode"].image_results(), iou, conditions=conditions)
        report[f"iou_{iou}"] = {k: v.as_json() for k, v in by.items()}
    for mod in mods:
        by = evaluate_by_condition(results[f"expert:{mod}"].image_results(), 0.6,
                                   conditions=conditions)
        report["experts"][mod] = {k: round(100 * v.ap, 1) for k, v in by.items()}
    (out / "test_eval.json").write_text(json.dumps(report, indent=1))
    return report


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    try:
        report = run(args)
    except AdafuseError as exc:
        sys.exit(f"error: {exc}")
    mode = {k: round(100 * v["ap"], 1) for k, v in report["iou_0.6"].items()}
    print(f"MoDE ({args.variant}) AP@0.6:", mode)
    for mod, ap in report["experts"].items():
        print(f"expert {mod} after stage 2 AP@0.6:", ap)


if __name__ == "__main__":
    main()
