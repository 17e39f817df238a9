"""Speed of the embedded tabletop suite on one core: env steps/s with both cameras rendered.

Measured (best of `--repeats`, so a shared machine's load spikes do not count):
    step       TabletopEnv.step with random actions, N envs at once, both 64 px cameras rendered
    expert     scripted-expert rollouts (expert + step + render), whole episodes
    reset      scene sampling + background painting, per environment
    generate   generate_demos("pretrain", ...): episodes/s, frames/s and the dataset's RAM per
               1,000 episodes; and the same with every scene in a set-up drawn from the
               `training` range (camera mounts, light, robot frame), as a ratio to the default

    python bench/suite_speed.py [--sizes 1 16 64 256 1024] [--repeats 3] [--episodes 500]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one core: numpy must not spread over threads

import argparse  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from delock.suites.tabletop.demos import generate_demos  # noqa: E402
from delock.suites.tabletop import SuiteConfig, TabletopEnv, expert_actions  # noqa: E402


def best(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def step_rate(n: int, steps: int, repeats: int, source: str = "pretrain") -> float:
    env = TabletopEnv(source, n, SuiteConfig(max_steps=10**6))  # never truncates: every env is live
    env.reset(range(n))
    actions = np.random.default_rng(0).uniform(-1, 1, size=(steps, n, 3))

    def go():
        for a in actions:
            env.step(a)

    return n * steps / best(go, repeats)


def expert_rate(n: int, repeats: int, source: str = "pretrain") -> tuple[float, float]:
    env = TabletopEnv(source, n)
    counted = {}

    def go():
        env.reset(range(n))
        rng = np.random.default_rng(0)
        while not env.done.all():
            env.step(expert_actions(env, rng))
        counted["steps"] = int(env.elapsed_steps.sum())

    t = best(go, repeats)
    return counted["steps"] / t, n / t


def reset_time(n: int, repeats: int) -> float:
    env = TabletopEnv("pretrain", n)
    return best(lambda: env.reset(range(n)), repeats) / n


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[1, 16, 64, 256, 1024])
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--episodes", type=int, default=500)
    args = p.parse_args()
    print(f"# tabletop suite speed ({platform.processor() or platform.machine()}, numpy {np.__version__}, "
          f"1 thread, 64x64 third-person + wrist)\n")
    print("| envs | env steps/s (random actions) | expert rollouts: env steps/s | episodes/s |")
    print("|---|---|---|---|")
    for n in args.sizes:
        steps = max(5, min(args.steps, 4000 // n))
        sr = step_rate(n, steps, args.repeats)
        er, eps = expert_rate(n, args.repeats)
        print(f"| {n} | {sr:,.0f} | {er:,.0f} | {eps:,.0f} |")
    print(f"\nreset (scene sampling + backgrounds): {reset_time(256, args.repeats) * 1e6:.0f} us per env (batch 256)")
    t = time.perf_counter()
    ds = generate_demos("pretrain", args.episodes, seed=0)
    dt = time.perf_counter() - t
    per_1000 = 1000 / args.episodes
    print(f"generate_demos('pretrain', {args.episodes}): {dt:.1f} s = {args.episodes / dt:.0f} episodes/s, "
          f"{ds.num_frames / dt:,.0f} frames/s; per 1,000 episodes: {ds.num_frames * per_1000:,.0f} frames, "
          f"{ds.nbytes() * per_1000 / 2**20:,.0f} MiB in RAM")
    t = time.perf_counter()
    generate_demos("pretrain", args.episodes, seed=0, config=SuiteConfig(pretrain_setups="training"))
    ranged = time.perf_counter() - t
    print(f"the same over the 'training' set-up range: {ranged:.1f} s, {ranged / dt:.1f}x the default's time")


if __name__ == "__main__":
    main()
