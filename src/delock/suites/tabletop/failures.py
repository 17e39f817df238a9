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
`bench/grasp_failures.py` prints the table for a checkpoint (docs/model_card.md, "The grasps that still miss").
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from delock.suites.tabletop.env import OPEN, TabletopEnv

FAILURE_MODES: tuple[str, ...] = ("wrong object", "passed over", "closed short", "never reached", "dropped", "door")


class GraspWatch:
    """A rollout observer (`evaluate.RolloutObserver`) that records, per episode, what the gripper
    did with the goal's object; `modes(successes)` names each failure. With `trace=True` it keeps,
    per step of the last rollout, the end-effector's distance to that object (NaN once an episode ended), whether the
    hand is closed and whether it holds the object, for reading single trials."""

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
            if self.trace is not None:
                self.trace.clear()
            return
        obj = self.obj
        d = np.linalg.norm(env.obj_pos[self.rows, obj] - env.ee, axis=-1)
        radius = env.obj_radius[self.rows, obj]
        self.open_within |= live & ~env.grip_closed & (d <= radius) & (env.held_obj != obj)
        self.closed_near |= live & env.grip_closed & ~self.was_closed & (env.held_obj < 0) & (d <= 2 * radius)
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
