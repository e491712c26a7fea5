"""The hallway preset's world: a university hallway, three fixed sensors, people passing.

World frame as in the rest of InOutDoor-Sim (geometry.py): x east, y north, z up, metres, the
floor at z = 0. The hallway runs along +y, x in [-half_width, half_width], from just behind the
sensor rig (y = 0) to an end wall at ``far_y`` (24-36 m, so people far beyond the depth
sensor's 8 m are in view). One side wall has a row of windows (daylight and sun patches, lit
in hallway_light.py); one or two junctions open both side walls, where people cross.

The rig (RGB-D People's set-up, Spinello & Arras 2011): three Kinect-class sensors mounted
vertically side by side, ``RIG_HEIGHT`` above the floor, level, yawed by ``SENSOR_YAWS``. A
vertically mounted sensor is modelled by portrait intrinsics (the Kinect's 640x480 turned
on its side: 480 wide, 640 tall, fx = fy = 525 px, `Intrinsics.kinect_portrait`), which is
the same camera with its image turned upright, as `adafuse convert rgbd-people` stores the
real data. Portrait, each sensor sees 49 degrees across and 63 up and down; yawed 45 degrees
apart the three see about 139 degrees together.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from adafuse.data.synth.geometry import AxisBox, AxisRect, Pose, camera_rotation
from adafuse.data.synth.materials import Material, PosterMaterial
from adafuse.data.synth.people import Person, PersonAppearance, PolylinePath, WalkPath
from adafuse.data.synth.render import ZONE_INDOOR, SceneObject
from adafuse.data.synth.world import coat_stand, plant, poster_colors, random_rgb, statue

# Zones of the hallway's emitting surfaces (render.ZONE_* are 0-2): a window pane shows the
# daylight outside, a lamp panel glows while the lamps are on (hallway_light.py shades them).
ZONE_WINDOW, ZONE_LAMP = 3, 4

RIG_HEIGHT = 1.1  # metres, optical centres above the floor
SENSOR_YAWS = (np.radians(45.0), 0.0, np.radians(-45.0))  # cameras 0, 1, 2: left to right
SENSOR_SPACING = 0.12  # metres between neighbouring sensors, side by side along x
BEHIND_RIG_Y = -2.5  # walking paths start or turn here, out of every sensor's view
JUNCTION_DEPTH = 8.0  # metres a junction's side corridors reach beyond the hallway walls


@dataclass
class Hallway:
    """One hallway world: geometry, windows, lamps, people and the rig's position.

    ``windows``: (N, 4) apertures in the window wall (x = ``window_x``) as y0, y1, z0, z1 in
    metres. ``occluders``: boxes that cast sun shadows (pillars, benches, cabinets).
    ``junctions``: (y0, y1) of each cross corridor. Lamps hang in rows across the hallway
    every ``lamp_spacing`` metres from y = ``lamp_offset``.
    """

    half_width: float
    height: float
    far_y: float
    window_side: float  # +1: windows in the east wall, -1: in the west wall
    windows: np.ndarray
    lamp_spacing: float
    lamp_offset: float
    rig_x: float
    junctions: list[tuple[float, float]] = field(default_factory=list)
    static: list[SceneObject] = field(default_factory=list)
    occluders: list[AxisBox] = field(default_factory=list)
    people: list[Person] = field(default_factory=list)

    @property
    def window_x(self) -> float:
        return self.window_side * self.half_width

    def sensor_pose(self, camera: int) -> Pose:
        """The fixed pose of sensor ``camera`` (0 left, 1 centre, 2 right): it never moves."""
        x = self.rig_x + (camera - 1) * SENSOR_SPACING
        return Pose(camera_rotation(SENSOR_YAWS[camera], 0.0, 0.0),
                    np.array([x, 0.0, RIG_HEIGHT]))

    def objects_at(self, time: float, pose: Pose, max_distance: float = 45.0
                   ) -> tuple[list[SceneObject], list[Person]]:
        """Static objects plus the posed body parts of the people in front of the sensor."""
        objs = list(self.static)
        forward = pose.rotation[:2, 2] / np.linalg.norm(pose.rotation[:2, 2])
        present = []
        for p in self.people:
            rel = p.position(time) - pose.position[:2]
            if rel @ forward < -1.0 or np.hypot(*rel) > max_distance:
                continue
            present.append(p)
            objs.extend(p.parts(time))
        return objs, present


def _segments(y0: float, y1: float, gaps: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """[y0, y1] without the (sorted, disjoint) ``gaps``."""
    out, y = [], y0
    for a, b in gaps:
        if a >= y1:
            break
        if a > y:
            out.append((y, a))
        y = max(y, b)
    if y < y1:
        out.append((y, y1))
    return out


def _rect(axis: int, offset: float, lo: tuple[float, float], hi: tuple[float, float],
          material) -> SceneObject:
    return SceneObject(AxisRect(axis, offset, lo, hi), material)


def _junction(s: list[SceneObject], hw: float, h: float, y0: float, y1: float, floor, wall,
              ceiling) -> None:
    """Side corridors of a junction on both sides, ``JUNCTION_DEPTH`` deep, closed at the end."""
    for side in (-1.0, 1.0):
        xa, xb = sorted((side * hw, side * (hw + JUNCTION_DEPTH)))
        s.append(_rect(2, 0.0, (xa, y0), (xb, y1), floor))
        s.append(_rect(2, h, (xa, y0), (xb, y1), ceiling))
        s.append(_rect(1, y0, (xa, 0.0), (xb, h), wall))
        s.append(_rect(1, y1, (xa, 0.0), (xb, h), wall))
        s.append(_rect(0, side * (hw + JUNCTION_DEPTH), (y0, 0.0), (y1, h), wall))


def _windows(rng: np.random.Generator, far_y: float, height: float,
             gaps: list[tuple[float, float]]) -> np.ndarray:
    """(N, 4) window apertures (y0, y1, z0, z1) at a regular pitch, none in a junction: a
    glass facade (60% of the hallways: panes from near the floor to near the ceiling between
    narrow posts) or a row of windows above a sill."""
    pitch = rng.uniform(2.4, 3.6)
    if rng.random() < 0.6:
        width = pitch - rng.uniform(0.12, 0.3)
        sill = rng.uniform(0.05, 0.4)
        top = height - rng.uniform(0.15, 0.4)
    else:
        width = rng.uniform(1.2, pitch - 0.6)
        sill = rng.uniform(0.8, 1.1)
        top = min(height - 0.3, rng.uniform(2.3, 2.8))
    out = []
    y = rng.uniform(-1.5, 0.5)  # from beside the rig: its sun patches fall in front of it
    while y + width < far_y - 1.0:
        # A window that runs into a junction is cut back to 0.3 m from its corner.
        for a, b in _segments(y, y + width, [(a - 0.3, b + 0.3) for a, b in gaps]):
            if b - a >= 0.5:
                out.append((a, b, sill, top))
        y += pitch
    return np.array(out, np.float64).reshape(-1, 4)


def _window_objects(s: list[SceneObject], x: float, side: float, windows: np.ndarray,
                    frame: Material) -> None:
    """Panes (no depth return: glass) and their frames, just inside the window wall."""
    pane = Material(albedo=(0.9, 0.95, 1.0), ir=0.01, grain=0.12, zone=ZONE_WINDOW)
    xp = x - side * 0.004
    xf = x - side * 0.008
    for y0, y1, z0, z1 in windows:
        s.append(_rect(0, xp, (y0, z0), (y1, z1), pane))
        mid = (y0 + y1) / 2
        s.append(_rect(0, xf, (mid - 0.03, z0), (mid + 0.03, z1), frame))  # mullion
        transom = z0 + 0.7 * (z1 - z0)
        s.append(_rect(0, xf, (y0, transom - 0.03), (y1, transom + 0.03), frame))


def _wall_props(rng: np.random.Generator, hall: Hallway, side: float,
                gaps: list[tuple[float, float]]) -> None:
    """Doors, notice boards, posters of people, pillars, benches, cabinets, plants, coat
    stands and the odd statue along one side wall (the window wall gets no doors or posters)."""
    hw, h, s = hall.half_width, hall.height, hall.static
    windowed = side == hall.window_side
    y = rng.uniform(1.0, 3.0)
    while y < hall.far_y - 2.0:
        if any(a - 1.2 < y < b + 0.2 for a, b in gaps):
            y += 1.0
            continue
        x_wall = side * (hw - 0.01)
        kind = rng.random()
        if kind < 0.2 and not windowed:  # a door: wood, or glass (no depth)
            glass = rng.random() < 0.3
            mat = Material(albedo=(0.1, 0.12, 0.13) if glass else random_rgb(rng, 0.2, 0.5),
                           ir=0.01 if glass else 0.45)
            s.append(_rect(0, x_wall, (y, 0.0), (y + 1.0, 2.1), mat))
            y += 1.0
        elif kind < 0.4 and not windowed:  # a notice board or a poster, often of a person
            if rng.random() < 0.5:
                mat = PosterMaterial(colors=poster_colors(rng), u_axis=1, u0=y, z0=0.6)
            else:
                mat = Material(albedo=random_rgb(rng, 0.2, 0.9), ir=0.5, grain=0.2)
            s.append(_rect(0, x_wall - side * 0.005, (y, 0.6), (y + 0.8, 2.2), mat))
            y += 0.8
        elif kind < 0.52:  # a pillar against the wall
            xc = side * (hw - 0.25)
            box = AxisBox(np.array([xc - 0.22, y, 0.0]), np.array([xc + 0.22, y + 0.44, h]))
            s.append(SceneObject(box, Material(albedo=random_rgb(rng, 0.4, 0.8), ir=0.6)))
            hall.occluders.append(box)
        elif kind < 0.72:  # a bench or a cabinet
            depth = rng.uniform(0.4, 0.6)
            top = rng.uniform(0.45, 0.5) if windowed or rng.random() < 0.5 else rng.uniform(
                1.0, 1.9)
            x_in = side * (hw - depth)
            box = AxisBox(np.array([min(x_in, side * hw), y, 0.0]),
                          np.array([max(x_in, side * hw), y + rng.uniform(0.8, 2.0), top]))
            s.append(SceneObject(box, Material(albedo=random_rgb(rng, 0.1, 0.6), ir=0.45)))
            hall.occluders.append(box)
        elif kind < 0.82:
            s.extend(plant(rng, side * (hw - 0.35), y + 0.3, ZONE_INDOOR))
        elif kind < 0.94:
            s.extend(coat_stand(rng, side * (hw - 0.35), y + 0.3))
        else:
            s.extend(statue(rng, side * (hw - 0.55), y + 0.5, ZONE_INDOOR))
        y += rng.uniform(1.5, 4.0)


def build_hallway(rng: np.random.Generator, duration_s: float) -> Hallway:
    """A random hallway with its people, for a sequence of ``duration_s`` seconds.

    Everything is drawn from ``rng``: the same generator state gives the same hallway, so the
    three sensors of one world (rendered in separate processes) see one scene.
    """
    # 7-11 m wide: a university hallway wide enough that the side sensors, 45 degrees out,
    # see people and not only the walls.
    hw = float(rng.uniform(3.5, 5.5))
    h = float(rng.uniform(2.8, 3.4))
    far_y = float(rng.uniform(18.0, 30.0))
    side = float(rng.choice([-1.0, 1.0]))
    # A junction near the rig (people crossing there walk through every sensor's view),
    # and half the time a second one further down.
    junctions = []
    for lo, hi in ((3.5, 8.0), (11.0, 18.0))[: int(rng.integers(1, 3))]:
        yc, half = float(rng.uniform(lo, hi)), float(rng.uniform(1.1, 1.5))
        junctions.append((yc - half, yc + half))
    hall = Hallway(half_width=hw, height=h, far_y=far_y, window_side=side,
                   windows=_windows(rng, far_y, h, junctions),
                   lamp_spacing=float(rng.uniform(3.0, 4.2)),
                   lamp_offset=float(rng.uniform(0.0, 2.0)),
                   rig_x=float(rng.uniform(-0.3, 0.3) * hw), junctions=junctions)
    s = hall.static
    y0 = BEHIND_RIG_Y - 1.0
    if rng.random() < 0.5:
        floor = Material(albedo=random_rgb(rng, 0.3, 0.65), second=random_rgb(rng, 0.2, 0.5),
                         pattern="checker", period=float(rng.uniform(0.4, 0.8)), ir=0.45)
    else:  # linoleum or stone
        floor = Material(albedo=random_rgb(rng, 0.2, 0.6), ir=0.45, grain=0.25)
    wall = Material(albedo=random_rgb(rng, 0.5, 0.85), ir=0.6, grain=0.05)
    ceiling = Material(albedo=(0.8, 0.8, 0.78), ir=0.6)
    frame = Material(albedo=random_rgb(rng, 0.1, 0.7), ir=0.5)
    s.append(_rect(2, 0.0, (-hw, y0), (hw, far_y), floor))
    s.append(_rect(2, h, (-hw, y0), (hw, far_y), ceiling))
    for wall_side in (-1.0, 1.0):
        for a, b in _segments(y0, far_y, junctions):
            s.append(_rect(0, wall_side * hw, (a, 0.0), (b, h), wall))
    end = Material(albedo=random_rgb(rng, 0.4, 0.8), ir=0.6, grain=0.05)
    s.append(_rect(1, far_y, (-hw, 0.0), (hw, h), end))
    s.append(_rect(1, far_y - 0.01, (-1.0, 0.0), (1.0, 2.2),  # double doors at the end
                   Material(albedo=random_rgb(rng, 0.1, 0.4), ir=0.4)))
    for a, b in junctions:
        _junction(s, hw, h, a, b, floor, wall, ceiling)
    _window_objects(s, hall.window_x, side, hall.windows, frame)
    lamp = Material(albedo=(0.92, 0.92, 0.9), ir=0.6, zone=ZONE_LAMP)
    y = hall.lamp_offset
    while y < far_y:
        for x in (-hw / 2, hw / 2):
            s.append(_rect(2, h - 0.005, (x - 0.3, y - 0.6), (x + 0.3, y + 0.6), lamp))
        y += hall.lamp_spacing
    for wall_side in (-1.0, 1.0):
        _wall_props(rng, hall, wall_side, junctions)
    hall.people = hallway_people(rng, hall, duration_s)
    return hall


def _lane_walker(rng, pid: int, hall: Hallway, x0: float, speed: float, towards: bool,
                 offset_m: float, app: PersonAppearance) -> Person:
    """Walking the hallway's length between behind the rig and the far end, back and forth;
    at time 0 ``offset_m`` along the way, coming ``towards`` the sensors or going away."""
    start = np.array([x0, BEHIND_RIG_Y])
    end = np.array([float(np.clip(x0 + rng.uniform(-0.8, 0.8), -hall.half_width + 0.45,
                                  hall.half_width - 0.45)), hall.far_y - 1.0])
    length = float(np.linalg.norm(end - start))
    travelled = 2 * length - offset_m if towards else offset_m
    path = WalkPath(start=start, end=end, speed=speed, phase0=float(rng.uniform(0, 6.3)),
                    time0=travelled / speed)
    return Person(pid, app, path, ZONE_INDOOR)


def _lane_x(rng: np.random.Generator, hall: Hallway, span: float = 0.0) -> float:
    """The left end of a lane ``span`` metres wide (a group side by side) along the hallway,
    0.5 m from the walls and 0.8 m clear of the rig on one side of it, so nobody walks
    through the sensors."""
    left = (-hall.half_width + 0.5, hall.rig_x - 0.8 - span)
    right = (hall.rig_x + 0.8, hall.half_width - 0.5 - span)
    widths = np.array([max(left[1] - left[0], 0.0), max(right[1] - right[0], 0.0)])
    lo, hi = left if rng.random() < widths[0] / widths.sum() else right
    return float(rng.uniform(lo, max(hi, lo)))


def hallway_people(rng: np.random.Generator, hall: Hallway, duration_s: float) -> list[Person]:
    """People of a busy hallway: walking alone or in groups of two or three towards or away
    from the sensors, crossing at the junctions or coming out of them, round the corner and
    along the hallway (and back), and standing alone or in groups of two to four. Walking
    paths turn round only out of view (behind the rig, at the far end, deep in a junction's
    side corridors), so nobody turns on the spot in front of a sensor. Walking speeds
    0.8-1.6 m/s; ``duration_s`` only keeps crossers near their junction.

    Densities per m^2 of hallway floor, and per junction (the one near the rig busier), are
    set so that about four fifths of the counted people are within the depth sensor's
    8 m and about three quarters walk (measured: docs/dataset.md, "The hallway preset")."""
    people: list[Person] = []

    def new_id() -> int:
        return len(people)

    hw = hall.half_width
    area = 2 * hw * hall.far_y  # m^2 of floor in view
    for _ in range(int(rng.poisson(0.012 * area))):  # alone along the hallway
        length = hall.far_y - BEHIND_RIG_Y
        people.append(_lane_walker(rng, new_id(), hall, _lane_x(rng, hall),
                                   float(rng.uniform(0.8, 1.6)), bool(rng.random() < 0.5),
                                   float(rng.uniform(0, length)), PersonAppearance.sample(rng)))
    for _ in range(int(rng.poisson(0.003 * area))):  # groups walking together, side by side
        n = int(rng.integers(2, 4))
        x0 = _lane_x(rng, hall, span=0.6 * (n - 1))
        speed = float(rng.uniform(0.8, 1.3))  # groups walk slower
        towards = bool(rng.random() < 0.5)
        offset = float(rng.uniform(0, hall.far_y))
        for k in range(n):
            people.append(_lane_walker(rng, new_id(), hall, x0 + 0.6 * k, speed, towards,
                                       offset + float(rng.uniform(-0.3, 0.3)),
                                       PersonAppearance.sample(rng)))
    reach = hw + JUNCTION_DEPTH - 1.5  # where paths out of a junction turn, out of view
    for a, b in hall.junctions:  # crossing the hallway at a junction
        near = a < 10.0
        for _ in range(int(rng.poisson(3.5 if near else 1.5))):
            ys = rng.uniform(a + 0.4, b - 0.4, 2)
            start, end = np.array([-reach, ys[0]]), np.array([reach, ys[1]])
            if rng.random() < 0.5:
                start, end = end, start
            speed = float(rng.uniform(0.8, 1.5))
            # Somewhere on the way across at time 0, out of the side corridor or about to be.
            travelled = float(rng.uniform(0.3, 1.7)) * reach - speed * duration_s / 2
            path = WalkPath(start=start, end=end, speed=speed,
                            phase0=float(rng.uniform(0, 6.3)), time0=max(travelled, 0.0) / speed)
            people.append(Person(new_id(), PersonAppearance.sample(rng), path, ZONE_INDOOR))
        # Out of a side corridor, round the corner and along the hallway towards the rig
        # (past it) or away from it, and back: these keep the junction busy.
        for _ in range(int(rng.poisson(3.0 if near else 1.0))):
            y = float(rng.uniform(a + 0.4, b - 0.4))
            x = _lane_x(rng, hall)
            points = np.array([[reach * float(rng.choice([-1.0, 1.0])), y], [x, y],
                               [x, BEHIND_RIG_Y if rng.random() < 0.7 else hall.far_y - 1.0]])
            speed = float(rng.uniform(0.8, 1.5))
            length = float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())
            path = PolylinePath(points=points, speed=speed, phase0=float(rng.uniform(0, 6.3)),
                                time0=float(rng.uniform(0, 2 * length)) / speed)
            people.append(Person(new_id(), PersonAppearance.sample(rng), path, ZONE_INDOOR))
    for _ in range(int(rng.poisson(0.006 * area))):  # standing, alone or chatting in a circle
        n = 1 if rng.random() < 0.4 else int(rng.integers(2, 5))
        centre = np.array([rng.uniform(-hw + 0.9, hw - 0.9), rng.uniform(2.5, 9.0)])
        if abs(centre[0] - hall.rig_x) < 0.9 and centre[1] < 4.0:
            centre[1] += 3.0  # not right in front of the rig
        radius = float(rng.uniform(0.45, 0.7))
        a0 = rng.uniform(0, 2 * np.pi)
        for k in range(n):
            a = a0 + 2 * np.pi * k / n + rng.uniform(-0.3, 0.3)
            spot = centre + (radius * np.array([np.cos(a), np.sin(a)]) if n > 1 else 0.0)
            spot = np.clip(spot, [-hw + 0.35, 1.0], [hw - 0.35, hall.far_y - 1.0])
            facing = (centre - spot) if n > 1 else np.array([np.cos(a), np.sin(a)])
            facing = facing / (np.linalg.norm(facing) + 1e-9)
            path = WalkPath(start=spot, end=spot + 0.01 * facing, speed=0.0, phase0=float(a),
                            time0=0.0)
            people.append(Person(new_id(), PersonAppearance.sample(rng), path, ZONE_INDOOR))
    return people
