"""The shared utilities of adafuse.core: atomic writes, JSON reading, digests, the device
setting and the settings comparison for resume."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import pytest
import torch

from adafuse.core.device import cpu_threads, resolve_device
from adafuse.core.errors import AdafuseError
from adafuse.core.files import (
    atomic_write_bytes,
    atomic_write_text,
    read_json,
    tensor_digest,
    write_json,
)
from adafuse.core.settings import check_resume, settings_diff

_WRITER = """
import sys
from adafuse.core.files import atomic_write_bytes
path, n = sys.argv[1], 0
while True:
    n += 1
    # 4 MB per version, each byte the version's number: a torn file would mix two values.
    atomic_write_bytes(path, bytes([n % 251]) * 4_000_000)
    print(n, flush=True)
"""


def test_a_killed_writer_leaves_the_old_or_the_new_file_and_no_stray_temporary(tmp_path):
    target = tmp_path / "state.bin"
    atomic_write_bytes(target, b"\xff" * 10)
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(target)],
                            stdout=subprocess.PIPE, text=True)
    try:
        for _ in range(3):  # let it finish a few versions, then kill it mid-way
            assert proc.stdout.readline()
        time.sleep(0.01)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    data = target.read_bytes()
    assert len(data) == 4_000_000 and len(set(data)) == 1
    # A SIGKILL gives no chance to clean up: at most the one temporary in flight is left,
    # named so that it cannot be taken for the file.
    strays = [p.name for p in tmp_path.iterdir() if p != target]
    assert len(strays) <= 1 and all(s.startswith(".state.bin.") for s in strays)


def test_a_failed_write_keeps_the_old_file_and_removes_its_temporary(tmp_path, monkeypatch):
    target = tmp_path / "a.json"
    write_json(target, {"b": 1, "a": 2})
    assert target.read_text() == '{\n  "a": 2,\n  "b": 1\n}\n'

    def interrupted(*_):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", interrupted)
    with pytest.raises(KeyboardInterrupt):
        atomic_write_text(target, "new")
    assert json.loads(target.read_text()) == {"a": 2, "b": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]


def test_write_json_creates_the_folder_and_keeps_insertion_order_when_asked(tmp_path):
    target = tmp_path / "sub" / "x.json"
    write_json(target, {"b": [1, 2], "a": None}, indent=1, sort_keys=False)
    assert target.read_text() == '{\n "b": [\n  1,\n  2\n ],\n "a": null\n}\n'


def test_read_json_names_the_file_and_what_is_wrong(tmp_path):
    with pytest.raises(AdafuseError, match=r"none\.json: no such annotations file$"):
        read_json(tmp_path / "none.json", "annotations")
    bad = tmp_path / "bad.json"
    bad.write_text('{"a": ')
    with pytest.raises(AdafuseError, match=r"bad\.json: not valid JSON "
                       r"\(Expecting value; line 1, column 7\); start again$"):
        read_json(bad, "settings", hint="start again")
    (tmp_path / "dir.json").mkdir()
    with pytest.raises(AdafuseError, match="no such run file"):
        read_json(tmp_path / "dir.json", "run")
    binary = tmp_path / "binary.json"
    binary.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(AdafuseError,
                       match=r"binary\.json: (cannot read the x file|not valid JSON)"):
        read_json(binary, "x")
    good = tmp_path / "good.json"
    good.write_text('[1, {"a": 2}]')
    assert read_json(good, "x") == [1, {"a": 2}]


def test_tensor_digest_depends_on_names_dtypes_shapes_and_values_not_order():
    a = {"w": torch.arange(6, dtype=torch.float32), "b": torch.zeros(2)}
    base = tensor_digest(a)
    assert tensor_digest({"b": torch.zeros(2), "w": torch.arange(6.0)}) == base
    assert tensor_digest({"w": torch.arange(6.0).reshape(2, 3), "b": torch.zeros(2)}) != base
    assert tensor_digest({"w": torch.arange(6, dtype=torch.float64), "b": torch.zeros(2)}) != base
    assert tensor_digest({"v": torch.arange(6.0), "b": torch.zeros(2)}) != base
    changed = torch.arange(6.0)
    changed[5] = 5.0000005
    assert tensor_digest({"w": changed, "b": torch.zeros(2)}) != base
    assert len(base) == 64


def test_resolve_device():
    assert resolve_device("cpu") == torch.device("cpu")
    if not torch.cuda.is_available():
        assert resolve_device("auto") == torch.device("cpu")
        with pytest.raises(AdafuseError, match="'cuda:1': CUDA is not available"):
            resolve_device("cuda:1")
    for bad in ("gpu", "cuda:x", "", "CPU"):
        with pytest.raises(AdafuseError, match="use auto, cpu, cuda or cuda:N"):
            resolve_device(bad)


def test_settings_diff_compares_json_values_paths_resolved_and_added_defaults(tmp_path,
                                                                          monkeypatch):
    monkeypatch.chdir(tmp_path)
    saved = {"lr": 0.01, "sizes": [1, 2], "data": str(tmp_path / "d"), "steps": 10}
    current = {"lr": 0.01, "sizes": (1, 2), "data": "./d", "steps": 20, "cache": False}
    assert settings_diff(saved, current, path_keys={"data"}, defaults={"cache": False}) == [
        "steps"]
    assert settings_diff(saved, current, path_keys={"data"}) == ["steps", "cache"]
    assert settings_diff(saved, current) == ["data", "steps", "cache"]
    assert settings_diff(saved, current, ignore={"steps", "cache"}, path_keys={"data"}) == []
    # A key only the saved settings have is not a difference (a setting since removed).
    assert settings_diff({**saved, "old": 1}, saved) == []


def test_check_resume_says_which_settings_changed(tmp_path):
    path = tmp_path / "checkpoint.safetensors"
    check_resume({"lr": 1, "iters": 5}, {"lr": 1, "iters": 9}, resumable={"iters"},
                 path_keys=(), path=path)
    with pytest.raises(AdafuseError, match=r"checkpoint\.safetensors: cannot --resume with "
                       r"different settings \(lr: 1 -> 2\)"):
        check_resume({"lr": 1, "iters": 5}, {"lr": 2, "iters": 9}, resumable={"iters"},
                     path_keys=(), path=Path(path))


def test_cpu_threads_sets_torch_and_opencv_and_restores_both_when_the_block_raises():
    before = (torch.get_num_threads(), cv2.getNumThreads())
    target = max(before) + 1  # neither count is already this
    with pytest.raises(RuntimeError, match="inside"), cpu_threads(target):
        assert (torch.get_num_threads(), cv2.getNumThreads()) == (target, target)
        raise RuntimeError("inside")
    assert (torch.get_num_threads(), cv2.getNumThreads()) == before
    with cpu_threads(None):
        assert (torch.get_num_threads(), cv2.getNumThreads()) == before
