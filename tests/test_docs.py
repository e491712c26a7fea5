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
