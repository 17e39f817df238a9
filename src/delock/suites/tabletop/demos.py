"""Expert demos of the tabletop suite: the scripted expert run in batched envs, kept if it succeeded.

Written in the dataset format of `delock.data` (`DemoDataset`).
"""

from __future__ import annotations

from dataclasses import asdict

import numpy as np

from delock.data import DemoDataset, episode_seeds
from delock.suites import spec
from delock.suites.tabletop.config import SuiteConfig
from delock.suites.tabletop.env import ACTION_DIM, MAX_OBJECTS, SOURCES, STATE_DIM, VARIANT_STRIDE, TabletopEnv
from delock.suites.tabletop.expert import SLIP_PHASES, commands_to_actions, expert_commands, slip_grip
from delock.suites.tabletop.setup import DEFAULT
from delock.suites.tabletop.world import COLOURS, KIND_CLASSES

_FRAME_KEYS = ("state", "actions_delta", "actions_absolute")  # (F, 3) each; plus grounding (F, 4), objects, goal places


class _Columns:
    """Growable frame columns. Memory is touched only where frames are written, and the first
    touch of fresh memory is what generation mostly costs, so frames are written once, in order."""

    def __init__(self, capacity: int):
        self.capacity, self.size, self.arrays = capacity, 0, {}

    def append(self, rows: dict[str, np.ndarray]) -> None:
        k = len(next(iter(rows.values())))
        if not self.arrays:
            self.arrays = {n: np.empty((self.capacity, *a.shape[1:]), a.dtype) for n, a in rows.items()}
        if self.size + k > self.capacity:
            self.capacity = max(2 * self.capacity, self.size + k)
            for n, a in self.arrays.items():
                grown = np.empty((self.capacity, *a.shape[1:]), a.dtype)
                grown[: self.size] = a[: self.size]
                self.arrays[n] = grown
        for n, a in rows.items():
            self.arrays[n][self.size: self.size + k] = a
        self.size += k

    def finish(self) -> dict[str, np.ndarray]:
        return {n: a[: self.size] for n, a in self.arrays.items()}


def _slip_plan(env: TabletopEnv, seeds: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per episode, from its seed: which slip (index into SLIP_PHASES; pre-training only, armed
    with probability `pretrain_recovery`, the four kinds equally likely), how far short of the
    tolerance an early slip happens (0.05-0.30 table units), and for how many steps it may slip
    (early: once; late: 1-3 steps)."""
    n = env.num_envs
    share = env.config.pretrain_recovery if env.source == "pretrain" else 0.0
    if share <= 0.0:
        return np.zeros(n, dtype=int), np.zeros(n), np.zeros(n, dtype=int)
    draws = np.array([np.random.default_rng(np.random.SeedSequence([int(s), 0x5119])).uniform(size=4) for s in seeds])
    phase = np.minimum((draws[:, 1] * len(SLIP_PHASES)).astype(int), len(SLIP_PHASES) - 1)
    reach = env.config.max_step * (0.5 + 2.5 * draws[:, 2])
    late = np.char.startswith(np.asarray(SLIP_PHASES)[phase], "late")
    budget = np.where(late, 1 + (draws[:, 3] * 3).astype(int), 1) * (draws[:, 0] < share)
    return phase, reach, budget


def _rollout_batch(env: TabletopEnv, seeds: np.ndarray, condition, rng: np.random.Generator,
                   scratch: dict[str, np.ndarray]) -> list[dict]:
    """Run the expert on one batch. Frames go to `scratch` (time-major: env i's step t at [t, i],
    reused across batches); returns per environment its frames (views into it) and metadata."""
    obs = env.reset(seeds, condition)
    n, horizon = env.num_envs, env.config.max_steps
    if not scratch or next(iter(scratch.values())).shape[1] < n:
        scratch.clear()
        scratch |= {f"images_{c}": np.empty((horizon, n, *im.shape[1:]), np.uint8) for c, im in obs["images"].items()}
        scratch |= {f"image_masks_{c}": np.empty((horizon, n), bool) for c in obs["image_masks"]}
        scratch |= {k: np.empty((horizon, n, 3), np.float32) for k in _FRAME_KEYS}
        scratch["grounding"] = np.empty((horizon, n, 4), np.float32)
        scratch |= {f"objects_{c}": np.empty((horizon, n, MAX_OBJECTS, 4), np.float32) for c in obs["images"]}
        scratch |= {f"goal_place_{c}": np.empty((horizon, n, 2), np.float32) for c in obs["images"]}
    phase, reach, budget = _slip_plan(env, seeds)
    slipped = np.zeros(n, dtype=bool)
    t = 0
    while not env.done.all():  # every live env is at step t: all episodes started together
        live = np.flatnonzero(~env.done)
        disp, grip = expert_commands(env, rng)
        delta = commands_to_actions(env, disp, grip, "delta")
        absolute = commands_to_actions(env, disp, grip, "absolute")
        for c in obs["images"]:
            scratch[f"images_{c}"][t, live] = obs["images"][c][live]
            scratch[f"image_masks_{c}"][t, live] = obs["image_masks"][c][live]
        for k, v in zip(_FRAME_KEYS, (obs["state"], delta, absolute)):
            scratch[k][t, live] = v[live]
        scratch["grounding"][t, live] = env.goal_points()[live]
        for c, points in env.object_points().items():
            scratch[f"objects_{c}"][t, live] = points[live]
        for c, place in env.goal_places().items():
            scratch[f"goal_place_{c}"][t, live] = place[live]
        # The recorded actions are the expert's; a slip changes only the executed gripper.
        action = delta if env.config.action_repr == "delta" else absolute
        if budget.any():  # episodes armed with a slip not yet spent (none without recovery demos)
            executed, slips = slip_grip(env, disp, grip, phase, reach, (budget > 0) & ~env.done)
            budget -= slips
            slipped |= slips
            if slips.any():
                action = commands_to_actions(env, disp, executed)
        obs, _, _, _, info = env.step(action)
        t += 1
    out = []
    for i, sc in enumerate(env.scenes):
        length = int(env.elapsed_steps[i])
        out.append({
            "success": bool(info["is_success"][i]),
            "arrays": {k: a[:length, i] for k, a in scratch.items()},
            "meta": {"seed": int(seeds[i]), "prompt": sc.prompt, "family": sc.family, "cameras": list(sc.cameras),
                     "condition": None if env.condition is None else env.condition.name,
                     "acted_on": info["acted_on"][i], "length": length,
                     "slip": SLIP_PHASES[phase[i]] if slipped[i] else None,
                     **({} if env.setups[i] == DEFAULT else {"setup": asdict(env.setups[i])})},
        })
    return out


def generate_demos(source: str, episodes: int, seed: int = 0, config: SuiteConfig | None = None,
                   condition: spec.Condition | str | None = None, batch_size: int = 256,
                   max_attempts_factor: float = 1.5) -> DemoDataset:
    """`episodes` successful expert demos of `source` ("T1".."T8": one condition, by default the
    trained prompt in distribution; "pretrain": the broad distribution), deterministic in `seed`
    (and independent of `batch_size` only up to the expert's noise draws)."""
    if source not in SOURCES:
        raise KeyError(f"unknown source {source!r}; expected one of {list(SOURCES)}")
    if episodes < 1:
        raise ValueError(f"episodes must be positive, got {episodes}")
    config = config or SuiteConfig()
    budget = int(np.ceil(episodes * max_attempts_factor)) + 8
    seeds = episode_seeds(seed, budget)
    if source == "pretrain" and config.pretrain_instructions > 1:
        # Each scene back to back under its instruction variants (contrast pairs).
        k = config.pretrain_instructions
        seeds = (seeds[: -(-budget // k), None] + VARIANT_STRIDE * np.arange(k)).reshape(-1)[:budget]
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xE1]))
    env: TabletopEnv | None = None
    scratch: dict[str, np.ndarray] = {}
    columns = _Columns(capacity=episodes * 32)
    metas: list[dict] = []
    tried = failed = 0
    while len(metas) < episodes:
        if tried >= budget:
            raise RuntimeError(f"the expert succeeded on only {len(metas)} of {tried} episodes of {source}")
        n = min(batch_size, budget - tried, episodes - len(metas) + 4)
        if env is None or env.num_envs != n:
            env = TabletopEnv(source, n, config)
        for ep in _rollout_batch(env, seeds[tried: tried + n], condition, rng, scratch):
            if not ep["success"]:
                failed += 1
            elif len(metas) < episodes:
                columns.append(ep["arrays"])
                metas.append(dict(ep["meta"], index=len(metas)))
        tried += n
    cols = columns.finish()
    lengths = [m["length"] for m in metas]
    cond = env.condition.name if env is not None and env.condition is not None else None
    return DemoDataset(
        images={c: cols[f"images_{c}"] for c in spec.CAMERAS},
        image_masks={c: cols[f"image_masks_{c}"] for c in spec.CAMERAS},
        state=cols["state"], actions_delta=cols["actions_delta"], actions_absolute=cols["actions_absolute"],
        episode_index=np.repeat(np.arange(len(metas), dtype=np.int32), lengths),
        frame_index=np.concatenate([np.arange(k, dtype=np.int32) for k in lengths]),
        episodes=metas, grounding=cols["grounding"],
        objects={c: cols[f"objects_{c}"] for c in spec.CAMERAS},
        goal_places={c: cols[f"goal_place_{c}"] for c in spec.CAMERAS},
        meta={"suite": "tabletop", "object_kinds": list(KIND_CLASSES), "object_colours": list(COLOURS), "source": source, "seed": int(seed), "condition": cond,
              "expert_failures": failed, "config": asdict(config), "state_dim": STATE_DIM, "action_dim": ACTION_DIM},
    )
