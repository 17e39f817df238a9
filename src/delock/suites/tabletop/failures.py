"""Why a pick-and-place trial failed, read off the environment's true state while a policy acts.

    wrong object     the first thing grasped was not the prompt's object (and it never was)
    passed over      the end-effector came within the object's grasp radius with the hand open
                     and never grasped it (the close came too late, or never)
    closed short     the hand closed on nothing within twice the grasp radius, never inside it
    never reached    the end-effector never came within the grasp radius
    dropped          the object was grasped, the goal never held (a release outside the
                     fixture's or the base block's tolerance, or time ran out while carrying)
    door             a door task's failure (not classified)

A `GraspWatch` observes an evaluator rollout (`evaluate.run_condition(..., observer=watch)`);
`experiments/grasp_failures.py` prints the table for a checkpoint (docs/model_card.md, "The grasps that still miss").
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from delock.suites.tabletop.env import OPEN, TabletopEnv

FAILURE_MODES: tuple[str, ...] = ("wrong object", "passed over", "closed short", "never reached", "dropped", "door")


class GraspWatch:
    """A rollout observer (`evaluate.RolloutObserver`) that records, per episode, what the gripper
    did with the goal's object; `modes(successes)` names each failure. Per episode it also keeps
    `first_close`, the end-effector's distance from the goal object's centre (where it was before
    that step) when the hand first closed (NaN if it never did: how precisely grasps land),
    `first_close_grasped`, whether that close grasped the goal's object, and `closed_on_nothing`,
    whether the hand ever closed on nothing (a success with it is a recovery: the policy opened
    and tried again), and `first_close_toward`, where that first close lay along the line from
    the goal object's centre to the nearest other object's (0 at the goal, 0.5 halfway, 1 at the
    other; NaN without another object or a close): a close between two look-alikes reads near
    0.5, one beside the goal near 0. With `trace=True` it keeps, per step of the last rollout, the
    end-effector's distance to that object (NaN once an episode ended), whether the hand is
    closed and whether it holds the object, for reading single trials."""

    def __init__(self, trace: bool = False) -> None:
        self.env: TabletopEnv | None = None
        self.trace: list[tuple[np.ndarray, np.ndarray, np.ndarray]] | None = [] if trace else None

    def __call__(self, env: TabletopEnv, live: np.ndarray) -> None:
        if env is not self.env:  # the call right after reset: a new rollout
            n = env.num_envs
            self.env, self.rows = env, np.arange(n)
            self.obj, self.door = env.goal[:, 1].copy(), env.goal[:, 0] == OPEN
            self.first_held = np.full(n, -1)
            self.held_goal, self.open_within, self.closed_near = (np.zeros(n, dtype=bool) for _ in range(3))
            self.was_closed = env.grip_closed.copy()
            self.first_close = np.full(n, np.nan)
            self.closed_on_nothing, self.first_close_grasped = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
            self.obj_before = env.obj_pos[self.rows, self.obj].copy()
            self.other = nearest_other(env, self.obj)
            self.first_close_toward = np.full(n, np.nan)
            if self.trace is not None:
                self.trace.clear()
            return
        obj = self.obj
        closes = live & env.grip_closed & ~self.was_closed
        # before the step: a grasp in this step carries the object to the hand
        d_before = np.linalg.norm(self.obj_before - env.ee, axis=-1)
        first = closes & np.isnan(self.first_close)
        self.first_close = np.where(first, d_before, self.first_close)
        if first.any():  # once per episode: not on every step
            self.first_close_toward = np.where(first, toward(self.obj_before, env.obj_pos[self.rows, self.other], env.ee,
                                                             self.other >= 0), self.first_close_toward)
        self.first_close_grasped |= first & (env.held_obj == obj)
        self.closed_on_nothing |= closes & (env.held_obj < 0)
        self.obj_before = env.obj_pos[self.rows, obj].copy()
        d = np.linalg.norm(env.obj_pos[self.rows, obj] - env.ee, axis=-1)
        radius = env.obj_radius[self.rows, obj]
        self.open_within |= live & ~env.grip_closed & (d <= radius) & (env.held_obj != obj)
        self.closed_near |= closes & (env.held_obj < 0) & (d <= 2 * radius)
        self.first_held = np.where(live & (self.first_held < 0) & (env.held_obj >= 0), env.held_obj, self.first_held)
        self.held_goal |= live & (env.held_obj == obj)
        self.was_closed = env.grip_closed.copy()
        if self.trace is not None:
            self.trace.append((np.where(live, d, np.nan), env.grip_closed.copy(), env.held_obj == obj))

    def modes(self, successes: Sequence[bool]) -> list[str | None]:
        """Per episode of the last rollout: None (a success) or its failure mode, checked in the
        order door, dropped, wrong object, passed over, closed short, never reached."""
        if self.env is None:
            raise RuntimeError("GraspWatch.modes: the watch has not observed a rollout")
        out: list[str | None] = []
        for i, ok in enumerate(successes):
            if ok:
                out.append(None)
            elif self.door[i]:
                out.append("door")
            elif self.held_goal[i]:
                out.append("dropped")
            elif self.first_held[i] >= 0:
                out.append("wrong object")
            elif self.open_within[i]:
                out.append("passed over")
            elif self.closed_near[i]:
                out.append("closed short")
            else:
                out.append("never reached")
        return out


def nearest_other(env: TabletopEnv, goal: np.ndarray) -> np.ndarray:
    """Per episode, the index of the present object nearest the goal object (-1: none)."""
    rows = np.arange(env.num_envs)
    d = np.linalg.norm(env.obj_pos - env.obj_pos[rows, goal][:, None], axis=-1)
    d[~env.obj_present.astype(bool)] = np.inf
    d[rows, goal] = np.inf
    return np.where(np.isfinite(d).any(axis=1), d.argmin(axis=1), -1)


def toward(goal: np.ndarray, other: np.ndarray, point: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Where `point` projects on the line goal → other: 0 at the goal, 1 at the other (NaN where
    not `valid`). Pure: (n, 2) arrays in, (n,) out."""
    axis = other - goal
    length2 = np.maximum((axis * axis).sum(axis=-1), 1e-12)
    return np.where(valid, ((point - goal) * axis).sum(axis=-1) / length2, np.nan)
