"""Sequence scripts: how the robot moves and how the light changes, and the dataset presets.

A sequence is a list of segments (a fraction of its duration each) saying what the robot does
(drive, turn, stop, shake), how bright the corridor lamps are and whether it is outside by then.
The door between the corridor and the street is placed where the robot first goes outside.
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


def _seg(fraction: float, motion: str, where: str) -> Segment:
    lux = {"bright": 400.0, "dark": 2.0, "out": 400.0}[where]
    return Segment(fraction, motion, lux, where == "out")


# Four sequences like the real InOutDoor data: two at midday, two at dusk, split by sequence.
# The test sequence starts in a bright corridor, goes dark, leaves into a dusk street with far
# people, and ends with strong shaking (motion blur). At midday the dark corridor comes first:
# near the sunlit door the auto-exposure meters the street, and the corridor goes black.
SEQUENCES = (
    SequenceSpec("seq0", "train", "midday", (
        _seg(0.15, "drive", "dark"), _seg(0.08, "shake", "dark"), _seg(0.25, "drive", "bright"),
        _seg(0.07, "turn", "bright"), _seg(0.25, "drive", "out"), _seg(0.1, "shake", "out"),
        _seg(0.1, "stop", "out"))),
    SequenceSpec("seq1", "train", "dusk", (
        _seg(0.15, "drive", "bright"), _seg(0.12, "drive", "dark"), _seg(0.08, "shake", "dark"),
        _seg(0.1, "drive", "dark"), _seg(0.25, "drive", "out"), _seg(0.1, "turn", "out"),
        _seg(0.2, "shake", "out"))),
    SequenceSpec("seq2", "val", "midday", (
        _seg(0.1, "drive", "dark"), _seg(0.16, "shake", "dark"), _seg(0.24, "drive", "bright"),
        _seg(0.25, "drive", "out"), _seg(0.1, "turn", "out"), _seg(0.15, "shake", "out"))),
    SequenceSpec("seq3", "test", "dusk", (
        _seg(0.18, "drive", "bright"), _seg(0.06, "turn", "bright"), _seg(0.14, "drive", "dark"),
        _seg(0.08, "stop", "dark"), _seg(0.1, "drive", "dark"), _seg(0.24, "drive", "out"),
        _seg(0.2, "shake", "out"))),
)


@dataclass(frozen=True)
class Preset:
    """frames: per sequence, in the order of SEQUENCES. frame_step: the dataset keeps every
    frame_step-th frame of the 30 Hz stream (the real data is annotated at 30 Hz; sparser
    presets cover the same route in fewer frames)."""

    frames: tuple[int, int, int, int]
    frame_step: int
    width: int
    height: int


PRESETS = {
    "tiny": Preset(frames=(6, 6, 6, 12), frame_step=60, width=160, height=120),
    "default": Preset(frames=(240, 200, 160, 200), frame_step=5, width=640, height=480),
    "full": Preset(frames=(2600, 2400, 2540, 1066), frame_step=1, width=640, height=480),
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
