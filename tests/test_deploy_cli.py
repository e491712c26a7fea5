"""``adafuse detect`` and ``adafuse export`` (ONNX and the shipped-model folder)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from adafuse.cli import main as cli_main
from adafuse.core.errors import AdafuseError
from adafuse.deploy import STAGES, Detector, load_model, save_model
from adafuse.deploy.annotate import VideoSink
from adafuse.deploy.export import ExportableDetector, example_inputs
from adafuse.deploy.sources import open_source
from test_deploy import random_model


def test_detect_on_a_dataset_split_writes_coco_results_frames_and_video(tiny_data, tmp_path,
                                                                        capsys):
    out = tmp_path / "out"
    assert cli_main(["detect", "--model", "mode-rgbd-cifarnet", "--input", str(tiny_data),
                     "--out", str(out), "--quiet", "--threads", "2"]) == 0
    printed = capsys.readouterr().out
    assert "4 frames" in printed and "frames/s" in printed
    results = json.loads((out / "results.json").read_text())
    ann = json.loads((tiny_data / "annotations.json").read_text())
    test_ids = {im["id"] for im in ann["images"] if im["split"] == "test"}
    assert results and {r["image_id"] for r in results} <= test_ids
    for r in results[:20]:
        assert r["category_id"] == 1 and len(r["bbox"]) == 4 and r["bbox"][2] > 0
        assert set(r["gate_weights"]) == {"rgb", "depth"}
        assert abs(sum(r["gate_weights"].values()) - 1) < 1e-3
    # Scorable with pycocotools against the dataset's own annotations.
    from pycocotools.coco import COCO

    gt = COCO(str(tiny_data / "annotations.json"))
    assert len(gt.loadRes(str(out / "results.json")).getAnnIds()) == len(results)
    frames = json.loads((out / "frames.json").read_text())
    assert [f["image_id"] for f in frames] == sorted(test_ids)
    assert all(set(f["frame_gate_weights"]) == {"rgb", "depth"} for f in frames)
    for f in frames:
        img = cv2.imread(str(out / f["annotated"]))
        assert img.shape == (120, 320, 3)  # RGB and depth panels side by side
    for seq in ("test00", "test01"):  # one video per sequence, two frames each
        video = cv2.VideoCapture(str(out / f"video-{seq}.mp4"))
        assert video.get(cv2.CAP_PROP_FRAME_COUNT) == 2
    run = json.loads((out / "run.json").read_text())
    assert run["model"] == "mode-rgbd-cifarnet" and run["frames"] == 4
    assert set(run["mean_stage_ms"]) == set(STAGES)
    # Never overwrites without --overwrite; never replaces what it did not write.
    assert cli_main(["detect", "--model", "mode-rgbd-cifarnet", "--input", str(tiny_data),
                     "--out", str(out), "--quiet"]) == 2
    assert "exists; pass --overwrite" in capsys.readouterr().err
    assert cli_main(["detect", "--model", "mode-rgbd-cifarnet", "--input", str(tiny_data),
                     "--out", str(out), "--quiet", "--overwrite", "--split", "val",
                     "--no-frames", "--no-video"]) == 0
    assert not (out / "frames").exists() and not list(out.glob("video*.mp4"))
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    assert cli_main(["detect", "--model", "mode-rgbd-cifarnet", "--input", str(tiny_data),
                     "--out", str(other), "--quiet", "--overwrite"]) == 2
    assert "not an adafuse detect output" in capsys.readouterr().err
    assert (other / "notes.txt").exists()


def _plain_folder(tiny_data: Path, root: Path) -> Path:
    """rgb/ and depth/ of the first tiny test sequence's two frames; the second frame has no
    depth file."""
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    ann = json.loads((tiny_data / "annotations.json").read_text())
    test = [im for im in ann["images"] if im["sequence"] == ann["splits"]["test"][0]]
    for i, im in enumerate(test):
        shutil.copy(tiny_data / im["modalities"]["rgb"], root / "rgb" / f"{i:06d}.png")
        if i == 0:
            shutil.copy(tiny_data / im["modalities"]["depth"], root / "depth" / f"{i:06d}.png")
    return root


def test_detect_on_a_plain_folder_renormalises_a_missing_depth_file(tiny_data, tmp_path):
    folder = _plain_folder(tiny_data, tmp_path / "rec")
    src = open_source(folder)
    assert src.kind == "folder" and [f.image_id for f in src] == [1, 2]
    assert set(src.frames[1].files) == {"rgb"}
    out = tmp_path / "out"
    assert cli_main(["detect", "--model", "mode-rgbd-cifarnet", "--input", str(folder),
                     "--out", str(out), "--quiet", "--video-format", "gif"]) == 0
    frames = json.loads((out / "frames.json").read_text())
    assert frames[0]["present"] == {"rgb": True, "depth": True}
    assert frames[1]["present"] == {"rgb": True, "depth": False}
    assert frames[1]["frame_gate_weights"]["depth"] == 0.0
    assert (out / "video.gif").stat().st_size > 0
    # A model that cannot run without depth: that frame has no detections, with the reason.
    out2 = tmp_path / "out2"
    assert cli_main(["detect", "--model", "cifarnet-depth", "--input", str(folder),
                     "--out", str(out2), "--quiet", "--no-video"]) == 0
    frames = json.loads((out2 / "frames.json").read_text())
    assert frames[1]["detections"] == 0
    assert "needs the depth sensor" in frames[1]["no_detections_because"]
    with pytest.raises(AdafuseError, match="neither a dataset .* nor a folder of images"):
        open_source(tmp_path)


def test_video_falls_back_to_gif_where_mp4_cannot_be_opened(tmp_path, monkeypatch):
    class Closed:
        def __init__(self, *args):
            pass

        def isOpened(self):  # noqa: N802 - OpenCV's name
            return False

        def release(self):
            pass

    monkeypatch.setattr(cv2, "VideoWriter", Closed)
    sink = VideoSink(base=tmp_path / "video", fps=10, expected_frames=3)
    for k in range(3):
        sink.write(np.full((40, 60, 3), 60 * k, np.uint8))
    path = sink.close()
    assert path == tmp_path / "video.gif"
    from PIL import Image

    with Image.open(path) as gif:
        assert gif.n_frames == 3 and gif.size == (30, 20)


@pytest.mark.parametrize("method,gate_input,box_source", [
    ("mode", "regions", "gated"), ("mode", "regions+frame", "gated"),
    ("mode", "regions+scores", "gated"),
    ("mode", "regions", "posterior"), ("switching", "regions", "gated"),
    ("average", "regions", "gated"), ("late", "regions", "gated"), (None, "regions", "gated")])
def test_the_export_graph_computes_what_the_detector_does(method, gate_input, box_source):
    mods = ("rgb", "depth") if method else ("depth",)
    model = random_model(mods, method=method, gate_input=gate_input, box_source=box_source)
    net = ExportableDetector(model=model)
    inputs = example_inputs(model, 120, 160)
    m = len(mods)
    with torch.no_grad():
        got = net(*inputs)
        if method is None:
            e = model.experts[0]
            out = e(inputs[0], [inputs[1]])
            np.testing.assert_allclose(got[0], out.class_probs[:, 1], atol=1e-6)
            np.testing.assert_allclose(got[1], e.person_boxes(out.box_deltas, [inputs[1]]),
                                       atol=1e-4)
            return
        fd = model.fused_detector().eval()
        out = fd(list(inputs[:m]), [inputs[m]], inputs[m + 1])
    np.testing.assert_allclose(got[0], out.fused_probs[:, 1], atol=1e-6)
    np.testing.assert_allclose(got[1], out.boxes, atol=1e-4)
    np.testing.assert_allclose(got[2], out.weights, atol=1e-6)


@pytest.mark.parametrize("arch,gate_input", [("cifarnet", "regions"),
                                             ("cifarnet-bn", "regions"),
                                             ("cifarnet-bn", "regions+frame"),
                                             ("cifarnet-bn", "regions+scores"),
                                             ("cifarnet-bn-align", "regions")])
def test_onnx_export_matches_pytorch_in_onnxruntime(tmp_path, capsys, arch, gate_input):
    pytest.importorskip("onnx")
    ort = pytest.importorskip("onnxruntime")
    model = random_model(method="mode", seed=4, arch=arch, gate_input=gate_input)
    shipped = save_model(model, tmp_path / "tiny-mode")
    manifest = json.loads((shipped / "model.json").read_text())
    assert manifest["fusion_head"]["gate_input"] == gate_input
    assert load_model(shipped).fusion_head.frame_context == (gate_input == "regions+frame")
    path = tmp_path / "model.onnx"
    assert cli_main(["export", "--model", str(shipped), "--out", str(path), "--height", "120",
                     "--width", "160", "--check"]) == 0
    assert "onnxruntime vs PyTorch" in capsys.readouterr().out
    sidecar = json.loads((tmp_path / "model.onnx.json").read_text())
    assert sidecar["inputs"] == ["image_rgb", "image_depth", "rois", "present"]
    assert sidecar["postprocess"]["nms_iou"] == 0.3
    import onnx

    graph = onnx.load(str(path)).graph
    pool = "RoiAlign" if arch.endswith("-align") else "MaxRoiPool"
    assert any(n.op_type == pool for n in graph.node)
    net = ExportableDetector(model=load_model(shipped))
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    # Another frame size and region count than the traced ones, and a missing sensor.
    for h, w, present in ((120, 160, [True, True]), (96, 128, [True, False])):
        inputs = list(example_inputs(model, h, w, seed=7))
        inputs[-1] = torch.tensor(present)
        with torch.no_grad():
            expected = net(*inputs)
        got = session.run(net.output_names,
                          {n: t.numpy() for n, t in zip(net.input_names, inputs, strict=True)})
        for g, e in zip(got, expected, strict=True):
            assert np.abs(g - e.numpy()).max() < 1e-4
        assert np.all(got[2][:, 1] == 0) if not present[1] else True
    assert cli_main(["export", "--model", str(shipped), "--out", str(path), "--height",
                     "120", "--width", "160"]) == 2  # exists


def test_export_to_a_folder_ships_a_run_without_its_paths(tmp_path, tiny_data):
    from test_deploy import _fake_runs

    runs = _fake_runs(tmp_path / "runs")
    out = tmp_path / "my-model"
    assert cli_main(["export", "--model", str(runs["mode"]), "--out", str(out)]) == 0
    manifest = json.loads((out / "model.json").read_text())
    assert manifest["name"] == "my-model" and manifest["method"] == "mode"
    assert str(tmp_path) not in json.dumps(manifest)
    shutil.rmtree(runs["rgb"])  # the shipped folder no longer needs the runs
    det = Detector.load(out, color_order="bgr")
    assert det.modalities == ("rgb", "depth")
    ann = json.loads((tiny_data / "annotations.json").read_text())
    im = ann["images"][-1]
    rgb = cv2.imread(str(tiny_data / im["modalities"]["rgb"]))
    assert len(det(rgb, None)) > 0
