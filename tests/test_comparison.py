"""Comparing methods with their uncertainty (`adafuse.engine.comparison`, ``adafuse
compare``): the weighted AP the bootstrap uses, the paired bootstrap on hand-made cases, and
the report from benchmark folders written here."""

from __future__ import annotations

import json

import numpy as np
import pytest

from adafuse.cli import main as cli_main
from adafuse.core.errors import AdafuseError
from adafuse.engine.comparison import CellMatch, Comparison, Difference, compare_cells, minus_each
from adafuse.engine.matching import ImageResult
from adafuse.engine.metrics import average_precision

PERSON = [10.0, 10.0, 30.0, 60.0]


def frame(found: bool, score: float, *, false_positive: float | None = None) -> ImageResult:
    """One frame with one person; ``found``: a detection on it; a false positive elsewhere
    with score ``false_positive``."""
    dets, scores = [], []
    if found:
        dets.append(PERSON)
        scores.append(score)
    if false_positive is not None:
        dets.append([100.0, 10.0, 120.0, 60.0])
        scores.append(false_positive)
    return ImageResult(np.array(dets).reshape(-1, 4), np.array(scores),
                       np.array([PERSON]), np.array([False]))


def random_images(rng, n=12):
    """Frames with 0-3 people (some ignored), a jittered detection on each and 0-5 others."""
    images = []
    for _ in range(n):
        k = int(rng.integers(0, 4))
        corner = rng.uniform(0, 80, (k, 2))
        gts = np.concatenate([corner, corner + rng.uniform(10, 40, (k, 2))], axis=1)
        others = rng.uniform(0, 100, (int(rng.integers(0, 6)), 4)).cumsum(axis=1)
        dets = np.concatenate([gts + rng.normal(0, 3, gts.shape), others])
        images.append(ImageResult(dets, rng.uniform(0, 1, len(dets)), gts,
                                  rng.random(k) < 0.2))
    return images


@pytest.mark.parametrize("seed", range(4))
def test_the_weighted_ap_is_the_ap_of_the_frames_repeated(seed):
    rng = np.random.default_rng(seed)
    images = random_images(rng)
    m = CellMatch.of(images, 0.5)
    assert m.ap() == pytest.approx(average_precision(images, 0.5).ap, abs=1e-12)
    weights = rng.integers(0, 4, len(images))
    repeated = [im for im, w in zip(images, weights, strict=True) for _ in range(w)]
    want = average_precision(repeated, 0.5).ap
    got = m.ap(weights.astype(float))
    assert (np.isnan(want) and np.isnan(got)) or got == pytest.approx(want, abs=1e-12)


def cell(found_a, found_b):
    """Two methods on the same frames: each finds the frames in its list."""
    n = len(found_a)
    a = [frame(f, 0.9 - 0.01 * i) for i, f in enumerate(found_a)]
    b = [frame(f, 0.9 - 0.01 * i) for i, f in enumerate(found_b)]
    assert len(b) == n
    return {"A": CellMatch.of(a, 0.6), "B": CellMatch.of(b, 0.6)}


def test_a_known_difference_is_recovered_and_resolved():
    # A finds all 20 people, B the even frames' only: AP 1 and 0.5 (precision 1 throughout).
    cells = {"c": cell([True] * 20, [i % 2 == 0 for i in range(20)])}
    sums, (diff,) = compare_cells(cells, boot=500, seed=1)
    assert [s.mean for s in sums] == [1.0, 0.5]
    assert diff.first == "A" and diff.second == "B" and diff.mean == 0.5
    assert diff.resolved and 0 < diff.low < 0.5 < diff.high <= 0.75
    # A's AP is 1 on every resample: its interval is the point.
    assert (sums[0].low, sums[0].high) == (1.0, 1.0)


def test_no_difference_is_not_resolved():
    same = {"c": cell([i % 3 != 0 for i in range(24)], [i % 3 != 0 for i in range(24)])}
    _, (diff,) = compare_cells(same, boot=300, seed=0)
    assert diff.mean == 0 and diff.low == 0 and diff.high == 0 and not diff.resolved
    # Different frames found, the same AP (0.5 each): a zero mean, an interval across 0.
    swapped = {"c": cell([i < 10 for i in range(20)], [i >= 10 for i in range(20)])}
    _, (diff,) = compare_cells(swapped, boot=500, seed=0)
    assert diff.mean == 0 and diff.low < 0 < diff.high and not diff.resolved


def test_the_mean_is_over_cells_and_cells_are_resampled():
    # Differences of 0.1, 0.2 and 0.3 (B finds 9, 8 and 7 of A's 10): the mean 0.2; with the
    # cells resampled the interval covers the cells' spread, not only the frames'.
    cells = {f"c{k}": cell([True] * 10, [i >= k for i in range(10)]) for k in (1, 2, 3)}
    sums, (diff,) = compare_cells(cells, boot=800, seed=0)
    assert diff.mean == pytest.approx(0.2)
    assert sums[1].mean == pytest.approx(0.8) and sums[1].std == pytest.approx(0.1)
    one = compare_cells({"c2": cells["c2"]}, boot=800, seed=0)[1][0]
    assert np.isnan(compare_cells({"c2": cells["c2"]}, boot=10)[0][1].std)
    assert diff.high - diff.low > 0 and one.mean == pytest.approx(0.2)


def test_sequences_as_the_resampling_unit():
    # Two sequences: A and B differ only in the second. Resampling sequences, a replicate
    # that draws the first sequence twice has no difference at all.
    cells = {"c": cell([True] * 10, [True] * 5 + [False] * 5)}
    units = {"c": np.array([0] * 5 + [1] * 5)}
    _, (by_seq,) = compare_cells(cells, units=units, boot=400, seed=0)
    assert by_seq.low == 0.0 and by_seq.mean == 0.5


def test_the_nested_draw_resamples_datasets_before_their_runs():
    # Two datasets of three identical runs each: B misses 1 of 10 people on the first, 3 on
    # the second (differences 0.1 and 0.3). One unit per cell, so only cells are drawn.
    cells = {f"d{d}/r{r}": cell([True] * 10, [i >= k for i in range(10)])
             for d, k in ((0, 1), (1, 3)) for r in range(3)}
    units = {c: np.zeros(10, int) for c in cells}
    datasets = {c: c.split("/")[0] for c in cells}
    _, (nested,) = compare_cells(cells, units=units, clusters=datasets, boot=2000, seed=0)
    _, (flat,) = compare_cells(cells, units=units, boot=2000, seed=0)
    assert nested.mean == flat.mean == pytest.approx(0.2)
    # Nested, a replicate's mean is 0.1, 0.2 or 0.3 (both datasets' draws 0 or 1 of each):
    # a quarter of the replicates at each end, so the interval is the two datasets' values.
    assert (nested.low, nested.high) == (pytest.approx(0.1), pytest.approx(0.3))
    # Flat, all six cells from one dataset has probability 2 / 64 < 5%: a narrower interval.
    assert nested.low < flat.low and flat.high < nested.high
    # One dataset: the nested draw is the flat one, replicate for replicate.
    first = {c: cells[c] for c in list(cells)[:3]}
    one = compare_cells(first, clusters={c: "d0" for c in first}, boot=50, seed=3)
    assert one == compare_cells(first, boot=50, seed=3)
    from adafuse.core.errors import AdafuseError

    with pytest.raises(AdafuseError, match="no dataset given for the cells d1/r0"):
        compare_cells(cells, clusters={c: "d0" for c in first}, boot=2)


def test_methods_must_share_frames_and_cells_must_exist():
    from adafuse.core.errors import AdafuseError

    with pytest.raises(AdafuseError, match="no cell"):
        compare_cells({}, boot=2)
    bad = {"c": {"A": CellMatch.of([frame(True, 0.9)], 0.6),
                 "B": CellMatch.of([frame(True, 0.9), frame(True, 0.8)], 0.6)}}
    with pytest.raises(AdafuseError, match="different frames"):
        compare_cells(bad, boot=2)


# -- the report from benchmark folders ------------------------------------------------------

METHODS = {"expert:rgb": lambda i: i % 2 == 0, "expert:depth": lambda i: i % 4 != 3,
           "mode-rgbd": lambda i: True}


def write_bench(root, name, frames=8, methods=METHODS):
    """A dataset of ``frames`` frames (2 sequences, conditions day/night) with one person
    each, and a benchmark folder whose one group's methods find the frames ``methods``
    says."""
    data = root / f"{name}-data"
    data.mkdir()
    images = [{"id": i + 1, "file_name": f"{i}.png", "width": 200, "height": 100,
               "split": "test", "sequence": f"s{i // 4}", "frame_index": i % 4,
               "conditions": {"label": "day" if i % 2 else "night"}} for i in range(frames)]
    anns = [{"id": i + 1, "image_id": i + 1, "category_id": 1, "bbox": [10, 10, 20, 50],
             "area": 1000, "iscrowd": 0} for i in range(frames)]
    (data / "annotations.json").write_text(json.dumps(
        {"images": images, "annotations": anns,
         "categories": [{"id": 1, "name": "person"}]}))
    bench = root / name
    (bench / "eval").mkdir(parents=True)
    (bench / "benchmark.json").write_text(json.dumps({
        "data": str(data), "scale": 0.5, "modalities": ["rgb", "depth"],
        "groups": [{"seed": 0, "arch": "cifarnet-bn-align", "runs": [],
                    "report": "eval/seed0-cifarnet-bn-align.json"}]}))
    records = {m: [{"image_id": im["id"], "sequence": im["sequence"],
                    "frame_index": im["frame_index"], "condition": im["conditions"]["label"],
                    # boxes in the evaluated (half-size) image
                    "detections": ([[5.0, 5.0, 15.0, 30.0, 0.9 - 0.01 * i]] if finds(i)
                                   else [])}
                   for i, im in enumerate(images)] for m, finds in methods.items()}
    (bench / "eval" / "seed0-cifarnet-bn-align.frames.json").write_text(json.dumps(records))
    return bench


def test_compare_two_benchmark_folders(tmp_path, capsys):
    first, second = write_bench(tmp_path, "d0"), write_bench(tmp_path, "d1")
    out = tmp_path / "cmp"
    assert cli_main(["compare", str(first), str(second), "--boot", "200", "--out", str(out),
                     "--quiet"]) == 0
    text = capsys.readouterr().out
    # The RGB expert finds frames 0, 2, 4, 6 (half): AP 50.0; depth (D) 6 of 8: 75.0; MoDE
    # every one: 100.
    assert "2 cells (dataset x expert run): d0/seed0-cifarnet-bn-align, " \
           "d1/seed0-cifarnet-bn-align" in text
    assert "| RGB expert | 50.0 | 0.0 |" in text
    assert "| D expert | 75.0 | 0.0 |" in text
    assert "| RGB-D MoDE | 100.0 | 0.0 | 100.0 .. 100.0 |" in text
    assert "| RGB expert - RGB-D MoDE | -50.0 |" in text
    assert "| cell | RGB expert | D expert | RGB-D MoDE |" in text
    assert "| d1/seed0-cifarnet-bn-align | 50.0 | 75.0 | 100.0 |" in text
    report = json.loads((out / "comparison.json").read_text())
    assert set(report["subsets"]) == {"all", "day", "night"}
    assert report["per_cell"]["d0/seed0-cifarnet-bn-align"] == {
        "RGB expert": 0.5, "D expert": 0.75, "RGB-D MoDE": 1.0}
    # Night frames are the even ones, which both experts find; of the odd (day) frames the
    # rgb expert finds none, the depth expert 1 and 5 of 1, 3, 5, 7.
    night = {m["method"]: m["mean"] for m in report["subsets"]["night"]["methods"]}
    assert night == {"RGB expert": 1.0, "D expert": 1.0, "RGB-D MoDE": 1.0}
    day = {m["method"]: m["mean"] for m in report["subsets"]["day"]["methods"]}
    assert day == {"RGB expert": 0.0, "D expert": 0.5, "RGB-D MoDE": 1.0}
    diffs = {(d["first"], d["second"]): d for d in report["subsets"]["all"]["differences"]}
    assert diffs[("RGB expert", "RGB-D MoDE")]["resolved"] is True
    assert (out / "comparison.md").read_text().startswith("`adafuse compare ")
    # Never over an earlier report unasked.
    assert cli_main(["compare", str(first), "--boot", "10", "--out", str(out)]) == 2
    assert "comparison.md: exists; pass --overwrite" in capsys.readouterr().err


def test_a_method_missing_from_a_cell_is_left_out_and_said(tmp_path, capsys):
    first = write_bench(tmp_path, "d0", methods={**METHODS, "late-rgbd": lambda i: i < 4})
    second = write_bench(tmp_path, "d1")
    assert cli_main(["compare", str(first), str(second), "--boot", "20", "--no-conditions",
                     "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "Left out, not in every cell: RGB-D late fusion (1 of 2)" in text
    assert "| RGB-D late fusion |" not in text
    assert "| RGB-D MoDE | 100.0 |" in text


def test_compare_nested_says_it_draws_datasets_first(tmp_path, capsys):
    first, second = write_bench(tmp_path, "d0"), write_bench(tmp_path, "d1")
    out = tmp_path / "cmp"
    assert cli_main(["compare", str(first), str(second), "--boot", "30", "--nested",
                     "--no-conditions", "--quiet", "--out", str(out)]) == 0
    assert "replicates (datasets, then cells within a dataset, then frames within a cell;" \
        in capsys.readouterr().out
    assert json.loads((out / "comparison.json").read_text())["settings"]["nested"] is True


def test_compare_names_a_folder_that_is_not_a_benchmark(tmp_path, capsys):
    assert cli_main(["compare", str(tmp_path)]) == 2
    assert f"{tmp_path / 'benchmark.json'}: no such benchmark description file" in \
        capsys.readouterr().err


def test_minus_each_turns_the_pairs_where_the_reference_is_second():
    diffs = [Difference("A", "B", 0.10, 0.05, 0.15), Difference("A", "C", -0.02, -0.06, 0.01),
             Difference("B", "C", 0.03, -0.01, 0.07)]
    comp = Comparison(cells=["c"], methods=["A", "B", "C"], subsets={"all": ([], diffs)})
    row = minus_each(comp, "B")["all"]
    # B - A is the stored A - B negated, its interval mirrored: -0.15 .. -0.05, resolved.
    assert (row["A"].first, row["A"].second) == ("B", "A")
    assert (row["A"].mean, row["A"].low, row["A"].high) == (-0.10, -0.15, -0.05)
    assert row["A"].resolved
    assert row["C"] is diffs[2] and not row["C"].resolved
    assert set(minus_each(comp, "A")["all"]) == {"B", "C"}
    with pytest.raises(AdafuseError, match="'D' is not compared here; the methods are: A, B, C"):
        minus_each(comp, "D")


def test_the_report_ends_with_mode_minus_each_method(tmp_path, capsys):
    first, second = write_bench(tmp_path, "d0"), write_bench(tmp_path, "d1")
    assert cli_main(["compare", str(first), str(second), "--boot", "50", "--quiet"]) == 0
    text = capsys.readouterr().out
    table = text[text.index("### RGB-D MoDE minus each method"):]
    assert "| frames | RGB expert | D expert |" in table
    # MoDE 100 against RGB 50 and depth 75 over all frames; at night every method finds every
    # frame: 0 with an interval of 0 .. 0, not resolved, so not bold.
    assert table.count("| all | **+50.0** (") == 1 and "| **+25.0** (" in table
    assert "| night | +0.0 (+0.0 .. +0.0) | +0.0 (+0.0 .. +0.0) |" in table
    assert cli_main(["compare", str(first), "--boot", "50", "--quiet", "--no-conditions",
                     "--reference", "D expert"]) == 0
    text = capsys.readouterr().out
    assert "### D expert minus each method" in text
    assert "| frames | RGB expert | RGB-D MoDE |" in text


def test_an_unknown_reference_is_named_before_the_bootstrap(tmp_path, capsys):
    bench = write_bench(tmp_path, "d0")
    assert cli_main(["compare", str(bench), "--reference", "RGB-D late fusion"]) == 2
    assert "reference method 'RGB-D late fusion' is not in every cell; the methods are: " \
        "RGB expert, D expert, RGB-D MoDE" in capsys.readouterr().err
