"""Do a checkpoint's misses on `delock generalize`'s pair cells come where the two objects stand
close together?

For each cell, the same scenes, seeds and sampler as `delock generalize` (so the successes equal
its); each trial's separation is the distance between the instructed object's centre and the
nearest other object's (table units, default set-up; a third-person token cell spans 0.25 of
them, a wrist one about 0.15). Success per separation bin, over the cells under the report's bar
and over as many cells the report has at 30 of 30 (controls). If the misses gather at small
separations, the two objects share image tokens (the encoder's resolution); if they spread
evenly, the separation is not what the policy lacks.

    python experiments/pair_separation.py --checkpoint runs/v7t-stage2/model \
        --below docs/results/generalize-v7t-val/generalize.json --split validation

Used by docs/model_card.md, "More scenes, a summed focus, recovery demos: v7t to v7x".
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from delock.evaluate import EvalConfig
from delock.generalize import checkpoint_policy, evaluate_cells, under_the_bar
from delock.suites.tabletop.generalize import cell_scene, cells, scene_rng

BINS = (0.0, 0.3, 0.4, 0.5, 0.7, np.inf)


def separations(cell, trials: int, split: str) -> np.ndarray:
    """Per trial: the instructed object's distance to the nearest other object (the scene alone decides it)."""
    out = []
    for t in range(trials):
        scene = cell_scene(cell, scene_rng(cell, t, split))
        goal = scene.goal.obj
        if goal < 0 or len(scene.objects) < 2:
            out.append(np.nan)
            continue
        centre = np.asarray(scene.objects[goal].pos)
        out.append(min(float(np.linalg.norm(np.asarray(o.pos) - centre))
                       for k, o in enumerate(scene.objects) if k != goal))
    return np.asarray(out)


def binned(sep: np.ndarray, ok: np.ndarray) -> list[str]:
    row = []
    for lo, hi in zip(BINS[:-1], BINS[1:]):
        inside = (sep >= lo) & (sep < hi)
        row.append(f"{int(ok[inside].sum())}/{int(inside.sum())}" if inside.any() else "–")
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", default=None, help="default: the shipped generalist")
    ap.add_argument("--below", required=True, help="a generalize.json: its cells under its bar, and as many controls")
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--split", default="validation")
    args = ap.parse_args()
    torch.set_num_threads(1)
    by_name = {c.name: c for c in cells()}
    report = json.loads(Path(args.below).read_text())
    # colour and kind: the attributes whose scenes are two objects and a fixture
    under, controls = under_the_bar(report, ("colour", "kind"))
    groups = {"under the bar": under, "30/30 controls": controls}
    cfg = EvalConfig(trials=args.trials, split=args.split)
    policy, suite = checkpoint_policy(Path(args.checkpoint) if args.checkpoint else None, cfg)
    edges = [f"{lo:.1f}–{hi:.1f}" if np.isfinite(hi) else f"≥ {lo:.1f}" for lo, hi in zip(BINS[:-1], BINS[1:])]
    print(f"checkpoint {args.checkpoint or 'shipped'}, {args.trials} {args.split} trials per cell; successes / "
          f"trials by the distance from the instructed object to the nearest other (table units)\n")
    print("| cell | " + " | ".join(edges) + " |")
    print("|---|" + "---|" * len(edges))
    for group, names in groups.items():
        if not names:
            continue
        results = evaluate_cells(policy, [by_name[n] for n in names], args.trials, suite, cfg, split=args.split)
        seps, oks = [], []
        for res in results:
            sep, ok = separations(res.cell, args.trials, args.split), np.asarray(res.per_trial)
            seps.append(sep)
            oks.append(ok)
            if group == "under the bar":
                print(f"| `{res.cell.name}` | " + " | ".join(binned(sep, ok)) + " |", flush=True)
        print(f"| **all {len(names)} cells {group}** | " + " | ".join(binned(np.concatenate(seps), np.concatenate(oks))) + " |",
              flush=True)


if __name__ == "__main__":
    main()
