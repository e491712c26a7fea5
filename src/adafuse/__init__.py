"""adafuse: adaptive multimodal fusion (mixture of deep experts) for people detection."""

__version__ = "0.1.0"
