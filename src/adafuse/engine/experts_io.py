"""Loading trained runs: expert runs (``adafuse train-expert``) and the trained fusion heads of
``adafuse train-fusion`` runs."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torch import nn

from adafuse.core.errors import AdafuseError
from adafuse.core.files import read_json
from adafuse.data.flow import AUTO_BEFORE_RECORD, FlowSettings
from adafuse.data.modalities import get_modality
from adafuse.detector import build_fusion_head
from adafuse.engine.checkpoint import load_weights
from adafuse.engine.train_expert import TrainExpertConfig, build_proposals, config_from_run
from adafuse.models import FastRCNNExpert, build_expert
from adafuse.ops import SlidingWindowProposals

__all__ = ["ExpertRun", "check_compatible", "flow_settings_for", "load_expert_run",
           "load_fusion_head", "read_run_config", "shared_proposals"]

WEIGHTS_NAME = "model.safetensors"


@dataclass
class ExpertRun:
    """A trained expert: its run folder, resolved stage-1 config, model and weights digest.

    ``flow_method`` is the optical-flow method its training inputs were made with (resolved:
    never ``auto``), which its inputs must be made with again wherever it is used; experts
    without flow carry it too and ignore it.
    """

    run_dir: Path
    config: TrainExpertConfig
    model: FastRCNNExpert
    weights_sha256: str
    flow_method: str

    @property
    def modality(self) -> str:
        return self.config.modality


def load_expert_run(run_dir: str | Path) -> ExpertRun:
    """Read ``run_dir/config.json`` and ``run_dir/model.safetensors`` (no pickle)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise AdafuseError(f"{run_dir}: no such expert run folder")
    weights = run_dir / WEIGHTS_NAME
    if not weights.is_file():
        raise AdafuseError(f"{weights}: missing; is {run_dir} a finished train-expert run?")
    cfg = config_from_run(run_dir)
    state, _ = load_weights(weights)
    model = build_expert(cfg.arch, in_channels=get_modality(cfg.modality).channels)
    try:
        model.load_state_dict(state)
    except (RuntimeError, KeyError) as exc:
        raise AdafuseError(f"{weights}: does not fit a {cfg.arch} {cfg.modality} expert "
                           f"({str(exc).splitlines()[0]})") from None
    model.eval()
    digest = hashlib.sha256(weights.read_bytes()).hexdigest()
    return ExpertRun(run_dir=run_dir, config=cfg, model=model, weights_sha256=digest,
                     flow_method=_trained_flow_method(run_dir, cfg.flow_method))


def _trained_flow_method(run_dir: Path, configured: str) -> str:
    """The resolved flow method ``config.json`` records (``flow_method_resolved``). ``auto``
    follows the installation, so a run is never read back through it: a run without the
    record (none written by this version) and ``auto`` gets `AUTO_BEFORE_RECORD`."""
    saved = read_json(run_dir / "config.json", "run config")
    recorded = saved.get("flow_method_resolved")
    if isinstance(recorded, str) and recorded != "auto":
        return recorded
    return AUTO_BEFORE_RECORD if configured == "auto" else configured


def flow_settings_for(runs: list[ExpertRun]) -> FlowSettings:
    """The flow settings that the flow-reading experts among ``runs`` were trained with (the
    defaults when none reads flow). Experts whose flow was made differently cannot share one
    input stream: AdafuseError naming them."""
    flow_runs = [r for r in runs if get_modality(r.modality).needs_flow]
    methods = {r.flow_method for r in flow_runs}
    if len(methods) > 1:
        raise AdafuseError("the flow experts were trained on different optical flow: "
                           + ", ".join(f"{r.run_dir} ({r.flow_method})" for r in flow_runs))
    return FlowSettings(method=methods.pop() if methods else "auto")


_SHARED_KEYS = ("arch", "scale", "proposal_min_height", "proposal_max_height",
                "proposal_height_step", "proposal_aspect_ratios", "proposal_stride_fraction")


def check_compatible(runs: list[ExpertRun]) -> None:
    """Experts fused together must differ only in modality: same architecture (one gate
    shape), same image scale and the same sliding windows (they score the same regions)."""
    if len(runs) < 2:
        raise AdafuseError(f"fusion needs at least 2 expert runs, got {len(runs)}")
    mods = [r.modality for r in runs]
    if len(set(mods)) != len(mods):
        raise AdafuseError(f"expert runs repeat a modality: {', '.join(mods)}")
    first = runs[0]
    for r in runs[1:]:
        for key in _SHARED_KEYS:
            a, b = getattr(first.config, key), getattr(r.config, key)
            if (list(a) if isinstance(a, tuple | list) else a) != (
                    list(b) if isinstance(b, tuple | list) else b):
                raise AdafuseError(f"{r.run_dir}: {key} is {b!r} but {first.run_dir} has "
                                   f"{a!r}; fused experts must share it")


def shared_proposals(runs: list[ExpertRun], image_height: int) -> SlidingWindowProposals:
    """The sliding windows all (compatible) experts were trained with."""
    return build_proposals(runs[0].config, image_height)


def read_run_config(run_dir: str | Path) -> tuple[str, dict[str, Any]]:
    """('expert' or 'fusion', the saved config) of a run folder; AdafuseError naming the file
    if it is unreadable or neither kind."""
    path = Path(run_dir) / "config.json"
    try:
        cfg = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise AdafuseError(f"{path}: cannot read the run config ({exc})") from None
    if "method" in cfg and "experts" in cfg:
        return "fusion", cfg
    if "modality" in cfg and "arch" in cfg:
        return "expert", cfg
    raise AdafuseError(f"{path}: neither a train-expert nor a train-fusion run config")


def load_fusion_head(run_dir: str | Path, cfg: dict[str, Any], runs: list[ExpertRun]
                     ) -> nn.Module | None:
    """The trained fusion head of the train-fusion run ``run_dir`` (``cfg`` its config) over
    the loaded expert ``runs``, in eval mode; None for ``average``. Refuses experts whose
    weights changed since the head was trained (its gate fits the old ones)."""
    run_dir = Path(run_dir)
    check_compatible(runs)
    recorded = cfg.get("expert_weights_sha256")
    if recorded and [r.weights_sha256 for r in runs] != list(recorded):
        changed = [str(r.run_dir) for r, d in zip(runs, recorded, strict=False)
                   if r.weights_sha256 != d]
        raise AdafuseError(f"{run_dir / 'config.json'}: expert weights changed since this "
                           f"fusion was trained ({', '.join(changed)}); its gate fits the old "
                           "experts")
    method = str(cfg["method"])
    c, p, _ = runs[0].model.feature_shape
    head = build_fusion_head(method, runs[0].config.arch, len(runs), c, p,
                             str(cfg.get("gate_input", "regions")))
    if head is None:
        return None
    weights = run_dir / WEIGHTS_NAME
    state, _ = load_weights(weights)
    try:
        head.load_state_dict(state)
    except (RuntimeError, KeyError) as exc:
        raise AdafuseError(f"{weights}: does not fit a {method} head "
                           f"({str(exc).splitlines()[0]})") from None
    return head.eval()
