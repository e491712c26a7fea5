"""Deployment: trained models on live frames and folders of images, shipped models, ONNX.

Sits between the engine and the CLI: it may use the data encoders, the detector, the models
and the engine's run loaders; nothing below imports it.

* `adafuse.deploy.detector`: `Detector`, the Python API (`Detector.load`, ``det(rgb, depth)``).
* `adafuse.deploy.frame_detect`: `FrameRunner`, the detector's per-frame computation.
* `adafuse.deploy.zoo`: the shipped-model folder format, `load_model`, `save_model`.
* `adafuse.deploy.inputs`: in-memory frames to the experts' inputs (the dataset's encodings).
* `adafuse.deploy.regions`: exact RoI pooling by table look-up, the linear pre-filter.
* `adafuse.deploy.sources`, `adafuse.deploy.annotate`, `adafuse.deploy.run`,
  `adafuse.deploy.output`, `adafuse.deploy.resume`: ``adafuse detect`` (input folders,
  drawing, videos, COCO results, resuming).
* `adafuse.deploy.export`: ONNX export of the fused detector.
"""

from adafuse.deploy.detector import STAGES, Detector, FrameDetections, MissingSensorError
from adafuse.deploy.zoo import ShippedModel, load_model, save_model, zoo_names

__all__ = ["STAGES", "Detector", "FrameDetections", "MissingSensorError", "ShippedModel",
           "load_model", "save_model", "zoo_names"]
