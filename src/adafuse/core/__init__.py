"""Core types and small ops shared by every layer (no imports from other adafuse layers)."""
