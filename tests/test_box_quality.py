"""benchmarks/box_quality.py: its table read off evaluation files, and its errors."""

from __future__ import annotations

import json

import pytest

from benchmark_scripts import load_benchmark_script

box_quality = load_benchmark_script("box_quality")


def _evaluation(path, methods):
    """An evaluation file as `adafuse evaluate --out` writes it, reduced to what the script
    reads: per method, per IoU threshold, the "all" condition's AP and mean IoU of the TPs."""
    report = {"methods": {
        name: {f"iou_{t}": {"all": {"ap": ap, "mean_iou_tp": iou}}
               for t, ap in zip(("0.4", "0.5", "0.6"), aps, strict=True)}
        for name, (aps, iou) in methods.items()}}
    path.write_text(json.dumps(report))
    return path


def test_rows_are_percent_ap_and_the_tp_iou_at_0_4(tmp_path):
    f = _evaluation(tmp_path / "eval.json", {"rgb": ((0.875, 0.75, 0.5), 0.7),
                                               "mode": ((0.9, 0.8, 0.625), 0.72)})
    assert box_quality.rows(f, None) == [("rgb", [87.5, 75.0, 50.0], 0.7),
                                         ("mode", [90.0, 80.0, 62.5], 0.72)]
    assert box_quality.rows(f, ["mode"]) == [("mode", [90.0, 80.0, 62.5], 0.72)]


def test_main_prints_one_line_per_method(tmp_path, capsys):
    f = _evaluation(tmp_path / "eval.json", {"rgb": ((0.875, 0.75, 0.5), 0.7)})
    box_quality.main([str(f)])
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2
    assert lines[1].split() == ["eval.json", "rgb", "87.5", "75.0", "50.0", "0.700"]


def test_a_file_that_is_no_evaluation_names_itself(tmp_path):
    f = tmp_path / "config.json"
    f.write_text(json.dumps({"arch": "cifarnet"}))
    with pytest.raises(SystemExit, match="config.json: not an adafuse evaluation file"):
        box_quality.rows(f, None)


def test_an_unknown_method_lists_the_file_s_methods(tmp_path):
    f = _evaluation(tmp_path / "eval.json", {"rgb": ((0.5, 0.5, 0.5), 0.6)})
    with pytest.raises(SystemExit, match="no method late; it has rgb"):
        box_quality.rows(f, ["late"])
