"""Why does a policy fail a pick-and-place condition? Counts every failed trial by what its gripper did.

Rolls a checkpoint out on the evaluator's test seeds (the same episodes, flow noise and chunking
as `delock quality` / `delock eval`, plain sampling, so the successes equal theirs) and classifies
each failure from the environment's true state (`delock.suites.tabletop.failures`): wrong object,
passed over (within the grasp radius with the hand open, never grasped), closed short (closed on
nothing within twice the radius), never reached, dropped (grasped; the goal never held).

    python experiments/grasp_failures.py                                    # the shipped generalist, T2-T4, T6, T7
    python experiments/grasp_failures.py --checkpoint runs/generalist/model --tasks T4 --trials 50
    python experiments/grasp_failures.py --tasks T4 --trace 5   # also each step of the first 5 failed trials
    python experiments/grasp_failures.py --noise-scale 1        # pi0's sampling instead of the suite's (0)
    python experiments/grasp_failures.py --below runs/gen/generalize.json --split validation
                                            # `delock generalize`'s cells under the bar, on its own scenes
    python experiments/grasp_failures.py --cells "kind:same colour:ball>cup" --split validation

A trace line reads `step:distance` to the goal's object, then `o` hand open, `C` closed, `H` holding it.
Three more columns: trials whose hand ever closed on nothing (and how many of them still
succeeded: recoveries); where the first close landed, the distance from the goal object's centre
(median / 90th percentile / largest over the trials that grasped the goal with that close); and,
over the trials whose first close missed the goal (grasped nothing or another object), where it
lay along the line from the goal's centre to the nearest other object's (`GraspWatch.first_close_toward`: 0 the goal, 0.5
halfway, 1 the other), as the median and how many lay between 0.25 and 0.75 (a blend of the two
places rather than a miss beside the goal).
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

import numpy as np
import torch

from delock.backends.tiny import TinyVLA
from delock.evaluate import EvalConfig, model_policy, run_condition
from delock.guidance import GuidanceConfig
from delock.backends.tiny.generalist import GENERALIST
from delock.run import checkpoint_record
from delock.suites.registry import suite_config
from delock.suites.spec import TASKS
from delock.suites.tabletop.failures import FAILURE_MODES, GraspWatch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", default=str(GENERALIST))
    ap.add_argument("--tasks", nargs="+", default=["T2", "T3", "T4", "T6", "T7"])
    ap.add_argument("--trials", type=int, default=50)
    ap.add_argument("--split", default="test")
    ap.add_argument("--trace", type=int, default=0, help="print each step of this many failed trials per condition")
    ap.add_argument("--noise-scale", type=float, default=None, help="the sampler's starting noise scale (default: the suite's)")
    ap.add_argument("--cells", nargs="+", default=None, help="`delock generalize` cells (by name) instead of tasks")
    ap.add_argument("--below", default=None, help="a generalize.json: its cells under its bar instead of tasks")
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.cells or args.below:
        return cells_table(args)
    model = TinyVLA.from_pretrained(args.checkpoint)
    action_repr = checkpoint_record(args.checkpoint).action_repr
    cfg = EvalConfig(trials=args.trials, split=args.split, noise_scale=args.noise_scale)
    suite = suite_config("tabletop", image_size=model.cfg.image_size, action_repr=action_repr)
    modes = [m for m in FAILURE_MODES if m != "door"]
    print(f"checkpoint {args.checkpoint}, {args.trials} {args.split} trials per condition, "
          f"noise scale {cfg.noise_scale_for('tabletop'):g}\n")
    print("| task | condition | success | " + " | ".join(modes) + " | closed on nothing (recovered) | first close on the goal: median / p90 / max | first close off the goal, toward the nearest other: median; between |")
    print("|---|---|---|" + "---|" * (len(modes) + 3))
    for task in args.tasks:
        guidance = GuidanceConfig(scale=1.0, negative_prompts=(TASKS[task].train_prompt,))
        policy = model_policy(model, guidance, cfg.flow_steps, cfg.noise_seed, cfg.noise_scale_for("tabletop"))
        for condition in TASKS[task].conditions():
            watch = GraspWatch(trace=args.trace > 0)
            result = run_condition(policy, task, condition, suite, cfg, observer=watch)
            print_row(f"{task} | {condition.name}", watch, [t["success"] for t in result.per_trial], modes, args.trace)


def print_row(label: str, watch: GraspWatch, successes, modes, trace: int) -> None:
    per_trial = watch.modes(successes)
    c = Counter(per_trial)
    ok = np.array([m is None for m in per_trial])
    nothing = watch.closed_on_nothing
    hit = watch.first_close[watch.first_close_grasped]
    landing = " / ".join(f"{q:.3f}" for q in np.quantile(hit, [0.5, 0.9, 1.0])) if hit.size else "—"
    t = watch.first_close_toward[~np.isnan(watch.first_close) & ~watch.first_close_grasped]
    t = t[~np.isnan(t)]
    blend = f"{np.median(t):.2f}; {((t >= 0.25) & (t <= 0.75)).sum()} of {t.size}" if t.size else "—"
    print(f"| {label} | {c[None]}/{len(per_trial)} | " + " | ".join(str(c[m]) for m in modes)
          + f" | {nothing.sum()} ({(nothing & ok).sum()}) | {landing} | {blend} |", flush=True)
    failed = [i for i, m in enumerate(per_trial) if m is not None][:trace]
    for i in failed:
        steps = [f"{t}:{d[i]:.2f}{'C' if closed[i] else 'o'}{'H' if held[i] else ''}"
                 for t, (d, closed, held) in enumerate(watch.trace) if not np.isnan(d[i])]
        print(f"    trial {i} ({per_trial[i]}): " + " ".join(steps))


def cells_table(args) -> None:
    """The same table over `delock generalize` cells: each cell's trials, on its own scenes and seeds,
    as one rollout (the successes equal generalize's at the same trials and split)."""
    from delock.generalize import checkpoint_policy, evaluate_cells, under_the_bar
    from delock.suites.tabletop.generalize import cells

    names = list(args.cells or [])
    if args.below:
        report = json.loads(Path(args.below).read_text())
        names += under_the_bar(report)[0]
    by_name = {c.name: c for c in cells()}
    unknown = [n for n in names if n not in by_name]
    if unknown:
        raise SystemExit(f"unknown cells {unknown}")
    cfg = EvalConfig(trials=1, noise_scale=args.noise_scale)
    policy, suite = checkpoint_policy(Path(args.checkpoint), cfg)
    modes = [m for m in FAILURE_MODES if m != "door"]
    print(f"checkpoint {args.checkpoint}, {args.trials} {args.split} trials per cell\n")
    print("| cell | success | " + " | ".join(modes) + " | closed on nothing (recovered) | first close on the goal: median / p90 / max | first close off the goal, toward the nearest other: median; between |")
    print("|---|---|" + "---|" * (len(modes) + 3))
    for name in names:
        watch = GraspWatch(trace=args.trace > 0)
        (result,) = evaluate_cells(policy, [by_name[name]], args.trials, suite, cfg, batch=args.trials,
                                   split=args.split, observer=watch)
        print_row(f"`{name}`", watch, list(result.per_trial), modes, args.trace)


if __name__ == "__main__":
    main()
