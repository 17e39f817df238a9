"""The scripted expert's success and episode length on every task, condition and the pre-training mix.

    python experiments/expert_success.py [--seeds 1000] [--first-seed 10000] [--grip-timing settle] [--landing-speed 0.5]

Prints the table of docs/suite.md ("The scripted expert"): successes, mean and range of steps
per episode, for seeds first-seed .. first-seed + seeds - 1 (the expert's jitter from rng seed 0).
"""

from __future__ import annotations

import argparse

import numpy as np

from delock.suites import TASKS
from delock.suites.tabletop import SuiteConfig, TabletopEnv, expert_actions


def rollout(source: str, condition: str | None, seeds: range, config: SuiteConfig) -> tuple[np.ndarray, np.ndarray]:
    """Success (n,) bool and steps (n,) of the expert on `seeds`."""
    env = TabletopEnv(source, len(seeds), config)
    env.reset(seeds, condition)
    rng = np.random.default_rng(0)
    info = {}
    while not env.done.all():
        _, _, _, _, info = env.step(expert_actions(env, rng))
    return np.asarray(info["is_success"], dtype=bool), np.asarray(info["elapsed_steps"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=1000)
    ap.add_argument("--first-seed", type=int, default=10000)
    ap.add_argument("--grip-timing", choices=("arrive", "settle"), default="arrive")
    ap.add_argument("--landing-speed", type=float, default=1.0)
    args = ap.parse_args()
    config = SuiteConfig(grip_timing=args.grip_timing, landing_speed=args.landing_speed)
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    cases = [(tid, c.name) for tid, t in TASKS.items() for c in t.conditions()] + [("pretrain", None)]
    print("| task | condition | success | mean steps | range |\n|---|---|---|---|---|")
    for source, condition in cases:
        ok, steps = rollout(source, condition, seeds, config)
        print(f"| {source} | {condition or 'broad mix'} | {ok.sum()}/{len(ok)} | {steps.mean():.1f} | "
              f"{steps.min()}–{steps.max()} |", flush=True)


if __name__ == "__main__":
    main()
