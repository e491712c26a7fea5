"""Articulated people: 13 ellipsoid body parts posed by a walking gait, each on its own path.

Body proportions follow standard anthropometric fractions of the stature H (hip height 0.53 H,
shoulder 0.82 H, head centre 0.93 H). The gait is a sinusoidal walking cycle: hip flexion,
knee flexion in the swing phase, counter-swinging arms; the body is lowered so that the lower
foot touches the ground, which gives the vertical bob of real walking.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from adafuse.data.synth.geometry import Ellipsoid
from adafuse.data.synth.materials import Material
from adafuse.data.synth.render import SceneObject

SKIN_TONES = np.array(
    [[0.62, 0.45, 0.36], [0.50, 0.34, 0.25], [0.33, 0.21, 0.15], [0.72, 0.56, 0.47],
     [0.20, 0.13, 0.09]], np.float32,
)
HAIR = np.array([[0.05, 0.04, 0.03], [0.25, 0.16, 0.08], [0.55, 0.45, 0.30],
                 [0.35, 0.35, 0.35]], np.float32)


@dataclass
class PersonAppearance:
    height: float  # stature, metres
    build: float  # width factor around 1
    skin: np.ndarray
    hair: np.ndarray
    shirt: np.ndarray
    shirt2: np.ndarray  # second stripe colour (equals shirt for plain clothes)
    trousers: np.ndarray
    shoes: np.ndarray
    long_sleeves: bool
    # Domain randomisation's (randomize.randomise_people); the presets carry no bag.
    bag: str = ""  # "", "backpack" or "shoulder"
    bag_colour: tuple[float, float, float] = (0.1, 0.1, 0.1)

    @classmethod
    def sample(cls, rng: np.random.Generator) -> PersonAppearance:
        def cloth() -> np.ndarray:
            # Mix of dark, muted and bright clothes; dark clothes are common and hard for IR.
            kind = rng.random()
            if kind < 0.35:
                return rng.uniform(0.02, 0.12, 3).astype(np.float32)
            if kind < 0.8:
                g = rng.uniform(0.15, 0.5)
                return np.clip(g + rng.normal(0, 0.08, 3), 0.02, 0.9).astype(np.float32)
            return rng.uniform(0.1, 0.85, 3).astype(np.float32)

        shirt = cloth()
        return cls(
            height=float(np.clip(rng.normal(1.72, 0.09), 1.5, 1.98)),
            build=float(rng.uniform(0.85, 1.2)),
            skin=SKIN_TONES[rng.integers(len(SKIN_TONES))],
            hair=HAIR[rng.integers(len(HAIR))],
            shirt=shirt,
            shirt2=cloth() if rng.random() < 0.3 else shirt,
            trousers=cloth(),
            shoes=rng.uniform(0.02, 0.2, 3).astype(np.float32),
            long_sleeves=bool(rng.random() < 0.6),
        )


def _ir_of(color: np.ndarray) -> float:
    # Near-infrared reflectivity loosely follows visible brightness for dyed fabric; black
    # fabric and hair return little, which is what makes them patchy in a Kinect.
    return float(np.clip(0.15 + 0.9 * color.mean(), 0.15, 0.85))


@dataclass
class WalkPath:
    """A straight path walked back and forth (ping-pong) at constant speed; speed 0 = standing."""

    start: np.ndarray  # (2,) world xy
    end: np.ndarray  # (2,)
    speed: float  # m/s
    phase0: float  # gait phase offset
    time0: float  # seconds offset into the ping-pong cycle

    def state(self, time: float) -> tuple[np.ndarray, float, float]:
        """Position (2,), heading (radians) and gait phase at ``time`` seconds."""
        seg = self.end - self.start
        length = float(np.linalg.norm(seg))
        if self.speed <= 0 or length < 1e-6:
            heading = float(np.arctan2(seg[1], seg[0])) if length > 1e-6 else self.phase0
            return self.start.copy(), heading, 0.0
        travelled = (time + self.time0) * self.speed
        cycle = travelled % (2 * length)
        forward = cycle < length
        frac = cycle / length if forward else 2 - cycle / length
        pos = self.start + frac * seg
        direction = seg if forward else -seg
        heading = float(np.arctan2(direction[1], direction[0]))
        return pos, heading, gait_phase(self.phase0, travelled, self.speed)


def gait_phase(phase0: float, travelled: float, speed: float) -> float:
    """Gait phase (radians) after ``travelled`` metres at ``speed`` m/s."""
    stride = 0.75 + 0.35 * speed  # metres per step pair grows with speed
    return float(phase0 + 2 * np.pi * travelled / stride)


@dataclass
class PolylinePath:
    """A path of straight legs through ``points`` (N, 2) world xy, walked back and forth
    (ping-pong) at ``speed`` m/s > 0: round a corner, e.g. out of a side corridor and down a
    hallway. ``phase0`` and ``time0`` as in `WalkPath`."""

    points: np.ndarray
    speed: float
    phase0: float
    time0: float

    def state(self, time: float) -> tuple[np.ndarray, float, float]:
        """Position (2,), heading (radians) and gait phase at ``time`` seconds."""
        legs = np.diff(self.points, axis=0)
        lengths = np.linalg.norm(legs, axis=1)
        total = float(lengths.sum())
        travelled = (time + self.time0) * self.speed
        cycle = travelled % (2 * total)
        forward = cycle < total
        along = cycle if forward else 2 * total - cycle
        k = min(int(np.searchsorted(np.cumsum(lengths), along, side="right")), len(legs) - 1)
        into = along - float(lengths[:k].sum())
        pos = self.points[k] + legs[k] * (into / lengths[k])
        direction = legs[k] if forward else -legs[k]
        heading = float(np.arctan2(direction[1], direction[0]))
        return pos, heading, gait_phase(self.phase0, travelled, self.speed)


@dataclass
class Person:
    person_id: int
    appearance: PersonAppearance
    path: WalkPath | PolylinePath
    zone: int
    _materials: dict | None = field(default=None, repr=False)

    def position(self, time: float) -> np.ndarray:
        return self.path.state(time)[0]

    def parts(self, time: float) -> list[SceneObject]:
        if self._materials is None:
            self._materials = clothing_materials(self.appearance, self.zone)
        pos, heading, phase = self.path.state(time)
        return body_parts(
            self.appearance, pos, heading, phase, walking=self.path.speed > 0,
            person=self.person_id, zone=self.zone, materials=self._materials,
        )


def limb_segment(a: np.ndarray, b: np.ndarray, side: np.ndarray, r_side: float, r_front: float,
             overlap: float = 0.02) -> Ellipsoid:
    axis_z = b - a
    length = float(np.linalg.norm(axis_z))
    axis_z = axis_z / length
    axis_x = side - axis_z * float(side @ axis_z)
    axis_x /= np.linalg.norm(axis_x)
    axis_y = np.array([axis_z[1] * axis_x[2] - axis_z[2] * axis_x[1],
                       axis_z[2] * axis_x[0] - axis_z[0] * axis_x[2],
                       axis_z[0] * axis_x[1] - axis_z[1] * axis_x[0]])
    return Ellipsoid(
        center=(a + b) / 2, axes=np.stack([axis_x, axis_y, axis_z], axis=1),
        radii=np.array([r_side, r_front, length / 2 + overlap]),
    )


def clothing_materials(app: PersonAppearance, zone: int) -> dict[str, Material]:
    def m(c: np.ndarray, **kw) -> Material:
        return Material(albedo=tuple(float(v) for v in c), ir=_ir_of(c), zone=zone, **kw)

    return {
        "shirt": m(app.shirt, pattern="stripes", second=tuple(app.shirt2), period=0.4,
                   grain=0.05),
        "trousers": m(app.trousers, grain=0.05),
        "skin": m(app.skin, grain=0.03),
        "shoes": m(app.shoes),
        "hair": Material(albedo=tuple(float(v) for v in app.hair), ir=0.18, zone=zone,
                         grain=0.15),
    } | ({"bag": m(np.asarray(app.bag_colour), grain=0.08)} if app.bag else {})


def body_parts(app: PersonAppearance, pos: np.ndarray, heading: float, phase: float,
               walking: bool, person: int, zone: int,
               materials: dict[str, Material] | None = None) -> list[SceneObject]:
    """The 13 ellipsoids of a person standing at ``pos`` facing ``heading`` (world radians)."""
    h, b = app.height, app.build
    fwd = np.array([np.cos(heading), np.sin(heading), 0.0])
    side = np.array([np.sin(heading), -np.cos(heading), 0.0])  # person's right
    up = np.array([0.0, 0.0, 1.0])
    amp = 1.0 if walking else 0.0

    def limb_dir(angle: float) -> np.ndarray:
        # Angle 0 hangs straight down; positive swings forward.
        return -np.cos(angle) * up + np.sin(angle) * fwd

    thigh, shin, foot_h = 0.245 * h, 0.246 * h, 0.039 * h
    hip_h = thigh + shin + foot_h
    pelvis = np.array([pos[0], pos[1], hip_h])
    hip_half = 0.085 * h * b
    joints = {}
    for name, sgn, ph in (("r", 1.0, phase), ("l", -1.0, phase + np.pi)):
        hip = pelvis + sgn * hip_half * side
        hip_angle = amp * 0.42 * np.sin(ph)
        knee_flex = amp * 0.65 * max(0.0, np.sin(ph + 1.3)) + 0.05
        knee = hip + thigh * limb_dir(hip_angle)
        ankle = knee + shin * limb_dir(hip_angle - knee_flex)
        joints[name] = (hip, knee, ankle)
    # Lower the body so that the lower ankle sits at foot height (feet on the ground).
    drop = min(joints["r"][2][2], joints["l"][2][2]) - foot_h
    shift = np.array([0.0, 0.0, -drop])

    mats = materials if materials is not None else clothing_materials(app, zone)
    shirt, trousers, skin, shoes, hair = (
        mats["shirt"], mats["trousers"], mats["skin"], mats["shoes"], mats["hair"])
    sleeve = shirt if app.long_sleeves else skin

    parts: list[tuple[Ellipsoid, Material]] = []
    for name in ("r", "l"):
        hip, knee, ankle = (j + shift for j in joints[name])
        parts.append((limb_segment(hip, knee, side, 0.062 * h * b, 0.07 * h * b), trousers))
        parts.append((limb_segment(knee, ankle, side, 0.042 * h * b, 0.045 * h * b), trousers))
        toe = ankle + 0.13 * h * fwd - np.array([0, 0, foot_h * 0.5])
        parts.append((limb_segment(ankle - 0.03 * h * fwd, toe, side, 0.03 * h, 0.022 * h), shoes))

    pel = pelvis + shift
    shoulder_c = pel + (0.82 - 0.53) * h * up
    parts.append((limb_segment(pel - 0.02 * h * up, shoulder_c + 0.01 * h * up, side,
                           0.125 * h * b, 0.075 * h * b), shirt))
    shoulder_half = 0.115 * h * b
    upper_arm, fore_arm = 0.17 * h, 0.16 * h
    for sgn, ph in ((1.0, phase + np.pi), (-1.0, phase)):
        sh = shoulder_c + sgn * shoulder_half * side - 0.02 * h * up
        swing = amp * 0.35 * np.sin(ph)
        elbow = sh + upper_arm * limb_dir(swing) + sgn * 0.012 * h * side
        wrist = elbow + fore_arm * limb_dir(swing + 0.15 + amp * 0.25 * (1 + np.sin(ph)) / 2)
        parts.append((limb_segment(sh, elbow, side, 0.033 * h * b, 0.035 * h * b), sleeve))
        parts.append((limb_segment(elbow, wrist, side, 0.027 * h * b, 0.028 * h * b), sleeve))
    head_c = pel + (0.93 - 0.53) * h * up
    head = Ellipsoid(center=head_c, axes=np.stack([side, np.cross(up, side), up], axis=1),
                     radii=np.array([0.056 * h, 0.064 * h, 0.068 * h]))
    parts.append((head, skin))
    # Hair: a slightly larger cap shifted up and back, so the face stays skin-coloured.
    hair_c = head_c + 0.012 * h * up - 0.012 * h * fwd
    parts.append((Ellipsoid(center=hair_c, axes=head.axes,
                            radii=np.array([0.058 * h, 0.062 * h, 0.06 * h])), hair))
    if app.bag:
        parts.append((_bag(app, pel, shoulder_c, fwd, side, up), mats["bag"]))
    return [SceneObject(shape=s, material=mat, person=person) for s, mat in parts]


def _bag(app: PersonAppearance, pelvis: np.ndarray, shoulder_c: np.ndarray, fwd: np.ndarray,
         side: np.ndarray, up: np.ndarray) -> Ellipsoid:
    """A backpack behind the upper torso or a shoulder bag at the right hip."""
    h, b = app.height, app.build
    axes = np.stack([side, fwd, up], axis=1)
    if app.bag == "backpack":
        c = shoulder_c - 0.1 * h * up - (0.075 * h * b + 0.045) * fwd
        return Ellipsoid(center=c, axes=axes, radii=np.array([0.1 * h * b, 0.06, 0.13 * h]))
    c = pelvis + (0.125 * h * b + 0.04) * side + 0.03 * h * up
    return Ellipsoid(center=c, axes=axes, radii=np.array([0.045, 0.14, 0.1]))
