"""Scripted-expert success per (task, condition) of the LIBERO suite, through LiberoEnv's worker processes.

    .venv-libero/bin/python experiments/libero_expert.py --seeds 20 --workers 2 --image-size 64
    .venv-libero/bin/python experiments/libero_expert.py --tasks T5 --seeds 5

Prints one line per condition: successes / episodes, median steps, seconds per episode (wall time of
the batch divided by its episodes, so with W workers it is ~1/W of one episode's duration), and
the number of distinct first-step expert actions (a check that demos vary). Seeds are the demo seeds
(delock.data.episode_seeds), as `delock data generate --suite libero` uses them.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from delock.data import episode_seeds
from delock.suites.libero import scenes
from delock.suites.libero.config import LiberoConfig
from delock.suites.libero.env import LiberoEnv


def run(task: str, condition: str, n: int, config: LiberoConfig, seed: int = 0) -> dict:
    seeds = episode_seeds(seed, n)
    ok, steps, first = [], [], set()
    t0 = time.perf_counter()
    with LiberoEnv(task, min(config.workers, n), config) as env:
        for k in range(0, n, env.num_envs):
            batch = list(seeds[k: k + env.num_envs])
            batch += [batch[-1]] * (env.num_envs - len(batch))  # a short last batch repeats a seed
            env.reset(batch, condition)
            a = env.expert_actions()
            first.update(tuple(np.round(r, 3)) for r in a)
            while not env.done.all():
                _, _, _, _, info = env.step(a)
                a = env.expert_actions()
            m = min(env.num_envs, n - k)
            ok += list(info["is_success"][:m])
            steps += list(info["elapsed_steps"][:m])
    sec = time.perf_counter() - t0
    return {"task": task, "condition": condition, "success": int(np.sum(ok)), "n": n,
            "median_steps": float(np.median(steps)), "s_per_episode": round(sec / n, 2), "wall_s": round(sec, 1),
            "distinct_first_actions": len(first)}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="+", default=list(scenes.TASK_IDS))
    p.add_argument("--seeds", type=int, default=20)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="also write the rows here")
    args = p.parse_args(argv)
    config = LiberoConfig(image_size=args.image_size, workers=args.workers)
    rows = []
    for task in args.tasks:
        for cond in scenes.task_scenes(task):
            r = run(task, cond, args.seeds, config, args.seed)
            rows.append(r)
            print(f"{task} {cond:16s} {r['success']}/{r['n']}  median steps {r['median_steps']:.0f}  "
                  f"{r['s_per_episode']:.2f} s/episode  wall {r['wall_s']:.0f} s  "
                  f"distinct first actions {r['distinct_first_actions']}", flush=True)
    if args.json:
        with open(args.json + ".tmp", "w") as f:
            json.dump(rows, f, indent=1)
        import os

        os.replace(args.json + ".tmp", args.json)


if __name__ == "__main__":
    main()
