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


# Setup's bounds: name -> (low, high, values (0: a scalar), why)
BOUNDS: dict[str, tuple[float, float, int, str]] = {
    "light": (0.2, 2.0, 0, ""),
    "tint": (0.2, 2.0, 3, " (red, green, blue gains)"),
    "haze": (0.0, 128.0, 0, " (pixel values)"),
    "rotation_deg": (-90.0, 90.0, 0, ""),
    "scale": (0.5, 2.0, 0, ""),
    "offset": (-0.5, 0.5, 2, " (x, y, table units)"),
    "view_rotation_deg": (-15.0, 15.0, 0, " (further could swap left and right in the image)"),
    "view_zoom": (0.75, 1.33, 0, ""),
    "view_shift": (-0.2, 0.2, 2, " (right, down, fractions of the image side)"),
    "wrist_zoom": (1.0, 1.33, 0, " (the wrist camera renders no more than its view)"),
    "wrist_pan": (-1.0, 1.0, 2, " (right, down, within the margin its zoom leaves)"),
}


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
    # cameras (`view_map`): the third-person image turned, zoomed about its centre and shifted
    # (right, down; fractions of its side) — beyond its render lies the floor, as beyond the table;
    # the wrist image zoomed in (a narrower field of view) and panned within the margin its zoom
    # leaves (-1 … 1 per axis), so it never shows past its render
    view_rotation_deg: float = 0.0
    view_zoom: float = 1.0
    view_shift: tuple[float, float] = (0.0, 0.0)
    wrist_zoom: float = 1.0
    wrist_pan: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        for name in ("tint", "offset", "view_shift", "wrist_pan"):
            object.__setattr__(self, name, tuple(float(g) for g in getattr(self, name)))
        if not self.name or not isinstance(self.name, str):
            raise ValueError(f"a set-up needs a name, got {self.name!r}")
        for name, (lo, hi, size, note) in BOUNDS.items():
            value = getattr(self, name)
            values = value if size else (value,)
            if len(values) != (size or 1) or not all(lo <= v <= hi for v in values):
                what = f"{size} values, each" if size else "a value"
                raise ValueError(f"{name} must be {what} in [{lo:g}, {hi:g}]{note}, got {value!r}")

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
        return appearance(frames, self.light * np.asarray(self.tint, dtype=np.float32), np.float32(self.haze))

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

    # -- cameras ---------------------------------------------------------------------------------
    @property
    def changes_view(self) -> bool:
        return any(self.view_map(c) != IDENTITY_VIEW for c in ("third_person", "wrist"))

    def view_map(self, camera: str) -> tuple[tuple[float, float, float, float], tuple[float, float]]:
        """How `camera`'s image moves: a point p of the default image (x right, y down, fractions of
        the side) appears at A · (p − ½) + ½ + t; returns (A row-major, t). The identity for the default."""
        if camera == "wrist":  # a pan of ±1 moves the view to the edge of what the zoom leaves
            angle, zoom = 0.0, self.wrist_zoom
            shift = tuple(p * (zoom - 1.0) / 2 for p in self.wrist_pan)
        else:
            angle, zoom, shift = self.view_rotation_deg, self.view_zoom, self.view_shift
        a = math.radians(angle)  # positive: the image content turns counter-clockwise as seen
        c, s = math.cos(a), math.sin(a)
        return (zoom * c, zoom * s, -zoom * s, zoom * c), (float(shift[0]), float(shift[1]))


Interval = tuple[float, float]
SCALAR_AXES = ("light", "haze", "rotation_deg", "scale", "view_rotation_deg", "view_zoom", "wrist_zoom")
VECTOR_AXES = {"tint": 3, "offset": 2, "view_shift": 2, "wrist_pan": 2}
AXES = ("light", "tint", "haze", "rotation_deg", "scale", "offset", "view_rotation_deg", "view_zoom", "view_shift",
        "wrist_zoom", "wrist_pan")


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
    view_rotation_deg: Interval = (0.0, 0.0)
    view_zoom: Interval = (1.0, 1.0)
    view_shift: tuple[Interval, Interval] = ((0.0, 0.0), (0.0, 0.0))
    wrist_zoom: Interval = (1.0, 1.0)
    wrist_pan: tuple[Interval, Interval] = ((0.0, 0.0), (0.0, 0.0))

    def __post_init__(self) -> None:
        def interval(v) -> Interval:
            lo, hi = (float(x) for x in v)
            if not lo <= hi:
                raise ValueError(f"set-up range {self.name!r}: interval {v!r} has its low end above its high end")
            return lo, hi

        for name in SCALAR_AXES:
            object.__setattr__(self, name, interval(getattr(self, name)))
        for name, k in VECTOR_AXES.items():
            if len(getattr(self, name)) != k:
                raise ValueError(f"set-up range {self.name!r}: {name} needs {k} intervals")
            object.__setattr__(self, name, tuple(interval(v) for v in getattr(self, name)))
        for end in (0, 1):  # both corners must be valid set-ups
            self._at(lambda iv: iv[end])

    def _at(self, pick) -> Setup:
        values = {name: pick(getattr(self, name)) for name in SCALAR_AXES}
        values |= {name: tuple(pick(iv) for iv in getattr(self, name)) for name in VECTOR_AXES}
        return Setup(self.name, **values)

    @classmethod
    def from_dict(cls, raw: dict) -> "SetupRange":
        unknown = set(raw) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown set-up range fields {sorted(unknown)}")
        return cls(**raw)

    def draw(self, rng: np.random.Generator) -> Setup:
        """One set-up of the range (a fixed number of draws, so a seed gives the same one)."""
        u = iter(rng.uniform(size=32))
        return self._at(lambda iv: iv[0] + (iv[1] - iv[0]) * next(u))

    def outside(self, setup: Setup) -> tuple[str, ...]:
        """The axes on which `setup` lies outside this range."""
        def out(v, iv):
            return not iv[0] <= v <= iv[1]

        scalar = [name for name in SCALAR_AXES if out(getattr(setup, name), getattr(self, name))]
        vector = [name for name in VECTOR_AXES
                  if any(out(v, iv) for v, iv in zip(getattr(setup, name), getattr(self, name)))]
        return tuple(n for n in AXES if n in scalar or n in vector)


IDENTITY_VIEW = ((1.0, 0.0, -0.0, 1.0), (0.0, 0.0))


def view_points(a: np.ndarray, t: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Where points (..., k, 2) of the default image, (x, y) as fractions, appear under the view
    A · (p − ½) + ½ + t (`Setup.view_map`; A (..., 2, 2) and t (..., 2): one view, or one per row)."""
    p = np.asarray(points, dtype=np.float64) - 0.5
    return np.einsum("...ij,...kj->...ki", a, p) + 0.5 + np.asarray(t)[..., None, :]


def appearance(frames: np.ndarray, gain: np.ndarray, haze: np.ndarray) -> np.ndarray:
    """clip(rint(value · gain + haze), 0, 255) of uint8 images (..., 3), in float32; gain and haze
    broadcast against them (one set-up's, or one per row)."""
    out = np.multiply(frames, gain, dtype=np.float32)
    out += haze
    np.rint(out, out=out)
    np.clip(out, 0, 255, out=out)
    return out.astype(np.uint8)


def view_source(view, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For every pixel of a size × size image under `view`, the default image's pixel it shows:
    (rows, cols) int arrays and whether that pixel exists (else the camera sees past the render)."""
    (a, b, c, d), t = view
    inv = np.linalg.inv(np.array([[a, b], [c, d]]))
    centres = (np.arange(size) + 0.5) / size
    x, y = np.meshgrid(centres, centres)  # output pixel centres, x right, y down
    q = np.stack([x - 0.5 - t[0], y - 0.5 - t[1]], axis=-1) @ inv.T + 0.5
    cols, rows = np.floor(q[..., 0] * size).astype(np.int64), np.floor(q[..., 1] * size).astype(np.int64)
    valid = (rows >= 0) & (rows < size) & (cols >= 0) & (cols < size)
    return np.clip(rows, 0, size - 1), np.clip(cols, 0, size - 1), valid


DEFAULT = Setup()
# The benchmark v2 deployment (docs/suite.md, "Set-ups"): the robot's frame turned and shifted, a
# cool, dim light, both cameras moved. A cast moves colours toward each other, so it is a mild one
# (the small-scale trial's stronger cast shifted the blue concept). The wrist zoom (1.25, far past
# the training range's 1.05) was calibrated so that the generalist fails T6 without post-training
# (docs/model_card.md, "Benchmark v2's deployment set-up").
DEPLOYMENT = Setup("deployment", light=0.85, tint=(0.85, 0.95, 1.15), haze=12.0, rotation_deg=15.0, scale=1.0,
                   offset=(0.10, -0.07), view_rotation_deg=8.0, view_zoom=1.08, view_shift=(0.04, -0.03),
                   wrist_zoom=1.25, wrist_pan=(0.0, 0.8))
SETUPS: dict[str, Setup] = {s.name: s for s in (DEFAULT, DEPLOYMENT)}
# The range benchmark v2's generalist is pre-trained over; `deployment` lies outside it on every
# axis but the scale (tests/test_setup.py).
TRAINING = SetupRange("training", light=(0.9, 1.1), tint=((0.93, 1.07),) * 3, haze=(0.0, 6.0),
                      rotation_deg=(-10.0, 10.0), scale=(0.9, 1.1), offset=((-0.05, 0.05),) * 2,
                      view_rotation_deg=(-4.0, 4.0), view_zoom=(0.96, 1.04), view_shift=((-0.02, 0.02),) * 2,
                      wrist_zoom=(1.0, 1.05), wrist_pan=((-1.0, 1.0),) * 2)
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
