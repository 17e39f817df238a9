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


DEFAULT = Setup()
# The benchmark v2 deployment (docs/suite.md, "Set-ups"): the robot's frame turned and shifted, a
# cool, dim light. A cast moves colours toward each other, so it is a mild one (the small-scale
# trial's stronger cast shifted the blue concept).
DEPLOYMENT = Setup("deployment", light=0.85, tint=(0.85, 0.95, 1.15), haze=12.0, rotation_deg=25.0, scale=1.0,
                   offset=(0.15, -0.10))
SETUPS: dict[str, Setup] = {s.name: s for s in (DEFAULT, DEPLOYMENT)}


def get_setup(name: str) -> Setup:
    if name not in SETUPS:
        raise KeyError(f"unknown set-up {name!r}; choose from {sorted(SETUPS)}")
    return SETUPS[name]
