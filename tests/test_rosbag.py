"""Robot recordings (issue 18): ROS 1 and ROS 2 bags written by the tests with rosbags' writers
(tests/rosbag_fixtures.py): pairing, encodings, detect with --out-bag, convert bag, check-data,
and every bad input."""

from __future__ import annotations

import json
import re
import shutil

import cv2
import numpy as np
import pytest

from adafuse.cli import main as cli_main
from adafuse.core.errors import AdafuseError
from adafuse.data.real.bags import (
    Bag,
    CameraModel,
    DepthRegistration,
    convert_bag,
    decode_color,
    decode_depth,
    open_recording,
    pair_stamps,
)
from adafuse.data.real.own_data import OwnDataOptions, load_own_frame, scan_own
from adafuse.data.real.problems import ProblemLog
from rosbag_fixtures import (
    DEPTH_OFFSET_NS,
    DEPTH_TOPIC,
    DROPPED,
    RGB_TOPIC,
    T0,
    compressed_depth_16,
    compressed_depth_32,
    compressed_msg,
    image_msg,
    scene,
    typestore,
    write_recording,
)

STORAGES = {"ros1": "rec.bag", "sqlite3": "rec-db3", "mcap": "rec-mcap"}


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    """One recording per storage: rgb8 colour, 16UC1 depth, depth message 3 dropped."""
    root = tmp_path_factory.mktemp("bags")
    return {s: write_recording(root / name, storage=s) for s, name in STORAGES.items()}


# -- pairing and decoding ------------------------------------------------------------------


def test_pairing_takes_the_nearest_within_the_tolerance_each_message_once():
    rgb = np.array([0, 33, 67, 100, 133]) * 1_000_000
    depth = np.array([2, 30, 101, 140]) * 1_000_000  # 67's partner dropped; 140 is 7 ms off
    p = pair_stamps(rgb, depth, tolerance_ns=5_000_000)
    assert p.pairs == [(0, 0), (1, 1), (2, None), (3, 2), (4, None), (None, 3)]
    assert list(p.offsets_ns) == [2_000_000, -3_000_000, 1_000_000]
    assert p.nearest_ns == 1_000_000
    # Two colour messages near one depth message: the nearer one gets it.
    p = pair_stamps(np.array([0, 10]), np.array([6]), tolerance_ns=8)
    assert p.pairs == [(0, None), (1, 0)]


@pytest.mark.parametrize("storage", list(STORAGES))
def test_each_storage_pairs_the_jittered_stamps_and_decodes_the_frames(recordings, storage):
    rec_info = recordings[storage]
    with open_recording(rec_info.path, progress=False) as rec:  # topics chosen automatically
        assert rec.topics == {"rgb": RGB_TOPIC, "depth": DEPTH_TOPIC}
        assert rec.pairing.paired == 5 and len(rec.frames) == 6
        assert [f.messages.get("depth") for f in rec.frames] == [0, 1, 2, None, 3, 4]
        offsets = [o for k, o in enumerate(DEPTH_OFFSET_NS) if k != DROPPED]
        assert list(rec.pairing.offsets_ns) == offsets
        for frame in rec.frames:
            images, problems = rec.read(frame)
            bgr, depth = rec_info.frames[frame.index]
            assert not problems
            assert np.array_equal(images["rgb"], bgr)
            if frame.index == DROPPED:
                assert images["depth"] is None
            else:
                assert np.array_equal(images["depth"], depth)
        assert rec.frames[0].stamp_ns == rec_info.rgb_stamps[0]


def _bgr():
    return np.array([[[1, 2, 3], [4, 5, 6], [7, 8, 9]],
                     [[10, 11, 12], [13, 14, 15], [200, 210, 220]]], np.uint8)


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8", "mono8"])
def test_colour_encodings_decode_to_bgr_by_hand(encoding):
    store = typestore(False)
    bgr = _bgr()
    laid_out = {"rgb8": bgr[..., ::-1], "bgr8": bgr,
                "rgba8": np.dstack([bgr[..., ::-1], np.full((2, 3), 255, np.uint8)]),
                "bgra8": np.dstack([bgr, np.full((2, 3), 7, np.uint8)]),
                "mono8": np.array([[0, 50, 100], [150, 200, 255]], np.uint8)}[encoding]
    msg = image_msg(store, T0, "c", laid_out, encoding, pad=3)  # rows padded: step > width
    got = decode_color(msg, where="x")
    assert got.shape == (2, 3, 3) and got.dtype == np.uint8
    if encoding == "mono8":
        assert np.array_equal(got, np.repeat(laid_out[..., None], 3, axis=2))
    else:
        assert np.array_equal(got, bgr)


def test_depth_encodings_decode_to_millimetres_by_hand():
    store = typestore(False)
    mm = np.array([[0, 1000, 1234], [65535, 500, 7]], np.uint16)
    assert np.array_equal(decode_depth(image_msg(store, T0, "d", mm, "16UC1"), where="x"), mm)
    big = image_msg(store, T0, "d", mm, "16UC1", bigendian=True)
    assert np.array_equal(decode_depth(big, where="x"), mm)
    metres = np.array([[np.nan, 1.0, 1.2344], [70.0, 0.0, -1.0]], np.float32)
    got = decode_depth(image_msg(store, T0, "d", metres, "32FC1"), where="x")
    # NaN, 0, negative and beyond 65.535 m: no reading; 1.2344 m rounds to 1234 mm.
    assert got.tolist() == [[0, 1000, 1234], [0, 0, 0]]
    png16 = compressed_msg(store, T0, "d", compressed_depth_16(mm), "16UC1; compressedDepth png")
    assert np.array_equal(decode_depth(png16, where="x"), mm)
    depth = np.array([[0, 2000], [4000, 1000]], np.uint16)
    q32 = compressed_msg(store, T0, "d", compressed_depth_32(depth), "32FC1; compressedDepth")
    got = decode_depth(q32, where="x").astype(int)
    assert got[0, 0] == 0 and np.all(np.abs(got - depth)[depth > 0] <= 0.002 * depth[depth > 0])


def test_compressed_colour_decodes_and_a_garbled_one_is_a_problem_naming_the_message():
    store = typestore(False)
    bgr, _ = scene(0)
    png = compressed_msg(store, T0, "c", cv2.imencode(".png", bgr)[1].tobytes(), "png")
    assert np.array_equal(decode_color(png, where="x"), bgr)
    jpg = compressed_msg(store, T0, "c", cv2.imencode(".jpg", bgr)[1].tobytes(), "jpeg")
    assert np.abs(decode_color(jpg, where="x").astype(int) - bgr).mean() < 4
    broken = compressed_msg(store, T0, "c", b"\xff\xd8garbage", "jpeg")
    with pytest.raises(AdafuseError, match="bag.mcap: /cam message 2: the compressed image"):
        decode_color(broken, where="bag.mcap: /cam message 2")


@pytest.mark.parametrize(("name", "storage", "color", "depth", "k"), [
    ("c.bag", "ros1", "bgra8", "32FC1", 1), ("z", "sqlite3", "png", "compressedDepth", 2)])
def test_other_encodings_in_a_bag(tmp_path, name, storage, color, depth, k):
    rec_info = write_recording(tmp_path / name, storage=storage, color_encoding=color,
                               depth_encoding=depth)
    with open_recording(rec_info.path, progress=False) as rec:
        images, _ = rec.read(rec.frames[k])
    assert np.array_equal(images["rgb"], rec_info.frames[k][0])
    assert np.array_equal(images["depth"], rec_info.frames[k][1])


def test_depth_reprojection_between_two_cameras():
    k_d = np.array([[100.0, 0, 80], [0, 100, 60], [0, 0, 1]])
    k_c = np.array([[50.0, 0, 40], [0, 50, 30], [0, 0, 1]])  # half the resolution
    reg = DepthRegistration(
        depth=CameraModel(matrix=k_d, distortion=np.zeros(5), size=(160, 120), frame_id="d"),
        color=CameraModel(matrix=k_c, distortion=np.zeros(5), size=(80, 60), frame_id="c"))
    depth = np.zeros((120, 160), np.uint16)
    depth[60, 80] = 2000  # on the axis
    depth[60, 100] = 1000  # 20 px right at f=100: x/z = 0.2, 10 px right at f=50
    depth[60, 101] = 3000  # x 50.5 rounds to 50 too, but farther: the z-buffer keeps 1000
    out = reg(depth)
    assert out.shape == (60, 80)
    assert out[30, 40] == 2000 and out[30, 50] == 1000
    assert np.count_nonzero(out) == 2
    shifted = DepthRegistration(depth=reg.depth, color=reg.color,
                                translation=np.array([0.12, 0.0, 0.0]))(depth)
    assert shifted[30, 43] == 2000  # 0.12 m sideways at 2 m, f = 50: 3 px


# -- detect, convert, check-data -----------------------------------------------------------


def test_detect_on_a_bag_writes_stamps_the_missing_sensor_frame_and_an_output_bag(
        recordings, tmp_path):
    from rosbags.highlevel import AnyReader

    bag = recordings["mcap"].path
    out, out_bag = tmp_path / "det", tmp_path / "det-bag"
    assert cli_main(["detect", "--model", "mode-rgbd-cifarnet", "--input", str(bag),
                     "--rgb-topic", RGB_TOPIC, "--depth-topic", DEPTH_TOPIC, "--out",
                     str(out), "--out-bag", str(out_bag), "--quiet", "--no-video",
                     "--score-threshold", "0.01"]) == 0
    records = json.loads((out / "frames.json").read_text())
    results = json.loads((out / "results.json").read_text())
    assert [r["stamp_ns"] for r in records] == recordings["mcap"].rgb_stamps
    assert records[1]["stamps_ns"]["depth"] == recordings["mcap"].depth_stamps[1]
    assert records[0]["files"]["rgb"] == f"{RGB_TOPIC}#0"
    missing = records[DROPPED]
    assert missing["present"] == {"rgb": True, "depth": False}
    assert "no /camera/aligned_depth_to_color/image_raw message within 16.7 ms" in \
        missing["missing_sensors"]["depth"]
    assert all(r["present"]["depth"] for k, r in enumerate(records) if k != DROPPED)
    with AnyReader([out_bag]) as reader:
        msgs = {c.topic: [] for c in reader.connections}
        for con, log_ns, raw in reader.messages():
            msgs[con.topic].append((log_ns, reader.deserialize(raw, con.msgtype)))
    dets, gates = msgs["/adafuse/detections"], msgs["/adafuse/gate_weights"]
    assert len(dets) == len(gates) == 6
    for record, (log_ns, msg), (_, gate) in zip(records, dets, gates, strict=True):
        entries = [e for e in results if e["image_id"] == record["image_id"]]
        assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == record["stamp_ns"]
        assert log_ns == record["bag_time_ns"] and msg.header.frame_id == "camera_color"
        assert len(msg.detections) == len(entries) == record["detections"]
        if entries:
            best = max(entries, key=lambda e: e["score"])
            d = msg.detections[0]
            assert d.results[0].hypothesis.class_id == "person"
            assert d.results[0].hypothesis.score == pytest.approx(best["score"])
            x, y, w, h = best["bbox"]
            assert d.bbox.center.position.x == pytest.approx(x + w / 2)
            assert d.bbox.size_y == pytest.approx(h)
        assert list(gate.modalities) == ["rgb", "depth"]
        assert gate.detection_weights.size == 2 * len(entries)
        assert list(gate.present) == [True, record["present"]["depth"]]
    assert sum(len(m.detections) for _, m in dets) > 0


def test_convert_bag_writes_own_data_that_loads(recordings, tmp_path):
    dst = tmp_path / "own"
    assert cli_main(["convert", "bag", str(recordings["ros1"].path), str(dst), "--quiet"]) == 0
    data = json.loads((dst / "annotations.json").read_text())
    assert data["annotations"] == [] and len(data["images"]) == 5  # frame 3 lacks depth
    assert [im["frame_index"] for im in data["images"]] == [0, 1, 2, 4, 5]
    assert [im["previous_image_id"] for im in data["images"]] == [None, 1, 2, 3, 4]
    assert data["images"][0]["stamp_ns"] == recordings["ros1"].rgb_stamps[0]
    frames, modalities = scan_own(dst, options=OwnDataOptions(),
                                  problems=ProblemLog(skip_bad=False))
    assert modalities == ["depth"] and len(frames) == 5 and frames[0].split == "train"
    frame = load_own_frame(frames[3], modalities=modalities, options=OwnDataOptions(),
                           problems=ProblemLog(skip_bad=False), root=dst)
    bgr, depth = recordings["ros1"].frames[4]
    assert np.array_equal(frame.images["rgb"], bgr)
    assert np.array_equal(frame.images["depth"], depth)
    every = convert_bag(recordings["sqlite3"].path, tmp_path / "every", every=2,
                        progress=False)
    assert every.frames == 3 and "skipped by --every 2" in every.format()
    assert cli_main(["convert", "own", str(dst), str(tmp_path / "converted"), "--quiet"]) == 0


def test_check_data_on_a_bag_summarises_topics_rates_and_pairing(recordings, capsys):
    assert cli_main(["check-data", str(recordings["sqlite3"].path), "--quiet"]) == 0
    out = capsys.readouterr().out
    rate = re.search(rf"{RGB_TOPIC} \[rgb\]: ([0-9.]+) Hz by stamp", out)
    assert "ROS 2 bag" in out and rate and 28 < float(rate.group(1)) < 32
    assert "encodings rgb8 (6)" in out and "16UC1 (5)" in out
    assert "5 pairs, 1 rgb without depth, 0 depth without rgb" in out
    assert "problems: none" in out


def test_frame_id_mismatch_warns_once_and_info_topics_reproject(tmp_path):
    rec_info = write_recording(tmp_path / "f.bag", storage="ros1", depth_frame_id="depth_optical",
                               camera_info=True)
    warnings: list[str] = []
    with open_recording(rec_info.path, progress=False, warn=warnings.append):
        pass
    assert len(warnings) == 1 and "frame_id 'depth_optical'" in warnings[0]
    with open_recording(rec_info.path, progress=False, warn=warnings.append,
                        rgb_info_topic="/camera/color/camera_info",
                        depth_info_topic="/camera/depth/camera_info") as rec:
        images, _ = rec.read(rec.frames[0])
    assert len(warnings) == 1 and rec.registration is not None
    # The fixture's two cameras have the same calibration: reprojection is the identity.
    assert np.array_equal(images["depth"], rec_info.frames[0][1])


# -- bad input -----------------------------------------------------------------------------


def _error(capsys, argv) -> str:
    assert cli_main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_bad_bags_are_one_line_errors_naming_file_and_topic(recordings, tmp_path, capsys):
    ros1 = recordings["ros1"].path
    missing = tmp_path / "nope.bag"
    assert "nope.bag: no such bag" in _error(capsys, ["check-data", str(missing)])
    cut = tmp_path / "cut.bag"
    cut.write_bytes(ros1.read_bytes()[: ros1.stat().st_size // 2])
    msg = _error(capsys, ["detect", "--model", "mode-rgbd-cifarnet", "--input", str(cut),
                          "--out", str(tmp_path / "o1"), "--quiet"])
    assert "cut.bag: cannot read the bag" in msg
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all" * 10)
    assert "junk.mcap: cannot read the bag" in _error(capsys, ["check-data", str(junk)])
    with pytest.raises(AdafuseError, match="notes.txt: not a bag"):
        (tmp_path / "notes.txt").write_text("x")
        Bag(path=tmp_path / "notes.txt")
    msg = _error(capsys, ["convert", "bag", str(ros1), str(tmp_path / "dst"), "--rgb-topic",
                          "/camera/rgb", "--quiet"])
    assert f"{ros1}: no topic '/camera/rgb'" in msg and f"{RGB_TOPIC} (sensor_msgs/msg/Image" \
        in msg and DEPTH_TOPIC in msg
    assert not (tmp_path / "dst").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".dst")]


def test_unsupported_encoding_out_of_order_and_no_pairs_are_refused(tmp_path, capsys):
    yuv = write_recording(tmp_path / "yuv.bag", storage="ros1", depth_encoding="yuv422")
    msg = _error(capsys, ["convert", "bag", str(yuv.path), str(tmp_path / "d1"),
                          "--rgb-topic", RGB_TOPIC, "--depth-topic", DEPTH_TOPIC, "--quiet"])
    assert f"{DEPTH_TOPIC}: unsupported depth encoding 'yuv422'" in msg
    stamps = [T0 + k * 33_333_333 for k in (0, 1, 3, 2, 4, 5)]
    back = write_recording(tmp_path / "back", storage="mcap", rgb_stamps=stamps, dropped=())
    msg = _error(capsys, ["convert", "bag", str(back.path), str(tmp_path / "d2"), "--quiet"])
    assert f"{RGB_TOPIC}: header stamps out of order at message 3" in msg
    assert cli_main(["check-data", str(back.path), "--quiet"]) == 1
    assert "out of order" in capsys.readouterr().out
    far = write_recording(tmp_path / "far", storage="sqlite3", depth_shift_ns=10**10)
    msg = _error(capsys, ["convert", "bag", str(far.path), str(tmp_path / "d3"), "--quiet"])
    assert f"no {RGB_TOPIC} message has a {DEPTH_TOPIC} message within 16.7 ms" in msg
    # 10 s later: the first depth stamp (+3 ms) against the last colour stamp (+2.5 ms)
    assert "(the nearest are 9833.8 ms apart)" in msg
    two = write_recording(tmp_path / "two", storage="mcap", second_color_topic=True)
    msg = _error(capsys, ["convert", "bag", str(two.path), str(tmp_path / "d4"), "--quiet"])
    assert "2 rgb topics" in msg and "--rgb-topic" in msg and "(sensor_msgs/msg/" \
        "CompressedImage, 6 messages)" in msg
    assert not any(p.name.startswith((".d", "d")) for p in tmp_path.iterdir())


def test_an_error_midway_leaves_nothing_in_dst(recordings, tmp_path, monkeypatch):
    import adafuse.data.real.bags.recording as recording

    calls = {"n": 0}
    real = recording.decode_depth

    def failing(msg, *, where):
        calls["n"] += 1
        if calls["n"] == 3:
            raise AdafuseError(f"{where}: broken")
        return real(msg, where=where)

    monkeypatch.setattr(recording, "decode_depth", failing)
    with pytest.raises(AdafuseError, match="message 2: broken"):
        convert_bag(recordings["mcap"].path, tmp_path / "half", progress=False)
    assert list(tmp_path.iterdir()) == []
    shutil.rmtree(tmp_path, ignore_errors=True)
