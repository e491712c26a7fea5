"""The models shipped with adafuse: one folder each (``model.json``, safetensors weights,
``README.md`` model card). Load them with ``adafuse.Detector.load(NAME)``; the format is
described in `adafuse.deploy.zoo`. This package holds data only."""
