"""Comparing the settings a run was made with to the settings of a command that would
continue it (``--resume``, a benchmark reusing a run folder, a detect output resumed)."""

from __future__ import annotations

import json
import os
from collections.abc import Collection, Mapping
from pathlib import Path
from typing import Any

from adafuse.core.errors import AdafuseError

__all__ = ["check_resume", "settings_diff"]


def _normalise(key: str, value: Any, path_keys: Collection[str]) -> Any:
    if key not in path_keys or value is None:
        return value
    if isinstance(value, list | tuple):
        return [os.path.realpath(str(v)) for v in value]
    return os.path.realpath(str(value))


def settings_diff(saved: Mapping[str, Any], current: Mapping[str, Any], *,
                  ignore: Collection[str] = (), path_keys: Collection[str] = (),
                  defaults: Mapping[str, Any] | None = None) -> list[str]:
    """The keys of ``current`` (except ``ignore``) whose value differs from ``saved``'s, in
    ``current``'s order. Values compare as JSON (a tuple equals the saved list); keys in
    ``path_keys`` compare as resolved paths, so ``data`` and ``./data`` are the same; a key of
    ``defaults`` missing from ``saved`` (a setting added after it was written) has its value
    there."""
    current = json.loads(json.dumps(current))
    saved = {**(defaults or {}), **saved}
    return [k for k in current if k not in ignore
            and _normalise(k, saved.get(k), path_keys) != _normalise(k, current[k], path_keys)]


def check_resume(saved: Mapping[str, Any], current: Mapping[str, Any], *,
                 resumable: Collection[str], path_keys: Collection[str], path: Path,
                 defaults: Mapping[str, Any] | None = None) -> None:
    """Refuse to resume the checkpoint at ``path`` whose settings differ from ``current``
    (except the keys in ``resumable``; `settings_diff`)."""
    diff = settings_diff(saved, current, ignore=resumable, path_keys=path_keys,
                         defaults=defaults)
    if diff:
        details = ", ".join(f"{k}: {saved.get(k)!r} -> {current[k]!r}" for k in diff)
        raise AdafuseError(f"{path}: cannot --resume with different settings ({details})")
