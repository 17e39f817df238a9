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

Used by docs/model_card.md's calibration table (benchmark v2) and docs/suite.md, "Set-ups".
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from delock.checkpoint import atomic_write_json
from delock.evaluate import EvalRunConfig, QualityConfig, quality
from delock.evaluate import run as evaluate
from delock.posttrain import PosttrainConfig
from delock.posttrain import run as posttrain
from delock.run import has_record
from delock.suites.spec import TASKS

TARGETS = {"zero_shot_trained_at_most": 0.40, "default_quality_at_least": 0.85, "sft_trained_at_least": 0.90}


def calibrate(base: Path, setup: str, tasks: list[str], out: Path, trials: int, demos: int) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    zero = quality(QualityConfig(checkpoint=base, trials=trials, split="validation", setup=setup,
                                 out=out / "quality-setup.json"))
    default = quality(QualityConfig(checkpoint=base, trials=trials, split="validation", out=out / "quality-default.json"))
    sft = {}
    for task in tasks:
        run_dir = out / f"sft-{task}"
        if not has_record(run_dir):
            posttrain(PosttrainConfig(task=task, recipe="sft", base=base, demos=demos, setup=setup, out=run_dir))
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
    result = {"base": str(base), "setup": setup, "trials": trials, "demos": demos, "targets": TARGETS, "tasks": rows,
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
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    result = calibrate(args.base, args.setup, args.tasks, args.out, args.trials, args.demos)
    print(f"\n| task | generalist in {args.setup}: trained | novel | SFT on {args.demos} {args.setup} demos: trained |")
    print("|---|---|---|---|")
    for r in result["tasks"]:
        novel = ", ".join(f"{k[6:]} {v[0]}/{v[1]}" for k, v in r["zero_shot_novel"].items()) or "–"
        print(f"| {r['task']} | {r['zero_shot_trained'][0]}/{r['zero_shot_trained'][1]} | {novel} | "
              f"{r['sft_trained'][0]}/{r['sft_trained'][1]} |")
    print(f"\nlowest default-set-up condition: {result['default_quality_lowest']:.2f}; meets: {json.dumps(result['meets'])}")


if __name__ == "__main__":
    main()
