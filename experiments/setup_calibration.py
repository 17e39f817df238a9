"""Benchmark v2's calibration of a deployment set-up, on validation seeds, before any recipe is compared.

For a generalist and a set-up of the tabletop suite (docs/suite.md, "Set-ups"):
  1. the generalist in the set-up, every condition (`delock quality --setup`): the trained prompt
     should succeed in at most 40% of trials on every task (post-training is needed, and it fails
     because of the set-up, not the words); the novel prompts are reported;
  2. the generalist in the default set-up, which lies inside the training range: >= 85% on every
     benchmark condition (the quality bar);
  3. plain SFT on `--demos` demos in the set-up (`delock posttrain --recipe sft --setup`), its
     trained prompt on validation seeds: >= 90% on every task.
Writes <out>/calibration.json and prints the table; each SFT run is kept under <out>/sft-<task>/
(a finished one is reused, so an interrupted calibration resumes).

    python experiments/setup_calibration.py --base src/delock/assets/generalist --setup deployment --out runs/calib-v6
    python experiments/setup_calibration.py --base runs/v8-stage2/model --tasks T2 T6 --out runs/calib-v8
    python experiments/setup_calibration.py --steps 2000 --lr 3e-4 --trials 50 --out runs/calib-v8-budget   # SFT's budget given
    python experiments/setup_calibration.py --base runs/v8-stage2/model --override wrist_zoom=1.25 rotation_deg=35 \
        --zero-shot-only --out runs/calib-v8-try   # a candidate change of the set-up, check 1 only

Used by docs/model_card.md's calibration table (benchmark v2) and docs/suite.md, "Set-ups".
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from delock.checkpoint import atomic_write_json
from delock.evaluate import EvalRunConfig, QualityConfig, quality
from delock.evaluate import run as evaluate
from delock.posttrain import PosttrainConfig, check_budget_overrides, posttrain_budget
from delock.posttrain import run as posttrain
from delock.run import has_record
from delock.suites.spec import TASKS
from delock.suites.tabletop.setup import Setup, get_setup

TARGETS = {"zero_shot_trained_at_most": 0.40, "default_quality_at_least": 0.85, "sft_trained_at_least": 0.90}


def with_overrides(name: str, overrides: list[str]) -> str | dict:
    """The named set-up, or (with `field=value` overrides; tuples as `a,b,c`) its fields changed:
    a candidate to screen before it is declared in `SETUPS`."""
    if not overrides:
        return name
    fields = dataclasses.asdict(get_setup(name))
    for item in overrides:
        key, _, value = item.partition("=")
        if key not in fields or key == "name" or not value:
            raise SystemExit(f"--override wants field=value with a Setup field, got {item!r}")
        parts = [float(v) for v in value.split(",")]
        fields[key] = tuple(parts) if isinstance(fields[key], (tuple, list)) else parts[0]
    fields["name"] = f"{name}+" + "+".join(overrides)
    Setup(**fields)  # validated before any compute
    return fields


def check_kept_budget(run_dir: Path, setup: str | dict, steps: int | None, lr: float | None) -> None:
    """A kept SFT run is reused only if it was trained with this budget: another would shift check 3."""
    name = setup if isinstance(setup, str) else None  # an overridden set-up has no registered budget
    want = posttrain_budget(name)
    want_steps, want_lr = steps or want.steps, lr or want.lr
    train = json.loads((run_dir / "metadata.json").read_text())["train"]
    if (train["steps"], train["lr"]) != (want_steps, want_lr):
        raise SystemExit(f"{run_dir} was trained {train['steps']} steps at lr {train['lr']}, this calibration asks "
                         f"{want_steps} at {want_lr}: give another --out")


def calibrate(base: Path, setup: str | dict, tasks: list[str], out: Path, trials: int, demos: int,
              zero_shot_only: bool = False, steps: int | None = None, lr: float | None = None) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    zero = quality(QualityConfig(checkpoint=base, trials=trials, split="validation", setup=setup,
                                 out=out / "quality-setup.json"))
    if zero_shot_only:
        rows = [{"task": r.task, "condition": r.condition, "successes": r.successes, "trials": r.trials} for r in zero]
        result = {"base": str(base), "setup": setup, "trials": trials, "zero_shot": rows}
        atomic_write_json(out / "zero_shot.json", result)
        return result
    default = quality(QualityConfig(checkpoint=base, trials=trials, split="validation", out=out / "quality-default.json"))
    sft = {}
    for task in tasks:
        run_dir = out / f"sft-{task}"
        if has_record(run_dir):
            check_kept_budget(run_dir, setup, steps, lr)
        else:
            posttrain(PosttrainConfig(task=task, recipe="sft", base=base, demos=demos, setup=setup, steps=steps, lr=lr,
                                      out=run_dir))
        report = evaluate(EvalRunConfig(run=run_dir, trials=trials, split="validation"))
        sft[task] = next(c for c in report["conditions"] if c["condition"] == "in_distribution")
    rows = []
    for task in tasks:
        trained = next(r for r in zero if r.task == task and r.condition == "in_distribution")
        novel = [r for r in zero if r.task == task and r.condition.startswith("novel_")]
        rows.append({"task": task, "zero_shot_trained": [trained.successes, trained.trials],
                     "zero_shot_novel": {r.condition: [r.successes, r.trials] for r in novel},
                     "sft_trained": [sft[task]["successes"], sft[task]["trials"]]})
    lowest_default = min(r.rate for r in default)
    budget = {"steps": steps, "lr": lr}  # None: the set-up's registered budget (posttrain.POSTTRAIN_BUDGETS)
    result = {"base": str(base), "setup": setup, "trials": trials, "demos": demos, "budget": budget,
              "targets": TARGETS, "tasks": rows,
              "default_quality_lowest": lowest_default,
              "meets": {"zero_shot": all(r["zero_shot_trained"][0] <= TARGETS["zero_shot_trained_at_most"] * r["zero_shot_trained"][1] for r in rows),
                        "default_quality": lowest_default >= TARGETS["default_quality_at_least"],
                        "sft": all(r["sft_trained"][0] >= TARGETS["sft_trained_at_least"] * r["sft_trained"][1] for r in rows)}}
    atomic_write_json(out / "calibration.json", result)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--base", type=Path, default=Path("src/delock/assets/generalist"))
    parser.add_argument("--setup", default="deployment")
    parser.add_argument("--tasks", nargs="+", default=list(TASKS))
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--demos", type=int, default=100)
    parser.add_argument("--steps", type=int, default=None, help="SFT steps (default: the set-up's budget)")
    parser.add_argument("--lr", type=float, default=None, help="SFT learning rate (default: the set-up's budget)")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--override", nargs="*", default=[], help="field=value changes to --setup (tuples: a,b,c)")
    parser.add_argument("--zero-shot-only", action="store_true", help="check 1 only (screening a candidate set-up)")
    args = parser.parse_args()
    setup = with_overrides(args.setup, args.override)
    check_budget_overrides(args.steps, args.lr)
    result = calibrate(args.base, setup, args.tasks, args.out, args.trials, args.demos, args.zero_shot_only,
                       args.steps, args.lr)
    if args.zero_shot_only:
        print(f"\n| task | condition | generalist in {setup if isinstance(setup, str) else setup['name']} |")
        print("|---|---|---|")
        for r in result["zero_shot"]:
            print(f"| {r['task']} | {r['condition']} | {r['successes']}/{r['trials']} |")
        return
    print(f"\n| task | generalist in {args.setup}: trained | novel | SFT on {args.demos} {args.setup} demos: trained |")
    print("|---|---|---|---|")
    for r in result["tasks"]:
        novel = ", ".join(f"{k[6:]} {v[0]}/{v[1]}" for k, v in r["zero_shot_novel"].items()) or "–"
        print(f"| {r['task']} | {r['zero_shot_trained'][0]}/{r['zero_shot_trained'][1]} | {novel} | "
              f"{r['sft_trained'][0]}/{r['sft_trained'][1]} |")
    print(f"\nlowest default-set-up condition: {result['default_quality_lowest']:.2f}; meets: {json.dumps(result['meets'])}")


if __name__ == "__main__":
    main()
