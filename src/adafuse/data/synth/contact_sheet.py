"""A dataset's contact sheet: frames per condition, RGB beside colourised depth, with boxes.

Green boxes are people that count; orange boxes are ignored people (partially occluded,
truncated or tiny: neither reward nor penalty).
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from adafuse.data.encoders import depth_to_jet
from adafuse.data.synth.statistics import dataset_conditions

COUNTED = (60, 220, 60)
IGNORED = (255, 150, 0)


def _read(root: Path, rel: str, flags: int) -> np.ndarray:
    img = cv2.imread(str(root / rel), flags)
    if img is None:
        raise FileNotFoundError(f"{root / rel}: missing or unreadable image")
    return img


def _draw_boxes(img: np.ndarray, anns: list[dict], scale: float) -> None:
    for a in anns:
        x, y, w, h = (v * scale for v in a["bbox"])
        color = IGNORED if a.get("ignore") else COUNTED
        cv2.rectangle(img, (int(x), int(y)), (int(x + w) - 1, int(y + h) - 1), color, 1)


def _label(img: np.ndarray, text: str) -> None:
    cv2.putText(img, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1,
                cv2.LINE_AA)


def write_contact_sheet(data: dict[str, Any], root: str | Path, out: str | Path, *,
                        per_condition: int = 3, thumb_width: int = 320) -> Path:
    """Write a PNG grid of the InOutDoor-Sim dataset ``data`` (its annotations.json, read)
    whose files lie under ``root``: one row per condition label, ``per_condition`` RGB|depth
    pairs each.

    Frames are picked evenly through each condition's frames, preferring the test split so the
    sheet shows what the methods are evaluated on.
    """
    root = Path(root)
    by_image = defaultdict(list)
    for a in data["annotations"]:
        by_image[a["image_id"]].append(a)
    by_condition = defaultdict(list)
    for img in data["images"]:
        by_condition[img["conditions"]["label"]].append(img)

    rows = []
    for cond in dataset_conditions(data):
        imgs = by_condition.get(cond, [])
        test = [i for i in imgs if i["split"] == "test"]
        pool = test if len(test) >= per_condition else imgs
        picks = [pool[int(j)] for j in np.linspace(0, len(pool) - 1, per_condition)] if pool else []
        tiles = []
        for img in picks:
            scale = thumb_width / img["width"]
            size = (thumb_width, int(round(img["height"] * scale)))
            rgb = cv2.resize(_read(root, img["modalities"]["rgb"], cv2.IMREAD_COLOR)[..., ::-1],
                             size, interpolation=cv2.INTER_AREA)
            depth = _read(root, img["modalities"]["depth"], cv2.IMREAD_UNCHANGED)
            jet = cv2.resize(depth_to_jet(depth), size, interpolation=cv2.INTER_NEAREST)
            rgb, jet = np.ascontiguousarray(rgb), np.ascontiguousarray(jet)
            for tile in (rgb, jet):
                _draw_boxes(tile, by_image[img["id"]], scale)
            c = img["conditions"]
            _label(rgb, f"{cond} {img['sequence']}#{img['frame_index']} "
                        f"{c['illuminance_lux']:.0f}lx {c['exposure_ms']:.1f}ms")
            _label(jet, f"depth  blur {c['blur_px']:.1f}px")
            tiles.append(np.concatenate([rgb, jet], axis=1))
        th = int(round(data["images"][0]["height"] * thumb_width / data["images"][0]["width"]))
        while len(tiles) < per_condition:
            blank = np.full((th, 2 * thumb_width, 3), 40, np.uint8)
            _label(blank, f"{cond}: no frames")
            tiles.append(blank)
        gap = np.full((th, 6, 3), 255, np.uint8)
        row = tiles[0]
        for t in tiles[1:]:
            row = np.concatenate([row, gap, t], axis=1)
        rows.append(row)
    sep = np.full((6, rows[0].shape[1], 3), 255, np.uint8)
    sheet = rows[0]
    for r in rows[1:]:
        sheet = np.concatenate([sheet, sep, r], axis=0)
    legend = np.full((22, sheet.shape[1], 3), 255, np.uint8)
    cv2.putText(legend, "green: person   orange: ignored (occluded / truncated / small)   "
                "depth: jet 0.5-8 m, black = no reading", (6, 15), cv2.FONT_HERSHEY_SIMPLEX,
                0.45, (0, 0, 0), 1, cv2.LINE_AA)
    sheet = np.concatenate([legend, sheet], axis=0)
    out = Path(out)
    cv2.imwrite(str(out), sheet[..., ::-1])
    return out
