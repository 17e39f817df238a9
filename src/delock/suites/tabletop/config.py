"""SuiteConfig: the knobs of the embedded tabletop suite (frozen, validated at construction)."""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path
from typing import Literal

from delock.suites.tabletop.setup import Setup, SetupRange, get_setup_range

ACTION_REPRS: tuple[str, ...] = ("delta", "absolute")
GRIP_TIMINGS: tuple[str, ...] = ("arrive", "settle")


@dataclass(frozen=True)
class SuiteConfig:
    """How the tabletop world is rendered, stepped and sampled.

    image_size: side of both camera images in pixels (square).
    action_repr: "delta" = (dx, dy) in [-1, 1] scaled by `max_step`; "absolute" = the target
        end-effector position in table coordinates (the table is [-1, 1]^2), approached with at
        most `max_step` per axis and step. The gripper channel is the same in both (> 0 closes).
    max_steps: episode length limit (truncation).
    max_step: largest end-effector displacement per axis and step, in table units.
    wrist_fov: width of the table area the wrist camera sees, in table units (the table is 2 wide).
    wrist_ahead: how far ahead (+y) of the end-effector the wrist view is centred, in table
        units; like a real eye-in-hand camera it sees the gripper in the lower part of its image.
    pretrain_task_mix: share of pre-training episodes drawn from the eight benchmark scene
        families (with any of their prompts and both placement regions); the rest comes from the
        broad families.
    pretrain_instructions: how many times each pre-training scene is recorded, each time with
        another of its instructions (the same layout, another object or target named), so that
        the words are all that tells the episodes apart; 1 records each scene once.
    pretrain_recovery: share of pre-training episodes with one gripper slip executed (not
        recorded): a grasp or a release too early or too late, then the expert's recovery
        (`expert.slip_grip`). Benchmark demos (post-training data) never slip.
    grip_timing: when the scripted expert closes (opens) the gripper: "arrive" = in the step that
        lands on the object (drop point); "settle" = one step later, with the hand already there.
    landing_speed: the expert's speed within one step of the object (door knob) it grips, as a
        share of its episode's speed (1: no slowing; 0.5: that last stretch in half steps).
    pretrain_contrast: share of the broad (non-benchmark) pre-training scenes drawn from the
        grammar's contrast cells (`generalize.contrast_scene`: the instructed thing beside a
        look-alike that differs in one attribute only; held-out cells never drawn). 0 draws
        nothing, so data generated before this option existed stay byte-identical.
    pretrain_hold_out: redraw every pre-training scene that shows a declared held-out
        composition (`generalize.HELD_OUT`), so `delock generalize` tests them unseen.
    pretrain_hold_out_scenes: with `pretrain_hold_out`, redraw a scene when any of its
        `pretrain_instructions` shows one, not only the instruction being recorded: otherwise a
        scene whose other instruction answers the held-out one stays (the banana on the right, the
        only one of two bananas ever instructed). False: as every generalist up to v7gl.
    pretrain_mix: how the broad scenes are drawn, a name of `pretrain.BROAD_MIXES` ("base": as
        every generalist up to v6 saw them).
    pretrain_focus: contrast cells drawn more often, (cell name, weight) pairs, or the path(s) of
        `delock generalize` reports whose training cells then weigh their misses, summed over the
        reports (`generalize.focus_weights`); () for none. A share `pretrain_focus_share` of the contrast
        scenes picks a focus cell by its weight, the rest are drawn as `pretrain_mix` says.
    pretrain_focus_mirrors: the focus may also name (a report's misses also weigh) the cells whose
        mirror is held out by its prompt alone (`generalize.mirror_held_out_by_prompt`); only with
        a `pretrain_mix` that draws them (`held_out_mirrors`). False: as v7 was made.
    setup: the deployment's appearance and embodiment (`setup.Setup`; a dict as `asdict` wrote
        it is read back); the default is the identity.
    pretrain_setups: a range of set-ups (`setup.SetupRange`, or a name of `setup.SETUP_RANGES`)
        each pre-training scene draws its own from (both instruction variants share it); None:
        every scene in `setup`.
    """

    image_size: int = 64
    action_repr: Literal["delta", "absolute"] = "delta"
    max_steps: int = 60
    max_step: float = 0.1
    wrist_fov: float = 1.2
    wrist_ahead: float = 0.25
    pretrain_task_mix: float = 0.5
    pretrain_instructions: int = 1
    pretrain_recovery: float = 0.0
    grip_timing: Literal["arrive", "settle"] = "arrive"
    landing_speed: float = 1.0
    pretrain_contrast: float = 0.0
    pretrain_hold_out: bool = False
    pretrain_hold_out_scenes: bool = False
    pretrain_mix: str = "base"
    pretrain_focus: tuple[tuple[str, float], ...] = ()
    pretrain_focus_share: float = 0.5
    pretrain_focus_mirrors: bool = False
    setup: Setup = field(default_factory=Setup)
    pretrain_setups: SetupRange | None = None

    def __post_init__(self) -> None:
        if isinstance(self.pretrain_setups, str):
            object.__setattr__(self, "pretrain_setups", get_setup_range(self.pretrain_setups))
        elif isinstance(self.pretrain_setups, dict):
            object.__setattr__(self, "pretrain_setups", SetupRange.from_dict(self.pretrain_setups))
        if self.pretrain_setups is not None and not isinstance(self.pretrain_setups, SetupRange):
            raise ValueError(f"pretrain_setups must be a SetupRange, its name or None, got {self.pretrain_setups!r}")
        if isinstance(self.setup, dict):
            object.__setattr__(self, "setup", Setup.from_dict(self.setup))
        if not isinstance(self.setup, Setup):
            raise ValueError(f"setup must be a Setup, got {type(self.setup).__name__}")
        if not isinstance(self.image_size, int) or not 16 <= self.image_size <= 256:
            raise ValueError(f"image_size must be an int in [16, 256], got {self.image_size!r}")
        if self.action_repr not in ACTION_REPRS:
            raise ValueError(f"action_repr must be one of {ACTION_REPRS}, got {self.action_repr!r}")
        if not isinstance(self.max_steps, int) or self.max_steps < 1:
            raise ValueError(f"max_steps must be a positive int, got {self.max_steps!r}")
        if not 0.01 <= self.max_step <= 0.5:
            raise ValueError(f"max_step must be in [0.01, 0.5] table units, got {self.max_step!r}")
        if not 0.5 <= self.wrist_fov <= 2.0:
            raise ValueError(f"wrist_fov must be in [0.5, 2.0] table units, got {self.wrist_fov!r}")
        if not 0.0 <= self.wrist_ahead <= self.wrist_fov / 2:
            raise ValueError(f"wrist_ahead must be in [0, wrist_fov / 2], got {self.wrist_ahead!r}")
        if not 0.0 <= self.pretrain_task_mix <= 1.0:
            raise ValueError(f"pretrain_task_mix must be in [0, 1], got {self.pretrain_task_mix!r}")
        if not isinstance(self.pretrain_instructions, int) or not 1 <= self.pretrain_instructions <= 4:
            raise ValueError(f"pretrain_instructions must be an int in [1, 4], got {self.pretrain_instructions!r}")
        if not 0.0 <= self.pretrain_recovery <= 1.0:
            raise ValueError(f"pretrain_recovery must be in [0, 1], got {self.pretrain_recovery!r}")
        from delock.suites.tabletop.pretrain import broad_mix

        broad_mix(self.pretrain_mix)  # raises on an unknown name
        if not 0.0 <= self.pretrain_contrast <= 1.0:
            raise ValueError(f"pretrain_contrast must be in [0, 1], got {self.pretrain_contrast!r}")
        self._resolve_focus()
        if self.pretrain_hold_out_scenes and not self.pretrain_hold_out:
            raise ValueError("pretrain_hold_out_scenes extends pretrain_hold_out: set both (--hold-out --hold-out-scenes)")
        if self.grip_timing not in GRIP_TIMINGS:
            raise ValueError(f"grip_timing must be one of {GRIP_TIMINGS}, got {self.grip_timing!r}")
        if not 0.2 <= self.landing_speed <= 1.0:
            raise ValueError(f"landing_speed must be in [0.2, 1], got {self.landing_speed!r}")

    def _resolve_focus(self) -> None:
        from delock.suites.tabletop.generalize import check_focus, focus_weights

        focus = self.pretrain_focus
        if isinstance(focus, (str, PathLike)):
            focus = (focus,)
        if focus is None:
            focus = ()
        elif isinstance(focus, Mapping):
            focus = tuple(sorted((str(k), float(v)) for k, v in focus.items()))
        elif focus and all(isinstance(f, (str, PathLike)) for f in focus):  # report paths: misses summed
            reports = []
            for path in map(Path, focus):
                try:
                    reports.append(json.loads(path.read_text()))
                except (OSError, json.JSONDecodeError) as err:
                    raise ValueError(f"pretrain_focus: cannot read the generalize report {path}: {err}") from err
            focus = focus_weights(*reports, mirrors=self.pretrain_focus_mirrors)
        else:
            focus = tuple((str(n), float(w)) for n, w in focus)
        if self.pretrain_focus_mirrors:
            from delock.suites.tabletop.pretrain import broad_mix

            if not broad_mix(self.pretrain_mix).held_out_mirrors:
                raise ValueError(f"pretrain_focus_mirrors needs a broad mix that draws the held-out cells' mirrors "
                                 f"(held_out_mirrors); {self.pretrain_mix!r} does not")
        if focus:
            check_focus(focus, mirrors=self.pretrain_focus_mirrors)
        object.__setattr__(self, "pretrain_focus", focus)
        if not 0.0 < self.pretrain_focus_share <= 1.0:
            raise ValueError(f"pretrain_focus_share must be in (0, 1], got {self.pretrain_focus_share!r}")
        if focus and not self.pretrain_contrast > 0:
            raise ValueError("a contrast focus needs contrast scenes: pretrain_contrast is 0")
