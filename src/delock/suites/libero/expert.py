"""Scripted experts with privileged state: OSC_POSE delta actions from true object poses.

A P-controller steers the end-effector to a waypoint (position error / POS_SCALE, clipped) and
holds an orientation (axis-angle of R_target R_eef^T / ROT_SCALE). Each episode draws its own
variation from `rng`: speed (gain), hover and lift heights, a small grasp offset, settle time,
and per-step action noise, so demos of one scene differ.

- mugs: grasp the cup wall on the side away from the handle (the mug is wider than the gripper's
  opening), fingers closing along world y, 3 cm below the rim; carry so that the mug's *body origin*
  (what LIBERO's `On` measures) lands on the plate; lower until it touches; open; retreat.
- moka pot: the gripper turned 90° about z grasps the handle (a body grasp slips: the pot is as
  wide as the opening); placed on the stove's cook region the same way.
- microwave doors (T5, from its pitched start pose): in front of the handle bar along the gripper's
  axis, in, close, then pull the bar along the hinge arc (privileged hinge and door angle), the
  gripper yawing with the door; a grasp that slips off is retried.
"""

from __future__ import annotations

import numpy as np
from robosuite.utils import transform_utils as T

from delock.suites.libero.sim import POS_SCALE, ROT_SCALE, LiberoSim

OPEN, CLOSE = -1.0, 1.0


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def steer(sim: LiberoSim, target: np.ndarray, target_mat: np.ndarray, grip: float, gain: float = 1.0) -> np.ndarray:
    """One OSC_POSE delta action toward a pose."""
    a = np.zeros(7)
    a[:3] = np.clip(gain * (target - sim.eef_pos) / POS_SCALE, -1.0, 1.0)
    err = T.quat2axisangle(T.mat2quat(target_mat @ sim.eef_mat.T))
    a[3:6] = np.clip(err / ROT_SCALE, -1.0, 1.0)
    a[6] = grip
    return a


def mug_grasp(sim: LiberoSim, mug: str) -> np.ndarray:
    """Grasp point on a porcelain mug's wall, on the side away from its handle (-y)."""
    walls = [(p, s) for p, s in sim.geoms(mug) if s[2] > 0.03]  # the eight tall wall boxes of the cup
    if not walls:
        raise ValueError(f"{mug} has no wall geoms: not a porcelain mug")
    pts = np.array([p for p, _ in walls])
    axis = pts[:, :2].mean(axis=0)
    radius = float(np.linalg.norm(pts[:, :2] - axis, axis=1).mean())
    rim = float(max(p[2] + s[2] for p, s in walls))
    return np.array([axis[0], axis[1] - radius, rim - 0.03])


def moka_grasp(sim: LiberoSim, pot: str) -> np.ndarray:
    """Grasp point on the moka pot's handle (toward -y of its body)."""
    top = max(p[2] + s.max() for p, s in sim.geoms(pot))
    b = sim.body_pos(pot)
    return np.array([b[0], b[1] - 0.055, top - 0.035])


class PickPlaceExpert:
    """Pick `obj` and put it on `target` (an object, or a fixture site such as flat_stove_1_cook_region)."""

    def __init__(self, sim: LiberoSim, obj: str, target: str, rng: np.random.Generator, kind: str = "mug",
                 contact_with: str | None = None):
        if kind not in ("mug", "moka"):
            raise ValueError(f"kind must be 'mug' or 'moka', got {kind!r}")
        self.sim, self.obj, self.target, self.kind = sim, obj, target, kind
        self.contact_with = contact_with or target
        self.gain = rng.uniform(0.6, 1.0)
        self.hover = rng.uniform(0.07, 0.12)
        self.lift = rng.uniform(0.12, 0.18)
        self.settle = int(rng.integers(1, 6))
        self.jitter = rng.uniform(-0.004, 0.004, size=2)
        self.place_jitter = rng.uniform(-0.006, 0.006, size=2)
        self.noise = rng.uniform(0.0, 0.08)
        self.rng = rng
        home = sim.eef_mat
        self.mat = _rot_z(np.pi / 2) @ home if kind == "moka" else home
        self.phase, self.t, self.grasp = "settle", 0, None
        self.offset = np.zeros(3)
        self.low_z = 0.0

    def _target_xy(self) -> np.ndarray:
        t = self.target
        p = self.sim.site_pos(t) if t in self.sim.inner.object_sites_dict else self.sim.body_pos(t)
        return p[:2] + self.place_jitter

    def _next(self, phase: str) -> None:
        self.phase, self.t = phase, 0

    def act(self) -> np.ndarray:
        s, g = self.sim, self.gain
        self.t += 1
        ph = self.phase
        if ph == "settle":
            a = steer(s, s.eef_pos, self.mat, OPEN, g)
            if self.t >= self.settle:
                fn = mug_grasp if self.kind == "mug" else moka_grasp
                self.grasp = fn(s, self.obj) + np.array([*self.jitter, 0.0])
                self._next("above")
        elif ph == "above":
            goal = self.grasp + [0, 0, self.hover]
            a = steer(s, goal, self.mat, OPEN, g)
            if np.linalg.norm(goal - s.eef_pos) < 0.012 or self.t > 80:
                fn = mug_grasp if self.kind == "mug" else moka_grasp
                self.grasp = fn(s, self.obj) + np.array([*self.jitter, 0.0])  # settled now: measure again
                self._next("descend")
        elif ph == "descend":
            a = steer(s, self.grasp, self.mat, OPEN, g)
            if np.linalg.norm(self.grasp - s.eef_pos) < 0.008 or self.t > 50:
                self._next("close")
        elif ph == "close":
            a = steer(s, self.grasp, self.mat, CLOSE, g)
            if self.t >= 10:
                self._next("lift")
        elif ph == "lift":
            goal = self.grasp + [0, 0, self.lift]
            a = steer(s, goal, self.mat, CLOSE, g)
            if s.eef_pos[2] > goal[2] - 0.015 or self.t > 60:
                self.offset = s.eef_pos - s.body_pos(self.obj)  # carry the body origin, not the gripper
                self._next("carry")
        elif ph == "carry":
            xy = self._target_xy() + self.offset[:2]
            goal = np.array([*xy, self.grasp[2] + self.lift])
            a = steer(s, goal, self.mat, CLOSE, g)
            if np.linalg.norm(goal[:2] - s.eef_pos[:2]) < 0.008 or self.t > 120:
                self._next("lower")
        elif ph == "lower":
            xy = self._target_xy() + self.offset[:2]
            goal = np.array([*xy, s.eef_pos[2] - 0.03])
            a = steer(s, goal, self.mat, CLOSE, 0.5 * g)
            if s.in_contact(self.obj, self.contact_with) or self.t > 60:
                self._next("release")
        elif ph == "release":
            a = steer(s, s.eef_pos, self.mat, OPEN, g)
            if self.t >= 8:
                self._next("retreat")
        else:  # retreat
            a = steer(s, s.eef_pos + [0, 0, 0.05], self.mat, OPEN, g)
        a[:6] += self.rng.normal(0.0, self.noise, size=6) * (ph not in ("descend", "close", "lower"))
        return np.clip(a, -1.0, 1.0)


def _rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


# LIBERO's home orientation of the end-effector frame (gripper pointing down, fingers along world y).
HOME_MAT = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])


def pitched(pitch: float, yaw: float = 0.0) -> np.ndarray:
    """The home orientation tilted forward by `pitch` (the gripper points toward +x and down), then yawed."""
    return _rot_z(yaw) @ _rot_y(-pitch) @ HOME_MAT


def door_handle(sim: LiberoSim, microwave: str) -> np.ndarray:
    """Centre of a microwave door's handle bar: the door's longest (vertical) collision capsule."""
    m, d = sim.env.sim.model, sim.env.sim.data
    door = m.body_name2id(f"{microwave}_microdoorroot")
    caps = [g for g in range(m.ngeom) if m.geom_bodyid[g] == door and m.geom_group[g] == 0 and m.geom_type[g] == 3]
    if not caps:
        raise ValueError(f"{microwave} has no handle capsule: not a LIBERO microwave")
    g = max(caps, key=lambda k: m.geom_size[k][1])
    return np.array(d.geom_xpos[g], dtype=np.float64)


class DoorExpert:
    """Open `microwave`'s door: reach in front of its handle, grasp the bar, pull it along the hinge arc.

    The hinge (position, axis z) and the door angle are privileged. While pulling, the target is the
    handle rotated a little further about the hinge and the gripper yaws with the door, so the grasp
    turns with the bar instead of twisting against it; the pitch flattens as the handle comes toward
    the robot (a steep pitch cannot reach that close to the base)."""

    OPEN_TO = -1.5   # rad: LIBERO's `Open` holds below -1.3

    def __init__(self, sim: LiberoSim, microwave: str, rng: np.random.Generator):
        self.sim, self.mw, self.rng = sim, microwave, rng
        self.joint = f"{microwave}_microjoint"
        jid = sim.env.sim.model.joint_name2id(self.joint)
        self.hinge = np.array(sim.env.sim.data.xanchor[jid], dtype=np.float64)
        self.gain = rng.uniform(0.6, 1.0)
        self.settle = int(rng.integers(1, 6))
        self.standoff = rng.uniform(0.06, 0.10)
        self.lead = rng.uniform(0.12, 0.2)          # rad ahead of the door while pulling
        self.pitch0 = np.deg2rad(rng.uniform(40.0, 50.0))
        self.pitch1 = np.deg2rad(rng.uniform(15.0, 25.0))
        # How much of the door's turn the gripper follows: all of it at the lower door (a partial turn
        # slips off the handle), half at a raised one (following fully runs the last wrist joint into its limit).
        self.yaw_follow = 1.0 if self.hinge[2] < 1.1 else rng.uniform(0.4, 0.6)
        self.noise = rng.uniform(0.0, 0.06)
        self.jitter = rng.uniform(-0.004, 0.004, size=3)
        self.phase, self.t = "settle", 0
        self.pitch, self.yaw = self.pitch0, 0.0
        self.theta0 = self.yaw0 = 0.0
        self.retries = 0

    def _next(self, phase: str) -> None:
        self.phase, self.t = phase, 0

    def act(self) -> np.ndarray:
        s, g = self.sim, self.gain
        self.t += 1
        ph = self.phase
        theta = s.joint_qpos(self.joint)
        handle = door_handle(s, self.mw) + self.jitter
        mat = pitched(self.pitch, self.yaw)
        axis = mat[:, 2]  # the gripper's approach direction
        if ph == "settle":
            a = steer(s, s.eef_pos, s.eef_mat, OPEN, g)
            if self.t >= self.settle:
                self._next("front")
        elif ph == "front":  # in front of the handle, on the gripper's axis
            goal = handle - self.standoff * axis
            a = steer(s, goal, mat, OPEN, g)
            if np.linalg.norm(goal - s.eef_pos) < 0.006 or self.t > 80:
                self._next("insert")
        elif ph == "insert":  # along the axis, the bar between the open fingers
            a = steer(s, handle, mat, OPEN, 0.6 * g)
            err = np.linalg.norm(handle - s.eef_pos)
            if err < 0.008:
                self._next("close")
            elif self.t > 40:  # blocked (a finger on the bar): back off and come again
                self._next("backoff")
        elif ph == "close":
            a = steer(s, handle, mat, CLOSE, g)
            if self.t >= 10:
                self.theta0, self.yaw0 = theta, self.yaw
                self._next("pull")
        elif ph == "pull":
            goal = self.hinge + _rot_z(-self.lead) @ (handle - self.hinge)
            frac = np.clip(theta / self.OPEN_TO, 0.0, 1.0)
            self.pitch = self.pitch0 + frac * (self.pitch1 - self.pitch0)
            self.yaw = self.yaw0 + self.yaw_follow * (theta - self.lead - self.theta0)
            a = steer(s, goal, pitched(self.pitch, self.yaw), CLOSE, g)
            if theta < self.OPEN_TO:
                self._next("release")
            elif np.linalg.norm(handle - s.eef_pos) > 0.03 or self.t > 150:  # slipped off: grasp again
                self.yaw = self.yaw0 + self.yaw_follow * (theta - self.theta0)
                self._next("backoff")
        elif ph == "backoff":
            a = steer(s, s.eef_pos - 0.03 * s.eef_mat[:, 2], s.eef_mat, OPEN, g)
            if self.t >= 10:
                self.retries += 1
                self._next("front" if self.retries <= 4 else "retreat")
        elif ph == "release":
            a = steer(s, s.eef_pos, s.eef_mat, OPEN, g)
            if self.t >= 8:
                self._next("retreat")
        else:  # retreat: back away along the gripper's axis
            a = steer(s, s.eef_pos - 0.05 * s.eef_mat[:, 2], s.eef_mat, OPEN, g)
        a[:6] += self.rng.normal(0.0, self.noise, size=6) * (ph in ("settle", "front", "retreat"))
        return np.clip(a, -1.0, 1.0)


def make_expert(sim: LiberoSim, scene, rng: np.random.Generator):
    """The expert for a `scenes.Scene`."""
    if scene.expert in ("mug", "moka"):
        return PickPlaceExpert(sim, scene.obj, scene.target, rng, scene.expert, scene.contact_with or None)
    if scene.expert == "door":
        return DoorExpert(sim, scene.obj, rng)
    raise ValueError(f"no expert {scene.expert!r}")
