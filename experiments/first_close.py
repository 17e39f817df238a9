"""Where a checkpoint's first chunk plans to close, on `delock generalize`'s scenes: toward the
look-alike, or scattered?

For each cell, the same scenes, seeds and sampler as `delock generalize` (so the successes equal
its); the chunk planned from each trial's first frame is read at its first close and the planned
point's offset from the instructed object's centre is split along the axis from that object to
the nearest other object (`toward`: positive = toward the look-alike) and across it (`across`),
table units, default set-up, absolute actions. A chunk that would average the two objects'
places shows a positive mean `toward` and a small `across`; a chunk that lands imprecisely
without regard to the look-alike shows both near 0 with like spreads.

    python experiments/first_close.py --checkpoint runs/v7l-stage2/model \
        --below docs/results/generalize-v7l-val/generalize.json --split validation
    python experiments/first_close.py --cells "kind:same colour:ball>bowl" "colour:mug:red>green"

`--below` takes the report's cells under its bar and as many control cells that scored 30 of 30
in it (the first ones in the report's order), so both are read with the same checkpoint.
Used by docs/model_card.md, "Look-alikes" and "Colour by construction".
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from delock.evaluate import EvalConfig
from delock.generalize import checkpoint_policy, evaluate_cells, under_the_bar
from delock.run import checkpoint_record
from delock.suites.tabletop.generalize import cells


def first_close_offsets(policy, suite, cell, trials: int, split: str, cfg: EvalConfig) -> tuple[int, np.ndarray]:
    """(successes, (n, 2) array of [toward, across] for the trials whose first chunk closes)."""
    first: dict[str, np.ndarray] = {}
    envs = []

    def recording(obs, prompts, step):
        chunk = policy(obs, prompts, step)
        if step == 0:
            first["chunk"] = np.asarray(chunk).copy()
        return chunk

    def observer(env, live):
        if not envs:
            envs.append(env)

    result = evaluate_cells(recording, [cell], trials, suite, cfg, split=split, observer=observer)[0]
    env, chunk = envs[0], first["chunk"]
    rows = []
    for i in range(trials):
        objects = env.scenes[i].objects
        goal = int(env.goal[i, 1])
        if goal < 0 or len(objects) < 2:
            continue
        closes = np.flatnonzero(chunk[i, :, 2] > 0)
        if not closes.size:
            continue
        centre = np.asarray(objects[goal].pos)
        others = [np.asarray(o.pos) for k, o in enumerate(objects) if k != goal]
        other = min(others, key=lambda p: float(np.linalg.norm(p - centre)))
        axis = (other - centre) / np.linalg.norm(other - centre)
        offset = chunk[i, closes[0], :2] - centre
        rows.append([offset @ axis, offset @ np.array([-axis[1], axis[0]])])
    return result.successes, np.asarray(rows).reshape(-1, 2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", default=None, help="default: the shipped generalist")
    ap.add_argument("--cells", nargs="+", default=None)
    ap.add_argument("--below", default=None, help="a generalize.json: its cells under its bar, and as many controls")
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--split", default="validation")
    args = ap.parse_args()
    torch.set_num_threads(1)
    by_name = {c.name: c for c in cells()}
    if args.below:
        report = json.loads(Path(args.below).read_text())
        under, controls = under_the_bar(report)
        names = [(n, "under") for n in under] + [(n, "control") for n in controls]
    elif args.cells:
        names = [(n, "") for n in args.cells]
    else:
        ap.error("give --cells or --below")
    unknown = [n for n, _ in names if n not in by_name]
    if unknown:
        ap.error(f"unknown cells {unknown}")
    if args.checkpoint and checkpoint_record(args.checkpoint).action_repr != "absolute":
        ap.error("absolute actions only: a delta chunk has no planned point to read")
    cfg = EvalConfig(trials=args.trials, split=args.split)
    policy, suite = checkpoint_policy(Path(args.checkpoint) if args.checkpoint else None, cfg)
    print(f"checkpoint {args.checkpoint or 'shipped'}, {args.trials} {args.split} trials per cell; the first chunk's "
          f"first close, from the instructed object's centre (table units)\n")
    print("| cell | group | success | closes in chunk 1 | distance median | toward look-alike: mean (sd) | across: mean (sd) |")
    print("|---|---|---|---|---|---|---|")
    pooled: dict[str, list[np.ndarray]] = {}
    for name, group in names:
        ok, off = first_close_offsets(policy, suite, by_name[name], args.trials, args.split, cfg)
        pooled.setdefault(group, []).append(off)
        if not len(off):
            print(f"| `{name}` | {group} | {ok}/{args.trials} | 0 | | | |")
            continue
        dist = np.linalg.norm(off, axis=1)
        print(f"| `{name}` | {group} | {ok}/{args.trials} | {len(off)} | {np.median(dist):.3f} | "
              f"{off[:, 0].mean():+.3f} ({off[:, 0].std():.3f}) | {off[:, 1].mean():+.3f} ({off[:, 1].std():.3f}) |", flush=True)
    for group, parts in pooled.items():
        off = np.concatenate(parts)
        if group and len(off):
            print(f"| all {group} cells | | | {len(off)} | {np.median(np.linalg.norm(off, axis=1)):.3f} | "
                  f"{off[:, 0].mean():+.3f} ({off[:, 0].std():.3f}) | {off[:, 1].mean():+.3f} ({off[:, 1].std():.3f}) |")


if __name__ == "__main__":
    main()
