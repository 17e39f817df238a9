"""The scripted expert's success and episode length on every task, condition and the pre-training mix.

    python experiments/expert_success.py [--seeds 1000] [--first-seed 10000] [--grip-timing settle] [--landing-speed 0.5]
    python experiments/expert_success.py --cells side --split validation --seeds 100

Prints the table of docs/suite.md ("The scripted expert"): successes, mean and range of steps
per episode, for seeds first-seed .. first-seed + seeds - 1 (the expert's jitter from rng seed 0).
With `--cells`: instead, `delock generalize`'s cells of those attributes (or cell names), on
the scenes that `delock generalize --split` rolls out for trials 0 .. seeds - 1 (docs/model_card.md,
"Grounding": the expert does what the generalist misses).
"""

from __future__ import annotations

import argparse

import numpy as np

from delock.suites import TASKS
from delock.suites.tabletop import SuiteConfig, TabletopEnv, expert_actions


def _expert_episodes(env: TabletopEnv) -> tuple[np.ndarray, np.ndarray]:
    """Success (n,) bool and steps (n,) of the expert's episodes from the env's reset state."""
    rng = np.random.default_rng(0)
    info = {}
    while not env.done.all():
        _, _, _, _, info = env.step(expert_actions(env, rng))
    return np.asarray(info["is_success"], dtype=bool), np.asarray(info["elapsed_steps"])


def rollout(source: str, condition: str | None, seeds: range, config: SuiteConfig) -> tuple[np.ndarray, np.ndarray]:
    """Success (n,) bool and steps (n,) of the expert on `seeds`."""
    env = TabletopEnv(source, len(seeds), config)
    env.reset(seeds, condition)
    return _expert_episodes(env)


def rollout_cells(cell_list, trials: int, split: str, config: SuiteConfig) -> tuple[np.ndarray, np.ndarray]:
    """Success (cells, trials) bool and steps of the expert on `delock generalize`'s scenes."""
    from delock.suites.tabletop.generalize import cell_scene, scene_rng

    jobs = [(c, t) for c in cell_list for t in range(trials)]
    env = TabletopEnv("pretrain", len(jobs), config)
    env.reset_to([cell_scene(c, scene_rng(c, t, split)) for c, t in jobs], seeds=list(range(len(jobs))))
    ok, steps = _expert_episodes(env)
    return ok.reshape(len(cell_list), trials), steps.reshape(len(cell_list), trials)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=1000)
    ap.add_argument("--first-seed", type=int, default=10000)
    ap.add_argument("--grip-timing", choices=("arrive", "settle"), default="arrive")
    ap.add_argument("--landing-speed", type=float, default=1.0)
    ap.add_argument("--cells", nargs="+", default=None,
                    help="`delock generalize` attributes or cell names: the expert on their scenes")
    ap.add_argument("--split", choices=("validation", "test"), default="validation", help="with --cells")
    args = ap.parse_args()
    config = SuiteConfig(grip_timing=args.grip_timing, landing_speed=args.landing_speed)
    if args.cells:
        from delock.suites.tabletop.generalize import ATTRIBUTES, cells

        every = cells()
        chosen = [c for c in every if c.attribute in args.cells or c.name in args.cells]
        unknown = [a for a in args.cells if a not in ATTRIBUTES and a not in {c.name for c in every}]
        if unknown or not chosen:
            raise SystemExit(f"--cells: {unknown or args.cells} match no attribute or cell of the grammar")
        ok, steps = rollout_cells(chosen, args.seeds, args.split, config)
        print(f"| cell | success ({args.split} scenes) | mean steps |\n|---|---|---|")
        for c, k, n in zip(chosen, ok, steps):
            print(f"| `{c.name}` | {k.sum()}/{len(k)} | {n.mean():.1f} |")
        print(f"\nall: {ok.sum()}/{ok.size}")
        return
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    cases = [(tid, c.name) for tid, t in TASKS.items() for c in t.conditions()] + [("pretrain", None)]
    print("| task | condition | success | mean steps | range |\n|---|---|---|---|---|")
    for source, condition in cases:
        ok, steps = rollout(source, condition, seeds, config)
        print(f"| {source} | {condition or 'broad mix'} | {ok.sum()}/{len(ok)} | {steps.mean():.1f} | "
              f"{steps.min()}–{steps.max()} |", flush=True)


if __name__ == "__main__":
    main()
