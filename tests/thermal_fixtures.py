"""Builders of tiny RGB-thermal dataset folders in exactly the releases' formats (the real data
cannot be downloaded here), for the KAIST and LLVIP converter and check-data tests.

* `build_kaist`: KAIST Multispectral Pedestrian: images/setXX/VYYY/{visible,lwir}/IZZZZZ.jpg
  (640x512 JPEGs; the LWIR image grey in three channels, as released) and
  annotations/setXX/VYYY/IZZZZZ.txt in bbGt version 3 (header ``% bbGt version=3``, then
  ``label x y w h occ vx vy vw vh ign ang`` per object). Two day and two night training videos,
  a day test video of 40 frames and a night test video of 20, so that ``--test-every 20``
  keeps frames 19 and 39, and 19.
* `build_llvip`: LLVIP: visible/{train,test}/<name>.jpg, infrared/{train,test}/<name>.jpg
  (1280x1024) and Annotations/<name>.xml (PASCAL VOC with <size>).

People are painted into both images (red in colour, warm = bright in thermal) so that the
tests can check boxes and pixels stay aligned.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

KAIST_SIZE = (640, 512)
LLVIP_SIZE = (1280, 1024)
PERSON_BGR = (0, 0, 255)
PERSON_WARM = 220
BACKGROUND_WARM = 60

# KAIST objects per frame: (label, x, y, w, h, occlusion, ignore flag). Frames not listed in a
# video's frame range get the header only (no people).
KAIST_OBJECTS: dict[str, list[tuple[str, int, int, int, int, int, int]]] = {
    "set00/V000/I00000": [
        ("person", 100, 100, 40, 80, 0, 0),     # counts
        ("person", 200, 100, 30, 50, 0, 0),     # ignored: 50 px < 55
        ("person", 300, 100, 40, 90, 1, 0),     # counts: partial occlusion
        ("person", 400, 100, 40, 90, 2, 0),     # ignored: heavy occlusion
        ("people", 450, 300, 80, 100, 0, 0),    # ignored: label
        ("person?", 10, 300, 30, 60, 0, 0),     # ignored: label
        ("cyclist", 550, 300, 40, 70, 0, 0),    # ignored: label
    ],
    "set00/V000/I00001": [],                    # no people
    "set00/V001/I00000": [
        ("person", 2, 200, 40, 90, 0, 0),       # ignored: 2 px from the left edge
        ("person", 620, 400, 40, 130, 0, 0),    # past the image: clipped, ignored
    ],
    "set03/V000/I00000": [
        ("person", 100, 100, 40, 80, 0, 1),     # ignored: the annotation's ignore flag
        ("person", 250, 150, 50, 100, 0, 0),    # counts
    ],
    "set03/V000/I00001": [("person", 300, 200, 45, 95, 0, 0)],
    "set03/V001/I00000": [("person", 50, 50, 40, 100, 0, 0)],
    "set06/V000/I00019": [("person", 100, 120, 40, 100, 0, 0)],
    "set06/V000/I00039": [("person", 200, 120, 30, 60, 0, 0)],
    "set09/V000/I00019": [("person", 300, 150, 40, 80, 0, 0)],
}
# video -> number of frames I00000 ... (the training videos list only the annotated frames)
KAIST_VIDEOS = {"set00/V000": 2, "set00/V001": 1, "set03/V000": 2, "set03/V001": 1,
                "set06/V000": 40, "set09/V000": 20}


def bbgt_text(objects: list[tuple[str, int, int, int, int, int, int]], version: int = 3) -> str:
    lines = [f"% bbGt version={version}"]
    for label, x, y, w, h, occ, ign in objects:
        vis = (x, y, w, h // 2) if occ else (0, 0, 0, 0)
        lines.append(f"{label} {x} {y} {w} {h} {occ} {' '.join(map(str, vis))} {ign} 0")
    return "\n".join(lines) + "\n"


def _paint(boxes: list[tuple[float, float, float, float]], size: tuple[int, int],
           seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(colour BGR, thermal grey) images of ``size`` with ``boxes`` (x, y, w, h) painted."""
    w, h = size
    rng = np.random.default_rng(seed)
    rgb = rng.integers(60, 120, (h, w, 3), dtype=np.uint8)
    thermal = np.full((h, w), BACKGROUND_WARM, np.uint8)
    for x, y, bw, bh in boxes:
        x1, y1 = int(max(0, x)), int(max(0, y))
        x2, y2 = int(min(w, x + bw)), int(min(h, y + bh))
        rgb[y1:y2, x1:x2] = PERSON_BGR
        thermal[y1:y2, x1:x2] = PERSON_WARM
    return rgb, thermal


@dataclass
class KaistFixture:
    root: Path
    frames: list[str]  # "setXX/VYYY/IZZZZZ" of every frame written


def build_kaist(root: Path) -> KaistFixture:
    """Write the KAIST folder at ``root`` (module docstring)."""
    frames = []
    for video, n in KAIST_VIDEOS.items():
        for number in range(n):
            name = f"{video}/I{number:05d}"
            objects = KAIST_OBJECTS.get(name, [])
            rgb, thermal = _paint([o[1:5] for o in objects], KAIST_SIZE, len(frames))
            for kind, img in (("visible", rgb),
                              ("lwir", cv2.cvtColor(thermal, cv2.COLOR_GRAY2BGR))):
                path = root / "images" / video / kind / f"I{number:05d}.jpg"
                path.parent.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(path), img, [cv2.IMWRITE_JPEG_QUALITY, 95])
            ann = root / "annotations" / f"{name}.txt"
            ann.parent.mkdir(parents=True, exist_ok=True)
            ann.write_text(bbgt_text(objects))
            frames.append(name)
    return KaistFixture(root=root, frames=frames)


# LLVIP: name -> (release split, objects (name, xmin, ymin, xmax, ymax, difficult))
LLVIP_FRAMES: dict[str, tuple[str, list[tuple[str, int, int, int, int, int]]]] = {
    "010001": ("train", [("person", 100, 200, 180, 400, 0), ("person", 500, 300, 560, 420, 1)]),
    "010002": ("train", []),
    "010003": ("train", [("person", 1200, 600, 1300, 900, 0)]),  # past the right edge
    "010004": ("train", [("person", 300, 300, 380, 520, 0), ("car", 700, 700, 900, 800, 0)]),
    "010005": ("train", [("person", 640, 100, 700, 260, 0)]),
    "190001": ("test", [("person", 400, 400, 480, 620, 0)]),
    "190002": ("test", [("person", 10, 20, 90, 240, 0)]),
}


def voc_xml(name: str, objects: list[tuple[str, int, int, int, int, int]],
            size: tuple[int, int] | None = LLVIP_SIZE) -> str:
    parts = ["<annotation>", "\t<folder>LLVIP</folder>", f"\t<filename>{name}.jpg</filename>",
             "\t<source>", "\t\t<database>Unknown</database>", "\t</source>"]
    if size is not None:
        parts += ["\t<size>", f"\t\t<width>{size[0]}</width>", f"\t\t<height>{size[1]}</height>",
                  "\t\t<depth>3</depth>", "\t</size>"]
    parts.append("\t<segmented>0</segmented>")
    for label, x1, y1, x2, y2, difficult in objects:
        parts += ["\t<object>", f"\t\t<name>{label}</name>", "\t\t<pose>Unspecified</pose>",
                  "\t\t<truncated>0</truncated>", f"\t\t<difficult>{difficult}</difficult>",
                  "\t\t<bndbox>", f"\t\t\t<xmin>{x1}</xmin>", f"\t\t\t<ymin>{y1}</ymin>",
                  f"\t\t\t<xmax>{x2}</xmax>", f"\t\t\t<ymax>{y2}</ymax>", "\t\t</bndbox>",
                  "\t</object>"]
    parts.append("</annotation>")
    return "\n".join(parts) + "\n"


def build_llvip(root: Path) -> Path:
    """Write the LLVIP folder at ``root`` (module docstring); returns ``root``."""
    for k, (name, (split, objects)) in enumerate(LLVIP_FRAMES.items()):
        boxes = [(x1, y1, x2 - x1, y2 - y1) for label, x1, y1, x2, y2, _ in objects
                 if label == "person"]
        rgb, thermal = _paint(boxes, LLVIP_SIZE, k)
        for kind, img in (("visible", rgb),
                          ("infrared", cv2.cvtColor(thermal, cv2.COLOR_GRAY2BGR))):
            path = root / kind / split / f"{name}.jpg"
            path.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(path), img, [cv2.IMWRITE_JPEG_QUALITY, 90])
        ann = root / "Annotations" / f"{name}.xml"
        ann.parent.mkdir(parents=True, exist_ok=True)
        ann.write_text(voc_xml(name, objects))
    return root
