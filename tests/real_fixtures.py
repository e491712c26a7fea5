"""Builders of tiny real-dataset folders in exactly the real formats (the real data cannot be
downloaded here), for the converter and check-data tests.

* `build_inoutdoor`: InOutDoor RGB-D People: Images/, Depth/, DepthJet/ PNGs, OpenCV-YAML
  Annotations/*.yml (first line ``%YAML:1.0``, no ``object`` key on frames without people),
  ImageSets/seq0..3.txt. Boxes are written at 1920x1080; the images are that size divided by
  ``factor`` (20: 96x54), as if the release's 1920x1080 images had been shrunk.
* `build_rgbd_people`: RGB-D People: mensa_seq0_1.1/rgb/*.ppm (P6), depth/*.pgm (P5, maxval
  65535, little-endian disparity, i.e. byte-swapped for the PGM standard's big-endian),
  track_annotations/*.txt with ``#`` comments; three cameras, stored landscape.
* `build_own`: the own-data layout of docs/datasets.md: COCO annotations.json, rgb/, depth/,
  thermal/ (8-bit grey), splits.json.

Each person is painted into the images (a flat colour in RGB, a constant depth or disparity)
so that tests can check that boxes and pixels stay aligned through scaling and rotation.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

PERSON_BGR = (0, 0, 255)  # pure red in the colour images
PERSON_MM = 2000  # InOutDoor and own data: person depth
BACKGROUND_MM = 6000
PERSON_DISPARITY = 900  # RGB-D People: 356.526 / 184 m = 1938 mm
BACKGROUND_DISPARITY = 1000  # 4244 mm


@dataclass
class InOutDoorFixture:
    root: Path
    ids: dict[str, list[str]]  # sequence -> frame ids
    boxes: dict[str, list[tuple[int, int, int, int]]]  # frame id -> (xmin, ymin, xmax, ymax)
    size: tuple[int, int]  # image (width, height)
    factor: int


def _yaml_annotation(frame_id: str, boxes: list[tuple[int, int, int, int]],
                     difficult: list[int] | None = None) -> str:
    lines = ["%YAML:1.0", "annotation:", "   folder: InOutDoorPeople",
             f'   filename: "{frame_id}.png"', "   size:", "      width: 1920",
             "      height: 1080", "      depth: 3"]
    if boxes:
        lines.append("   object:")
        for k, (x1, y1, x2, y2) in enumerate(boxes):
            lines += ["      -", "         name: person", "         pose: Unspecified",
                      "         truncated: 0",
                      f"         difficult: {difficult[k] if difficult else 0}",
                      "         bndbox:", f"            xmin: {x1}", f"            ymin: {y1}",
                      f"            xmax: {x2}", f"            ymax: {y2}"]
    return "\n".join(lines) + "\n"


def inoutdoor_boxes(seq_index: int, i: int) -> list[tuple[int, int, int, int]]:
    """The people of frame ``i`` of sequence ``seq_index`` at 1920x1080 (every third frame has
    none; boxes multiples of 20 so that every shrink factor used keeps them whole)."""
    if i % 3 == 2:
        return []
    x = 200 + 160 * ((seq_index + i) % 5)
    boxes = [(x, 200, x + 300, 900)]
    if i % 2 == 0:
        boxes.append((1300, 100, 1500, 600))
    return boxes


def build_inoutdoor(root: Path, *, frames_per_seq: tuple[int, ...] = (3, 3, 2, 2),
                    factor: int = 20, depth_jet: bool = True) -> InOutDoorFixture:
    """Write an InOutDoor folder at ``root``; images are 1920x1080 / ``factor``."""
    w, h = 1920 // factor, 1080 // factor
    for name in ("Images", "Depth", "Annotations", "ImageSets") + (("DepthJet",)
                                                                  if depth_jet else ()):
        (root / name).mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    ids: dict[str, list[str]] = {}
    all_boxes: dict[str, list[tuple[int, int, int, int]]] = {}
    for s, n in enumerate(frames_per_seq):
        seq = f"seq{s}"
        ids[seq] = []
        for i in range(n):
            frame_id = f"seq_{1454064096 + 1000 * s + i // 30}.{(i % 30) * 3 + 10:02d}"
            boxes = inoutdoor_boxes(s, i)
            rgb = rng.integers(40, 200, (h, w, 3), dtype=np.uint8)
            depth = np.full((h, w), BACKGROUND_MM, np.uint16)
            depth[:, : w // 8] = 0  # a band without readings
            for x1, y1, x2, y2 in boxes:
                sl = np.s_[y1 // factor: y2 // factor, x1 // factor: x2 // factor]
                rgb[sl] = PERSON_BGR
                depth[sl] = PERSON_MM
            cv2.imwrite(str(root / "Images" / f"{frame_id}.png"), rgb)
            cv2.imwrite(str(root / "Depth" / f"{frame_id}.png"), depth)
            if depth_jet:
                scaled = (depth.astype(np.float32) / depth.max() * 255).astype(np.uint8)
                cv2.imwrite(str(root / "DepthJet" / f"{frame_id}.png"),
                            cv2.applyColorMap(scaled, cv2.COLORMAP_JET))
            (root / "Annotations" / f"{frame_id}.yml").write_text(
                _yaml_annotation(frame_id, boxes))
            ids[seq].append(frame_id)
            all_boxes[frame_id] = boxes
        (root / "ImageSets" / f"{seq}.txt").write_text("\n".join(ids[seq]) + "\n")
    return InOutDoorFixture(root=root, ids=ids, boxes=all_boxes, size=(w, h), factor=factor)


@dataclass
class TrackLine:
    image: str
    timestamp: float
    depth_box: tuple[int, int, int, int]
    rgb_box: tuple[int, int, int, int]
    visible: int


@dataclass
class RGBDPeopleFixture:
    root: Path  # the mensa_seq0_1.1 folder
    names: list[str]
    tracks: dict[str, list[TrackLine]] = field(default_factory=dict)  # file name -> lines
    size: tuple[int, int] = (80, 60)


def _write_ppm(path: Path, bgr: np.ndarray) -> None:
    h, w = bgr.shape[:2]
    path.write_bytes(f"P6\n{w} {h}\n255\n".encode() + bgr[..., ::-1].tobytes())


def _write_disparity_pgm(path: Path, disparity: np.ndarray) -> None:
    """The release's depth files: P5, maxval 65535, the values little-endian (PGM's standard
    is big-endian: read by the standard, the bytes come out swapped)."""
    h, w = disparity.shape
    path.write_bytes(f"P5\n{w} {h}\n65535\n".encode() + disparity.astype("<u2").tobytes())


def build_rgbd_people(parent: Path, *, frames_per_camera: int = 12,
                      size: tuple[int, int] = (80, 60)) -> RGBDPeopleFixture:
    """Write ``parent/mensa_seq0_1.1`` with three cameras of ``frames_per_camera`` frames.

    Frame i of each camera: track 1 (visible) on every frame, lying sideways in the stored
    image (wide boxes, the cameras were mounted vertically); track 2 on even frames, partly
    visible (visibility 0) and reaching past the right edge (clipped). The depth box is the RGB
    box shifted by 2 px right (the cameras are not registered).
    """
    root = parent / "mensa_seq0_1.1"
    for name in ("rgb", "depth", "track_annotations"):
        (root / name).mkdir(parents=True, exist_ok=True)
    w, h = size
    rng = np.random.default_rng(1)
    tracks: dict[str, list[TrackLine]] = {"track_1.txt": [], "track_2.txt": []}
    names = []
    for cam in range(3):
        for i in range(frames_per_camera):
            name = f"seq0_{i + 1:04d}_{cam}"
            names.append(name)
            t = 1294833378.0 + i / 30.0 + cam * 0.001
            rgb = rng.integers(40, 200, (h, w, 3), dtype=np.uint8)
            disp = np.full((h, w), BACKGROUND_DISPARITY, np.uint16)
            disp[:3, :] = 0  # invalid: no reading
            disp[3:6, :] = 2047  # invalid: beyond the formula's pole
            boxes = [(4 + i % 4, 20, 36, 14, 1, "track_1.txt")]
            if i % 2 == 0:
                boxes.append((w - 20, 30, 30, 12, 0, "track_2.txt"))
            for x, y, bw, bh, vis, track in boxes:
                rgb[y: y + bh, x: x + bw] = PERSON_BGR
                disp[y: y + bh, x + 2: x + 2 + bw] = PERSON_DISPARITY
                tracks[track].append(TrackLine(name, t, (x + 2, y, bw, bh), (x, y, bw, bh),
                                               vis))
            _write_ppm(root / "rgb" / f"{name}.ppm", rgb)
            _write_disparity_pgm(root / "depth" / f"{name}.pgm", disp)
    for track, lines in tracks.items():
        text = ["# track annotation", "# image timestamp depth(x y w h) rgb(x y w h) visible"]
        for ln in lines:
            text.append(f"{ln.image} {ln.timestamp:.6f} {' '.join(map(str, ln.depth_box))} "
                        f"{' '.join(map(str, ln.rgb_box))} {ln.visible}")
        (root / "track_annotations" / track).write_text("\n".join(text) + "\n")
    return RGBDPeopleFixture(root=root, names=names, tracks=tracks, size=size)


@dataclass
class OwnFixture:
    root: Path
    annotations: dict


def build_own(root: Path, *, size: tuple[int, int] = (64, 48),
              frames: dict[str, int] | None = None) -> OwnFixture:
    """The own-data layout: sequences walk_a (train), walk_b (val), walk_c (test), with rgb/,
    depth/ (millimetres), thermal/ (8-bit grey) and a COCO annotations.json; one crowd box
    (ignored) and one box of another category (left out)."""
    frames = frames or {"walk_a": 3, "walk_b": 2, "walk_c": 2}
    w, h = size
    rng = np.random.default_rng(2)
    images, anns = [], []
    for seq, n in frames.items():
        for name in ("rgb", "depth", "thermal"):
            (root / name / seq).mkdir(parents=True, exist_ok=True)
        for i in range(n):
            file_name = f"{seq}/{i:05d}.png"
            rgb = rng.integers(40, 200, (h, w, 3), dtype=np.uint8)
            depth = np.full((h, w), BACKGROUND_MM, np.uint16)
            box = [10 + 2 * i, 8, 12, 30]
            x, y, bw, bh = box
            rgb[y: y + bh, x: x + bw] = PERSON_BGR
            depth[y: y + bh, x: x + bw] = PERSON_MM
            cv2.imwrite(str(root / "rgb" / file_name), rgb)
            cv2.imwrite(str(root / "depth" / file_name), depth)
            cv2.imwrite(str(root / "thermal" / file_name), rgb[..., 2].copy())
            image_id = len(images) + 1
            images.append({"id": image_id, "file_name": file_name, "width": w, "height": h})
            anns.append({"id": len(anns) + 1, "image_id": image_id, "category_id": 1,
                         "bbox": box, "area": bw * bh, "iscrowd": 0})
            if i == 0:
                anns.append({"id": len(anns) + 1, "image_id": image_id, "category_id": 1,
                             "bbox": [w - 10, 20, 20, 20], "area": 400, "iscrowd": 1})
                anns.append({"id": len(anns) + 1, "image_id": image_id, "category_id": 2,
                             "bbox": [1, 1, 5, 5], "area": 25, "iscrowd": 0})
    data = {"images": images, "annotations": anns,
            "categories": [{"id": 1, "name": "person"}, {"id": 2, "name": "bicycle"}]}
    (root / "annotations.json").write_text(json.dumps(data, indent=1))
    seqs = list(frames)
    (root / "splits.json").write_text(json.dumps({"train": [seqs[0]], "val": [seqs[1]],
                                                  "test": seqs[2:]}))
    return OwnFixture(root=root, annotations=data)
