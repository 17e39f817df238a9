"""Expert demos of the LIBERO suite, in the embedded suite's dataset format (`delock.data.DemoDataset`).

state is (F, 8) and both action columns are (F, 7): `actions_delta` is the OSC_POSE action sent,
`actions_absolute` the same with the position part replaced by the target end-effector position
(eef + delta * 0.05 m). Only successful episodes are kept; seeds are >= 2**31 as in the embedded suite.
"""

from __future__ import annotations

import time
from dataclasses import asdict

import numpy as np

from delock.data import DemoDataset, episode_seeds
from delock.suites import spec
from delock.suites.libero.config import LiberoConfig
from delock.suites.libero.env import ACTION_DIM, SOURCES, STATE_DIM, LiberoEnv

# the absolute action's rotation part (3:6) stays LIBERO's delta: zero holds the orientation
ABSOLUTE_DELTA_DIMS = (3, 4, 5)


def generate_demos(source: str, episodes: int, seed: int = 0, config: LiberoConfig | None = None,
                   condition: spec.Condition | str | None = None, max_attempts_factor: float = 1.5) -> DemoDataset:
    if source not in SOURCES:
        raise KeyError(f"unknown LIBERO source {source!r}; expected one of {list(SOURCES)}")
    if episodes < 1:
        raise ValueError(f"episodes must be positive, got {episodes}")
    config = config or LiberoConfig()
    budget = int(np.ceil(episodes * max_attempts_factor)) + 2
    seeds = episode_seeds(seed, budget)
    frames: dict[str, list] = {}
    metas: list[dict] = []
    tried = failed = 0
    t0 = time.perf_counter()
    with LiberoEnv(source, min(config.workers, episodes), config) as env:
        while len(metas) < episodes:
            if tried >= budget:
                raise RuntimeError(f"the expert succeeded on only {len(metas)} of {tried} LIBERO episodes of {source}")
            n = env.num_envs
            obs = env.reset(seeds[tried: tried + n], condition)
            rec: list[list[tuple]] = [[] for _ in range(n)]
            while not env.done.all():
                live = np.flatnonzero(~env.done)
                delta = env.expert_actions()
                absolute = env.to_absolute(delta)
                for i in live:
                    rec[i].append(({c: obs["images"][c][i] for c in spec.CAMERAS},
                                   {c: obs["image_masks"][c][i] for c in spec.CAMERAS},
                                   obs["state"][i], delta[i], absolute[i]))
                obs, _, _, _, info = env.step(delta if config.action_repr == "delta" else absolute)
            for i in range(n):
                if not info["is_success"][i]:
                    failed += 1
                    continue
                if len(metas) >= episodes:
                    break
                sc = env.scenes[i]
                metas.append({"seed": int(env.seeds[i]), "prompt": sc.prompt, "family": sc.bddl.removesuffix(".bddl"),
                              "cameras": list(sc.cameras), "acted_on": info["acted_on"][i],
                              "condition": None if env.condition is None else env.condition.name,
                              "length": len(rec[i]), "index": len(metas)})
                for k, col in enumerate(("images", "image_masks", "state", "actions_delta", "actions_absolute")):
                    frames.setdefault(col, []).extend(r[k] for r in rec[i])
            tried += n
    lengths = [m["length"] for m in metas]
    return DemoDataset(
        images={c: np.stack([f[c] for f in frames["images"]]) for c in spec.CAMERAS},
        image_masks={c: np.array([f[c] for f in frames["image_masks"]], bool) for c in spec.CAMERAS},
        state=np.stack(frames["state"]).astype(np.float32),
        actions_delta=np.stack(frames["actions_delta"]).astype(np.float32),
        actions_absolute=np.stack(frames["actions_absolute"]).astype(np.float32),
        episode_index=np.repeat(np.arange(len(metas), dtype=np.int32), lengths),
        frame_index=np.concatenate([np.arange(k, dtype=np.int32) for k in lengths]),
        episodes=metas,
        meta={"suite": "libero", "source": source, "absolute_delta_dims": list(ABSOLUTE_DELTA_DIMS), "seed": int(seed), "expert_failures": failed,
              "condition": metas[0]["condition"] if metas else None, "config": asdict(config),
              "state_dim": STATE_DIM, "action_dim": ACTION_DIM,
              "seconds": round(time.perf_counter() - t0, 1)},
    )
