"""The project's dataset format (docs/dataset.md, "On disk"): ``DIR/annotations.json``, COCO
plus adafuse's fields (``modalities``, ``splits``, ``condition_labels``, per-image ``sequence``,
``frame_index``, ``modalities``, ``conditions``), beside one folder of PNG files per modality.

Every writer writes it (InOutDoor-Sim in `adafuse.data.synth.dataset`, the converters of real
datasets and of a user's own data through `adafuse.data.real.writer`) and every reader reads it
through `load_annotations` / `load_dataset_index`. This module owns the format's version.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from adafuse.core.errors import AdafuseError
from adafuse.core.files import read_json

__all__ = ["ANNOTATIONS_NAME", "FORMAT_VERSION", "SIM_CONDITIONS", "SIM_GENERATOR",
           "check_dataset_output", "condition_order", "load_annotations",
           "load_dataset_index"]

ANNOTATIONS_NAME = "annotations.json"
# Written as ``info.version`` into annotations.json and as ``format_version`` into the writer's
# config. 2: InOutDoor-Sim's many worlds (one per sequence), people where the robot meets
# them, the reasonable-protocol counting policy. A converted dataset's files mean the same in
# version 1 as in 2 (only the simulator changed), so both are read; a simulated dataset must
# be version 2.
FORMAT_VERSION = 2
_CONVERTED_VERSIONS = (1, 2)
# ``info.generator`` of InOutDoor-Sim datasets.
SIM_GENERATOR = "adafuse.synth"
# InOutDoor-Sim's condition labels (``conditions.label`` of an image), in the order every
# table lists them.
SIM_CONDITIONS = ("bright_indoor", "dark_indoor", "outdoor", "motion_blur")


def load_annotations(path: str | Path) -> dict[str, Any]:
    """Read an annotations.json with a clear error for a missing or malformed file, a COCO key
    missing, or a format version this adafuse does not read."""
    path = Path(path)
    data = read_json(path, "annotations")
    if not isinstance(data, dict):
        raise AdafuseError(f"{path}: not a COCO annotations object (a JSON object with "
                           "images, annotations and categories)")
    for key in ("images", "annotations", "categories"):
        if key not in data:
            raise AdafuseError(f"{path}: missing the COCO key {key!r}")
    info = data.get("info") if isinstance(data.get("info"), dict) else {}
    version = info.get("version")
    if info.get("generator") == SIM_GENERATOR and version != FORMAT_VERSION:
        raise AdafuseError(
            f"{path}: an InOutDoor-Sim dataset of format version {version!r}; this "
            f"adafuse reads version {FORMAT_VERSION} (many worlds, the reasonable counting "
            f"policy). Regenerate it: adafuse synth --out {path.parent} --overwrite "
            f"--preset {info.get('preset', 'default')} --seed {info.get('seed', 0)}")
    if info.get("converter") is not None and version not in _CONVERTED_VERSIONS:
        raise AdafuseError(f"{path}: a converted dataset of format version {version!r}; this "
                           f"adafuse reads versions {', '.join(map(str, _CONVERTED_VERSIONS))}. "
                           "Convert it again with `adafuse convert`")
    return data


def load_dataset_index(root: str | Path) -> dict[str, Any]:
    """Read ``root/annotations.json`` with one-line errors for a missing folder or file."""
    root = Path(root)
    if not root.is_dir():
        raise AdafuseError(f"{root}: no such dataset folder")
    return load_annotations(root / ANNOTATIONS_NAME)


def condition_order(images: Iterable[Mapping[str, Any]]) -> list[str]:
    """The condition labels of ``images`` (image records of annotations.json) in a fixed
    order: InOutDoor-Sim's first, in `SIM_CONDITIONS` order, then any other, sorted."""
    present = {str((im.get("conditions") or {}).get("label")) for im in images}
    return [c for c in SIM_CONDITIONS if c in present] + sorted(present - set(SIM_CONDITIONS))


def check_dataset_output(out: Path, *, overwrite: bool, marker: str, kind: str,
                         sources: Iterable[Path] = ()) -> None:
    """Refuse a folder a dataset writer must not write into: a file; one that is or holds a
    source folder; a non-empty one without ``overwrite``; with it, one that does not hold a
    dataset this writer made (its config file ``marker``; ``kind`` names such a dataset in
    the message), so that --overwrite never replaces an arbitrary folder; one whose parent
    cannot be created or written."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise AdafuseError(f"{out} exists and is not a folder")
    resolved = out.resolve()
    for src in sources:
        s = Path(src).resolve()
        if s == resolved or resolved in s.parents:
            raise AdafuseError(f"{out} is or contains the source folder {src}; choose another "
                               "output folder")
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise AdafuseError(f"{out} is not empty; pass --overwrite to replace it")
        if not (out / marker).is_file():
            raise AdafuseError(f"{out} is not empty and does not hold {kind} (no {marker}); "
                               "refusing to replace it even with --overwrite")
    parent = resolved.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise AdafuseError(f"cannot create the folder {parent}: {exc.strerror}") from None
    if not os.access(parent, os.W_OK):
        raise AdafuseError(f"cannot write to {parent}")
