"""adafuse: adaptive multimodal fusion (mixture of deep experts) for people detection.

``adafuse.Detector`` (`adafuse.deploy.detector.Detector`) is the Python API for trained and
shipped models; it is imported on first use, so ``import adafuse`` stays cheap.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"
__all__ = ["Detector", "__version__"]

if TYPE_CHECKING:
    from adafuse.deploy.detector import Detector


def __getattr__(name: str) -> Any:
    if name == "Detector":
        from adafuse.deploy.detector import Detector

        return Detector
    raise AttributeError(f"module 'adafuse' has no attribute {name!r}")
