"""Shipped models: a self-contained folder format, the models in the package, and loading.

A shipped model is one folder::

    NAME/
      model.json                  manifest: architecture, modalities, fusion method, image
                                  scale, sliding-window and flow settings, one entry per
                                  weights file with its sha256, training and test metrics
      expert-<modality>.safetensors   one per expert (``rgb+depth`` is written ``rgb_depth``)
      fusion-head.safetensors     the gate (mode, switching) or late-fusion classifier; absent
                                  for a single expert and for average fusion
      README.md                   the model card, rendered from the manifest

Loading reads JSON and safetensors only, so it never executes code from a file (no pickle,
no ``torch.load``). Every weights file is checked in this order, each failure an
`AdafuseError` naming the file: it parses as safetensors (a pickle or zip renamed
``.safetensors`` is recognised and refused), it holds exactly the tensors the architecture
has with the right shapes and dtypes, and its bytes match the manifest's sha256 (a flipped
byte is caught even when the shapes still fit).

`load_model` also accepts the run folders of ``adafuse train-expert`` (one expert) and
``adafuse train-fusion`` (which name their experts by path), so a fresh run can be used or
re-shipped with `save_model` (``adafuse export --out FOLDER``) without the paths.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save
from torch import Tensor, nn

from adafuse.core.errors import AdafuseError
from adafuse.data.flow import AUTO_BEFORE_RECORD, FLOW_METHODS, FlowSettings
from adafuse.data.modalities import get_modality
from adafuse.detector import (
    FUSION_METHODS,
    FusedDetector,
    build_fusion_head,
    gate_input_of,
)
from adafuse.models import ARCHITECTURES, FastRCNNExpert, build_expert
from adafuse.ops.proposals import (
    DEFAULT_ASPECT_RATIOS,
    DEFAULT_STRIDE_FRACTION,
    SlidingWindowProposals,
    geometric_heights,
)

__all__ = [
    "MANIFEST_NAME",
    "MODEL_FORMAT",
    "MODEL_FORMAT_VERSION",
    "ProposalSettings",
    "ShippedModel",
    "load_model",
    "render_card",
    "save_model",
    "write_expert_run",
    "zoo_dir",
    "zoo_names",
]

MANIFEST_NAME = "model.json"
CARD_NAME = "README.md"
MODEL_FORMAT = "adafuse-model"
MODEL_FORMAT_VERSION = 1
FUSION_HEAD_FILE = "fusion-head.safetensors"


def zoo_dir() -> Path:
    """The folder of the models shipped inside the package (``adafuse/zoo``)."""
    return Path(str(resources.files("adafuse.zoo")))


def zoo_names() -> list[str]:
    """Names of the shipped models (sub-folders of `zoo_dir` holding a manifest)."""
    root = zoo_dir()
    return sorted(p.name for p in root.iterdir() if (p / MANIFEST_NAME).is_file())


@dataclass(frozen=True)
class ProposalSettings:
    """The sliding windows a model was trained with, for 480-pixel-high images; for an image
    H pixels high the heights scale by H / 480 (as `adafuse.engine.train_expert` does).

    Attributes:
        min_height, max_height, height_step: window heights, `geometric_heights`.
        aspect_ratios: window width / height.
        stride_fraction: (horizontal, vertical) step as a fraction of the window size.
    """

    min_height: float = 24.0
    max_height: float = 480.0
    height_step: float = 1.5
    aspect_ratios: tuple[float, ...] = DEFAULT_ASPECT_RATIOS
    stride_fraction: tuple[float, float] = DEFAULT_STRIDE_FRACTION

    def build(self, image_height: int) -> SlidingWindowProposals:
        """The windows for images ``image_height`` pixels high."""
        k = image_height / 480.0
        heights = geometric_heights(self.min_height * k, self.max_height * k, self.height_step)
        return SlidingWindowProposals(heights=heights, aspect_ratios=self.aspect_ratios,
                                      stride_fraction=self.stride_fraction)

    def to_dict(self) -> dict[str, Any]:
        return {"min_height": self.min_height, "max_height": self.max_height,
                "height_step": self.height_step, "aspect_ratios": list(self.aspect_ratios),
                "stride_fraction": list(self.stride_fraction)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ProposalSettings:
        return cls(min_height=float(d["min_height"]), max_height=float(d["max_height"]),
                   height_step=float(d["height_step"]),
                   aspect_ratios=tuple(float(a) for a in d["aspect_ratios"]),
                   stride_fraction=tuple(float(s) for s in d["stride_fraction"]))


@dataclass
class ShippedModel:
    """A loaded model: M >= 1 experts and, for M >= 2, a fusion rule.

    Attributes:
        name: the model's name (folder name for shipped and run folders).
        arch: expert architecture (a key of `adafuse.models.ARCHITECTURES`).
        modalities: the experts' modalities, in the order of ``experts``.
        experts: the experts (eval mode).
        method: the fusion method (`adafuse.detector.FUSION_METHODS`), None for one expert.
        fusion_head: the gate or late-fusion classifier, None for one expert and average.
        box_source: ``"gated"`` or a modality (see `adafuse.detector.FusedDetector`).
        scale: the resize factor the experts were trained at (input frames are resized by it).
        proposals: the sliding windows.
        flow: optical-flow settings (used when a modality needs flow).
        info: the manifest's ``training``, ``metrics`` and ``source`` entries.
        source: where it was loaded from.
    """

    name: str
    arch: str
    modalities: tuple[str, ...]
    experts: list[FastRCNNExpert]
    method: str | None
    fusion_head: nn.Module | None
    box_source: str = "gated"
    scale: float = 1.0
    proposals: ProposalSettings = field(default_factory=ProposalSettings)
    flow: FlowSettings = field(default_factory=FlowSettings)
    info: dict[str, Any] = field(default_factory=dict)
    source: Path | None = None

    @property
    def is_fused(self) -> bool:
        return self.method is not None

    def fused_detector(self) -> FusedDetector:
        """The `FusedDetector` over the experts (an error for a single expert)."""
        if self.method is None:
            raise AdafuseError(f"model {self.name!r} is a single {self.modalities[0]} expert, "
                               "not a fused detector")
        return FusedDetector(experts=self.experts, modalities=self.modalities,
                             method=self.method, fusion_head=self.fusion_head,
                             box_source=self.box_source)


# -- weights files ---------------------------------------------------------------------------

def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _describe_foreign(data: bytes) -> str | None:
    """What a file that is not safetensors looks like, for the error message."""
    if data[:2] in (b"\x80\x02", b"\x80\x03", b"\x80\x04", b"\x80\x05"):
        return "a Python pickle (e.g. torch.save); adafuse never unpickles model files"
    if data[:4] == b"PK\x03\x04":
        return ("a zip archive (torch.save's format, which holds a pickle); adafuse never "
                "unpickles model files")
    return None


def _read_tensors(path: Path) -> tuple[dict[str, Tensor], bytes]:
    """(tensors, file bytes) of a safetensors file; AdafuseError naming ``path`` otherwise."""
    if not path.is_file():
        raise AdafuseError(f"{path}: missing weights file")
    data = path.read_bytes()
    foreign = _describe_foreign(data)
    if foreign is not None:
        raise AdafuseError(f"{path}: not a safetensors file but {foreign}")
    try:
        tensors = st_load(data)
    except (SafetensorError, ValueError, RuntimeError, OSError) as exc:
        raise AdafuseError(f"{path}: not a valid safetensors file ({exc})") from None
    return tensors, data


def _load_module_weights(module: nn.Module, path: Path, expected_sha256: str | None,
                         what: str) -> None:
    """Fill ``module`` from ``path`` after checking names, shapes, dtypes and the digest."""
    tensors, data = _read_tensors(path)
    expected = module.state_dict()
    missing = sorted(set(expected) - set(tensors))
    extra = sorted(set(tensors) - set(expected))

    def listing(names: list[str]) -> str:
        return ", ".join(names[:4]) + (f" and {len(names) - 4} more" if len(names) > 4 else "")

    if missing:
        raise AdafuseError(f"{path}: missing tensors for the {what}: {listing(missing)}")
    if extra:
        raise AdafuseError(f"{path}: unexpected tensors for the {what}: {listing(extra)}")
    for name, ref in expected.items():
        got = tensors[name]
        if tuple(got.shape) != tuple(ref.shape):
            raise AdafuseError(f"{path}: tensor {name} has shape {tuple(got.shape)}, the "
                               f"{what} needs {tuple(ref.shape)}")
        if got.dtype != ref.dtype:
            raise AdafuseError(f"{path}: tensor {name} is {got.dtype}, the {what} needs "
                               f"{ref.dtype}")
    if expected_sha256 is not None and _sha256(data) != expected_sha256:
        raise AdafuseError(f"{path}: contents do not match the sha256 in {MANIFEST_NAME} "
                           "(the file was modified or is corrupt)")
    module.load_state_dict(tensors)


def _file_name(modality: str) -> str:
    return f"expert-{modality.replace('+', '_')}.safetensors"


# -- loading ---------------------------------------------------------------------------------

def _manifest_error(path: Path, message: str) -> AdafuseError:
    return AdafuseError(f"{path}: {message}")


def _load_shipped(folder: Path) -> ShippedModel:
    path = folder / MANIFEST_NAME
    try:
        m = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise _manifest_error(path, f"cannot read the model manifest ({exc})") from None
    if not isinstance(m, dict) or m.get("format") != MODEL_FORMAT:
        raise _manifest_error(path, f"not an adafuse model manifest (no \"format\": "
                              f"\"{MODEL_FORMAT}\")")
    if m.get("format_version") != MODEL_FORMAT_VERSION:
        raise _manifest_error(path, f"format version {m.get('format_version')!r}; this adafuse "
                              f"reads version {MODEL_FORMAT_VERSION}")
    try:
        arch = str(m["arch"])
        modalities = tuple(str(e["modality"]) for e in m["experts"])
        method = m.get("method")
        box_source = str(m.get("box_source", "gated"))
        scale = float(m.get("scale", 1.0))
        proposals = ProposalSettings.from_dict(m["proposals"])
        flow = FlowSettings(**m.get("flow", {}))
    except (KeyError, TypeError, ValueError) as exc:
        raise _manifest_error(path, f"malformed manifest ({type(exc).__name__}: {exc})") from None
    if arch not in ARCHITECTURES:
        raise _manifest_error(path, f"unknown architecture {arch!r} (this adafuse has "
                              f"{', '.join(ARCHITECTURES)})")
    if flow.method not in FLOW_METHODS:
        raise _manifest_error(path, f"unknown flow method {flow.method!r}")
    if not modalities or len(set(modalities)) != len(modalities):
        raise _manifest_error(path, f"experts must name distinct modalities, got "
                              f"{list(modalities)}")
    if (method is None) != (len(modalities) == 1):
        raise _manifest_error(path, "a single expert has no fusion method and a fused model "
                              "needs one")
    if method is not None and method not in FUSION_METHODS:
        raise _manifest_error(path, f"unknown fusion method {method!r}")
    experts = []
    for entry in m["experts"]:
        mod = str(entry["modality"])
        try:
            channels = get_modality(mod).channels
            file = folder / str(entry["file"])
        except (AdafuseError, KeyError) as exc:
            raise _manifest_error(path, f"bad expert entry {entry!r} ({exc})") from None
        expert = build_expert(arch, in_channels=channels)
        _load_module_weights(expert, file, entry.get("sha256"), f"{arch} {mod} expert")
        experts.append(expert.eval())
    if flow.method == "auto" and any(get_modality(mod).needs_flow for mod in modalities):
        # Saved before manifests recorded the resolved method: the model's flow must be made
        # as it was in training, not as auto resolves today.
        flow = FlowSettings(method=AUTO_BEFORE_RECORD, max_flow_fraction=flow.max_flow_fraction)
    head = None
    if method is not None:
        c, p, _ = experts[0].feature_shape
        entry = m.get("fusion_head")
        gate_input = str(entry.get("gate_input", "regions")) if isinstance(entry, dict) else (
            "regions")
        try:
            head = build_fusion_head(method, arch, len(experts), c, p, gate_input)
        except AdafuseError as exc:
            raise _manifest_error(path, f"bad fusion head entry ({exc})") from None
        if head is not None:
            if not isinstance(entry, dict) or "file" not in entry:
                raise _manifest_error(path, f"a {method} model needs a \"fusion_head\" entry "
                                      "with a \"file\"")
            _load_module_weights(head, folder / str(entry["file"]), entry.get("sha256"),
                                 f"{method} fusion head")
            head.eval()
    info = {k: m[k] for k in ("training", "metrics", "source", "description") if k in m}
    return ShippedModel(name=str(m.get("name", folder.name)), arch=arch, modalities=modalities,
                        experts=experts, method=method, fusion_head=head,
                        box_source=box_source, scale=scale, proposals=proposals, flow=flow,
                        info=info, source=folder)


def _expert_proposals(cfg: Any) -> ProposalSettings:
    return ProposalSettings(min_height=cfg.proposal_min_height,
                            max_height=cfg.proposal_max_height,
                            height_step=cfg.proposal_height_step,
                            aspect_ratios=tuple(cfg.proposal_aspect_ratios),
                            stride_fraction=tuple(cfg.proposal_stride_fraction))


def _load_run(folder: Path) -> ShippedModel:
    # Imported here: run folders need the training engine's config readers, shipped models not.
    from adafuse.engine.experts_io import (
        flow_settings_for,
        load_expert_run,
        load_fusion_head,
        read_run_config,
    )

    kind, cfg = read_run_config(folder)
    source = {"run": str(folder.resolve())}
    if kind == "fusion":
        runs = [load_expert_run(e) for e in cfg["experts"]]
        method = str(cfg["method"])
        experts = [r.model.eval() for r in runs]
        head = load_fusion_head(folder, cfg, runs)
        first = runs[0].config
        flow = flow_settings_for(runs)
        source["experts"] = [str(r.run_dir.resolve()) for r in runs]
        return ShippedModel(name=folder.name, arch=first.arch,
                            modalities=tuple(r.modality for r in runs), experts=experts,
                            method=method, fusion_head=head,
                            box_source=str(cfg.get("box_source", "gated")), scale=first.scale,
                            proposals=_expert_proposals(first), flow=flow,
                            info={"source": source}, source=folder)
    run = load_expert_run(folder)  # read_run_config: an expert run
    # The resolved config travels into a shipped copy (save_model), so the copy can stand in
    # for this run again (write_expert_run).
    return ShippedModel(name=folder.name, arch=run.config.arch,
                        modalities=(run.modality,), experts=[run.model.eval()],
                        method=None, fusion_head=None, scale=run.config.scale,
                        proposals=_expert_proposals(run.config),
                        flow=FlowSettings(method=run.flow_method),
                        info={"source": source, "training": {"config": cfg}}, source=folder)


def load_model(path_or_name: str | os.PathLike[str]) -> ShippedModel:
    """A shipped model by name (`zoo_names`), a shipped-model folder (with ``model.json``), or
    a ``train-expert`` / ``train-fusion`` run folder."""
    path = Path(path_or_name)
    if path.is_dir():
        if (path / MANIFEST_NAME).is_file():
            return _load_shipped(path)
        if (path / "config.json").is_file():
            return _load_run(path)
        raise AdafuseError(f"{path}: neither a shipped model (no {MANIFEST_NAME}) nor a "
                           "training run (no config.json)")
    if path.exists():
        raise AdafuseError(f"{path}: a model is a folder (shipped model or training run), "
                           "not a file")
    name = str(path_or_name)
    if os.sep not in name and (zoo_dir() / name / MANIFEST_NAME).is_file():
        return _load_shipped(zoo_dir() / name)
    raise AdafuseError(f"{name}: no such model folder, and not a shipped model (shipped: "
                       f"{', '.join(zoo_names()) or 'none'})")


# -- shipped experts as training runs ---------------------------------------------------------

def write_expert_run(name_or_folder: str | os.PathLike[str], dest: str | os.PathLike[str]
                     ) -> Path:
    """A ``train-expert`` run folder at ``dest`` made from a shipped single-expert model, so
    that stage 2 (``train-fusion``, ``benchmark --expert``) can train on shipped experts.

    The folder gets ``config.json`` (the resolved training config the manifest records under
    ``training.config``), ``model.safetensors`` (the shipped weights file byte for byte, so
    fusion runs record the shipped sha256) and ``summary.json``. The model is loaded and
    checked first (`load_model`). A ``dest`` that already holds this model's run is reused;
    one holding anything else is an error (nothing is overwritten). Returns ``dest``.
    """
    model = load_model(name_or_folder)
    folder = model.source
    manifest_path = None if folder is None else Path(folder) / MANIFEST_NAME
    if manifest_path is None or not manifest_path.is_file():
        raise AdafuseError(f"{name_or_folder}: not a shipped model folder (a training run "
                           "can be used as an expert run as it is)")
    manifest = json.loads(manifest_path.read_text())
    if model.method is not None:
        raise AdafuseError(f"{manifest_path}: a {model.method} fusion, not a single expert")
    config = manifest.get("training", {}).get("config")
    if not isinstance(config, dict) or config.get("modality") != model.modalities[0]:
        raise AdafuseError(f"{manifest_path}: records no training config of its "
                           f"{model.modalities[0]} expert (training.config), so it cannot "
                           "stand in for a train-expert run")
    entry = manifest["experts"][0]
    weights = (Path(folder) / str(entry["file"])).read_bytes()
    summary = {"step": config.get("iters"), "shipped_model": model.name,
               "weights_sha256": _sha256(weights)}
    dest = Path(dest)
    if dest.exists():
        try:
            have = json.loads((dest / "summary.json").read_text())
        except (OSError, ValueError):
            have = {}
        if have == summary and (dest / "model.safetensors").is_file() and _sha256(
                (dest / "model.safetensors").read_bytes()) == summary["weights_sha256"]:
            return dest
        raise AdafuseError(f"{dest}: exists and does not hold the run of shipped model "
                           f"{model.name}; move it away or choose another folder")
    _write_folder(dest, [
        ("config.json", (json.dumps(config, indent=2, sort_keys=True) + "\n").encode()),
        ("model.safetensors", weights),
        ("summary.json", (json.dumps(summary, indent=2) + "\n").encode())])
    return dest


def _write_folder(folder: Path, files: Sequence[tuple[str, bytes]]) -> None:
    """Write ``files`` (name, bytes) as ``folder``: into a staging folder beside it, then one
    rename, so a reader never sees half a folder; an existing ``folder`` is replaced (the
    callers decide whether it may be)."""
    folder.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=folder.parent))
    try:
        staging.chmod(0o755)  # mkdtemp makes it private; a model folder is data to share
        for fname, data in files:
            (staging / fname).write_bytes(data)
        if folder.exists():
            shutil.rmtree(folder)
        os.replace(staging, folder)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


# -- saving ----------------------------------------------------------------------------------

def _weights_bytes(module: nn.Module, kind: str) -> bytes:
    tensors = {k: v.detach().cpu().contiguous().clone() for k, v in module.state_dict().items()}
    # Metadata is plain strings; no paths, so the file is the same wherever it was trained.
    return st_save(tensors, metadata={"format": MODEL_FORMAT, "content": kind})


def save_model(model: ShippedModel, folder: str | os.PathLike[str], *,
               name: str | None = None, description: str | None = None,
               training: Mapping[str, Any] | None = None,
               metrics: Mapping[str, Any] | None = None, overwrite: bool = False) -> Path:
    """Write ``model`` as a self-contained shipped folder (see the module docstring).

    ``training`` (commands, seed, data) and ``metrics`` (test AP ...) go into the manifest and
    the model card. The folder is written next to its destination and renamed into place;
    an existing ``folder`` is replaced only with ``overwrite`` and only if it is a shipped
    model itself.
    """
    folder = Path(folder)
    if folder.exists():
        if not overwrite:
            raise AdafuseError(f"{folder}: exists; pass --overwrite to replace it")
        if not (folder / MANIFEST_NAME).is_file():
            raise AdafuseError(f"{folder}: exists and is not a shipped model; refusing to "
                               "replace it")
    name = name or model.name
    files: list[tuple[str, bytes]] = []
    experts = []
    for mod, expert in zip(model.modalities, model.experts, strict=True):
        data = _weights_bytes(expert, f"{model.arch} {mod} expert")
        files.append((_file_name(mod), data))
        experts.append({"modality": mod, "file": _file_name(mod), "sha256": _sha256(data)})
    manifest: dict[str, Any] = {
        "format": MODEL_FORMAT, "format_version": MODEL_FORMAT_VERSION, "name": name,
        "description": description or _default_description(model),
        "arch": model.arch, "method": model.method, "box_source": model.box_source,
        "scale": model.scale, "proposals": model.proposals.to_dict(),
        # Resolved, so that the model is read back with the flow it uses now, whatever auto
        # resolves to where it is read.
        "flow": asdict(model.flow.resolved() if any(get_modality(m).needs_flow
                                                    for m in model.modalities) else model.flow),
        "experts": experts, "fusion_head": None,
    }
    if model.fusion_head is not None:
        data = _weights_bytes(model.fusion_head, f"{model.method} fusion head")
        files.append((FUSION_HEAD_FILE, data))
        manifest["fusion_head"] = {"file": FUSION_HEAD_FILE, "sha256": _sha256(data)}
        if model.method in ("mode", "switching"):
            manifest["fusion_head"]["gate_input"] = gate_input_of(model.fusion_head)
    recorded = model.info.get("training") or {}
    if training is None:
        training = recorded
    elif "config" in recorded and "config" not in training:
        # An expert's resolved config lets the copy stand in for its run (write_expert_run);
        # commands and notes given for the card must not drop it.
        training = {**training, "config": recorded["config"]}
    if training:
        manifest["training"] = dict(training)
    if metrics:
        manifest["metrics"] = dict(metrics)
    files.append((MANIFEST_NAME, (json.dumps(manifest, indent=2) + "\n").encode()))
    files.append((CARD_NAME, render_card(manifest).encode()))
    _write_folder(folder, files)
    return folder


def _default_description(model: ShippedModel) -> str:
    if model.method is None:
        return f"A single {model.arch} Fast R-CNN expert on {model.modalities[0]}."
    return (f"{model.method} fusion of {model.arch} Fast R-CNN experts on "
            f"{' and '.join(model.modalities)}.")


# -- model cards -----------------------------------------------------------------------------

def _pct(x: Any) -> str:
    return "n/a" if x is None else f"{100 * float(x):.1f}"


def render_card(manifest: Mapping[str, Any]) -> str:
    """The model card (Markdown) of a manifest: what the model is, its inputs, how it was
    trained (exact commands, seed, data), its test metrics and its files."""
    mods = [e["modality"] for e in manifest["experts"]]
    lines = [f"# {manifest['name']}", "", str(manifest.get("description", "")), ""]
    lines += ["| | |", "|---|---|",
              f"| architecture | {manifest['arch']} |",
              f"| modalities | {', '.join(mods)} |",
              f"| fusion | {manifest.get('method') or 'none (a single expert)'} |",
              f"| boxes | {manifest.get('box_source', 'gated')} |",
              f"| input scale | {manifest.get('scale', 1.0)} |"]
    head = manifest.get("fusion_head")
    if isinstance(head, dict) and "gate_input" in head:
        lines.append(f"| gate input | {head['gate_input']} |")
    lines.append("")
    lines += ["Use it:", "", "```",
              f"adafuse detect --model {manifest['name']} --input DIR --out OUT",
              "```", ""]
    training = manifest.get("training")
    if training:
        lines += ["## Training", ""]
        for key in ("seed", "data"):
            if key in training:
                lines.append(f"- {key}: {training[key]}")
        for key, digest in training.get("source_weights_sha256", {}).items():
            lines.append(f"- the trained run's `{key}` sha256: `{digest}`")
        if training.get("notes"):
            lines.append(f"- notes: {training['notes']}")
        if training.get("commands"):
            lines += ["", "The commands that trained it:", "", "```"]
            lines += list(training["commands"])
            lines += ["```"]
        lines.append("")
    metrics = manifest.get("metrics")
    if metrics:
        lines += ["## Test metrics", "", str(metrics.get("what", "")), ""]
        ap = metrics.get("ap_iou_0.6", {})
        if ap:
            lines += ["| subset | AP at IoU 0.6 (%) |", "|---|---|"]
            lines += [f"| {k} | {_pct(v)} |" for k, v in ap.items()]
            lines.append("")
        for key in ("recall_iou_0.6", "eer_iou_0.6", "ap_iou_0.4", "eer_iou_0.4"):
            if key in metrics:
                lines.append(f"- {key.replace('_', ' ')}: {_pct(metrics[key])} %")
        if metrics.get("command"):
            lines += ["", "Measured with:", "", "```", *metrics["command"], "```"]
        lines.append("")
        # Test worlds of other dataset seeds: what to expect of a world it never saw.
        other = metrics.get("other_worlds") or []
        if other:
            lines += ["On worlds it was not trained on (test splits of other dataset seeds):", "",
                      "| data | frames | AP at IoU 0.6 (%) |", "|---|---|---|"]
            lines += [f"| {w['data']} | {w['frames']} | {_pct(w['ap_iou_0.6'])} |"
                      for w in other]
            commands = [w["command"] for w in other if w.get("command")]
            if commands:
                lines += ["", "Measured with:", "", "```", *commands, "```"]
            lines.append("")
    lines += ["## Files", "", "| file | sha256 |", "|---|---|"]
    entries: Sequence[Mapping[str, Any]] = list(manifest["experts"])
    if manifest.get("fusion_head"):
        entries = [*entries, manifest["fusion_head"]]
    lines += [f"| {e['file']} | `{e['sha256']}` |" for e in entries]
    lines += ["", "Weights are safetensors (no code is executed on loading); "
              f"`{MANIFEST_NAME}` is the manifest `adafuse.deploy.zoo.load_model` reads.", ""]
    return "\n".join(lines)

