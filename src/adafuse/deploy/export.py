"""ONNX export of a model: backbones, region heads and the fusion rule in one graph.

The graph (`ExportableDetector`) takes

* one image per expert, ``image_<modality>``: (1, C, H, W) float32, encoded and
  mean-subtracted as the experts were trained (`adafuse.deploy.inputs.FrameEncoder`; BGR and
  jet BGR minus the Fast R-CNN pixel means), H and W free;
* ``rois``: (R, 4) float32 (x1, y1, x2, y2) pixel boxes, R free (the model's sliding windows,
  `adafuse.deploy.zoo.ProposalSettings.build`);
* ``present`` (fused models only): (M,) bool, which sensors delivered the frame (pass zeros as
  a missing sensor's image);

and returns per region ``scores`` (R,) the fused person probability, ``boxes`` (R, 4) the fused
boxes (x1, y1, x2, y2) before clipping, and for fused models ``weights`` (R, M) the experts'
weights and ``expert_scores`` (R, M). Proposals, clipping, the score threshold and NMS stay
outside the graph, as the sidecar JSON written next to the ``.onnx`` file says: they are a
few lines with any NMS (e.g. ``torchvision.ops.nms`` or OpenCV's ``dnn.NMSBoxes``).

It is exported with PyTorch's TorchScript-based exporter (``dynamo=False``): RoI max pooling
becomes ONNX ``MaxRoiPool`` (RoI Align ``RoiAlign``) through torchvision's registered
symbolics, which the dynamo exporter does not translate.
"""

from __future__ import annotations

import json
import os
import warnings
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn
from torchvision.ops import roi_align, roi_pool

from adafuse.core.errors import AdafuseError
from adafuse.data.modalities import PIXEL_MEANS_BGR, get_modality
from adafuse.deploy.zoo import ShippedModel
from adafuse.fusion import build_rule, fuse_regions, run_fusion_head
from adafuse.models.fast_rcnn import ALIGN_SAMPLING_RATIO
from adafuse.ops.sampling import PERSON

__all__ = ["DEFAULT_OPSET", "ExportableDetector", "example_inputs", "export_onnx",
           "onnxruntime_check"]

DEFAULT_OPSET = 17


class ExportableDetector(nn.Module):
    """The model's per-region computation without data-dependent Python control flow, so it
    traces to one static graph. Same numbers as `FusedDetector.forward` (and
    `FastRCNNExpert.forward` for a single expert); see the module docstring for the inputs.

    Args:
        model: a loaded `ShippedModel`.
    """

    def __init__(self, *, model: ShippedModel) -> None:
        super().__init__()
        self.modalities = tuple(model.modalities)
        self.experts = nn.ModuleList(model.experts)
        self.method = model.method
        self.fusion_head = model.fusion_head
        self.rule = build_rule(model.method, model.fusion_head) if model.is_fused else None
        self.box_source = model.box_source
        self.eval()

    @property
    def input_names(self) -> list[str]:
        names = [f"image_{m.replace('+', '_')}" for m in self.modalities] + ["rois"]
        return names + (["present"] if self.method is not None else [])

    @property
    def output_names(self) -> list[str]:
        base = ["scores", "boxes"]
        return base + (["weights", "expert_scores"] if self.method is not None else [])

    def _expert(self, k: int, image: Tensor, rois: Tensor
                ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(features (R, C, P, P), probs (R, 2), person boxes (R, 4), frame features (1, C))
        of expert k."""
        e = self.experts[k]
        head = e.head
        fmap = e.backbone(image)
        indexed = torch.cat([torch.zeros_like(rois[:, :1]), rois], dim=1)
        if head.pooling == "align":
            pooled = roi_align(fmap, indexed, head.pool_size, head.spatial_scale,
                               sampling_ratio=ALIGN_SAMPLING_RATIO, aligned=True)
        else:
            pooled = roi_pool(fmap, indexed, head.pool_size, head.spatial_scale)
        features = head.conv(pooled)
        hidden = head.fc(features)
        probs = torch.softmax(head.cls_score(hidden), dim=1)
        deltas = head.bbox_pred(hidden)
        boxes = e.box_coder.decode(deltas[:, 4 * PERSON:4 * PERSON + 4], rois)
        return features, probs, boxes, fmap.mean(dim=(2, 3))

    def forward(self, *inputs: Tensor) -> tuple[Tensor, ...]:
        m = len(self.modalities)
        images, rois = inputs[:m], inputs[m]
        outs = [self._expert(k, images[k], rois) for k in range(m)]
        if self.method is None:
            _, probs, boxes, _ = outs[0]
            return probs[:, PERSON], boxes
        present = inputs[m + 1].to(torch.bool)
        probs = torch.stack([o[1] for o in outs], dim=1)            # (R, M, 2)
        expert_boxes = torch.stack([o[2] for o in outs], dim=1)     # (R, M, 4)
        mask = present.view(1, m).expand(probs.shape[0], m)
        head_output = None
        if self.fusion_head is not None:
            context = ([o[3].expand(probs.shape[0], -1) for o in outs]
                       if getattr(self.fusion_head, "frame_context", False) else None)
            head_output = run_fusion_head(self.fusion_head, [o[0] for o in outs], mask, probs,
                                          context)
        # The rule's own arithmetic (adafuse.fusion.rules), without the checks on tensor
        # values that a traced graph cannot make (the sidecar says what needs every sensor).
        fused = fuse_regions(self.rule, probs, mask, head_output, expert_boxes,
                             box_source=self.box_source, modalities=self.modalities,
                             check=False)
        return fused.probs[:, PERSON], fused.boxes, fused.weights, probs[:, :, PERSON]


def example_inputs(model: ShippedModel, height: int = 480, width: int = 640,
                   seed: int = 0) -> tuple[Tensor, ...]:
    """Inputs of `ExportableDetector` for an ``height`` x ``width`` frame: random
    mean-subtracted images, the model's sliding windows, every sensor present."""
    g = torch.Generator().manual_seed(seed)
    images = [torch.randn((1, get_modality(m).channels, height, width), generator=g) * 60.0
              for m in model.modalities]
    rois = model.proposals.build(height)((height, width))
    extra = [torch.ones(len(model.modalities), dtype=torch.bool)] if model.is_fused else []
    return (*images, rois, *extra)


def export_onnx(model: ShippedModel, path: str | os.PathLike[str], *, height: int = 480,
                width: int = 640, opset: int = DEFAULT_OPSET, overwrite: bool = False
                ) -> Path:
    """Write ``path`` (the graph) and ``path + ".json"`` (how to feed it: modalities, pixel
    means, windows, thresholds). Needs the ``onnx`` package (``pip install
    'adafuse[export]'``)."""
    path = Path(path)
    sidecar = path.with_name(path.name + ".json")
    for p in (path, sidecar):
        if p.exists() and not overwrite:
            raise AdafuseError(f"{p}: exists; pass --overwrite to replace it")
    try:
        import onnx  # noqa: F401 - torch's exporter needs it
    except ImportError:
        raise AdafuseError("ONNX export needs the onnx package: pip install 'adafuse[export]'"
                           ) from None
    net = ExportableDetector(model=model)
    inputs = example_inputs(model, height, width)
    dynamic: dict[str, dict[int, str]] = {"rois": {0: "regions"}}
    for name in net.input_names[:len(model.modalities)]:
        dynamic[name] = {2: "height", 3: "width"}
    for name in net.output_names:
        dynamic[name] = {0: "regions"}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    with warnings.catch_warnings():
        # The TorchScript exporter warns that it is deprecated and about traced constants
        # that are in fact fixed (pool size, expert count); the result is checked by tests.
        warnings.simplefilter("ignore")
        torch.onnx.export(net, inputs, str(tmp), input_names=net.input_names,
                          output_names=net.output_names, dynamic_axes=dynamic,
                          opset_version=opset, dynamo=False)
    tmp.replace(path)
    sidecar.write_text(json.dumps(_sidecar(model, net, height, width, opset), indent=2) + "\n")
    return path


def _sidecar(model: ShippedModel, net: ExportableDetector, height: int, width: int,
             opset: int) -> dict[str, Any]:
    return {
        "model": model.name, "opset": opset, "traced_at": [height, width],
        "inputs": net.input_names, "outputs": net.output_names,
        "modalities": list(model.modalities), "method": model.method,
        "encoding": {
            "channel_order": "BGR for every 3-channel group (rgb as BGR, depth as jet BGR)",
            "pixel_means_bgr": list(PIXEL_MEANS_BGR),
            "depth_jet_range_m": [0.5, 8.0],
            "scale": model.scale,
        },
        "proposals": {**model.proposals.to_dict(),
                      "note": "heights scale by image height / 480; see "
                              "adafuse.deploy.zoo.ProposalSettings"},
        "flow": asdict(model.flow),
        "postprocess": {"clip_to_image": True, "score_threshold": 0.05, "nms_iou": 0.3,
                        "max_detections": 100,
                        "note": "not in the graph: drop scores <= threshold, NMS, keep the "
                                "best 100"},
    }


def onnxruntime_check(model: ShippedModel, path: str | os.PathLike[str], *, height: int = 480,
                      width: int = 640, seed: int = 1) -> dict[str, float]:
    """Max abs difference per output between onnxruntime on ``path`` and PyTorch on the same
    inputs (another random frame than the one traced). Needs ``onnxruntime``. Boxes are
    pixels: float32 rounding alone is ~3e-5 at 500 px."""
    try:
        import onnxruntime as ort
    except ImportError:
        raise AdafuseError("the check needs onnxruntime: pip install 'adafuse[export]'"
                           ) from None
    net = ExportableDetector(model=model)
    inputs = example_inputs(model, height, width, seed=seed)
    with torch.no_grad():
        expected = net(*inputs)
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    feed = {n: t.numpy() for n, t in zip(net.input_names, inputs, strict=True)}
    got = session.run(net.output_names, feed)
    return {name: float((torch.from_numpy(g) - e).abs().max()) if e.numel() else 0.0
            for name, g, e in zip(net.output_names, got, expected, strict=True)}
