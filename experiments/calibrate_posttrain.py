"""Calibrate the post-training budget (learning rate, step count): plain SFT must reach >= 90% on the trained prompt.

Post-trains a recipe (default `sft`) on each task once per learning rate, in a set-up of the suite,
reading its validation trials after each checkpoint. The LR is constant after a warm-up of
min(100, steps // 10) steps, so the model at step k of a run as long as the longest checkpoint is
the k-step model whenever the warm-ups agree (100 steps from 1,000 steps on). Rows go to
<out>/<recipe>-lr<lr>/<task>.json when the task's last checkpoint is read (a finished task is
skipped on a rerun, an interrupted one trained again from its first step); `--report` prints the
table of every row there.

    python experiments/calibrate_posttrain.py --tasks T2 T6 T7 --checkpoints 250 500 1000 2000 --out runs/calibrate
    python experiments/calibrate_posttrain.py --setup deployment --lr 3e-4 --checkpoints 1000 2000 3000 --out runs/budget-v7
    python experiments/calibrate_posttrain.py --out runs/budget-v7 --report

Used by docs/model_card.md, "Benchmark v2's post-training budget" (the deployment set-up's lr and
steps, `reproduce.POSTTRAIN_BUDGETS`) and docs/history.md, "Calibrating the step count" (v1's steps).
"""

from __future__ import annotations

import argparse
import copy
import json
import shutil
import time
from pathlib import Path

import torch

from delock.backends.tiny.backend import TINY
from delock.backends.tiny.generalist import GENERALIST
from delock.batches import DatasetBatches
from delock.checkpoint import atomic_write_json
from delock.evaluate import EvalConfig, evaluate_policy
from delock.posttrain import POSTTRAIN_LR, load_policy, suite_config_for, task_datasets
from delock.recipes import get_recipe, prepare
from delock.run import checkpoint_record
from delock.suites.registry import get_suite
from delock.suites.spec import TASKS
from delock.train import TrainConfig, train


def calibrate_task(task: str, recipe_name: str, base_path: Path, setup: str | None, lr: float, checkpoints: list[int],
                   trials: int, out: Path, seed: int = 0) -> list[dict]:
    """One training of `recipe_name` on `task`, read on validation seeds at each checkpoint."""
    rows_path = out / f"{task}.json"
    if rows_path.is_file():
        done = json.loads(rows_path.read_text())
        if [r["steps"] for r in done] == sorted(checkpoints):
            return done
    run_dir = out / f"{task}-run"
    if run_dir.exists():  # an interrupted task: its checkpoint's step would shift every read, so start over
        shutil.rmtree(run_dir)
    base = load_policy(base_path)
    base_record = checkpoint_record(base_path)
    suite_config = suite_config_for("tabletop", base, base_record, base_path, setup=setup)
    recipe = get_recipe(recipe_name)
    total = max(checkpoints)
    torch.manual_seed(seed)  # as posttrain.train_recipe: adapters' init from the run's seed
    groups = TINY.param_groups(base)
    model, anchor = prepare(recipe, copy.deepcopy(base), groups)
    data = DatasetBatches(task_datasets(recipe, task, 100, 0, suite_config), action_repr=base_record.action_repr,
                          horizon=base.horizon)
    cfg = TrainConfig(steps=total, lr=lr, seed=seed, warmup_steps=min(100, total // 10),
                      checkpoint_every=min(checkpoints))
    owner = get_suite("tabletop")
    record = {"task": task, "negative_prompts": [TASKS[task].train_prompt], "action_repr": base_record.action_repr,
              "suite": "tabletop", "setup": owner.setup_record(owner.setup(setup))}
    rows, done, t0 = [], 0, time.time()
    for k in sorted(checkpoints):
        model = train(model, data, cfg, run_dir, anchor=anchor, param_groups=groups,
                      stop_after=k - done, progress=False)
        done = k
        results = evaluate_policy(model.eval(), record, EvalConfig(trials=trials, split="validation"))
        model.train()
        rows.append({"task": task, "recipe": recipe_name, "lr": lr, "steps": k, "setup": setup or "default",
                     "trials": trials, "seconds": round(time.time() - t0, 1),
                     "successes": {r.condition: r.successes for r in results},
                     "acted_on": {r.condition: r.acted_on for r in results}})
        print(json.dumps({k: v for k, v in rows[-1].items() if k != "acted_on"}), flush=True)
    atomic_write_json(rows_path, rows)
    return rows


def report(out: Path) -> None:
    """The trained prompt's successes per (recipe, lr, steps) × task, from every row under `out`."""
    table: dict[tuple, dict[str, int]] = {}
    trials = None
    for path in sorted(out.glob("*/T*.json")):
        for r in json.loads(path.read_text()):
            table.setdefault((r["recipe"], r["lr"], r["steps"]), {})[r["task"]] = r["successes"]["in_distribution"]
            trials = r["trials"]
    if not table:
        raise SystemExit(f"no calibration rows under {out}")
    tasks = sorted({t for row in table.values() for t in row})
    print(f"The trained prompt's successes of {trials} validation trials:\n")
    print(f"| recipe | lr | steps | {' | '.join(tasks)} | lowest | total |")
    print("|---|---|---|" + "---|" * (len(tasks) + 2))
    for (recipe, lr, steps), row in sorted(table.items(), key=lambda kv: (kv[0][0], -kv[0][1], kv[0][2])):
        cells = [str(row.get(t, "–")) for t in tasks]
        full = len(row) == len(tasks)
        print(f"| {recipe} | {lr:g} | {steps} | {' | '.join(cells)} | {min(row.values()) if full else '–'} | "
              f"{sum(row.values()) if full else '–'} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", nargs="+", default=list(TASKS))
    ap.add_argument("--checkpoints", nargs="+", type=int, default=[250, 500, 1000, 2000])
    ap.add_argument("--recipe", default="sft")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--lr", type=float, default=POSTTRAIN_LR)
    ap.add_argument("--base", type=Path, default=GENERALIST)
    ap.add_argument("--setup", default=None, help="the suite's set-up the demos come from and the trials run in")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("runs/calibrate"))
    ap.add_argument("--report", action="store_true", help="print the table of the rows under --out and stop")
    args = ap.parse_args()
    if args.report:
        report(args.out)
        return
    unknown = [t for t in args.tasks if t not in TASKS]
    if unknown or not args.lr > 0 or min(args.checkpoints) <= 0:
        raise SystemExit(f"--tasks from {list(TASKS)}, --lr > 0 and --checkpoints > 0 (got {unknown}, {args.lr}, "
                         f"{args.checkpoints})")
    get_suite("tabletop").setup(args.setup)  # an unknown set-up fails here, before any training
    get_recipe(args.recipe)
    torch.set_num_threads(args.threads)
    out = args.out / f"{args.recipe}-lr{args.lr:g}"
    out.mkdir(parents=True, exist_ok=True)
    for task in args.tasks:
        calibrate_task(task, args.recipe, args.base, args.setup, args.lr, args.checkpoints, args.trials, out)


if __name__ == "__main__":
    main()
