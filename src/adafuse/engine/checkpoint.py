"""Training checkpoints as single safetensors files, loaded without executing anything.

One file holds everything needed to continue a run exactly:

* tensors: ``model.<name>`` (the weights), ``optim.<param index>.<key>`` (optimizer state such
  as SGD momentum buffers), ``rng.torch`` and ``rng.cuda.<i>`` (generator states, uint8) and
  ``rng.numpy`` (the Mersenne-Twister key, uint32 stored as int64);
* safetensors metadata (strings): ``adafuse.checkpoint`` (format version), ``step``,
  ``config`` (the resolved run config, JSON), ``optimizer`` (the optimizer state without its
  tensors: param groups and non-tensor per-parameter entries, JSON), ``scheduler`` (its
  state_dict, JSON), ``rng`` (numpy and Python ``random`` states without the arrays, JSON) and
  ``sha256`` (a digest of all tensors, so a flipped byte is caught, not only a truncated file).

Files are written to a temporary file in the same folder, flushed to disk and renamed over the
old one (``os.replace`` is atomic), so a kill at any moment leaves either the previous or the new
checkpoint, never a partial one. Never uses ``torch.load`` (pickle).
"""

from __future__ import annotations

import hashlib
import json
import random
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save as st_save
from torch import Tensor

from adafuse.core.errors import AdafuseError
from adafuse.core.files import atomic_write_bytes, tensor_digest

__all__ = [
    "CHECKPOINT_FORMAT",
    "Checkpoint",
    "capture_rng_state",
    "load_checkpoint",
    "load_matching_weights",
    "load_weights",
    "restore_rng_state",
    "save_checkpoint",
    "save_weights",
]

CHECKPOINT_FORMAT = "1"


@dataclass
class Checkpoint:
    """A loaded checkpoint (see the module docstring for the file layout)."""

    model: dict[str, Tensor]
    optimizer: dict[str, Any]  # a torch optimizer state_dict
    scheduler: dict[str, Any]
    step: int
    config: dict[str, Any]
    rng: dict[str, Any]


def capture_rng_state() -> tuple[dict[str, Tensor], dict[str, Any]]:
    """(tensors, JSON-able) states of torch (CPU and CUDA), numpy and Python ``random``."""
    tensors = {"rng.torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"rng.cuda.{i}"] = s
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    tensors["rng.numpy"] = torch.from_numpy(np.asarray(keys, np.int64))
    py_version, py_state, py_gauss = random.getstate()
    meta = {
        "numpy": {"kind": kind, "pos": int(pos), "has_gauss": int(has_gauss),
                  "cached_gaussian": float(cached)},
        "python": {"version": py_version, "state": list(py_state), "gauss": py_gauss},
    }
    return tensors, meta


def restore_rng_state(rng: dict[str, Any]) -> None:
    """Inverse of `capture_rng_state` (``rng`` as in `Checkpoint.rng`)."""
    if "torch" in rng:
        torch.set_rng_state(rng["torch"])
    cuda = rng.get("cuda", [])
    if cuda and torch.cuda.is_available() and len(cuda) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(cuda)
    if "numpy" in rng and "numpy_keys" in rng:
        n = rng["numpy"]
        np.random.set_state((n["kind"], rng["numpy_keys"].numpy().astype(np.uint32), n["pos"],
                             n["has_gauss"], n["cached_gaussian"]))
    if "python" in rng:
        p = rng["python"]
        random.setstate((p["version"], tuple(p["state"]), p["gauss"]))


def _split_optimizer(state: dict[str, Any]) -> tuple[dict[str, Tensor], dict[str, Any]]:
    tensors: dict[str, Tensor] = {}
    plain: dict[str, dict[str, Any]] = {}
    for idx, entries in state["state"].items():
        for key, value in entries.items():
            if isinstance(value, Tensor):
                tensors[f"optim.{idx}.{key}"] = value
            else:
                plain.setdefault(str(idx), {})[key] = value
    return tensors, {"param_groups": state["param_groups"], "plain_state": plain}


def save_checkpoint(
    path: str | Path,
    *,
    model: dict[str, Tensor],
    optimizer: dict[str, Any],
    scheduler: dict[str, Any],
    step: int,
    config: dict[str, Any],
) -> None:
    """Atomically write a checkpoint; the current RNG states are captured as well.

    Args:
        model: the model's state_dict (unwrapped from DDP).
        optimizer: ``optimizer.state_dict()``; scheduler: ``scheduler.state_dict()``.
        step: number of optimisation steps done.
        config: the resolved run config (JSON-able).
    """
    tensors: dict[str, Tensor] = {f"model.{k}": v for k, v in model.items()}
    opt_tensors, opt_meta = _split_optimizer(optimizer)
    tensors.update(opt_tensors)
    rng_tensors, rng_meta = capture_rng_state()
    tensors.update(rng_tensors)
    # safetensors refuses shared or non-contiguous storage: store independent CPU copies.
    tensors = {k: v.detach().cpu().contiguous().clone() for k, v in tensors.items()}
    metadata = {
        "adafuse.checkpoint": CHECKPOINT_FORMAT,
        "step": str(int(step)),
        "config": json.dumps(config, sort_keys=True),
        "optimizer": json.dumps(opt_meta),
        "scheduler": json.dumps(scheduler),
        "rng": json.dumps(rng_meta),
        "sha256": tensor_digest(tensors),
    }
    atomic_write_bytes(Path(path), st_save(tensors, metadata=metadata))


def _read(path: Path) -> tuple[dict[str, Tensor], dict[str, str]]:
    if not path.is_file():
        raise AdafuseError(f"{path}: no such checkpoint file")
    try:
        with safe_open(str(path), framework="pt", device="cpu") as fh:
            metadata = dict(fh.metadata() or {})
            tensors = {k: fh.get_tensor(k) for k in fh.keys()}  # noqa: SIM118 - not a dict
    except Exception as exc:  # safetensors raises its own error types for malformed files
        raise AdafuseError(
            f"{path}: corrupt or not a safetensors checkpoint ({type(exc).__name__}: {exc})"
        ) from None
    expected = metadata.get("sha256")
    if expected is not None and tensor_digest(tensors) != expected:
        raise AdafuseError(f"{path}: corrupt checkpoint (tensor checksum mismatch)")
    return tensors, metadata


def load_checkpoint(path: str | Path) -> Checkpoint:
    """Read a checkpoint written by `save_checkpoint`; AdafuseError naming the file if it is
    missing, truncated, altered or of another kind."""
    path = Path(path)
    tensors, meta = _read(path)
    if meta.get("adafuse.checkpoint") != CHECKPOINT_FORMAT:
        raise AdafuseError(f"{path}: not an adafuse training checkpoint (format "
                           f"{meta.get('adafuse.checkpoint')!r}, expected {CHECKPOINT_FORMAT!r})")
    try:
        step = int(meta["step"])
        config = json.loads(meta["config"])
        opt_meta = json.loads(meta["optimizer"])
        scheduler = json.loads(meta["scheduler"])
        rng_meta = json.loads(meta["rng"])
    except (KeyError, ValueError) as exc:
        raise AdafuseError(f"{path}: corrupt checkpoint metadata ({exc})") from None
    model = {k[len("model."):]: v for k, v in tensors.items() if k.startswith("model.")}
    state: dict[int, dict[str, Any]] = {}
    for k, v in tensors.items():
        if k.startswith("optim."):
            _, idx, key = k.split(".", 2)
            state.setdefault(int(idx), {})[key] = v
    for idx, entries in opt_meta.get("plain_state", {}).items():
        state.setdefault(int(idx), {}).update(entries)
    optimizer = {"state": state, "param_groups": opt_meta["param_groups"]}
    rng: dict[str, Any] = dict(rng_meta)
    if "rng.torch" in tensors:
        rng["torch"] = tensors["rng.torch"]
    cuda = sorted((int(k.rsplit(".", 1)[1]), v) for k, v in tensors.items()
                  if k.startswith("rng.cuda."))
    rng["cuda"] = [v for _, v in cuda]
    if "rng.numpy" in tensors:
        rng["numpy_keys"] = tensors["rng.numpy"]
    return Checkpoint(model=model, optimizer=optimizer, scheduler=scheduler, step=step,
                      config=config, rng=rng)


def save_weights(path: str | Path, state_dict: dict[str, Tensor], config: dict[str, Any]) -> None:
    """Atomically write model weights only (for later stages), with the run config."""
    tensors = {k: v.detach().cpu().contiguous().clone() for k, v in state_dict.items()}
    metadata = {"adafuse.weights": "1", "config": json.dumps(config, sort_keys=True),
                "sha256": tensor_digest(tensors)}
    atomic_write_bytes(Path(path), st_save(tensors, metadata=metadata))


def load_weights(path: str | Path) -> tuple[dict[str, Tensor], dict[str, Any]]:
    """(state_dict, config) from `save_weights` or the model part of a checkpoint."""
    path = Path(path)
    tensors, meta = _read(path)
    try:
        config = json.loads(meta.get("config", "{}"))
    except ValueError as exc:
        raise AdafuseError(f"{path}: corrupt weights metadata ({exc})") from None
    if meta.get("adafuse.checkpoint"):
        tensors = {k[len("model."):]: v for k, v in tensors.items() if k.startswith("model.")}
    return tensors, config


def load_matching_weights(model: torch.nn.Module, path: str | Path) -> dict[str, Any]:
    """Initialise ``model`` from a weights file: every tensor whose name and shape match one of
    the model's parameters or buffers is copied, the rest of the model keeps its values.

    ``path`` is a safetensors file (`save_weights` output, a checkpoint, or any safetensors
    state dict with the model's names) or a train-expert run folder (its model.safetensors).
    Nothing is unpickled. Returns a report: the file, its sha256, the names loaded, the
    model's names left as they were, and the file's names that did not fit (with shapes).
    AdafuseError when fewer than half of the model's tensors fit (a file of another
    architecture shares a few bias shapes by chance; loading just those would be nonsense).
    """
    path = Path(path)
    if path.is_dir():
        path = path / "model.safetensors"
    if not path.is_file():
        raise AdafuseError(f"{path}: no such weights file (give a .safetensors file or a "
                           "train-expert run folder)")
    tensors, _ = load_weights(path)
    own = model.state_dict()
    loaded = [n for n, v in tensors.items() if n in own and own[n].shape == v.shape]
    mismatched = {n: f"{tuple(v.shape)} in the file, {tuple(own[n].shape)} here"
                  for n, v in tensors.items() if n in own and own[n].shape != v.shape}
    if 2 * len(loaded) < len(own):
        sample = ", ".join(sorted(tensors)[:3]) or "none"
        raise AdafuseError(f"{path}: only {len(loaded)} of this model's {len(own)} tensors are "
                           f"in it with the same name and shape (its first names: {sample}); "
                           "is it another architecture?")
    with torch.no_grad():
        for name in loaded:
            own[name].copy_(tensors[name].to(own[name].dtype))
    return {"file": str(path.resolve()),
            "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
            "loaded": sorted(loaded), "kept": sorted(set(own) - set(loaded)),
            "mismatched": mismatched,
            "unused": sorted(set(tensors) - set(own))}
