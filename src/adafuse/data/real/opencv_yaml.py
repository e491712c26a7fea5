"""Reading OpenCV-style YAML files (``cv::FileStorage``), e.g. InOutDoor's annotations.

OpenCV writes ``%YAML:1.0`` as the first line, which is not a valid YAML directive (YAML wants
``%YAML 1.0`` followed by ``---``), so PyYAML rejects such files as they are. OpenCV may also tag
matrices ``!!opencv-matrix``, a tag PyYAML's safe loader refuses. This reader blanks the
directive line (keeping line numbers), composes the document with PyYAML's safe composer and
builds plain Python values from the node tree itself, remembering the line of every mapping,
key and list item, so that a missing or malformed field can be reported as ``FILE:LINE``.

Result types: mappings are `YamlMap` (a dict), sequences `YamlSeq` (a list), scalars int, float,
bool, None or str as YAML 1.1 resolves them (``832`` -> int, ``832.`` -> float, quoted -> str).
Values under unknown tags (``!!opencv-matrix``) are built by their node kind, without the tag.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from adafuse.data.real.problems import bad

__all__ = ["YamlMap", "YamlSeq", "load_opencv_yaml", "parse_opencv_yaml"]


class YamlMap(dict):
    """A YAML mapping. ``line``: 1-based line where it starts; ``key_lines``: key -> line."""

    line: int
    key_lines: dict[Any, int]

    def line_of(self, key: Any) -> int:
        """The line of ``key`` if present, else the mapping's own line."""
        return self.key_lines.get(key, self.line)


class YamlSeq(list):
    """A YAML sequence. ``line``: 1-based line where it starts; ``item_lines``: per item."""

    line: int
    item_lines: list[int]


_STANDARD_SCALARS = {
    "tag:yaml.org,2002:null", "tag:yaml.org,2002:bool", "tag:yaml.org,2002:int",
    "tag:yaml.org,2002:float", "tag:yaml.org,2002:str", "tag:yaml.org,2002:timestamp",
}


def _build(node: yaml.Node, scalars: yaml.SafeLoader, path: str) -> Any:
    line = node.start_mark.line + 1
    if isinstance(node, yaml.MappingNode):
        out = YamlMap()
        out.line, out.key_lines = line, {}
        for key_node, value_node in node.value:
            key = _build(key_node, scalars, path)
            if isinstance(key, (dict, list)):
                raise bad(path, "a mapping key must be a plain value", key_node.start_mark.line + 1)
            if key in out:
                raise bad(path, f"duplicate key {key!r} (first on line {out.key_lines[key]})",
                          key_node.start_mark.line + 1)
            out.key_lines[key] = key_node.start_mark.line + 1
            out[key] = _build(value_node, scalars, path)
        return out
    if isinstance(node, yaml.SequenceNode):
        seq = YamlSeq(_build(item, scalars, path) for item in node.value)
        seq.line = line
        seq.item_lines = [item.start_mark.line + 1 for item in node.value]
        return seq
    if node.tag in _STANDARD_SCALARS:
        try:
            return scalars.construct_object(node, deep=True)
        except (yaml.YAMLError, ValueError) as exc:
            raise bad(path, f"bad value {node.value!r} ({exc})", line) from None
    return node.value  # a scalar under an unknown tag: its text


def parse_opencv_yaml(text: str, path: str | Path = "<string>") -> Any:
    """Parse OpenCV-style YAML ``text`` (``path`` only names it in errors).

    Returns the document's root value (usually a `YamlMap`). Raises BadInputError for an empty
    document or a syntax error (naming the line).
    """
    path = str(path)
    lines = text.split("\n")
    if lines and lines[0].lstrip("\ufeff").startswith("%YAML:"):
        lines[0] = ""  # blank, not removed: line numbers stay those of the file
    body = "\n".join(lines)
    try:
        node = yaml.compose(body, Loader=yaml.SafeLoader)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        problem = exc.problem or exc.context or "syntax error"
        raise bad(path, f"not valid YAML: {problem}",
                  mark.line + 1 if mark is not None else None) from None
    except yaml.YAMLError as exc:
        raise bad(path, f"not valid YAML: {exc}") from None
    if node is None:
        raise bad(path, "empty YAML document")
    return _build(node, yaml.SafeLoader(""), path)


def load_opencv_yaml(path: str | Path) -> Any:
    """Read and parse an OpenCV-style YAML file (see `parse_opencv_yaml`)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise bad(path, "no such file") from None
    except OSError as exc:
        raise bad(path, f"cannot read: {exc.strerror}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise bad(path, f"not UTF-8 text (byte {exc.start})") from None
    return parse_opencv_yaml(text, path)
