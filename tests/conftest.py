"""Shared fixtures: one tiny InOutDoor-Sim dataset per test session (8 frames, 160x120)."""

from __future__ import annotations

from pathlib import Path

import pytest

from adafuse.data.synth.dataset import SynthConfig, generate_dataset


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory) -> Path:
    """8 frames (2 per sequence: train 4, val 2, test 2), 160x120. Treat as read-only: tests
    that write (caches, edits) copy it first."""
    out = tmp_path_factory.mktemp("tiny") / "data"
    generate_dataset(out, SynthConfig.resolve(preset="tiny", frames=8), workers=1,
                     progress=False, contact_sheet=False)
    return out
