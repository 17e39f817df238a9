"""Calibrate the post-training step count: plain SFT must reach >= 90% on the trained prompt.

Post-trains `sft` on each task once, evaluating on validation seeds after each checkpoint
(the LR is constant after warm-up, so the model at step k is the k-step model), and prints
trained-prompt and novel-prompt success per step count.

    python experiments/calibrate_posttrain.py --tasks T2 T6 T7 --checkpoints 250 500 1000 2000
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from pathlib import Path

import torch

from delock.evaluate import EvalConfig, evaluate_policy
from delock.backends.tiny.generalist import GENERALIST
from delock.posttrain import load_policy, task_datasets
from delock.run import checkpoint_record
from delock.backends.tiny.backend import tiny_param_groups
from delock.recipes import get_recipe, prepare
from delock.suites.spec import TASKS
from delock.suites.tabletop import SuiteConfig
from delock.batches import DatasetBatches
from delock.train import TrainConfig, train


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tasks", nargs="+", default=["T2", "T6", "T7"])
    ap.add_argument("--checkpoints", nargs="+", type=int, default=[250, 500, 1000, 2000])
    ap.add_argument("--recipe", default="sft")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--base", type=Path, default=GENERALIST)
    ap.add_argument("--out", type=Path, default=Path("runs/calibrate"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    base = load_policy(args.base)
    action_repr = checkpoint_record(args.base).action_repr
    suite = SuiteConfig(image_size=base.cfg.image_size, action_repr=action_repr)
    recipe = get_recipe(args.recipe)
    total = max(args.checkpoints)
    rows = []
    for task in args.tasks:
        model, anchor = prepare(recipe, copy.deepcopy(base), tiny_param_groups(base))
        data = DatasetBatches(task_datasets(recipe, task, 100, 0, suite), action_repr=action_repr)
        cfg = TrainConfig(steps=total, lr=args.lr, warmup_steps=min(100, total // 10), checkpoint_every=min(args.checkpoints))
        meta = {"task": task, "negative_prompts": [TASKS[task].train_prompt], "action_repr": action_repr}
        done = 0
        t0 = time.time()
        for k in sorted(args.checkpoints):
            model = train(model, data, cfg, args.out / f"{task}-{args.recipe}", anchor=anchor, stop_after=k - done,
                          progress=False)
            done = k
            res = evaluate_policy(model.eval(), meta, EvalConfig(trials=args.trials, split="validation"))
            model.train()
            row = {"task": task, "steps": k, "seconds": round(time.time() - t0, 1),
                   **{r.condition: f"{r.successes}/{r.trials}" for r in res},
                   "locked_in": {r.condition: r.locked_in for r in res if r.condition.startswith("novel")}}
            rows.append(row)
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
