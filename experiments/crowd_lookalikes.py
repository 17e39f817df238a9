"""Are `delock generalize`'s distractor cells look-alike cells in a crowd?

A distractor cell's scene holds the instructed object and 1 … 4 others drawn at random from the
vocabulary, so the more there are, the likelier one of them shares the target's kind (another
colour) or its colour (another kind): the look-alikes of the colour and kind cells. For each
distractor cell, the same scenes, seeds and sampler as `delock generalize` (so the successes equal
its), this splits the trials by what stands beside the target: a distractor of the same kind, one
of the same colour (and no same kind), or neither; and by the distance to the nearest distractor.
If the misses gather where a look-alike stands, the crowd adds nothing of its own.

    python experiments/crowd_lookalikes.py --checkpoint runs/v7zl-stage2/model --split validation --trials 100

Used by docs/model_card.md, "Read at 100 trials".
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from delock.evaluate import EvalConfig
from delock.generalize import checkpoint_policy, evaluate_cells
from delock.suites.tabletop.generalize import cell_scene, cells, scene_rng

NEAR = 0.4  # table units: closer than this the nearest distractor counts as "near" (a token cell: 0.25)


def company(scene) -> tuple[str, float]:
    """What stands beside the target (scene.goal.obj): "same kind", "same colour" or "neither",
    and the distance to the nearest other object."""
    goal = scene.objects[scene.goal.obj]
    others = [o for k, o in enumerate(scene.objects) if k != scene.goal.obj]
    if any(o.kind == goal.kind for o in others):
        kind = "same kind"
    elif goal.colour is not None and any(o.colour == goal.colour for o in others):
        kind = "same colour"
    else:
        kind = "neither"
    near = min(float(np.linalg.norm(np.subtract(o.pos, goal.pos))) for o in others)
    return kind, near


def share(ok: np.ndarray, mask: np.ndarray) -> str:
    """Successes / trials among the trials `mask` selects."""
    return f"{int(ok[mask].sum())}/{int(mask.sum())}" if mask.any() else "–"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", default=None, help="default: the shipped generalist")
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--split", default="validation")
    args = ap.parse_args()
    torch.set_num_threads(1)
    crowd = cells(("distractors",))
    cfg = EvalConfig(trials=args.trials, split=args.split)
    policy, suite = checkpoint_policy(Path(args.checkpoint) if args.checkpoint else None, cfg)
    results = evaluate_cells(policy, crowd, args.trials, suite, cfg, split=args.split)
    groups = ("same kind", "same colour", "neither")
    print(f"checkpoint {args.checkpoint or 'shipped'}, {args.trials} {args.split} trials per cell; "
          f"successes / trials by what stands beside the target, and by the nearest distractor's distance\n")
    print("| cell | all | " + " | ".join(groups) + f" | nearest < {NEAR} | nearest ≥ {NEAR} |")
    print("|---|---|" + "---|" * (len(groups) + 2))
    for res in results:
        seen = [company(cell_scene(res.cell, scene_rng(res.cell, t, args.split))) for t in range(args.trials)]
        ok = np.asarray(res.per_trial)
        kinds = np.asarray([k for k, _ in seen])
        near = np.asarray([d for _, d in seen]) < NEAR
        row = [share(ok, kinds == g) for g in groups] + [share(ok, near), share(ok, ~near)]
        print(f"| `{res.cell.name}` | {res.successes}/{res.trials} | " + " | ".join(row) + " |", flush=True)


if __name__ == "__main__":
    main()
