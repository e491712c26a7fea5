"""Sequence scripts: how the robot moves and how the light changes, and the dataset presets.

A sequence is a list of segments (a fraction of its duration each) saying what the robot does
(drive, turn, stop, shake), how bright the corridor lamps are and whether it is outside by then.
The door between the corridor and the street is placed where the robot first goes outside.
Every sequence is a route through its own world (generated in frames.py from the seed and the
sequence), so a split of many sequences is a split of many worlds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FPS = 30.0

MOTIONS = ("drive", "turn", "stop", "shake")
TIMES_OF_DAY = ("midday", "dusk")


@dataclass(frozen=True)
class Segment:
    fraction: float
    motion: str
    indoor_lux: float
    outdoors: bool


@dataclass(frozen=True)
class SequenceSpec:
    name: str
    split: str
    time_of_day: str
    segments: tuple[Segment, ...]
    world: tuple[int, int] = (0, 0)  # (split index, index in split): seeds the world


SPLITS = ("train", "val", "test")


def _seg(fraction: float, motion: str, where: str) -> Segment:
    # Dark corridors are 0.3-3 lx (emergency and night lighting); the frame's exact level is
    # drawn per sequence in frames.py, so 2 lx here only marks the segment as dark.
    lux = {"bright": 400.0, "dark": 2.0, "out": 400.0}[where]
    return Segment(fraction, motion, lux, where == "out")


def _script(time_of_day: str, rng: np.random.Generator) -> tuple[Segment, ...]:
    """A robot route through one world: corridor (bright and dark stretches), door, street.

    Every route has every condition: bright and dark indoor driving, shaking in the dark (the
    long exposure there is what turns shaking into motion blur), a door, the street with a
    look around or a stop, and shaking outdoors (blurred at dusk, sharp under the midday sun).
    At midday the dark stretch comes first, far from the sunlit door (near it the exposure
    follows the street and the corridor goes black); at dusk either order.
    """
    u = rng.uniform
    # The last metres of corridor count as outdoor frames (the door fills the view), so the
    # indoor segments take more of the route than the indoor labels get.
    dark = [_seg(u(0.14, 0.2), "drive", "dark"), _seg(u(0.07, 0.1), "shake", "dark")]
    if rng.random() < 0.4:  # the robot waits in the dark (a lift, a closed door)
        dark.append(_seg(u(0.03, 0.06), "stop", "dark"))
    bright = [_seg(u(0.2, 0.26), "drive", "bright"),
              _seg(u(0.04, 0.07), str(rng.choice(["turn", "stop"])), "bright")]
    # At dusk either order; at midday the dark stretch first (see the docstring).
    indoor = bright + dark if time_of_day == "dusk" and rng.random() < 0.5 else dark + bright
    street = [_seg(u(0.12, 0.18), "drive", "out"),
              _seg(u(0.06, 0.1), str(rng.choice(["turn", "stop"])), "out"),
              _seg(u(0.07, 0.1), "shake", "out")]
    if rng.random() < 0.5:  # drive on after the shaking stretch
        street.append(_seg(u(0.04, 0.06), "drive", "out"))
    return tuple(indoor + street)


def sequence_specs(counts: tuple[int, int, int], seed: int) -> tuple[SequenceSpec, ...]:
    """The sequences of a dataset: ``counts`` = (train, val, test) routes, each in its own world.

    Within each split the times of day alternate (midday first), so every split with two or
    more sequences has both. A route's script is drawn from (seed, split, index in split): the
    val and test routes do not change when the number of training routes does.
    """
    specs = []
    for split, n in zip(SPLITS, counts, strict=True):
        for k in range(n):
            rng = np.random.default_rng(np.random.SeedSequence([seed, SPLITS.index(split), k, 7]))
            tod = TIMES_OF_DAY[k % 2]
            specs.append(SequenceSpec(f"{split}{k:02d}", split, tod, _script(tod, rng),
                                      world=(SPLITS.index(split), k)))
    return tuple(specs)


@dataclass(frozen=True)
class Preset:
    """sequences: (train, val, test) worlds (routes), one world each. frames: kept frames per
    sequence of each split. frame_step: the dataset keeps every frame_step-th frame of the
    30 Hz stream (the real data is annotated at 30 Hz; sparser presets cover a route in fewer
    frames). scene: ``inoutdoor`` (a robot's route, this module) or ``hallway`` (three fixed
    sensors, hallway.py); cameras: sequences per world (one per sensor)."""

    sequences: tuple[int, int, int]
    frames: tuple[int, int, int]
    frame_step: int
    width: int
    height: int
    scene: str = "inoutdoor"
    cameras: int = 1

    def frames_per_sequence(self) -> tuple[int, ...]:
        return tuple(f for n, f in zip(self.sequences, self.frames, strict=True)
                     for _ in range(n * self.cameras))


PRESETS = {
    "tiny": Preset(sequences=(2, 2, 2), frames=(8, 8, 8), frame_step=45, width=160, height=120),
    # 1408 frames: about 2.5 minutes on two cores. Routes of about 20 s, kept at 3 Hz.
    "default": Preset(sequences=(16, 4, 4), frames=(64, 48, 48), frame_step=10, width=640,
                      height=480),
    # 28,800 frames at 30 Hz (the real InOutDoor has 8,605), routes of 20 s.
    "full": Preset(sequences=(32, 8, 8), frames=(600, 600, 600), frame_step=1, width=640,
                   height=480),
    # RGB-D People's set-up: 12 + 4 + 4 hallways seen by three vertical sensors (portrait),
    # 2.4 s (train) or 2 s of each kept at 10 Hz: 1,344 frames, flow spans 0.1 s.
    "hallway": Preset(sequences=(12, 4, 4), frames=(24, 20, 20), frame_step=3, width=480,
                      height=640, scene="hallway", cameras=3),
}


@dataclass
class RobotState:
    """Camera pose parameters at one instant."""

    x: float
    y: float
    yaw: float
    pitch: float
    roll: float
    segment: Segment


def _shake_angles(t: np.ndarray, amp: np.ndarray, phases: np.ndarray) -> np.ndarray:
    # Sum of vibrations between 2 and 11 Hz (a wheeled base on rough ground).
    freqs = np.array([2.3, 4.1, 6.7, 10.9])
    return (amp[None, :] * np.sin(2 * np.pi * freqs[None, :] * t[:, None] + phases)).sum(axis=1)


class Trajectory:
    """The robot's camera path over a sequence, integrated at 30 Hz from its segment script."""

    def __init__(self, spec: SequenceSpec, n_steps: int, rng: np.random.Generator):
        self.spec = spec
        self.n_steps = n_steps
        bounds = np.cumsum([0.0] + [s.fraction for s in spec.segments])
        bounds /= bounds[-1]
        idx = np.arange(n_steps)
        seg_index = np.minimum(np.searchsorted(bounds, (idx + 0.5) / n_steps, side="right") - 1,
                               len(spec.segments) - 1)
        self.segment_index = seg_index
        speed_of = {"drive": 1.0, "turn": 0.35, "stop": 0.0, "shake": 0.8}
        cruise = rng.uniform(0.8, 1.2)
        speed = np.array([speed_of[spec.segments[i].motion] for i in seg_index]) * cruise
        # Smooth speed changes over half a second.
        k = np.ones(15) / 15
        speed = np.convolve(np.pad(speed, 7, mode="edge"), k, mode="valid")
        t = idx / FPS
        turning = np.array([spec.segments[i].motion == "turn" for i in seg_index], float)
        turning = np.convolve(np.pad(turning, 7, mode="edge"), k, mode="valid")
        look = 0.45 * np.sin(2 * np.pi * t / rng.uniform(3.0, 5.0)) * turning
        wander = 0.05 * np.sin(2 * np.pi * t / 17.0 + rng.uniform(0, 6))
        self.yaw = look + wander
        self.y = np.concatenate([[0.0], np.cumsum(speed[:-1] * np.cos(self.yaw[:-1]) / FPS)])
        self.x = np.concatenate([[0.0], np.cumsum(-speed[:-1] * np.sin(self.yaw[:-1]) / FPS)])
        self.x = np.clip(self.x, -0.8, 0.8)
        shaking = np.array([spec.segments[i].motion == "shake" for i in seg_index], float)
        shaking = np.convolve(np.pad(shaking, 7, mode="edge"), k, mode="valid")
        amp_scale = 0.0015 + 0.03 * shaking + 0.0015 * (speed > 0.1)
        phases = rng.uniform(0, 2 * np.pi, (3, 4))
        base_amp = np.array([1.0, 0.6, 0.4, 0.25])
        self.pitch = np.radians(-2.0) + amp_scale * _shake_angles(t, base_amp, phases[0])
        self.roll = 0.5 * amp_scale * _shake_angles(t, base_amp, phases[1])
        self.yaw = self.yaw + amp_scale * _shake_angles(t, base_amp, phases[2])
        # Angular velocity for motion blur, from central differences.
        self.yaw_rate = np.gradient(self.yaw) * FPS
        self.pitch_rate = np.gradient(self.pitch) * FPS
        outdoors = np.array([spec.segments[i].outdoors for i in seg_index])
        first_out = int(np.argmax(outdoors)) if outdoors.any() else None
        self.door_y = float(self.y[first_out]) if first_out is not None else float("inf")

    def state(self, step: int) -> RobotState:
        return RobotState(float(self.x[step]), float(self.y[step]), float(self.yaw[step]),
                          float(self.pitch[step]), float(self.roll[step]),
                          self.spec.segments[int(self.segment_index[step])])
