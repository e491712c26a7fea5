"""benchmarks/paper_tables.py: the paper's rows beside ours, read off results.json files."""

from __future__ import annotations

import json

import pytest

from benchmark_scripts import load_benchmark_script

paper_tables = load_benchmark_script("paper_tables")


def _row(inputs, method, ap, recall=0.5, eer=0.5, eer_04=0.75, arch="cifarnet-bn-align"):
    """One results.json row, reduced to what the script reads ("all" frames only)."""
    def cell(v):
        return {"mean": v, "std": None, "per_seed": [v]}
    return {"arch": arch, "input": inputs, "method": method,
            "metrics": {"iou_0.6": {"all": {"ap": cell(ap), "recall": cell(recall),
                                            "eer": cell(eer)}},
                        "iou_0.4": {"all": {"eer": cell(eer_04)}}}}


def _bench(folder, rows):
    folder.mkdir()
    (folder / "results.json").write_text(json.dumps({"rows": rows}))
    return folder


def _cells(lines, inputs, method):
    """The cells of the first table line whose input and method match."""
    for line in lines:
        cells = [c.strip() for c in line.strip("|").split("|")]
        if cells[:2] == [inputs, method]:
            return cells
    raise AssertionError(f"no row {inputs} {method}")


def test_table_one_puts_the_seeds_mean_and_sd_beside_the_papers_row(tmp_path):
    s0 = _bench(tmp_path / "s0", [_row("D", "expert", 0.60, recall=0.7, eer=0.6, eer_04=0.8),
                                  _row("D-OF-RGB", "MoDE", 0.70),
                                  _row("D-OF-RGB", "switching", 0.65)])
    s1 = _bench(tmp_path / "s1", [_row("D", "expert", 0.64, recall=0.8, eer=0.7, eer_04=0.9),
                                  _row("D-OF-RGB", "MoDE", 0.80),
                                  _row("D-OF-RGB", "switching", 0.75)])
    rgbd = [_bench(tmp_path / f"r{i}", [_row("RGB-D", "MoDE", ap), _row("RGB", "expert", 0.1)])
            for i, ap in enumerate((0.66, 0.72))]
    lines = paper_tables.table_one([paper_tables.load_results(s) for s in (s0, s1)], ["s0", "s1"],
                                   [paper_tables.load_results(r) for r in rgbd])
    assert lines[0].split("|")[5:7] == [" s0 ", " s1 "]
    # mean 62.0, sample sd sqrt(((60-62)^2 + (64-62)^2) / 1) = 2.83; recall, EERs are means
    assert _cells(lines, "Depth", "CifarNet") == ["Depth", "CifarNet", "78.0 / 88.0",
                                                  "84.5 (93.7 @0.4)", "60.0", "64.0",
                                                  "62.0 ± 2.8", "75.0", "65.0", "85.0"]
    assert _cells(lines, "RGB-D-OF", "CifarNet MoDE")[4:7] == ["70.0", "80.0", "75.0 ± 7.1"]
    # a paper row that no seed has, rows the paper has not, RGB-D from the other folders only
    assert _cells(lines, "OF", "CifarNet")[4:] == ["n/a"] * 6
    assert _cells(lines, "RGB-D-OF", "switching")[4:7] == ["65.0", "75.0", "70.0 ± 7.1"]
    assert _cells(lines, "RGB-D", "MoDE")[4:7] == ["66.0", "72.0", "69.0 ± 4.2"]
    assert not any(line.startswith("| RGB | expert") for line in lines)


def test_table_three_gives_every_architecture_a_column(tmp_path):
    bench = _bench(tmp_path / "b", [_row("RGB", "expert", 0.621, recall=0.728),
                                    _row("RGB", "expert", 0.566, recall=0.685,
                                         arch="googlenet-xxs-bn-align"),
                                    _row("RGB-D", "MoDE", 0.768, recall=0.832)])
    lines = paper_tables.table_three([("b", paper_tables.load_results(bench))])
    assert lines[0].split("|")[5:7] == [" cifarnet-bn-align ", " googlenet-xxs-bn-align "]
    assert _cells(lines, "RGB", "expert") == ["RGB", "expert", "70.0 / 79.6", "55.3 / 62.9",
                                              "62.1 / 72.8", "56.6 / 68.5"]
    assert _cells(lines, "RGB-D", "MoDE")[2:] == ["80.4 / 81.1", "", "76.8 / 83.2", ""]


def test_a_folder_without_results_is_named(tmp_path, capsys):
    with pytest.raises(SystemExit, match="no results.json"):
        paper_tables.main(["table1", str(tmp_path)])
    (tmp_path / "results.json").write_text("{not json")
    with pytest.raises(SystemExit, match="not a benchmark's results.json"):
        paper_tables.main(["table3", str(tmp_path)])


def test_rgbd_folders_must_match_the_seeds(tmp_path):
    a = _bench(tmp_path / "a", [_row("D", "expert", 0.5)])
    with pytest.raises(SystemExit, match="--rgbd: 2 folders for 1"):
        paper_tables.main(["table1", str(a), "--rgbd", str(a), str(a)])
