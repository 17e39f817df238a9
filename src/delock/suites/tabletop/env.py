"""TabletopEnv: a batch of tabletop episodes stepped together (numpy, gymnasium-style).

    env = TabletopEnv("T2", num_envs=8, config=SuiteConfig())
    obs = env.reset(seeds=range(8), condition="novel_red")
    obs, reward, terminated, truncated, info = env.step(actions)   # actions (8, 3) in [-1, 1]

Actions (dim 3 for every task): (dx, dy, grip) with action_repr "delta" (displacement / max_step)
or (x, y, grip) with "absolute" (target end-effector position in table coordinates, reached with
at most max_step per axis and step). grip > 0 closes the gripper, <= 0 opens it. Closing within
an object's grasp radius (nearest object or handle knob first) grasps it; opening releases it.
A held handle constrains the end-effector to its door's arc: moving along the arc opens the door.

State (dim 3, float32): end-effector x, y (table coordinates, [-0.95, 0.95]) and gripper
aperture: +1 open, 0 closed on something, -1 closed on nothing.

An episode ends when its goal holds (terminated) or after max_steps (truncated). There is no
auto-reset: finished environments stay frozen (their flags stay set) until the next reset().
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache

import numpy as np

from delock.suites import spec
from delock.suites.tabletop.config import SuiteConfig
from delock.suites.tabletop.pretrain import broad_mix, pretrain_scene
from delock.suites.tabletop.probes import condition_scene
from delock.suites.tabletop.render import Camera, wrist_half
from delock.suites.tabletop.scene import GOAL_KINDS, Scene
from delock.suites.tabletop import palette
from delock.suites.tabletop.setup import IDENTITY_VIEW, Setup, appearance, setup_arrays, view_points, view_source
from delock.suites.tabletop.sprites import OBJECT_ID, door_bin
from delock.suites.tabletop.world import (ALL_KINDS, BODIES, COLOURS, EE_BOUND, FIXTURES, HANDLE_TOL, KIND_CLASSES, SHADOW_OFFSET,
                                           STACK_OFFSET, STACK_TOL)

ACTION_DIM = 3
STATE_DIM = 3
MAX_OBJECTS, MAX_FIXTURES, MAX_DOORS = 5, 2, 2  # 5: T4's probe adds two foods to three
PLACE, STACK, OPEN = (GOAL_KINDS.index(k) for k in ("place", "stack", "open"))
NO_GOAL = -1
SOURCES: tuple[str, ...] = (*spec.TASKS, "pretrain")
# A pre-training seed s + v * VARIANT_STRIDE is scene s under instruction variant v.
VARIANT_STRIDE = 2**40


def _seed_rng(seed: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), 0x5EED]))


@lru_cache(maxsize=4096)
def _view_source(view, size: int):
    return view_source(view, size)


class TabletopEnv:
    """`num_envs` episodes of one source: a benchmark task ("T1".."T8") or "pretrain"."""

    def __init__(self, source: str, num_envs: int, config: SuiteConfig | None = None):
        if source not in SOURCES:
            raise KeyError(f"unknown source {source!r}; expected one of {list(SOURCES)}")
        if not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        self.source, self.num_envs = source, int(num_envs)
        self.config = config or SuiteConfig()
        self.task: spec.TaskSpec | None = spec.TASKS.get(source)
        n, s = self.num_envs, self.config.image_size
        fov, ahead = self.config.wrist_fov, self.config.wrist_ahead
        self.cameras = {
            "third_person": Camera(n, s, s / 2.0, 1.0, fixed=True),
            "wrist": Camera(n, s, s / fov, wrist_half(fov, ahead, s / fov), fixed=False, ahead=ahead),
        }
        self.scenes: list[Scene] = []
        self.condition: spec.Condition | None = None
        self._allocate()

    # -- public views ----------------------------------------------------------------------------
    @property
    def prompts(self) -> list[str]:
        return [sc.prompt for sc in self.scenes]

    @property
    def done(self) -> np.ndarray:
        return self._done.copy()

    @property
    def elapsed_steps(self) -> np.ndarray:
        return self._steps.copy()

    def _allocate(self) -> None:
        n = self.num_envs
        self.ee = np.zeros((n, 2))
        self.grip_closed = np.zeros(n, dtype=bool)
        self.held_obj = np.full(n, -1)
        self.held_door = np.full(n, -1)
        self.obj_present = np.zeros((n, MAX_OBJECTS), dtype=bool)
        self.obj_pos = np.zeros((n, MAX_OBJECTS, 2))
        self.obj_radius = np.zeros((n, MAX_OBJECTS))
        self.obj_block = np.zeros((n, MAX_OBJECTS), dtype=bool)
        self.obj_sprite = np.zeros((n, MAX_OBJECTS), dtype=np.int64)
        self.obj_kind = np.full((n, MAX_OBJECTS), -1, dtype=np.int64)  # index into KIND_CLASSES
        self.obj_colour = np.full((n, MAX_OBJECTS), -1, dtype=np.int64)  # index into COLOURS; -1: none (a food)
        self.obj_below = np.full((n, MAX_OBJECTS), -1)
        self.fix_present = np.zeros((n, MAX_FIXTURES), dtype=bool)
        self.fix_pos = np.zeros((n, MAX_FIXTURES, 2))
        self.fix_tol = np.zeros((n, MAX_FIXTURES))
        self.door_present = np.zeros((n, MAX_DOORS), dtype=bool)
        self.door_hinge = np.zeros((n, MAX_DOORS, 2))
        self.door_side = np.ones((n, MAX_DOORS))
        self.door_angle = np.zeros((n, MAX_DOORS))
        self.door_max = np.ones((n, MAX_DOORS))
        self.door_open_at = np.ones((n, MAX_DOORS))
        self.door_handle = np.zeros((n, MAX_DOORS, 2))  # knob in the door frame: (along, -out)
        self.door_sprite0 = np.zeros((n, MAX_DOORS), dtype=np.int64)
        self.goal = np.zeros((n, 3), dtype=np.int64)  # kind, obj, target
        self.trained_goal = np.full((n, 3), NO_GOAL, dtype=np.int64)
        self.image_masks = {c: np.zeros(n, dtype=bool) for c in spec.CAMERAS}
        self._steps = np.zeros(n, dtype=np.int64)
        self._done = np.zeros(n, dtype=bool)
        self._success = np.zeros(n, dtype=bool)
        self._locked = np.zeros(n, dtype=bool)
        self._grasped: list[str | None] = [None] * n
        self._placed: list[str | None] = [None] * n
        self._use_setups([self.config.setup] * n)

    def _use_setups(self, setups: Sequence[Setup]) -> None:
        """Per-row set-ups (`setup.Setup`): the light each row's cameras see, each row's robot frame."""
        self.setups = list(setups)
        self._setup = setup_arrays(self.setups)
        self._looks = any(s.changes_appearance for s in self.setups)
        self._moves = any(s.changes_embodiment for s in self.setups)
        # camera -> per row: which pixel of the default images each pixel shows (flat over all rows),
        # whether it exists, and the map itself (A, t) for the object labels
        self._views: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}
        size = self.config.image_size
        for cam in self.cameras:
            maps = [s.view_map(cam) for s in self.setups]
            if any(m != IDENTITY_VIEW for m in maps):
                rows, cols, valid = (np.stack(p) for p in zip(*[_view_source(m, size) for m in maps]))
                flat = (np.arange(len(maps))[:, None, None] * size + rows) * size + cols
                a = np.array([m[0] for m in maps], dtype=np.float64).reshape(-1, 2, 2)
                self._views[cam] = (flat.reshape(-1), valid, a, np.array([m[1] for m in maps], dtype=np.float64))

    # -- the robot's frame (each row's set-up; the identity touches nothing) ------------------------
    def to_table(self, robot_xy: np.ndarray) -> np.ndarray:
        """Robot-frame points (n, 2), one per row, -> table units."""
        if not self._moves:
            return robot_xy
        return np.einsum("nij,nj->ni", self._setup["linear"], robot_xy) + self._setup["offset"]

    def to_robot(self, table_xy: np.ndarray) -> np.ndarray:
        if not self._moves:
            return table_xy
        return np.einsum("nij,nj->ni", self._setup["inverse"], table_xy - self._setup["offset"])

    def motion_to_table(self, robot_d: np.ndarray) -> np.ndarray:
        return robot_d if not self._moves else np.einsum("nij,nj->ni", self._setup["linear"], robot_d)

    def motion_to_robot(self, table_d: np.ndarray) -> np.ndarray:
        return table_d if not self._moves else np.einsum("nij,nj->ni", self._setup["inverse"], table_d)

    def _view(self, cam: str, frames: np.ndarray) -> np.ndarray:
        """`cam`'s images as each row's camera mount sees them (beyond the render: the floor)."""
        if cam not in self._views:
            return frames
        flat, valid = self._views[cam][:2]
        pixels = np.ascontiguousarray(frames).view(palette.PIXEL).reshape(-1)  # one 3-byte value per pixel
        out = pixels[flat].view(np.uint8).reshape(frames.shape)
        out[~valid] = palette.RGB[palette.idx("floor")]
        return out

    def _appearance(self, frames: np.ndarray) -> np.ndarray:
        if not self._looks:
            return frames
        return appearance(frames, self._setup["gain"][:, None, None, :], self._setup["haze"][:, None, None, None])

    # -- reset -------------------------------------------------------------------------------------
    def resolve_condition(self, condition: spec.Condition | str | None) -> spec.Condition | None:
        if self.task is None:
            if condition is not None:
                raise ValueError("the pretrain source has no conditions; pass condition=None")
            return None
        if condition is None:
            return self.task.conditions()[0]
        if isinstance(condition, str):  # a probe ("probe_...") or a condition of the task
            return self.task.probe(condition) if condition.startswith("probe_") else self.task.condition(condition)
        if condition not in self.task.conditions() and condition not in self.task.probes():
            raise ValueError(f"{condition!r} is not a condition or probe of task {self.task.id}")
        return condition

    def reset(self, seeds: Sequence[int], condition: spec.Condition | str | None = None) -> dict:
        """Start one episode per environment, each sampled from its own seed.

        condition: a `Condition` of the task (or one of its `probes()`), its name, or None (the
        trained prompt, in-distribution). The same seed gives the same scene under every condition of a task
        except the OOD-location one; only the instruction (and goal) differs.
        """
        seeds = [int(s) for s in seeds]
        if len(seeds) != self.num_envs:
            raise ValueError(f"reset needs {self.num_envs} seeds, got {len(seeds)}")
        self.condition = self.resolve_condition(condition)
        scenes, setups = [], []
        drawn = self.task is None and self.config.pretrain_setups is not None
        for seed in seeds:
            if self.task is None:
                variant, scene_seed = divmod(seed, VARIANT_STRIDE)
                scenes.append(pretrain_scene(_seed_rng(scene_seed), self.config.pretrain_task_mix, variant,
                                             self.config.pretrain_contrast, self.config.pretrain_hold_out,
                                             broad_mix(self.config.pretrain_mix), self.config.pretrain_focus,
                                             self.config.pretrain_focus_share,
                                             self.config.pretrain_instructions if self.config.pretrain_hold_out_scenes else 0))
                if drawn:  # from its own stream: a scene's instruction variants share it
                    setups.append(self.config.pretrain_setups.draw(np.random.default_rng([scene_seed, 0x5E7])))
            else:
                scenes.append(condition_scene(self.task.id, _seed_rng(seed), self.condition))
        return self.reset_to(scenes, seeds, setups if drawn else None)

    def reset_to(self, scenes: Sequence[Scene], seeds: Sequence[int] | None = None,
                 setups: Sequence[Setup] | None = None) -> dict:
        """Start episodes from given scenes (one per environment); `seeds` label them; `setups`
        (one per environment; default: the config's) say what each row's cameras see and its robot frame."""
        if len(scenes) != self.num_envs:
            raise ValueError(f"reset_to needs {self.num_envs} scenes, got {len(scenes)}")
        if setups is not None and len(setups) != self.num_envs:
            raise ValueError(f"reset_to needs {self.num_envs} set-ups, got {len(setups)}")
        self._allocate()
        if setups is not None:
            self._use_setups(setups)
        self.seeds = np.arange(self.num_envs, dtype=np.int64) if seeds is None else np.asarray(seeds, dtype=np.int64)
        self.scenes = list(scenes)
        for i, sc in enumerate(self.scenes):
            self._load(i, sc)
        for cam in self.cameras.values():
            for i, sc in enumerate(self.scenes):
                cam.paint_background(i, sc.fixtures, sc.bodies)
        return self._observe()

    def _load(self, i: int, sc: Scene) -> None:
        if len(sc.objects) > MAX_OBJECTS or len(sc.fixtures) > MAX_FIXTURES or len(sc.doors) > MAX_DOORS:
            raise ValueError(f"scene {sc.family!r} has more things than the environment holds")
        self.ee[i] = sc.ee
        for k, o in enumerate(sc.objects):
            self.obj_present[i, k] = True
            self.obj_pos[i, k] = o.pos
            self.obj_radius[i, k] = ALL_KINDS[o.kind].radius
            self.obj_block[i, k] = o.kind == "block"
            self.obj_sprite[i, k] = OBJECT_ID[(o.kind, o.colour)]
            self.obj_kind[i, k] = KIND_CLASSES.index(o.kind)
            self.obj_colour[i, k] = COLOURS.index(o.colour) if o.colour is not None else -1
        for k, f in enumerate(sc.fixtures):
            self.fix_present[i, k] = True
            self.fix_pos[i, k] = f.pos
            self.fix_tol[i, k] = FIXTURES[f.kind].place_tol
        for k, d in enumerate(sc.doors):
            b = BODIES[d.body]
            self.door_present[i, k] = True
            self.door_hinge[i, k] = d.hinge
            self.door_side[i, k] = d.side
            self.door_max[i, k] = b.max_angle
            self.door_open_at[i, k] = b.open_angle
            self.door_handle[i, k] = (b.handle_at, -b.handle_out)
            self.door_sprite0[i, k] = self.cameras["third_person"].atlas.door_base[(d.body, d.side)]
        self.goal[i] = (GOAL_KINDS.index(sc.goal.kind), sc.goal.obj, sc.goal.target)
        if sc.trained_goal is not None:
            g = sc.trained_goal
            self.trained_goal[i] = (GOAL_KINDS.index(g.kind), g.obj, g.target)
        for c in spec.CAMERAS:
            self.image_masks[c][i] = c in sc.cameras

    # -- geometry helpers --------------------------------------------------------------------------
    def handle_pos(self, angle: np.ndarray | None = None) -> np.ndarray:
        """Handle knob positions (n, MAX_DOORS, 2) at the doors' current (or given) angles."""
        ang = self.door_angle if angle is None else angle
        c, s = np.cos(ang), np.sin(ang)
        side = self.door_side
        along = np.stack([side * c, -s], axis=-1)
        into = np.stack([side * s, c], axis=-1)
        return self.door_hinge + self.door_handle[..., :1] * along + self.door_handle[..., 1:] * into

    def goal_points(self) -> np.ndarray:
        """Where the prompt's goal is, now (n, 4): the thing to grasp (the object; a door's knob)
        and where it must go (the fixture or base object; the knob again for a door), table units.

        Privileged labels for a grounding loss ("where is the red mug?"), never a policy input.
        The thing to grasp is NaN (no label) while it is in the gripper: it is then where the
        gripper is, which says nothing about the words.
        """
        return self._goal_xy().astype(np.float32)

    def _goal_xy(self) -> np.ndarray:
        """`goal_points` in float64 (the projection to pixels floors them)."""
        r = np.arange(self.num_envs)
        kind, obj, tgt = self.goal[:, 0], np.maximum(self.goal[:, 1], 0), np.maximum(self.goal[:, 2], 0)
        knob = self.handle_pos()[r, np.minimum(tgt, MAX_DOORS - 1)]
        subject = np.where((kind == OPEN)[:, None], knob, self.obj_pos[r, obj])
        dest = np.where((kind == PLACE)[:, None], self.fix_pos[r, np.minimum(tgt, MAX_FIXTURES - 1)],
                        self.obj_pos[r, np.minimum(tgt, MAX_OBJECTS - 1)])
        dest = np.where((kind == OPEN)[:, None], knob, dest)
        held = np.where(kind == OPEN, self.held_door == tgt, self.held_obj == obj)
        subject = np.where(held[:, None], np.nan, subject)
        return np.concatenate([subject, dest], axis=1)

    def object_points(self) -> dict[str, np.ndarray]:
        """Where each object is in each camera's current image, what kind it is and its colour: per
        camera (n, MAX_OBJECTS, 4) float32 of (row, col) as fractions of the image side, the kind's
        index in KIND_CLASSES and the colour's in COLOURS (-1: none, a food); NaN where there is no
        object or it lies outside the image.

        Privileged labels for the encoder's co-training (which kind and which colour stand in
        which image cell: `TinyVLA.kind_loss`, `colour_loss`), never a policy input. Valid for the
        last observation returned.
        """
        out = {}
        for name, rc in self._image_places(self.obj_pos).items():
            seen = self.obj_present & ~np.isnan(rc[..., 0])
            points = np.concatenate([rc, self.obj_kind[..., None], self.obj_colour[..., None]], axis=-1).astype(np.float32)
            points[~seen] = np.nan
            out[name] = points
        return out

    def goal_places(self) -> dict[str, np.ndarray]:
        """Where the thing to grasp (`goal_points`' first two) is in each camera's current image:
        per camera (n, 2) float32 of (row, col) as fractions of the image side; NaN while it is in
        the gripper or outside the image.

        Privileged labels for the action expert's pointing loss (`TinyVLA.pointing_loss`), never a
        policy input. Valid for the last observation returned.
        """
        subject = self._goal_xy()[:, None, :2]
        held = np.isnan(subject).any(-1)
        places = self._image_places(np.where(held[..., None], 0.0, subject))
        return {name: np.where(held[..., None], np.nan, rc)[:, 0].astype(np.float32) for name, rc in places.items()}

    def _image_places(self, xy: np.ndarray) -> dict[str, np.ndarray]:
        """Table points (n, k, 2) -> per camera (n, k, 2) float64 (row, col) as fractions of the
        image side in each row's current view (its camera mount's too); NaN outside the image."""
        out = {}
        for name, cam in self.cameras.items():
            rc = (self.project(name, xy) + 0.5) / cam.size
            if name in self._views:  # where each row's camera mount shows them
                rc = view_points(*self._views[name][2:], rc[..., ::-1])[..., ::-1]
            inside = np.all((rc >= 0) & (rc < 1), axis=-1)
            out[name] = np.where(inside[..., None], rc, np.nan)
        return out

    def _angle_at(self, rows: np.ndarray, k: np.ndarray, point: np.ndarray) -> np.ndarray:
        """Door angle that puts door k's knob on the ray from its hinge through `point`."""
        v = point - self.door_hinge[rows, k]
        side = self.door_side[rows, k]
        a, b = self.door_handle[rows, k, 0], self.door_handle[rows, k, 1]
        # At angle 0 the knob sits at (side*a, b) from the hinge; opening turns it by -side*angle.
        closed = np.arctan2(b, side * a)
        turn = np.arctan2(v[:, 1], v[:, 0]) - closed
        turn = (turn + np.pi) % (2 * np.pi) - np.pi
        return np.clip(-side * turn, 0.0, self.door_max[rows, k])

    # -- stepping ----------------------------------------------------------------------------------
    def _validate(self, actions) -> np.ndarray:
        a = np.asarray(actions, dtype=np.float64)
        if a.shape != (self.num_envs, ACTION_DIM):
            raise ValueError(f"actions must have shape ({self.num_envs}, {ACTION_DIM}), got {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError("actions contain NaN or inf")
        return np.clip(a, -1.0, 1.0)

    def step(self, actions):
        if not self.scenes:
            raise RuntimeError("call reset() before step()")
        a = self._validate(actions)
        live = ~self._done
        ms = self.config.max_step
        # actions are in each row's robot frame (the identity by default)
        if self.config.action_repr == "delta":
            d = self.motion_to_table(a[:, :2] * ms)
        else:
            d = np.clip(self.to_table(a[:, :2]) - self.ee, -ms, ms)
        self.ee = np.where(live[:, None], np.clip(self.ee + d, -EE_BOUND, EE_BOUND), self.ee)

        rows = np.flatnonzero(live & (self.held_door >= 0))
        if rows.size:  # a held handle follows its door's arc
            k = self.held_door[rows]
            self.door_angle[rows, k] = self._angle_at(rows, k, self.ee[rows])
            self.ee[rows] = self.handle_pos()[rows, k]
        rows = np.flatnonzero(live & (self.held_obj >= 0))
        self.obj_pos[rows, self.held_obj[rows]] = self.ee[rows]

        close = a[:, 2] > 0
        self._grasp(np.flatnonzero(live & close & ~self.grip_closed))
        self._release(np.flatnonzero(live & ~close & self.grip_closed))

        success = self._holds(self.goal)
        newly = live & success
        self._success |= newly
        locked = self._holds(self.trained_goal) & (self.trained_goal[:, 0] != NO_GOAL)
        self._locked |= live & locked
        self._steps += live
        self._done |= newly | (live & ~success & (self._steps >= self.config.max_steps))
        reward = newly.astype(np.float32)
        info = self._info()
        return self._observe(np.flatnonzero(live)), reward, self._success.copy(), self._done & ~self._success, info

    def _grasp(self, rows: np.ndarray) -> None:
        self.grip_closed[rows] = True
        if not rows.size:
            return
        ee = self.ee[rows]
        # Objects: present, not covered by a stacked block, within their grasp radius.
        covered = np.zeros((rows.size, MAX_OBJECTS), dtype=bool)
        below = self.obj_below[rows]
        for k in range(MAX_OBJECTS):
            on = below[:, k]
            covered[np.flatnonzero(on >= 0), on[on >= 0]] = True
        d_obj = np.linalg.norm(self.obj_pos[rows] - ee[:, None], axis=-1)
        ok_obj = self.obj_present[rows] & ~covered & (d_obj <= self.obj_radius[rows])
        d_obj = np.where(ok_obj, d_obj, np.inf)
        d_door = np.linalg.norm(self.handle_pos()[rows] - ee[:, None], axis=-1)
        d_door = np.where(self.door_present[rows] & (d_door <= HANDLE_TOL), d_door, np.inf)
        best_obj, best_door = d_obj.argmin(1), d_door.argmin(1)
        knobs = self.handle_pos()
        o_d, h_d = d_obj[np.arange(rows.size), best_obj], d_door[np.arange(rows.size), best_door]
        for j, i in enumerate(rows):
            if np.isfinite(o_d[j]) and o_d[j] <= h_d[j]:
                k = int(best_obj[j])
                self.held_obj[i] = k
                self.obj_below[i, k] = -1
                self.obj_pos[i, k] = self.ee[i]
                self._grasped[i] = self.scenes[i].objects[k].label
            elif np.isfinite(h_d[j]):
                k = int(best_door[j])
                self.held_door[i] = k
                self.ee[i] = knobs[i, k]
                self._grasped[i] = self.scenes[i].doors[k].label

    def _release(self, rows: np.ndarray) -> None:
        self.grip_closed[rows] = False
        for i in rows:
            self.held_door[i] = -1
            k = int(self.held_obj[i])
            if k < 0:
                continue
            self.held_obj[i] = -1
            p = self.obj_pos[i, k]
            if self.obj_block[i, k]:
                bases = [j for j in range(MAX_OBJECTS) if j != k and self.obj_present[i, j] and self.obj_block[i, j]
                         and self.obj_below[i, j] < 0 and not (self.obj_below[i] == j).any()]
                dist = [np.hypot(*(self.obj_pos[i, j] - p)) for j in bases]
                if dist and min(dist) <= STACK_TOL:
                    j = bases[int(np.argmin(dist))]
                    self.obj_below[i, k] = j
                    self.obj_pos[i, k] = self.obj_pos[i, j] + STACK_OFFSET
            placed = None
            dist = np.linalg.norm(self.fix_pos[i] - self.obj_pos[i, k], axis=-1)
            dist = np.where(self.fix_present[i], dist, np.inf)
            j = int(dist.argmin())
            if dist[j] <= self.fix_tol[i, j]:
                placed = self.scenes[i].fixtures[j].label
            self._placed[i] = placed

    def _holds(self, goal: np.ndarray) -> np.ndarray:
        """Whether each environment's goal (kind, obj, target) holds now; False for NO_GOAL."""
        n = self.num_envs
        r = np.arange(n)
        kind, obj, tgt = goal[:, 0], np.maximum(goal[:, 1], 0), np.maximum(goal[:, 2], 0)
        free = self.held_obj != obj
        d = np.linalg.norm(self.obj_pos[r, obj] - self.fix_pos[r, np.minimum(tgt, MAX_FIXTURES - 1)], axis=-1)
        placed = (kind == PLACE) & free & (d <= self.fix_tol[r, np.minimum(tgt, MAX_FIXTURES - 1)])
        stacked = (kind == STACK) & free & (self.obj_below[r, obj] == tgt)
        k = np.minimum(tgt, MAX_DOORS - 1)
        opened = (kind == OPEN) & (self.door_angle[r, k] > self.door_open_at[r, k])
        return placed | stacked | opened

    def _info(self) -> dict:
        acted = [self._placed[i] if sc.acted_role == "target" else self._grasped[i] for i, sc in enumerate(self.scenes)]
        return {
            "is_success": self._success.copy(),
            "locked_in": self._locked.copy(),
            "acted_on": acted,
            "grasped": list(self._grasped),
            "placed_on": list(self._placed),
            "elapsed_steps": self._steps.copy(),
        }

    # -- observation -------------------------------------------------------------------------------
    def state(self) -> np.ndarray:
        holding = (self.held_obj >= 0) | (self.held_door >= 0)
        aperture = np.where(self.grip_closed, np.where(holding, 0.0, -1.0), 1.0)
        ee = self.to_robot(self.ee)  # the policy reads its own frame
        return np.concatenate([ee, aperture[:, None]], axis=1).astype(np.float32)

    def _layers(self) -> list[tuple[np.ndarray, np.ndarray]]:
        atlas = self.cameras["third_person"].atlas  # sprite ids are the same at every scale
        n = self.num_envs
        r = np.arange(n)
        layers = []
        for k in range(MAX_DOORS):
            ids = self.door_sprite0[:, k] + door_bin(self.door_angle[:, k], self.door_max[:, k])
            layers.append((np.where(self.door_present[:, k], ids, atlas.empty), self.door_hinge[:, k]))
        held = self.held_obj >= 0
        shadow_at = self.obj_pos[r, np.maximum(self.held_obj, 0)] + SHADOW_OFFSET
        layers.append((np.where(held, atlas.shadow, atlas.empty), shadow_at))
        # Objects bottom-up: on the table, stacked, held (ties by slot).
        height = np.where(self.obj_below >= 0, 1, 0)
        height[r[held], self.held_obj[held]] = 2
        order = np.argsort(height * MAX_OBJECTS + np.arange(MAX_OBJECTS), axis=1, kind="stable")
        for j in range(MAX_OBJECTS):
            k = order[:, j]
            ids = np.where(self.obj_present[r, k], self.obj_sprite[r, k], atlas.empty)
            layers.append((ids, self.obj_pos[r, k]))
        grip = np.where(self.grip_closed, atlas.gripper_closed, atlas.gripper_open)
        layers.append((grip, self.ee))
        return layers

    def _observe(self, rows: np.ndarray | None = None) -> dict:
        """Observations of all environments; only `rows` (default: all) changed since the last one."""
        layers = self._layers()
        images = {}
        for name, cam in self.cameras.items():
            cam.set_view(self.ee)
            images[name] = self._appearance(self._view(name, cam.render(layers, rows)))
        return {
            "images": images,
            "image_masks": {c: m.copy() for c, m in self.image_masks.items()},
            "state": self.state(),
        }

    def project(self, camera: str, xy: np.ndarray) -> np.ndarray:
        """Image pixel (row, col) of table points xy (n, ..., 2) in each environment's current view."""
        return self.cameras[camera].project(xy)
