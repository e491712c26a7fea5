"""What a dataset holds: frames and counted people per split x condition, and where the counted
people are (box height, distance), as numbers and as a figure.

"Counted" people are the annotations with ``ignore`` false (the counting policy of
``GroundTruthPolicy``); ignored people are neither rewarded nor penalised by the evaluation.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from adafuse.data.synth.frames import CONDITIONS

# The depth sensor's working range (DepthSensorModel.max_range) splits near from far people.
NEAR_LIMIT_M = 8.0


def dataset_conditions(data: dict) -> tuple[str, ...]:
    """The dataset's condition labels in its own order (``condition_labels``; InOutDoor-Sim's
    four for a dataset that does not list them)."""
    return tuple(data.get("condition_labels") or CONDITIONS)


def split_condition_table(data: dict) -> dict[str, dict[str, tuple[int, int]]]:
    """split -> condition label -> (frames, counted people)."""
    label_of = {img["id"]: img["conditions"]["label"] for img in data["images"]}
    labels = dataset_conditions(data)
    table: dict[str, dict[str, list[int]]] = {}
    for img in data["images"]:
        row = table.setdefault(img["split"], {c: [0, 0] for c in labels})
        row[img["conditions"]["label"]][0] += 1
    split_of = {img["id"]: img["split"] for img in data["images"]}
    for a in data["annotations"]:
        if not a.get("ignore"):
            table[split_of[a["image_id"]]][label_of[a["image_id"]]][1] += 1
    return {s: {c: (v[0], v[1]) for c, v in row.items()} for s, row in table.items()}


def counted_people(data: dict, split: str | None = None) -> dict[str, np.ndarray]:
    """Arrays over the counted people (of ``split``, or all): ``height_frac`` (box height /
    image height), ``height_px``, ``distance_m`` and ``outdoor`` (the frame's label)."""
    images = {img["id"]: img for img in data["images"]}
    rows = []
    for a in data["annotations"]:
        img = images[a["image_id"]]
        if a.get("ignore") or (split is not None and img["split"] != split):
            continue
        rows.append((a["bbox"][3] / img["height"], a["bbox"][3], a["distance_m"],
                     img["conditions"]["label"] == "outdoor"))
    arr = np.array(rows, np.float64).reshape(-1, 4)
    return {"height_frac": arr[:, 0], "height_px": arr[:, 1], "distance_m": arr[:, 2],
            "outdoor": arr[:, 3].astype(bool)}


def people_summary(data: dict, split: str | None = None) -> dict[str, float]:
    """Fractions of counted people within the depth sensor's range and far outdoors, and the
    median box height (fraction of the image height) and distance."""
    p = counted_people(data, split)
    n = len(p["distance_m"])
    if n == 0:
        return {"counted": 0}
    near = p["distance_m"] < NEAR_LIMIT_M
    return {"counted": n, "within_8m": float(near.mean()),
            "far_outdoor": float((~near & p["outdoor"]).mean()),
            "median_height_frac": float(np.median(p["height_frac"])),
            "median_distance_m": float(np.median(p["distance_m"]))}


def format_statistics(data: dict) -> str:
    """The split x condition table (frames / counted people) and the people summary lines."""
    table = split_condition_table(data)
    tods = {}
    for img in data["images"]:
        tods.setdefault(img["split"], set()).add(img["conditions"]["time_of_day"])
    lines = [f"{'split':5s}  " + "  ".join(f"{c:>17s}" for c in dataset_conditions(data))
             + "   (frames / counted people)"]
    for split, row in table.items():
        cells = "  ".join(f"{f'{f} / {n}':>17s}" for f, n in row.values())
        lines.append(f"{split:5s}  {cells}   {', '.join(sorted(tods[split]))}")
    s = people_summary(data)
    if s["counted"]:
        # Without outdoor frames (the hallway) every far person is one out of depth range.
        far = (f"{100 * s['far_outdoor']:.0f}% beyond 8 m outdoors"
               if "outdoor" in dataset_conditions(data)
               else f"{100 * (1 - s['within_8m']):.0f}% beyond 8 m (no depth)")
        # Synthetic people say whether they walk; converted real ones do not.
        counted = [a for a in data["annotations"] if not a.get("ignore")]
        walking = (f", {100 * np.mean([a['walking'] for a in counted]):.0f}% walking"
                   if all("walking" in a for a in counted) else "")
        lines.append(
            f"counted people: {s['counted']} ({s['counted'] / len(data['images']):.1f} per "
            f"frame){walking}, {100 * s['within_8m']:.0f}% within 8 m, {far}, median box "
            f"{100 * s['median_height_frac']:.0f}% of the image height, median distance "
            f"{s['median_distance_m']:.1f} m")
    return "\n".join(lines)


def write_people_figure(data: dict, path: str | Path) -> Path:
    """Histograms of the counted people's box height and distance, one line per split."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_h, ax_d) = plt.subplots(1, 2, figsize=(10, 3.6))
    height = data["images"][0]["height"] if data["images"] else 480
    min_frac = data.get("ignore_policy", {}).get("min_height_frac", 0.1)
    for split in dict.fromkeys(img["split"] for img in data["images"]):
        p = counted_people(data, split)
        if not len(p["height_px"]):
            continue
        ax_h.hist(p["height_px"], bins=np.linspace(0, height, 31), histtype="step",
                  density=True, label=f"{split} ({len(p['height_px'])})")
        ax_d.hist(p["distance_m"], bins=np.linspace(0, 20, 41), histtype="step", density=True,
                  label=split)
    ax_h.axvline(min_frac * height, color="grey", ls="--", lw=1)
    ax_h.set(xlabel=f"box height, px (of {height}); dashed: counting limit",
             ylabel="density", title="counted people: box height")
    ax_d.axvline(NEAR_LIMIT_M, color="grey", ls="--", lw=1)
    ax_d.set(xlabel="distance, m; dashed: the depth sensor's range",
             title="counted people: distance")
    ax_h.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
