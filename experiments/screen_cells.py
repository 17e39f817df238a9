"""A quick read of a candidate generalist where the full `delock generalize` read keeps failing.

The full read (330 cells × 100 trials) takes ten minutes on two cores; a candidate that does not
move its weakest cells is not worth it. This rolls out, at the suite's sampler, only: the four
distractor cells (split, as `crowd_lookalikes.py` does, by whether a same-coloured distractor of
another kind stands in the scene), every declared held-out composition (what every way of naming
colour with kind so far has cost), and the cells whose mean rate over the given reports lies under
`--under` (default: under 90% on the reports' mean); and, on the crowds with a same-coloured other
kind, how often the prefix's grounding head points nearer the target than any other object on the
first frame (`grounding_cells.nearer_target`: whether the words are read, before any acting). It
prints one table row per group and writes
the per-cell successes (and what each cell's trials acted on) as JSON, so that two candidates read
this way can be set side by side.

    python experiments/screen_cells.py --checkpoint runs/x/model --weak docs/results/generalize-v7zr-val100/generalize.json \\
        --split validation --trials 100 --out runs/x-screen.json

The scenes, seeds and sampler are `delock generalize`'s, so each cell's successes equal a full read's.
Used by docs/model_card.md, "Screening stage-2 changes by fine-tuning".
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from delock.backends.tiny import TinyVLA
from delock.backends.tiny.generalist import GENERALIST
from delock.checkpoint import atomic_write_json
from delock.evaluate import EvalConfig
from delock.generalize import checkpoint_policy, evaluate_cells
from delock.suites.tabletop.generalize import ATTRIBUTES, cell_scene, cells, scene_rng
from grounding_cells import nearer_target  # experiments/, beside this script


def weak_cells(reports: list[Path], under: float) -> list[str]:
    """The cells whose mean rate over `reports` lies under `under`, in the first report's order."""
    rates: dict[str, list[float]] = {}
    for path in reports:
        for c in json.loads(path.read_text())["cells"]:
            rates.setdefault(c["cell"], []).append(c["rate"])
    return [name for name, r in rates.items() if len(r) == len(reports) and float(np.mean(r)) < under]


def lookalike_in_crowd(scene) -> bool:
    """Whether a distractor of another kind and the target's colour stands in the scene."""
    goal = scene.objects[scene.goal.obj]
    return goal.colour is not None and any(
        o.colour == goal.colour and o.kind != goal.kind for k, o in enumerate(scene.objects) if k != scene.goal.obj)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", default=None, help="default: the shipped generalist")
    ap.add_argument("--weak", type=Path, nargs="*", default=[], help="generalize.json reports whose weak cells join")
    ap.add_argument("--under", type=float, default=0.9)
    ap.add_argument("--split", default="validation")
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None, help="per-cell successes as JSON")
    args = ap.parse_args()
    if args.trials < 1:
        raise SystemExit("--trials must be >= 1")
    missing = [str(p) for p in args.weak if not p.is_file()]
    if missing:
        raise SystemExit(f"no such report: {', '.join(missing)}")
    torch.set_num_threads(args.threads)
    by_name = {c.name: c for c in cells(ATTRIBUTES)}
    groups = {"distractors": [c for c in by_name.values() if c.attribute == "distractors"],
              "held out": [c for c in by_name.values() if c.held_out]}
    taken = {c.name for g in groups.values() for c in g}
    groups["weak"] = [by_name[n] for n in weak_cells(args.weak, args.under) if n not in taken]
    chosen = [c for g in groups.values() for c in g]
    cfg = EvalConfig(trials=args.trials, split=args.split)
    policy, suite = checkpoint_policy(Path(args.checkpoint) if args.checkpoint else None, cfg)
    results = {r.cell.name: r for r in evaluate_cells(policy, chosen, args.trials, suite, cfg, split=args.split)}

    crowd_ok = crowd_n = head_ok = plain_head_ok = plain_n = 0
    model = TinyVLA.from_pretrained(args.checkpoint or GENERALIST).eval()
    grounded = model.cfg.grounding_dim > 0
    for c in groups["distractors"]:
        ok = results[c.name].per_trial
        scenes = [cell_scene(c, scene_rng(c, t, args.split)) for t in range(args.trials)]
        look = [lookalike_in_crowd(s) for s in scenes]
        crowd_ok += sum(o for o, m in zip(ok, look) if m)
        crowd_n += sum(look)
        if grounded:
            with torch.no_grad():
                near = nearer_target(model, scenes, suite)
            head_ok += int(near[np.asarray(look)].sum())
            plain_head_ok += int(near[~np.asarray(look)].sum())
            plain_n += len(look) - sum(look)
    print(f"checkpoint {args.checkpoint or 'shipped'}, {args.trials} {args.split} trials per cell, the suite's sampler\n")
    print("| group | cells | at ≥ 85% | successes |")
    print("|---|---|---|---|")
    for name, group in groups.items():
        if group:
            rs = [results[c.name] for c in group]
            print(f"| {name} | {len(rs)} | {sum(r.rate >= 0.85 for r in rs)} | "
                  f"{sum(r.successes for r in rs)} / {sum(r.trials for r in rs)} |")
    print(f"| crowd, a same-coloured other kind beside the target | – | – | {crowd_ok} / {crowd_n} |")
    if grounded:
        print(f"| the same crowds: grounding head nearer the target (first frame) | – | – | {head_ok} / {crowd_n} |")
        print(f"| crowds without one: grounding head nearer the target | – | – | {plain_head_ok} / {plain_n} |")
    print("\n" + ", ".join(f"{n} {r.successes}" for n, r in results.items()))
    if args.out:
        atomic_write_json(args.out, {"checkpoint": args.checkpoint, "split": args.split, "trials": args.trials,
                                     "groups": {k: [c.name for c in v] for k, v in groups.items()},
                                     "crowd_lookalike": [crowd_ok, crowd_n],
                                     "crowd_lookalike_head": [head_ok, crowd_n] if grounded else None,
                                     "crowd_plain_head": [plain_head_ok, plain_n] if grounded else None,
                                     "successes": {n: r.successes for n, r in results.items()},
                                     "acted_on": {n: r.acted_on for n, r in results.items()}})


if __name__ == "__main__":
    main()
