"""Latency of one action chunk (10 Euler steps, batch 1, one CPU thread) for the tiny VLA,
plain and with CPG (one negative prompt), and their ratio. Targets: ≤ 10 ms, ratio ≤ 1.25.

    python bench/inference.py [--checkpoint src/delock/assets/generalist] [--repeats 200] [--compiled]
                              [--breakdown]

--compiled also times `sample_chunk(compiled=True)` (the Euler loop under torch.compile), interleaved
with the eager runs, after compiling both graphs (plain and CPG; their compile time is printed).
--breakdown also prints where a plain chunk's time goes (image encoding, prefix, one Euler step)
and how many top-level aten calls a chunk and a step make (the expert is dispatch-bound).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from delock.backends.tiny import TinyVLA, TinyVLAConfig
from delock.guidance import GuidanceConfig
from delock.policy import Observation, sample_chunk
from delock.backends.tiny.generalist import GENERALIST


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", type=Path, default=GENERALIST)
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--compiled", action="store_true")
    ap.add_argument("--breakdown", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if (args.checkpoint / "config.json").exists():
        model = TinyVLA.from_pretrained(args.checkpoint)
    else:  # same architecture, untrained: latency does not depend on the weights
        model = TinyVLA(TinyVLAConfig.preset("base", words=("put", "mug", "on", "left", "right", "plate"))).eval()
    cfg = model.cfg
    rng = np.random.default_rng(0)
    obs = Observation({c: torch.from_numpy(rng.integers(0, 256, (1, cfg.image_size, cfg.image_size, 3), dtype=np.uint8))
                       for c in cfg.cameras}, torch.zeros(1, cfg.state_dim))
    guided = GuidanceConfig(scale=1.5, negative_prompts=("put mug on left plate",))
    prompt = ["put mug on right plate"]

    def timed(guidance, compiled: bool) -> float:
        t0 = time.perf_counter()
        sample_chunk(model, obs, prompt, guidance, compiled=compiled)
        return time.perf_counter() - t0

    modes = [False, True] if args.compiled else [False]
    if args.compiled:
        for guidance in (None, guided):
            t0 = time.perf_counter()
            timed(guidance, True)
            print(f"compiling ({'CPG' if guidance else 'plain'}) took {time.perf_counter() - t0:.1f} s")
    for _ in range(20):  # warm-up
        for compiled in modes:
            timed(None, compiled), timed(guided, compiled)
    times = {(c, g): [] for c in modes for g in (False, True)}
    for _ in range(args.repeats):  # interleaved, so machine load hits every kind alike
        for compiled in modes:
            times[compiled, False].append(timed(None, compiled))
            times[compiled, True].append(timed(guided, compiled))
    print(f"parameters {sum(x.numel() for x in model.parameters()):,}, threads {args.threads}")
    for compiled in modes:
        plain, cpg = times[compiled, False], times[compiled, True]
        p, c = statistics.median(plain) * 1e3, statistics.median(cpg) * 1e3
        ratios = [b / a for a, b in zip(plain, cpg)]
        name = "compiled" if compiled else "eager"
        print(f"{name:8s} plain chunk  median {p:.2f} ms (target <= 10)")
        print(f"{name:8s} CPG chunk    median {c:.2f} ms")
        print(f"{name:8s} CPG / plain  {c / p:.3f} (paired median {statistics.median(ratios):.3f}; target <= 1.25)")
    if args.compiled:
        paired = [c / e for c, e in zip(times[True, False], times[False, False])]
        print(f"compiled / eager, plain chunk: paired median {statistics.median(paired):.3f}")
    if args.breakdown:
        breakdown(model, obs, prompt, args.repeats)


def median_ms(fn, repeats: int) -> float:
    for _ in range(20):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def aten_calls(fn) -> int:
    from torch.profiler import ProfilerActivity, profile
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        fn()
    return sum(1 for e in prof.events() if e.key.startswith("aten::") and e.cpu_parent is None)


def breakdown(model: TinyVLA, obs: Observation, prompt: list[str], repeats: int) -> None:
    with torch.inference_mode():
        features = model.encode_images(obs)
        prefix = model.build_prefix(features, prompt, obs.state)
        x = torch.randn(1, model.horizon, model.action_dim)
        parts = {"image encoding": lambda: model.encode_images(obs),
                 "prefix": lambda: model.build_prefix(features, prompt, obs.state),
                 "one Euler step": lambda: model.velocity(prefix, x, 0.5)}
        for name, fn in parts.items():
            print(f"{name:15s} median {median_ms(fn, repeats):.2f} ms")
        print(f"aten calls: one Euler step {aten_calls(parts['one Euler step'])}, "
              f"a plain chunk {aten_calls(lambda: sample_chunk(model, obs, prompt))}")


if __name__ == "__main__":
    main()
