"""Shared fixtures: one tiny InOutDoor-Sim dataset per test session (12 frames, 160x120)."""

from __future__ import annotations

from pathlib import Path

import pytest

from adafuse.data.synth.dataset import SynthConfig, generate_dataset


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory) -> Path:
    """12 frames (2 per sequence: train 4, val 4, test 4), 160x120. Treat as read-only: tests
    that write (caches, edits) copy it first."""
    out = tmp_path_factory.mktemp("tiny") / "data"
    generate_dataset(out, SynthConfig.resolve(preset="tiny", frames=12), workers=1,
                     progress=False, contact_sheet=False)
    return out
