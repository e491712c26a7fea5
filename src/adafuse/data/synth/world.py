"""Scene layouts: an indoor corridor that opens through a door onto an outdoor street.

The world is a strip along +y. The corridor spans y in [y_start, door_y) and the street
y >= door_y; a sequence that never leaves the building has no door. Both zones carry
person-like distractors: coat stands, poles, plants, statues and posters of people.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from adafuse.data.synth.geometry import (
    AxisBox,
    AxisRect,
    Ellipsoid,
    Pose,
    RayGrid,
    VerticalCylinder,
    screen_bounds,
)
from adafuse.data.synth.materials import Material, PosterMaterial
from adafuse.data.synth.people import Person, PersonAppearance, WalkPath, body_parts
from adafuse.data.synth.render import ZONE_INDOOR, ZONE_OUTDOOR, SceneObject

CORRIDOR_HEIGHT = 2.8
DOOR_HALF_WIDTH = 1.3
DOOR_HEIGHT = 2.4
# The exit is an automatic door: it opens when the robot comes within this distance (a door
# sensor's usual 2-3 m). Closed, it keeps daylight out: through an open door a sunlit street
# lights a corridor to more than 100 lx at 12 m, so a dark corridor at midday needs a closed
# door (or 40 m of distance).
DOOR_OPENS_AT = 2.5
STREET_HALF_WIDTH = 4.0  # road
SIDEWALK_OUTER = 11.0  # building line


@dataclass
class World:
    y_start: float
    y_end: float
    door_y: float  # +inf when the sequence stays indoors
    corridor_half_width: float
    static: list[SceneObject] = field(default_factory=list)
    people: list[Person] = field(default_factory=list)
    buildings: list[AxisBox] = field(default_factory=list)  # shadow casters outdoors
    distractors: list[SceneObject] = field(default_factory=list)  # domain randomisation's

    def door_open(self, camera_xy: np.ndarray) -> bool:
        return bool(np.isfinite(self.door_y) and camera_xy[1] >= self.door_y - DOOR_OPENS_AT)

    def objects_at(self, time: float, camera_xy: np.ndarray, heading: float,
                   max_distance: float = 45.0) -> tuple[list[SceneObject], list[Person]]:
        """Static objects plus the posed body parts of people in front of the camera."""
        objs = list(self.static)
        if np.isfinite(self.door_y) and not self.door_open(camera_xy):
            objs.append(SceneObject(
                AxisRect(1, self.door_y, (-DOOR_HALF_WIDTH, 0.0), (DOOR_HALF_WIDTH, DOOR_HEIGHT)),
                Material(albedo=(0.3, 0.32, 0.33), ir=0.5)))
        forward = np.array([-np.sin(heading), np.cos(heading)])
        present = []
        for p in self.people:
            pos = p.position(time)
            rel = pos - camera_xy
            if rel @ forward < -1.0 or np.hypot(*rel) > max_distance:
                continue
            present.append(p)
            objs.extend(p.parts(time))
        return objs, present

    def portal(self, pose: Pose, grid: RayGrid):
        """Where outdoor scenery can appear: everywhere (True) once outside; from inside,
        the door's screen rectangle (None when the door is out of view or closed)."""
        if not np.isfinite(self.door_y) or pose.position[1] >= self.door_y:
            return True
        if not self.door_open(pose.position[:2]):
            return None
        door = AxisRect(1, self.door_y, (-DOOR_HALF_WIDTH, 0.0), (DOOR_HALF_WIDTH, DOOR_HEIGHT))
        return screen_bounds(door.corners(), pose, grid, clip_to_image=True)


def random_rgb(rng: np.random.Generator, lo: float, hi: float) -> tuple[float, float, float]:
    """A linear RGB albedo, each channel uniform in [lo, hi]."""
    return tuple(float(v) for v in rng.uniform(lo, hi, 3))


def poster_colors(rng: np.random.Generator) -> np.ndarray:
    """(4, 3) colours of a poster of a person: background, skin, shirt, trousers."""
    app = PersonAppearance.sample(rng)
    bg = np.array(random_rgb(rng, 0.4, 0.9), np.float32)
    return np.stack([bg, app.skin, app.shirt, app.trousers])


def statue(rng: np.random.Generator, x: float, y: float, zone: int) -> list[SceneObject]:
    """A stone person (a depth and RGB distractor) on a 0.3 m plinth centred at (x, y)."""
    stone = np.full(3, rng.uniform(0.35, 0.65), np.float32)
    app = PersonAppearance.sample(rng)
    app.skin = app.hair = app.shirt = app.shirt2 = app.trousers = app.shoes = stone
    parts = body_parts(app, np.array([x, y + 0.0]), float(rng.uniform(0, 2 * np.pi)),
                       phase=float(rng.uniform(0, 6)), walking=True, person=-1, zone=zone)
    plinth = AxisBox(np.array([x - 0.4, y - 0.4, 0.0]), np.array([x + 0.4, y + 0.4, 0.3]))
    base = SceneObject(plinth, Material(albedo=tuple(stone * 0.8), ir=0.5, zone=zone))
    for p in parts:  # stand the statue on its plinth
        p.shape.center = p.shape.center + np.array([0.0, 0.0, 0.3])
    return parts + [base]


def coat_stand(rng: np.random.Generator, x: float, y: float) -> list[SceneObject]:
    """A 1.8 m coat stand at (x, y) with one to three coats: person-sized blobs."""
    wood = Material(albedo=random_rgb(rng, 0.15, 0.35), ir=0.4)
    objs = [SceneObject(VerticalCylinder(np.array([x, y]), 0.025, 0.0, 1.8), wood),
            SceneObject(VerticalCylinder(np.array([x, y]), 0.22, 0.0, 0.03), wood)]
    for _ in range(int(rng.integers(1, 4))):
        coat = np.array(random_rgb(rng, 0.02, 0.4), np.float32)
        c = np.array([x + rng.uniform(-0.12, 0.12), y + rng.uniform(-0.12, 0.12),
                      rng.uniform(1.15, 1.45)])
        objs.append(SceneObject(
            Ellipsoid(c, np.eye(3), np.array([0.2, 0.14, rng.uniform(0.35, 0.5)])),
            Material(albedo=tuple(coat), ir=float(0.15 + 0.9 * coat.mean()), grain=0.1)))
    return objs


def plant(rng: np.random.Generator, x: float, y: float, zone: int) -> list[SceneObject]:
    """A potted plant at (x, y), 1.1-1.9 m tall."""
    pot_h = rng.uniform(0.3, 0.5)
    height = rng.uniform(1.1, 1.9)
    return [
        SceneObject(VerticalCylinder(np.array([x, y]), 0.22, 0.0, pot_h),
                    Material(albedo=random_rgb(rng, 0.2, 0.6), ir=0.5, zone=zone)),
        SceneObject(Ellipsoid(np.array([x, y, pot_h + (height - pot_h) / 2]), np.eye(3),
                              np.array([0.3, 0.3, (height - pot_h) / 2])),
                    Material(albedo=(0.08, 0.25, 0.06), ir=0.55, pattern="foliage", zone=zone)),
    ]


def _walker(rng: np.random.Generator, pid: int, y_lo: float, y_hi: float, x_half: float,
            zone: int, lateral_bias: float) -> Person:
    app = PersonAppearance.sample(rng)
    y0 = rng.uniform(y_lo, y_hi)
    kind = rng.random()
    if kind < 0.25:  # standing still, often in small groups facing each other
        start = np.array([rng.uniform(-x_half, x_half), y0])
        end = start + np.array([np.cos(a := rng.uniform(0, 2 * np.pi)), np.sin(a)]) * 0.01
        speed = 0.0
    elif kind < 0.45:  # crossing the robot's path
        x0 = rng.uniform(-x_half, x_half)
        start, end = np.array([-x_half, y0]), np.array([x_half, y0 + rng.uniform(-2, 2)])
        if x0 > 0:
            start, end = end, start
        speed = rng.uniform(0.8, 1.5)
    else:  # walking along the corridor or street, towards or away from the robot
        x0 = float(np.clip(rng.normal(lateral_bias, x_half / 2), -x_half, x_half))
        length = rng.uniform(6, 20)
        start = np.array([x0, y0])
        end = np.array([float(np.clip(x0 + rng.uniform(-1, 1), -x_half, x_half)),
                        y0 + length * (1 if rng.random() < 0.5 else -1)])
        speed = rng.uniform(0.7, 1.6)
    # Keep indoor people indoors and outdoor people outdoors.
    start[1], end[1] = np.clip([start[1], end[1]], y_lo, y_hi)
    path = WalkPath(start=start, end=end, speed=float(speed), phase0=float(rng.uniform(0, 6.3)),
                    time0=float(rng.uniform(0, 60)))
    return Person(person_id=pid, appearance=app, path=path, zone=zone)


def _meeting(rng: np.random.Generator, pid: int, time: float, robot_xy: np.ndarray,
             zone: int, x_half: float, y_lo: float, y_hi: float) -> list[Person]:
    """People the robot meets at ``time``: 1.5-7.5 m ahead of it, within its field of view.

    Standing (alone or in a group of two or three), coming towards the robot, walking ahead of
    it at a walker's pace, or crossing its path. Moving people are put on a path that passes
    the meeting point at ``time``; before and after, they walk it back and forth.
    """
    distance = float(rng.uniform(1.5, 7.5))
    target = np.array([robot_xy[0] + rng.uniform(-0.45, 0.45) * distance,
                       robot_xy[1] + distance])
    target = np.clip(target, [-x_half, y_lo], [x_half, y_hi])
    kind = rng.random()
    people = []
    if kind < 0.3:
        for k in range(1 if rng.random() < 0.6 else int(rng.integers(2, 4))):
            spot = target + (rng.uniform(-0.8, 0.8, 2) if k else 0.0)
            spot = np.clip(spot, [-x_half, y_lo], [x_half, y_hi])
            a = rng.uniform(0, 2 * np.pi)
            path = WalkPath(start=spot, end=spot + 0.01 * np.array([np.cos(a), np.sin(a)]),
                            speed=0.0, phase0=float(a), time0=0.0)
            people.append(Person(pid + k, PersonAppearance.sample(rng), path, zone))
        return people
    if kind < 0.55:  # towards the robot, passing beside it
        direction = np.array([rng.uniform(-0.15, 0.15), -1.0])
    elif kind < 0.78:  # ahead of the robot, the same way
        direction = np.array([rng.uniform(-0.1, 0.1), 1.0])
    else:  # across the robot's path
        direction = np.array([1.0 if rng.random() < 0.5 else -1.0, rng.uniform(-0.3, 0.3)])
    direction /= np.linalg.norm(direction)
    speed = float(rng.uniform(0.7, 1.5))
    before, after = rng.uniform(3.0, 8.0, 2) * speed
    start = np.clip(target - before * direction, [-x_half, y_lo], [x_half, y_hi])
    end = np.clip(target + after * direction, [-x_half, y_lo], [x_half, y_hi])
    if np.linalg.norm(end - start) < 0.5:
        end = start + 0.01 * direction
        speed = 0.0
    # The ping-pong position at ``time`` is the meeting point: travelled = |target - start|.
    time0 = float(np.linalg.norm(target - start)) / speed - time if speed else 0.0
    path = WalkPath(start=start, end=end, speed=speed, phase0=float(rng.uniform(0, 6.3)),
                    time0=time0)
    return [Person(pid, PersonAppearance.sample(rng), path, zone)]


def build_world(rng: np.random.Generator, y_start: float, y_end: float, door_y: float,
                people_per_metre: float, route: tuple[np.ndarray, np.ndarray] | None = None,
                meetings_per_second: float = 0.0) -> World:
    """A random corridor (and street beyond ``door_y``) covering the robot's route.

    People: a background population along the corridor and street (``people_per_metre``,
    seen from near and far) and, with ``route`` = (times (T,) s, robot xy (T, 2) m), people the
    robot meets at close range, ``meetings_per_second`` of route on average.
    """
    hw = float(rng.uniform(1.8, 3.0))
    world = World(y_start=y_start, y_end=y_end, door_y=door_y, corridor_half_width=hw)
    indoor_end = min(door_y, y_end + 40.0)
    s = world.static
    _add_corridor(rng, s, hw, y_start - 3.0, indoor_end, has_door=np.isfinite(door_y))
    if np.isfinite(door_y):
        _add_street(rng, world, door_y, y_end + 80.0)

    pid = 0
    ahead = 25.0  # people beyond the route's end are still visible from its last frames
    y_hi = min(door_y - 0.5, y_end + ahead)
    if y_hi > y_start + 1.5:  # a corridor long enough to hold people
        n = int(rng.poisson(people_per_metre * (y_hi - y_start)))
        for _ in range(n):
            world.people.append(_walker(rng, pid, y_start + 1.0, y_hi, hw - 0.35, ZONE_INDOOR, 0.0))
            pid += 1
    if np.isfinite(door_y) and door_y < y_end + ahead:
        y_hi = y_end + ahead + 15
        n = int(rng.poisson(1.2 * people_per_metre * (y_hi - door_y)))
        for _ in range(n):
            bias = float(rng.choice([-6.5, 0.0, 6.5]))  # sidewalks and road
            world.people.append(
                _walker(rng, pid, door_y + 1.0, y_hi, SIDEWALK_OUTER - 1.0, ZONE_OUTDOOR, bias))
            pid += 1
    if route is not None and meetings_per_second > 0:
        times, xy = route
        n = int(rng.poisson(meetings_per_second * float(times[-1] - times[0])))
        for t_index in np.sort(rng.integers(0, len(times), n)):
            robot = xy[t_index]
            if robot[1] + 1.5 < door_y - 0.5:  # inside, with room ahead before the door
                args = (ZONE_INDOOR, hw - 0.35, y_start + 1.0, door_y - 0.5)
            elif robot[1] >= door_y:
                args = (ZONE_OUTDOOR, SIDEWALK_OUTER - 1.0, door_y + 1.0, y_end + ahead)
            else:
                continue  # at the door
            met = _meeting(rng, pid, float(times[t_index]), robot, *args)
            world.people.extend(met)
            pid += len(met)
    return world


def _add_corridor(rng: np.random.Generator, s: list[SceneObject], hw: float, y0: float,
                  y1: float, has_door: bool) -> None:
    h = CORRIDOR_HEIGHT
    tile_a, tile_b = random_rgb(rng, 0.35, 0.7), random_rgb(rng, 0.2, 0.5)
    floor = Material(albedo=tile_a, second=tile_b, pattern="checker", period=0.6, ir=0.45)
    wall = Material(albedo=random_rgb(rng, 0.45, 0.85), ir=0.6, grain=0.05)
    s.append(SceneObject(AxisRect(2, 0.0, (-hw, y0), (hw, y1)), floor))
    s.append(SceneObject(AxisRect(2, h, (-hw, y0), (hw, y1)),
                         Material(albedo=(0.8, 0.8, 0.78), ir=0.6)))
    for side in (-1.0, 1.0):
        s.append(SceneObject(AxisRect(0, side * hw, (y0, 0.0), (y1, h)), wall))
    end_wall = wall
    if has_door:
        d = DOOR_HALF_WIDTH
        s.append(SceneObject(AxisRect(1, y1, (-hw, 0.0), (-d, h)), end_wall))
        s.append(SceneObject(AxisRect(1, y1, (d, 0.0), (hw, h)), end_wall))
        s.append(SceneObject(AxisRect(1, y1, (-d, DOOR_HEIGHT), (d, h)), end_wall))
    else:
        s.append(SceneObject(AxisRect(1, y1, (-hw, 0.0), (hw, h)), end_wall))

    y = y0 + rng.uniform(1, 4)
    while y < y1 - 2.0:
        side = float(rng.choice([-1.0, 1.0]))
        x_wall = side * (hw - 0.01)
        kind = rng.random()
        if kind < 0.25:  # a door in the side wall (wood, or glass that gives depth holes)
            glass = rng.random() < 0.3
            mat = Material(albedo=(0.1, 0.12, 0.13) if glass else random_rgb(rng, 0.2, 0.5),
                           ir=0.01 if glass else 0.45)
            s.append(SceneObject(AxisRect(0, x_wall, (y, 0.0), (y + 1.0, 2.1)), mat))
            y += 1.0
        elif kind < 0.45:  # poster, often of a person
            if rng.random() < 0.6:
                mat = PosterMaterial(colors=poster_colors(rng), u_axis=1, u0=y, z0=0.6)
            else:
                mat = Material(albedo=random_rgb(rng, 0.1, 0.9), ir=0.5)
            s.append(SceneObject(AxisRect(0, x_wall - side * 0.005, (y, 0.6), (y + 0.8, 2.2)), mat))
            y += 0.8
        elif kind < 0.6:  # pillar
            xc = side * (hw - 0.25)
            s.append(SceneObject(AxisBox(np.array([xc - 0.22, y, 0.0]),
                                         np.array([xc + 0.22, y + 0.44, h])),
                                 Material(albedo=random_rgb(rng, 0.4, 0.8), ir=0.6)))
        elif kind < 0.72:  # bench or cabinet
            depth = rng.uniform(0.4, 0.6)
            top = rng.uniform(0.45, 1.9)
            x_in = side * (hw - depth)
            lo = np.array([min(x_in, side * hw), y, 0.0])
            hi = np.array([max(x_in, side * hw), y + rng.uniform(0.8, 2.0), top])
            s.append(SceneObject(AxisBox(lo, hi),
                                 Material(albedo=random_rgb(rng, 0.1, 0.6), ir=0.45)))
        elif kind < 0.82:
            s.extend(coat_stand(rng, side * (hw - 0.35), y + 0.3))
        elif kind < 0.94:
            s.extend(plant(rng, side * (hw - 0.35), y + 0.3, ZONE_INDOOR))
        else:
            s.extend(statue(rng, side * (hw - 0.55), y + 0.5, ZONE_INDOOR))
        y += rng.uniform(1.5, 4.5)


def _add_street(rng: np.random.Generator, world: World, y0: float, y1: float) -> None:
    s = world.static
    out = ZONE_OUTDOOR
    r, b = STREET_HALF_WIDTH, SIDEWALK_OUTER
    # One ground plane whose pattern switches between road, sidewalk and grass by |x|: one
    # large rectangle is cheaper to ray-cast than five.
    s.append(SceneObject(AxisRect(2, 0.0, (-80.0, y0), (80.0, y1)),
                         Material(albedo=(0.09, 0.09, 0.1), second=(0.35, 0.33, 0.3),
                                  pattern="street", period=1.0, ir=0.35, grain=0.25, zone=out)))
    for side in (-1.0, 1.0):
        # Buildings along the building line, with gaps.
        y = y0 + rng.uniform(0, 6)
        while y < y1:
            length = rng.uniform(8, 30)
            height = rng.uniform(6, 22)
            depth = rng.uniform(8, 15)
            xs = sorted((side * b, side * (b + depth)))
            box = AxisBox(np.array([xs[0], y, 0.0]), np.array([xs[1], y + length, height]))
            facade = Material(albedo=random_rgb(rng, 0.25, 0.7), second=(0.05, 0.06, 0.08),
                              pattern="windows", ir=0.55, zone=out)
            s.append(SceneObject(box, facade))
            world.buildings.append(box)
            if rng.random() < 0.3:  # billboard with a person on the facade
                yb = y + rng.uniform(1, max(1.5, length - 3))
                s.append(SceneObject(
                    AxisRect(0, side * (b - 0.01), (yb, 0.5), (yb + 1.0, 2.5)),
                    PosterMaterial(colors=poster_colors(rng), u_axis=1, u0=yb, z0=0.5,
                                   width=1.0, height=2.0, zone=out)))
            y += length + rng.uniform(2, 8)
        # Street furniture on the sidewalk: trees, lamp posts, sign poles, bins, statues, cars.
        y = y0 + rng.uniform(1, 5)
        while y < y1:
            kind = rng.random()
            x = side * rng.uniform(r + 0.6, r + 2.0)
            if kind < 0.3:
                s.append(SceneObject(VerticalCylinder(np.array([x, y]), 0.15, 0.0, 2.6),
                                     Material(albedo=(0.2, 0.14, 0.09), pattern="bark", ir=0.5,
                                              zone=out)))
                crown = rng.uniform(1.2, 2.2)
                s.append(SceneObject(
                    Ellipsoid(np.array([x, y, 2.4 + crown]), np.eye(3),
                              np.array([crown, crown, crown * 1.1])),
                    Material(albedo=(0.07, 0.2, 0.05), pattern="foliage", ir=0.6, zone=out)))
            elif kind < 0.5:
                s.append(SceneObject(VerticalCylinder(np.array([x, y]), 0.07, 0.0,
                                                      rng.uniform(3.5, 5.5)),
                                     Material(albedo=random_rgb(rng, 0.15, 0.4), ir=0.5, zone=out)))
            elif kind < 0.65:
                s.append(SceneObject(VerticalCylinder(np.array([x, y]), 0.04, 0.0, 2.5),
                                     Material(albedo=(0.5, 0.5, 0.5), ir=0.5, zone=out)))
            elif kind < 0.72:
                s.append(SceneObject(VerticalCylinder(np.array([x, y]), 0.3, 0.0, 1.0),
                                     Material(albedo=random_rgb(rng, 0.05, 0.3), ir=0.4, zone=out)))
            elif kind < 0.78:
                s.extend(statue(rng, side * (r + 4.0), y, out))
            elif kind < 0.85:
                s.extend(plant(rng, side * (b - 0.5), y, out))
            else:  # parked car at the kerb: body and a dark glass cabin
                xc = side * (r - 1.0)
                paint = random_rgb(rng, 0.05, 0.8)
                lo = np.array([xc - 0.9, y, 0.25])
                hi = np.array([xc + 0.9, y + 4.3, 1.05])
                s.append(SceneObject(AxisBox(lo, hi),
                                     Material(albedo=paint, ir=0.5, grain=0.02, zone=out)))
                cabin = AxisBox(np.array([xc - 0.8, y + 1.2, 1.05]),
                                np.array([xc + 0.8, y + 3.2, 1.5]))
                s.append(SceneObject(cabin, Material(albedo=(0.05, 0.06, 0.07), ir=0.01, zone=out)))
                y += 4.3
            y += rng.uniform(2.0, 7.0)
