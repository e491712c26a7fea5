"""Distractors of domain randomisation: geometry shaped like what detectors take for people.

Measured on real photographs (issue 32), the RGB expert trained on InOutDoor-Sim scores
building corners, windows, lamp posts, railings and a tripod highest. These are such objects,
built from the renderer's own primitives (so they have depth, occlude, and move in the flow
like everything else) and never annotated: posts and bollards, signs on poles, bins, trees
(trunk and crown), window frames with mullions, parked vans, tripods, coat racks, railings.
`add_distractors` places them along the corridor walls and in the street; their materials get
textures like the rest of the world (`randomize.texture_world`).
"""

from __future__ import annotations

import numpy as np

from adafuse.data.synth.geometry import AxisBox, AxisRect, Ellipsoid, VerticalCylinder
from adafuse.data.synth.materials import Material
from adafuse.data.synth.people import limb_segment
from adafuse.data.synth.render import ZONE_INDOOR, ZONE_OUTDOOR, SceneObject
from adafuse.data.synth.world import CORRIDOR_HEIGHT, SIDEWALK_OUTER, STREET_HALF_WIDTH

CORRIDOR_SPACING = (1.5, 4.0)  # metres between distractors along the corridor
STREET_SPACING = (1.5, 5.0)  # per side of the street
FACADE_WINDOW_FLOORS = 2  # framed windows on the lowest floors of a facade


def _mat(rng: np.random.Generator, zone: int, lo: float = 0.05, hi: float = 0.8,
         **kw) -> Material:
    albedo = rng.uniform(lo, hi, 3)
    return Material(albedo=tuple(float(v) for v in albedo),
                    ir=float(np.clip(0.15 + 0.7 * albedo.mean(), 0.1, 0.8)), zone=zone, **kw)


def _box(lo, hi) -> AxisBox:
    return AxisBox(np.asarray(lo, float), np.asarray(hi, float))


def _cyl(x: float, y: float, r: float, z0: float, z1: float) -> VerticalCylinder:
    return VerticalCylinder(np.array([x, y]), r, z0, z1)


def post(rng, x, y, zone) -> list[SceneObject]:
    """A bollard (0.7-1.2 m) or a tall pole (3-7 m) with a lamp head or nothing."""
    m = _mat(rng, zone, 0.05, 0.6)
    if rng.random() < 0.5:
        r = float(rng.uniform(0.05, 0.13))
        return [SceneObject(_cyl(x, y, r, 0.0, float(rng.uniform(0.7, 1.2))), m)]
    h = float(rng.uniform(3.0, 7.0))
    out = [SceneObject(_cyl(x, y, float(rng.uniform(0.04, 0.1)), 0.0, h), m)]
    if rng.random() < 0.6:
        out.append(SceneObject(Ellipsoid(np.array([x, y, h]), np.eye(3),
                                         np.array([0.25, 0.25, 0.12])), m))
    return out


def sign_pole(rng, x, y, zone) -> list[SceneObject]:
    """A pole 2-3 m with one or two sign panels (rectangular, facing along y)."""
    h = float(rng.uniform(2.0, 3.0))
    out = [SceneObject(_cyl(x, y, 0.035, 0.0, h), _mat(rng, zone, 0.3, 0.6))]
    top = h
    for _ in range(int(rng.integers(1, 3))):
        w, hh = rng.uniform(0.3, 0.8), rng.uniform(0.3, 0.8)
        out.append(SceneObject(_box((x - w / 2, y - 0.02, top - hh), (x + w / 2, y + 0.02, top)),
                               _mat(rng, zone, 0.1, 0.9)))
        top -= hh + 0.05
    return out


def bin_(rng, x, y, zone) -> list[SceneObject]:
    """A round litter bin with a lid, or a wheelie bin (a box)."""
    m = _mat(rng, zone, 0.05, 0.5)
    if rng.random() < 0.5:
        h = float(rng.uniform(0.7, 1.0))
        return [SceneObject(_cyl(x, y, float(rng.uniform(0.2, 0.3)), 0.0, h), m),
                SceneObject(Ellipsoid(np.array([x, y, h]), np.eye(3),
                                      np.array([0.3, 0.3, 0.08])), m)]
    w, d, h = rng.uniform(0.5, 0.7), rng.uniform(0.5, 0.8), rng.uniform(0.9, 1.2)
    return [SceneObject(_box((x - w / 2, y - d / 2, 0.0), (x + w / 2, y + d / 2, h)), m)]


def tree(rng, x, y, zone) -> list[SceneObject]:
    """A trunk (bark) 1.5-4 m with a crown of one to three foliage ellipsoids."""
    trunk = float(rng.uniform(1.5, 4.0))
    r = float(rng.uniform(0.08, 0.3))
    out = [SceneObject(_cyl(x, y, r, 0.0, trunk + 0.3),
                       Material(albedo=tuple(float(v) for v in rng.uniform(0.08, 0.3, 3)),
                                pattern="bark", ir=0.5, zone=zone))]
    leaf = Material(albedo=(float(rng.uniform(0.04, 0.15)), float(rng.uniform(0.12, 0.3)),
                            float(rng.uniform(0.03, 0.1))), pattern="foliage", ir=0.6, zone=zone)
    for _ in range(int(rng.integers(1, 4))):
        size = rng.uniform(0.6, 1.8, 3) * np.array([1.0, 1.0, 1.2])
        c = np.array([x, y, trunk + size[2] * 0.8]) + np.append(rng.uniform(-0.6, 0.6, 2), 0)
        out.append(SceneObject(Ellipsoid(c, np.eye(3), size), leaf))
    return out


def tripod(rng, x, y, zone) -> list[SceneObject]:
    """Three slanted legs from a head 1.2-1.7 m up, a centre column and a camera or lamp."""
    top = float(rng.uniform(1.2, 1.7))
    spread = float(rng.uniform(0.3, 0.55))
    m = _mat(rng, zone, 0.02, 0.4)
    apex = np.array([x, y, top])
    out = []
    a0 = rng.uniform(0, 2 * np.pi)
    for k in range(3):
        a = a0 + 2 * np.pi * k / 3
        foot = np.array([x + spread * np.cos(a), y + spread * np.sin(a), 0.0])
        side = np.array([-np.sin(a), np.cos(a), 0.0])
        out.append(SceneObject(limb_segment(apex, foot, side, 0.015, 0.015), m))
    out.append(SceneObject(_cyl(x, y, 0.02, top, top + 0.25), m))
    w, d, h = rng.uniform(0.1, 0.3), rng.uniform(0.1, 0.3), rng.uniform(0.08, 0.25)
    out.append(SceneObject(_box((x - w / 2, y - d / 2, top + 0.25), (x + w / 2, y + d / 2,
                                                                     top + 0.25 + h)),
                           _mat(rng, zone, 0.02, 0.6)))
    return out


def coat_rack(rng, x, y, zone) -> list[SceneObject]:
    """Two posts and a rail 1.6-1.8 m up (along y), two to five coats and maybe a bag."""
    length = float(rng.uniform(0.8, 1.6))
    rail_h = float(rng.uniform(1.6, 1.8))
    m = _mat(rng, zone, 0.1, 0.6)
    out = [SceneObject(_cyl(x, y, 0.02, 0.0, rail_h), m),
           SceneObject(_cyl(x, y + length, 0.02, 0.0, rail_h), m),
           SceneObject(_box((x - 0.015, y, rail_h - 0.03), (x + 0.015, y + length, rail_h)), m)]
    n = int(rng.integers(2, 6))
    for k in range(n):
        yc = y + length * (k + 0.5) / n
        half = float(rng.uniform(0.35, 0.55))
        c = np.array([x, yc, rail_h - 0.05 - half])
        coat = _mat(rng, zone, 0.02, 0.6, grain=0.1)
        out.append(SceneObject(Ellipsoid(c, np.eye(3), np.array([0.1, 0.22, half])), coat))
        out.append(SceneObject(Ellipsoid(c + np.array([0, 0, half]), np.eye(3),
                                         np.array([0.07, 0.18, 0.06])), coat))
    return out


def van(rng, x, y, zone) -> list[SceneObject]:
    """A parked van or box truck along the kerb: a tall box and a cab box."""
    paint = _mat(rng, zone, 0.05, 0.85, grain=0.02)
    length, height = rng.uniform(4.5, 7.0), rng.uniform(1.9, 3.0)
    out = [SceneObject(_box((x - 1.0, y, 0.3), (x + 1.0, y + length, height)), paint),
           SceneObject(_box((x - 0.95, y - 1.2, 0.3), (x + 0.95, y, 1.9)), paint),
           SceneObject(_box((x - 0.9, y - 1.0, 1.2), (x + 0.9, y - 0.05, 1.85)),
                       Material(albedo=(0.04, 0.05, 0.06), ir=0.01, zone=zone))]
    for dy in (0.2, length - 0.8):  # wheels as dark blocks
        out.append(SceneObject(_box((x - 1.02, y + dy, 0.0), (x + 1.02, y + dy + 0.7, 0.6)),
                               Material(albedo=(0.03, 0.03, 0.03), ir=0.2, zone=zone)))
    return out


def railing(rng, x, y, zone) -> list[SceneObject]:
    """A stair or fence railing along y: posts, a hand rail and balusters."""
    length = float(rng.uniform(1.5, 4.0))
    h = float(rng.uniform(0.9, 1.1))
    m = _mat(rng, zone, 0.05, 0.7)
    out = [SceneObject(_box((x - 0.03, y, h - 0.05), (x + 0.03, y + length, h)), m)]
    step = float(rng.uniform(0.1, 0.25))
    for yb in np.arange(y, y + length + 1e-6, step):
        out.append(SceneObject(_box((x - 0.012, yb, 0.0), (x + 0.012, yb + 0.025, h)), m))
    return out


def window_frame(rng, wall_x: float, y: float, z0: float, width: float, height: float,
                 zone: int, into: float) -> list[SceneObject]:
    """A framed window on the wall x = ``wall_x``: a pane, a frame of four bars and mullions,
    standing ``into`` metres (signed) off the wall into the room or street."""
    frame = _mat(rng, zone, 0.05, 0.9)
    pane_albedo = tuple(float(v) for v in rng.uniform(0.03, 0.4, 3))
    x_pane = wall_x + 0.5 * into
    out = [SceneObject(AxisRect(0, x_pane, (y, z0), (y + width, z0 + height)),
                       Material(albedo=pane_albedo, ir=0.01, zone=zone))]
    xs = sorted((wall_x, wall_x + into))
    bar = float(rng.uniform(0.04, 0.1))

    def vbar(yc):
        return SceneObject(_box((xs[0], yc - bar / 2, z0), (xs[1], yc + bar / 2, z0 + height)),
                           frame)

    def hbar(zc):
        return SceneObject(_box((xs[0], y, zc - bar / 2), (xs[1], y + width, zc + bar / 2)),
                           frame)

    out += [vbar(y), vbar(y + width), hbar(z0), hbar(z0 + height)]
    for k in range(1, int(rng.integers(1, 4))):
        out.append(vbar(y + width * k / int(rng.integers(2, 4))))
    if rng.random() < 0.7:
        out.append(hbar(z0 + height * rng.uniform(0.3, 0.7)))
    return out


# (builder, weight) of the free-standing distractors, indoors and outdoors.
INDOOR = ((post, 1.0), (sign_pole, 0.6), (bin_, 0.8), (tree, 0.3), (tripod, 1.0),
          (coat_rack, 1.0), (railing, 0.8))
OUTDOOR = ((post, 1.5), (sign_pole, 1.2), (bin_, 1.0), (tree, 1.5), (tripod, 0.6),
           (coat_rack, 0.3), (railing, 0.8), (van, 0.8))


def _choose(rng: np.random.Generator, table) -> object:
    weights = np.array([w for _, w in table])
    return table[int(rng.choice(len(table), p=weights / weights.sum()))][0]


def add_distractors(world, rng: np.random.Generator) -> list[SceneObject]:
    """Add distractors to ``world.static`` (and list them in ``world.distractors``)."""
    added: list[SceneObject] = []
    hw = world.corridor_half_width
    indoor_end = min(world.door_y, world.y_end + 40.0)
    y = world.y_start + rng.uniform(0.5, 2.0)
    while y < indoor_end - 1.5:
        side = float(rng.choice([-1.0, 1.0]))
        if rng.random() < 0.25:  # a window (or glazed partition) in the wall
            w = float(rng.uniform(0.8, 2.4))
            z0 = float(rng.uniform(0.3, 1.0))
            added += window_frame(rng, side * hw, y, z0, w,
                                  float(rng.uniform(1.0, CORRIDOR_HEIGHT - 0.2 - z0)),
                                  ZONE_INDOOR, -side * 0.06)
            y += w
        else:
            x = side * (hw - rng.uniform(0.3, 0.8)) if rng.random() < 0.8 \
                else float(rng.uniform(-0.5, 0.5)) * hw
            added += _choose(rng, INDOOR)(rng, x, y, ZONE_INDOOR)
        y += rng.uniform(*CORRIDOR_SPACING)
    if np.isfinite(world.door_y):
        street_end = world.y_end + 60.0
        for side in (-1.0, 1.0):
            y = world.door_y + rng.uniform(0.5, 3.0)
            while y < street_end:
                if rng.random() < 0.15:  # a vehicle at the kerb
                    added += van(rng, side * (STREET_HALF_WIDTH - 1.1), y, ZONE_OUTDOOR)
                    y += 7.5
                else:
                    x = side * rng.uniform(STREET_HALF_WIDTH + 0.4, SIDEWALK_OUTER - 0.5)
                    added += _choose(rng, OUTDOOR)(rng, x, y, ZONE_OUTDOOR)
                y += rng.uniform(*STREET_SPACING)
        for box in world.buildings:  # framed windows on the lowest floors of the facades
            if box.lo[1] > street_end or rng.random() < 0.4:
                continue
            wall_x = box.lo[0] if box.lo[0] > 0 else box.hi[0]
            out_dir = -1.0 if box.lo[0] > 0 else 1.0
            width = float(rng.uniform(1.0, 2.2))
            spacing = width + float(rng.uniform(0.8, 2.5))
            for floor in range(FACADE_WINDOW_FLOORS):
                z0 = 1.0 + floor * 3.2 + float(rng.uniform(0, 0.3))
                yw = float(box.lo[1]) + 0.5
                while yw + width < box.hi[1] - 0.5:
                    added += window_frame(rng, float(wall_x), yw, z0, width, 2.0,
                                          ZONE_OUTDOOR, out_dir * 0.12)
                    yw += spacing
    world.static.extend(added)
    world.distractors = added
    return added
