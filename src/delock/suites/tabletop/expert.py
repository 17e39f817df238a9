"""The scripted expert: privileged, noisy, and different from one demo to the next.

It reads the environment's true state and its goal (the prompt's, or with `target="trained"`
the trained prompt's: what a locked-in policy does), and steers the end-effector:

    pick and place / stack:  reach the object, close, carry to the target, open
    open a door:             reach the handle knob, close, pull along the hinge arc

Variation per episode (from the episode's seed, so a demo is reproducible): speed (65-100% of
max_step), a curved approach (heading turned by up to 0.35 rad, a spiral that still converges),
grasp and release points off-centre (within a third of the object's radius, 0.05 of the
target), how far a door is opened (1.0-1.15 rad; open counts from 0.9). Per step: Gaussian
jitter of 10% of max_step on every move. `SuiteConfig.grip_timing` says when the gripper acts:
in the step that lands on the object or drop point ("arrive") or in the step after ("settle");
`SuiteConfig.landing_speed` slows the last step's stretch before a grip.

`slip_grip` perturbs what is *executed*, never what is recorded (DART-style recovery data): per
armed episode one grasp or release too early (short of the object or target) or too late (held
open on arriving, held closed at the target), so that the demos show the states a policy's own
mistimed gripper leads to (closed on nothing, the object dropped beside its target, the hand open
over the object) and the expert's way out of them.
"""

from __future__ import annotations

import weakref

import numpy as np

from delock.suites.tabletop.env import NO_GOAL, OPEN, PLACE, STACK, TabletopEnv
from delock.suites.tabletop.world import HANDLE_TOL, STACK_TOL

_NOISE = 0.1
_SETTLE = 0.2  # grip_timing "settle": on the waypoint = within this share of max_step (landing jitter: 3%)
_STYLE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _style(env: TabletopEnv) -> dict[str, np.ndarray]:
    """Per-episode style, drawn from each episode's seed (cached until the next reset)."""
    cached = _STYLE.get(env)
    if cached is not None and cached[0] is env.scenes:
        return cached[1]
    rows = []
    for seed in env.seeds:
        g = np.random.default_rng(np.random.SeedSequence([int(seed), 0xE4]))
        grasp = g.uniform(-1, 1, 2)
        place = g.uniform(-1, 1, 2)
        rows.append([g.uniform(0.65, 1.0), g.uniform(-0.35, 0.35),
                     *(grasp / max(1.0, np.hypot(*grasp)) * 0.33), *(place / max(1.0, np.hypot(*place)) * 0.05),
                     g.uniform(1.0, 1.15), *(g.uniform(-0.02, 0.02, 2))])
    a = np.asarray(rows, dtype=np.float64)
    style = {"speed": a[:, 0], "curve": a[:, 1], "grasp": a[:, 2:4], "place": a[:, 4:6], "open_to": a[:, 6],
             "knob": a[:, 7:9]}
    _STYLE[env] = (env.scenes, style)
    return style


def expert_commands(env: TabletopEnv, rng: np.random.Generator, target: str = "prompt") -> tuple[np.ndarray, np.ndarray]:
    """The expert's end-effector displacement (n, 2) in table units and gripper command (n,) in {-1, +1}."""
    if target not in ("prompt", "trained"):
        raise ValueError(f"target must be 'prompt' or 'trained', got {target!r}")
    goal = env.goal if target == "prompt" else env.trained_goal
    if target == "trained" and (goal[:, 0] == NO_GOAL).any():
        raise ValueError("target='trained' needs a novel-prompt condition of a task (a trained goal per env)")
    st = _style(env)
    n = env.num_envs
    r = np.arange(n)
    kind, obj, tgt = goal[:, 0], np.maximum(goal[:, 1], 0), np.maximum(goal[:, 2], 0)
    ms = env.config.max_step
    step_len = st["speed"] * ms

    way = env.ee.copy()
    curve = st["curve"].copy()
    release = np.zeros(n, dtype=bool)

    # Pick and place / stack.
    pick = (kind == PLACE) | (kind == STACK)
    carrying = pick & (env.held_obj == obj)
    reaching = pick & ~carrying
    grasp_at = env.obj_pos[r, obj] + st["grasp"] * env.obj_radius[r, obj][:, None]
    fix = np.minimum(tgt, env.fix_pos.shape[1] - 1)
    base = np.minimum(tgt, env.obj_pos.shape[1] - 1)
    drop_at = np.where((kind == PLACE)[:, None], env.fix_pos[r, fix], env.obj_pos[r, base]) + st["place"]
    way = np.where(reaching[:, None], grasp_at, way)
    way = np.where(carrying[:, None], drop_at, way)
    release |= pick & (((env.held_obj >= 0) & ~carrying) | (env.held_door >= 0))

    # Doors.
    door = kind == OPEN
    k = np.minimum(tgt, env.door_angle.shape[1] - 1)
    pulling = door & (env.held_door == k)
    knobs = env.handle_pos()[r, k]
    way = np.where((door & ~pulling)[:, None], knobs + st["knob"], way)
    radius = np.linalg.norm(env.door_handle[r, k], axis=-1)
    next_angle = np.minimum(env.door_angle[r, k] + 0.9 * step_len / np.maximum(radius, 1e-6), st["open_to"])
    ahead = env.door_angle.copy()
    ahead[r, k] = next_angle
    way = np.where(pulling[:, None], env.handle_pos(ahead)[r, k], way)
    curve[pulling] = 0.0
    release |= door & ((env.held_obj >= 0) | ((env.held_door >= 0) & ~pulling))

    # Move toward the waypoint: a turned heading far away, land exactly when within a step.
    # Within one step of an object or knob to grip, steps shrink to `landing_speed` of the
    # episode's speed, straight at it: a close the policy times a step early then falls short by
    # that share of a step, not by a whole one.
    vec = way - env.ee
    dist = np.linalg.norm(vec, axis=-1)
    gripping = reaching | (door & ~pulling)
    landing = gripping & (dist <= step_len) & (env.config.landing_speed < 1.0)
    step = np.where(landing, env.config.landing_speed * step_len, step_len)
    arrive = dist <= step
    c, s = np.cos(curve), np.sin(curve)
    turned = np.stack([c * vec[:, 0] - s * vec[:, 1], s * vec[:, 0] + c * vec[:, 1]], axis=-1)
    heading = np.where(landing[:, None], vec, turned)
    far = heading / np.maximum(dist, 1e-9)[:, None] * step[:, None]
    disp = np.where(arrive[:, None], vec, far)
    jitter = rng.normal(0.0, _NOISE * ms, size=(n, 2)) * np.where(arrive | landing, 0.3, 1.0)[:, None]
    disp = np.clip(disp + jitter * ~pulling[:, None], -ms, ms)
    disp[release] = 0.0

    # Gripper: closed while carrying or pulling; closes at an object or knob, opens at the drop
    # point. grip_timing "arrive": in the step that lands there (the step moves, then the gripper
    # acts); "settle": in the step after, so that each toggle is seen from the hand on its waypoint.
    at = arrive if env.config.grip_timing == "arrive" else dist <= _SETTLE * ms
    close = (carrying & ~at) | pulling | ((reaching | (door & ~pulling)) & at)
    # A gripper closed on nothing must open before it can grasp.
    close &= ~release & ~(env.grip_closed & (env.held_obj < 0) & (env.held_door < 0))
    return disp, np.where(close, 1.0, -1.0)


def commands_to_actions(env: TabletopEnv, disp: np.ndarray, grip: np.ndarray, action_repr: str | None = None) -> np.ndarray:
    """Actions (n, 3) in `action_repr` (default: the env's) that command `disp` and `grip`: `disp`
    in table units, the actions in each row's robot frame (`TabletopEnv.setups`)."""
    repr_ = action_repr or env.config.action_repr
    if repr_ == "delta":
        xy = env.motion_to_robot(disp) / env.config.max_step
    elif repr_ == "absolute":
        xy = env.to_robot(env.ee + disp)
    else:
        raise ValueError(f"unknown action_repr {repr_!r}")
    return np.concatenate([np.clip(xy, -1.0, 1.0), grip[:, None]], axis=1)


def expert_actions(env: TabletopEnv, rng: np.random.Generator, target: str = "prompt") -> np.ndarray:
    """The expert's actions (n, 3) in the env's action representation, for the current state."""
    disp, grip = expert_commands(env, rng, target)
    return commands_to_actions(env, disp, grip)


SLIP_PHASES: tuple[str, ...] = ("early_grasp", "early_release", "late_grasp", "late_release")


def slip_grip(env: TabletopEnv, disp: np.ndarray, grip: np.ndarray, phase: np.ndarray, reach: np.ndarray,
              armed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The gripper command to execute (n,) and which rows slip now (n,) bool.

    Early slips toggle the gripper where the expert would not yet: "early_grasp" closes when the
    end-effector lands (after `disp`) outside the goal object's grasp radius (the door knob's
    tolerance) but within `reach` of it; "early_release" opens while carrying the goal's object
    outside the fixture's (base block's) tolerance but within `reach` of it. Late slips keep the
    gripper as it is where the expert toggles it: "late_grasp" stays open on arriving at the
    object or knob, "late_release" stays closed on arriving where the object goes. Rows not armed,
    or armed but not at their moment, execute `grip` unchanged. Doors have no release slips.
    """
    n = env.num_envs
    r = np.arange(n)
    kind, obj, tgt = env.goal[:, 0], np.maximum(env.goal[:, 1], 0), np.maximum(env.goal[:, 2], 0)
    ee = env.ee + disp
    pick = (kind == PLACE) | (kind == STACK)
    door = kind == OPEN
    k = np.minimum(tgt, env.door_angle.shape[1] - 1)
    carrying = pick & (env.held_obj == obj)
    reaching = ~env.grip_closed & (pick & (env.held_obj != obj) | door & (env.held_door != k))
    # Early grasp: the hand is open and short of the object's grasp radius (or the knob's tolerance).
    d_obj = np.linalg.norm(env.obj_pos[r, obj] - ee, axis=-1)
    d_knob = np.linalg.norm(env.handle_pos()[r, k] - ee, axis=-1)
    tol_grasp = np.where(door, HANDLE_TOL, env.obj_radius[r, obj])
    d_grasp = np.where(door, d_knob, d_obj)
    early_grasp = reaching & (d_grasp > tol_grasp) & (d_grasp <= tol_grasp + reach)
    # Early release: carrying the goal's object, short of the fixture's tolerance or the base block's.
    fix = np.minimum(tgt, env.fix_pos.shape[1] - 1)
    base = np.minimum(tgt, env.obj_pos.shape[1] - 1)
    dest = np.where((kind == PLACE)[:, None], env.fix_pos[r, fix], env.obj_pos[r, base])
    tol_release = np.where(kind == PLACE, env.fix_tol[r, fix], STACK_TOL)
    d_dest = np.linalg.norm(dest - ee, axis=-1)
    early_release = carrying & (d_dest > tol_release) & (d_dest <= tol_release + reach)
    late_grasp = reaching & (grip > 0)
    late_release = carrying & env.grip_closed & (grip <= 0)
    moment = np.select([phase == i for i in range(len(SLIP_PHASES))],
                       [early_grasp, early_release, late_grasp, late_release], default=False)
    slips = armed & moment
    forced = np.choose(phase, [1.0, -1.0, -1.0, 1.0])
    return np.where(slips, forced, grip), slips
