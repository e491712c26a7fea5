import json

import cv2
import numpy as np
import pytest

from adafuse.core.errors import AdafuseError
from adafuse.data.flow import (
    FlowCache,
    FlowSettings,
    brox_available,
    compute_flow,
    encode_flow,
    resolve_flow_method,
    zero_flow_image,
)
from adafuse.data.loader import DetectionDataset


def _shifted_pair(dx=3):
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur((rng.random((120, 160, 3)) * 255).astype(np.uint8), (7, 7), 2)
    return base, np.roll(base, dx, axis=1)


@pytest.mark.parametrize("method", ["dis", "farneback"])
def test_cpu_flow_recovers_a_shift(method):
    prev, curr = _shifted_pair(3)
    flow = compute_flow(prev, curr, method)
    assert flow.shape == (120, 160, 2) and flow.dtype == np.float32
    inner = flow[20:-20, 20:-20]
    assert abs(float(np.median(inner[..., 0])) - 3.0) < 0.5
    assert abs(float(np.median(inner[..., 1]))) < 0.5


def test_encoding_is_documented_uv_magnitude():
    flow = np.zeros((2, 2, 2), np.float32)
    flow[0, 0] = (10.0, 0.0)  # half of max_flow to the right
    flow[0, 1] = (0.0, -40.0)  # past max_flow upwards: clipped
    enc = encode_flow(flow, max_flow=20.0)
    assert enc.dtype == np.uint8 and enc.shape == (2, 2, 3)
    assert tuple(enc[0, 0]) == (192, 128, 128)
    assert tuple(enc[0, 1]) == (128, 1, 255)
    assert tuple(enc[1, 1]) == (128, 128, 0)
    assert (zero_flow_image(3, 4) == np.array([128, 128, 0], np.uint8)).all()


def test_auto_and_brox_resolution():
    assert resolve_flow_method("auto") == ("brox" if brox_available() else "farneback")
    if not brox_available():
        with pytest.raises(AdafuseError, match="CUDA"):
            resolve_flow_method("brox")
    with pytest.raises(AdafuseError, match="farneback"):
        resolve_flow_method("lucas-kanade")


def test_first_frame_of_a_sequence_gets_zero_flow(tiny_data, tmp_path):
    ds = DetectionDataset(root=tiny_data, split="train", modality="flow", cache_root=tmp_path,
                          flow=FlowSettings(method="dis"))
    firsts = [i for i, p in enumerate(ds.previous) if p is None]
    # Two train sequences of two frames: frames 0 and 2 start a sequence.
    assert firsts == [0, 2]
    for i in firsts:
        np.testing.assert_array_equal(ds.encoded(i), zero_flow_image(120, 160))
    assert ds.flow_cache.computed == 0
    later = ds.encoded(1)
    assert not (later == zero_flow_image(120, 160)).all()
    assert ds.flow_cache.computed == 1


def test_cache_hit_on_second_run(tiny_data, tmp_path):
    settings = FlowSettings(method="dis")
    first = DetectionDataset(root=tiny_data, split="train", modality="flow",
                             cache_root=tmp_path, flow=settings)
    a = [first.encoded(i) for i in range(len(first))]
    assert first.flow_cache.computed == 2 and first.flow_cache.hits == 0
    files = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*.png"))
    assert len(files) == 2 and all(str(f).startswith("flow-") for f in files)
    assert not list(tmp_path.rglob("*.tmp*")), "no temporary files left behind"
    second = DetectionDataset(root=tiny_data, split="train", modality="flow",
                              cache_root=tmp_path, flow=settings)
    b = [second.encoded(i) for i in range(len(second))]
    assert second.flow_cache.computed == 0 and second.flow_cache.hits == 2
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    # Other settings -> another cache folder, computed afresh.
    other = FlowCache(cache_root=tmp_path, settings=FlowSettings(method="farneback"))
    assert other.folder != first.flow_cache.folder


def test_cache_key_follows_the_input_files(tiny_data, tmp_path):
    import shutil

    root = tmp_path / "data"
    shutil.copytree(tiny_data, root)
    data = json.loads((root / "annotations.json").read_text())
    ds = DetectionDataset(root=root, split="train", modality="flow",
                          flow=FlowSettings(method="dis"))
    ds.encoded(1)
    assert (root / "cache").is_dir()
    # Rewrite the current frame: the cached flow must not be reused.
    path = root / data["images"][1]["modalities"]["rgb"]
    img = cv2.imread(str(path))
    cv2.imwrite(str(path), np.roll(img, 5, axis=1))
    ds2 = DetectionDataset(root=root, split="train", modality="flow",
                           flow=FlowSettings(method="dis"))
    ds2.encoded(1)
    assert ds2.flow_cache.computed == 1


def _run_folder(tmp_path, name, **saved):
    folder = tmp_path / name
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps(saved))
    return folder


def test_a_run_is_read_back_with_the_flow_it_was_trained_on(tmp_path):
    """`auto` follows the installation; a trained run must keep the method it resolved to."""
    from adafuse.engine.experts_io import ExpertRun, _trained_flow_method, flow_settings_for
    from adafuse.engine.train_expert import build_train_config

    recorded = _run_folder(tmp_path, "recorded", flow_method="auto",
                           flow_method_resolved="dis")
    assert _trained_flow_method(recorded, "auto") == "dis"
    # Written before the record existed: auto then meant DIS on a CPU.
    assert _trained_flow_method(_run_folder(tmp_path, "old", flow_method="auto"), "auto") == "dis"
    assert _trained_flow_method(_run_folder(tmp_path, "named"), "farneback") == "farneback"

    def run(modality, method):
        cfg = build_train_config(data=str(tmp_path), out=str(tmp_path / modality),
                                 modality=modality)
        return ExpertRun(run_dir=tmp_path / modality, config=cfg, model=None,
                         weights_sha256="", flow_method=method)

    assert flow_settings_for([run("rgb", "farneback"), run("flow", "dis")]).method == "dis"
    assert flow_settings_for([run("rgb", "dis"), run("depth", "dis")]).method == "auto"
    with pytest.raises(AdafuseError, match="different optical flow"):
        flow_settings_for([run("flow", "dis"), run("rgb+depth+flow", "farneback")])


def test_flow_quality_measures_by_hand():
    from benchmark_scripts import load_benchmark_script

    fq = load_benchmark_script("flow_quality")
    # Pairs (2, 1) (3, 1) (3, 2) won, (2, 2) tied: (3 + 0.5) / 4.
    assert fq.auc([2.0, 3.0], [1.0, 2.0]) == 0.875
    assert np.isnan(fq.auc([], [1.0]))
    magnitude = np.arange(100, dtype=np.float32).reshape(10, 10)
    assert fq.box_statistic(magnitude, (0, 0, 10, 1)) == pytest.approx(8.1)  # 0..9
    occupied = np.zeros((10, 10), bool)
    occupied[:, :5] = True
    boxes = fq.background_boxes(np.random.default_rng(0), occupied, 3, 4, 5)
    assert boxes and all(x0 >= 5 and x1 - x0 == 3 and y1 - y0 == 4 for x0, y0, x1, y1 in boxes)
