"""docs/dataset.md documents the sensor and ground-truth parameters the code uses."""

from __future__ import annotations

import re
from dataclasses import fields
from pathlib import Path

import pytest

from adafuse.data.synth.frames import GroundTruthPolicy
from adafuse.data.synth.sensors import DepthSensorModel, RGBCameraModel

DOC = Path(__file__).resolve().parents[1] / "docs" / "dataset.md"


@pytest.mark.parametrize("model", [RGBCameraModel, DepthSensorModel, GroundTruthPolicy])
def test_parameter_tables_match_the_code(model):
    rows = dict(re.findall(r"^\| `(\w+)` \| ([^|]+) \|", DOC.read_text(), flags=re.M))
    for f in fields(model):
        assert f.name in rows, f"{model.__name__}.{f.name} is not documented in {DOC.name}"
        assert float(rows[f.name]) == pytest.approx(float(f.default)), f.name


def test_presets_table_matches_the_code():
    from adafuse.data.synth.sequences import PRESETS

    rows = re.findall(r"^\| `(\w+)` \| ([\d, ]+) \| ([\d, ]+) \| [^|]+ \| (\d+)x(\d+) \| (\d+) \|$",
                      DOC.read_text(), flags=re.M)
    table = {name: (tuple(map(int, worlds.split(","))), tuple(map(int, frames.split(","))),
                    (int(w), int(h)), int(total))
             for name, worlds, frames, w, h, total in rows}
    assert table == {name: (p.sequences, p.frames, (p.width, p.height),
                            sum(p.frames_per_sequence())) for name, p in PRESETS.items()}


# The README and the current docs (not the dated lab pages, which are records of their day)
# name only modules, objects and files that exist.
ROOT = DOC.parents[1]
CURRENT_DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def _resolves(ref: str) -> bool:
    import importlib

    parts = ref.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        for name in parts[i:]:
            if not hasattr(obj, name):
                return False
            obj = getattr(obj, name)
        return True
    return False


@pytest.mark.parametrize("doc", CURRENT_DOCS, ids=lambda p: p.name)
def test_docs_name_only_python_objects_that_exist(doc):
    refs = set(re.findall(r"`(adafuse(?:\.[A-Za-z_]\w*)+)", doc.read_text()))
    assert sorted(r for r in refs if not _resolves(r)) == []


@pytest.mark.parametrize("doc", CURRENT_DOCS, ids=lambda p: p.name)
def test_docs_name_only_files_that_exist(doc):
    text = doc.read_text()
    modules = re.findall(r"\b(?:src/adafuse/)?((?:core|ops|data|models|fusion|detector|engine|"
                         r"deploy|cli)/[a-z_/]+\.py)\b", text)
    others = re.findall(r"\b((?:tests|benchmarks)/[a-z_0-9]+\.py)\b", text)
    missing = [m for m in modules if not (ROOT / "src" / "adafuse" / m).is_file()]
    missing += [o for o in others if not (ROOT / o).is_file()]
    assert missing == []
