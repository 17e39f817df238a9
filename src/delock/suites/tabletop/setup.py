"""Set-ups of the tabletop suite: what the cameras see and how the robot executes its commands.

A `Setup` is the part of a deployment that the words do not change: the light on the scene and the
robot's own frame. The policy's state and actions live in the robot's frame; the world (the table,
the cameras, the tasks' success tests) lives in table units, and

    executed table point = rotation(rotation_deg) · (scale · robot point) + offset.

So an absolute action (a waypoint) goes through the whole map and a delta action through its linear
part, and the state the policy reads is the end-effector in the robot's frame (the inverse map).
Left/right and upper/lower stay defined in the image the policy sees (the cameras are not moved by
an embodiment: they look at the table as before), so a prompt means what it meant.

Appearance acts on every rendered pixel of both cameras: value · light · tint + haze, clipped
to 0..255 (a light level and colour, a haze that lifts the blacks). `SETUPS` names the declared ones;
`Setup()` is the identity, the suite as every generalist up to now saw it (and computes it
bit for bit: no pixel or coordinate is touched).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Setup:
    """A deployment's appearance and embodiment (frozen, validated; serialized with every dataset
    and run through `SuiteConfig.setup`)."""

    name: str = "default"
    # appearance: every pixel of both cameras becomes clip(value · light · tint + haze, 0, 255)
    light: float = 1.0
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    haze: float = 0.0
    # embodiment: executed table point = R(rotation_deg) · (scale · robot point) + offset
    rotation_deg: float = 0.0
    scale: float = 1.0
    offset: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "tint", tuple(float(g) for g in self.tint))
        object.__setattr__(self, "offset", tuple(float(o) for o in self.offset))
        if not self.name or not isinstance(self.name, str):
            raise ValueError(f"a set-up needs a name, got {self.name!r}")
        if not 0.2 <= self.light <= 2.0:
            raise ValueError(f"light must be in [0.2, 2.0], got {self.light!r}")
        if len(self.tint) != 3 or not all(0.2 <= g <= 2.0 for g in self.tint):
            raise ValueError(f"tint must be three gains in [0.2, 2.0] (red, green, blue), got {self.tint!r}")
        if not 0.0 <= self.haze <= 128.0:
            raise ValueError(f"haze must be in [0, 128] (pixel values), got {self.haze!r}")
        if not -90.0 <= self.rotation_deg <= 90.0:
            raise ValueError(f"rotation_deg must be in [-90, 90], got {self.rotation_deg!r}")
        if not 0.5 <= self.scale <= 2.0:
            raise ValueError(f"scale must be in [0.5, 2.0], got {self.scale!r}")
        if len(self.offset) != 2 or not all(abs(o) <= 0.5 for o in self.offset):
            raise ValueError(f"offset must be (x, y) with each within 0.5 table units, got {self.offset!r}")

    @classmethod
    def from_dict(cls, raw: dict) -> "Setup":
        """The inverse of `dataclasses.asdict` (as datasets and run records store it)."""
        known = set(cls.__dataclass_fields__)
        unknown = set(raw) - known
        if unknown:
            raise ValueError(f"unknown set-up fields {sorted(unknown)}")
        return cls(**raw)

    # -- appearance ------------------------------------------------------------------------------
    @property
    def changes_appearance(self) -> bool:
        return self.light != 1.0 or self.tint != (1.0, 1.0, 1.0) or self.haze != 0.0

    def appearance(self, frames: np.ndarray) -> np.ndarray:
        """uint8 images (..., 3) as this set-up's cameras see them (the same array if unchanged)."""
        if not self.changes_appearance:
            return frames
        gain = self.light * np.asarray(self.tint, dtype=np.float32)
        out = frames.astype(np.float32) * gain + np.float32(self.haze)
        return np.clip(np.rint(out), 0, 255).astype(np.uint8)

    # -- embodiment ------------------------------------------------------------------------------
    @property
    def changes_embodiment(self) -> bool:
        return self.rotation_deg != 0.0 or self.scale != 1.0 or self.offset != (0.0, 0.0)

    @property
    def linear(self) -> np.ndarray:
        """The 2 × 2 linear part of the robot-to-table map: R(rotation) · scale."""
        a = math.radians(self.rotation_deg)
        return self.scale * np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])

    def to_table(self, robot_xy: np.ndarray) -> np.ndarray:
        """Robot-frame points (..., 2) -> table units."""
        if not self.changes_embodiment:
            return robot_xy
        return np.asarray(robot_xy) @ self.linear.T + np.asarray(self.offset)

    def to_robot(self, table_xy: np.ndarray) -> np.ndarray:
        """Table points (..., 2) -> the robot's frame."""
        if not self.changes_embodiment:
            return table_xy
        return (np.asarray(table_xy) - np.asarray(self.offset)) @ np.linalg.inv(self.linear).T

    def motion_to_table(self, robot_d: np.ndarray) -> np.ndarray:
        """A displacement (..., 2) in the robot's frame -> table units (the linear part only)."""
        return robot_d if not self.changes_embodiment else np.asarray(robot_d) @ self.linear.T

    def motion_to_robot(self, table_d: np.ndarray) -> np.ndarray:
        return table_d if not self.changes_embodiment else np.asarray(table_d) @ np.linalg.inv(self.linear).T


Interval = tuple[float, float]


@dataclass(frozen=True)
class SetupRange:
    """A declared range of set-ups (each axis an interval, drawn uniformly): what a generalist is
    pre-trained over (`SuiteConfig.pretrain_setups`), as pi0.5 is a generalist over robots and rooms."""

    name: str
    light: Interval = (1.0, 1.0)
    tint: tuple[Interval, Interval, Interval] = ((1.0, 1.0), (1.0, 1.0), (1.0, 1.0))
    haze: Interval = (0.0, 0.0)
    rotation_deg: Interval = (0.0, 0.0)
    scale: Interval = (1.0, 1.0)
    offset: tuple[Interval, Interval] = ((0.0, 0.0), (0.0, 0.0))

    def __post_init__(self) -> None:
        def interval(v) -> Interval:
            lo, hi = (float(x) for x in v)
            if not lo <= hi:
                raise ValueError(f"set-up range {self.name!r}: interval {v!r} has its low end above its high end")
            return lo, hi

        for name in ("light", "haze", "rotation_deg", "scale"):
            object.__setattr__(self, name, interval(getattr(self, name)))
        if len(self.tint) != 3 or len(self.offset) != 2:
            raise ValueError(f"set-up range {self.name!r}: tint needs 3 intervals and offset 2")
        object.__setattr__(self, "tint", tuple(interval(v) for v in self.tint))
        object.__setattr__(self, "offset", tuple(interval(v) for v in self.offset))
        for end in (0, 1):  # both corners must be valid set-ups
            self._at(lambda iv: iv[end])

    def _at(self, pick) -> Setup:
        return Setup(f"{self.name}", light=pick(self.light), tint=tuple(pick(t) for t in self.tint), haze=pick(self.haze),
                     rotation_deg=pick(self.rotation_deg), scale=pick(self.scale),
                     offset=tuple(pick(o) for o in self.offset))

    @classmethod
    def from_dict(cls, raw: dict) -> "SetupRange":
        unknown = set(raw) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown set-up range fields {sorted(unknown)}")
        return cls(**raw)

    def draw(self, rng: np.random.Generator) -> Setup:
        """One set-up of the range (a fixed number of draws, so a seed gives the same one)."""
        u = iter(rng.uniform(size=10))
        return self._at(lambda iv: iv[0] + (iv[1] - iv[0]) * next(u))

    def outside(self, setup: Setup) -> tuple[str, ...]:
        """The axes on which `setup` lies outside this range."""
        def out(v, iv):
            return not iv[0] <= v <= iv[1]

        axes = [("light", out(setup.light, self.light)), ("haze", out(setup.haze, self.haze)),
                ("rotation_deg", out(setup.rotation_deg, self.rotation_deg)), ("scale", out(setup.scale, self.scale)),
                ("tint", any(out(v, iv) for v, iv in zip(setup.tint, self.tint))),
                ("offset", any(out(v, iv) for v, iv in zip(setup.offset, self.offset)))]
        return tuple(name for name, o in axes if o)


DEFAULT = Setup()
# The benchmark v2 deployment (docs/suite.md, "Set-ups"): the robot's frame turned and shifted, a
# cool, dim light. A cast moves colours toward each other, so it is a mild one (the small-scale
# trial's stronger cast shifted the blue concept).
DEPLOYMENT = Setup("deployment", light=0.85, tint=(0.85, 0.95, 1.15), haze=12.0, rotation_deg=25.0, scale=1.0,
                   offset=(0.15, -0.10))
SETUPS: dict[str, Setup] = {s.name: s for s in (DEFAULT, DEPLOYMENT)}
# The range benchmark v2's generalist is pre-trained over; `deployment` lies outside it on every
# axis but the scale (tests/test_setup.py).
TRAINING = SetupRange("training", light=(0.9, 1.1), tint=((0.93, 1.07),) * 3, haze=(0.0, 6.0),
                      rotation_deg=(-10.0, 10.0), scale=(0.9, 1.1), offset=((-0.05, 0.05),) * 2)
SETUP_RANGES: dict[str, SetupRange] = {r.name: r for r in (TRAINING,)}


def get_setup(name: str) -> Setup:
    if name not in SETUPS:
        raise KeyError(f"unknown set-up {name!r}; choose from {sorted(SETUPS)}")
    return SETUPS[name]


def get_setup_range(name: str) -> SetupRange:
    if name not in SETUP_RANGES:
        raise KeyError(f"unknown set-up range {name!r}; choose from {sorted(SETUP_RANGES)}")
    return SETUP_RANGES[name]


def setup_arrays(setups) -> dict[str, np.ndarray]:
    """Per-row arrays of a batch of set-ups (the env's vectorized form): gain (n, 3), haze (n,),
    linear (n, 2, 2), its inverse, offset (n, 2)."""
    linear = np.stack([s.linear for s in setups])
    return {"gain": np.array([[s.light * g for g in s.tint] for s in setups], dtype=np.float32),
            "haze": np.array([s.haze for s in setups], dtype=np.float32),
            "linear": linear, "inverse": np.linalg.inv(linear),
            "offset": np.array([s.offset for s in setups], dtype=np.float64)}
