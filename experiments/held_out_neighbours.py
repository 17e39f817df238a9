"""What pre-training shows next to a held-out relation × kind: scenes with two of the kind that a
side word picks one of, counted by the side instructed.

A held-out composition (`generalize.HELD_OUT`, e.g. "put left banana …") is never instructed, but
a scene recorded under two instructions (left and right) may lose only the held-out one: with
`--hold-out` alone the scene is drawn again for that instruction and kept for the other, so two
bananas appear only when the right one is meant. `--hold-out-scenes` draws the whole scene again.
This counts, over the first `--scenes` scene seeds of a pre-training's draws (both instructions of
each), the scenes that hold two objects of a held-out side composition's kind and name one of them
with a side word, by side; `--controls` kinds (held out nowhere) alongside.

    python experiments/held_out_neighbours.py --scenes 20000 --contrast 0.7 --mix lookalike_pairs_labels \
        --out docs/results/two-bananas/neighbours.json

Used by docs/model_card.md, "Two bananas" (docs/results/two-bananas/).
"""

from __future__ import annotations

import argparse
import re
from collections import Counter
from pathlib import Path

from delock.checkpoint import atomic_write_json
from delock.suites.tabletop.env import _seed_rng
from delock.suites.tabletop.generalize import HELD_OUT
from delock.suites.tabletop.pretrain import broad_mix, pretrain_scene
from delock.suites.tabletop.world import KINDS


def side_kinds() -> list[str]:
    """The kinds of the held-out side compositions among two objects ("banana/objects")."""
    return sorted({group.split("/")[0] for attribute, group, _ in HELD_OUT
                   if attribute == "side" and group.endswith("/objects")})


def count(scenes: int, task_mix: float, contrast: float, mix: str, scene_variants: int,
          controls: tuple[str, ...] = ()) -> dict:
    kinds = side_kinds()
    if not kinds:
        raise ValueError("generalize.HELD_OUT declares no side composition among two objects")
    kinds += [k for k in controls if k not in kinds]
    counts: Counter = Counter()
    for seed in range(scenes):
        for variant in (0, 1):
            scene = pretrain_scene(_seed_rng(seed), task_mix, variant, contrast, hold_out=True, mix=broad_mix(mix),
                                   scene_variants=scene_variants)
            for kind in kinds:
                named = re.search(rf"\b(left|right) {kind}\b", scene.prompt)
                if named and sum(o.kind == kind for o in scene.objects) == 2:
                    counts[f"{kind}: {named.group(1)}"] += 1
    return {key: counts.get(key, 0) for key in (f"{k}: {s}" for k in kinds for s in ("left", "right"))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", type=int, default=20000)
    ap.add_argument("--task-mix", type=float, default=0.5, help="the suite's pretrain_task_mix")
    ap.add_argument("--contrast", type=float, default=0.7, help="--contrast-share of the stage read")
    ap.add_argument("--mix", default="lookalike_pairs_labels", help="--broad-mix of the stage read")
    ap.add_argument("--controls", nargs="*", default=["apple"], help="kinds counted alongside, held out nowhere")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    if args.scenes < 1:
        raise SystemExit("--scenes must be >= 1")
    unknown = [k for k in args.controls if k not in KINDS]
    if unknown:
        raise SystemExit(f"unknown kinds {unknown}; choose from {sorted(KINDS)}")
    broad_mix(args.mix)  # an unknown mix fails here, before any draw
    controls = tuple(args.controls)
    rows = {"--hold-out": count(args.scenes, args.task_mix, args.contrast, args.mix, 0, controls),
            "--hold-out --hold-out-scenes": count(args.scenes, args.task_mix, args.contrast, args.mix, 2, controls)}
    print(f"{args.scenes} scene seeds x 2 instructions, contrast share {args.contrast}, mix {args.mix}")
    print("| data | " + " | ".join(next(iter(rows.values()))) + " |")
    print("|---|" + "---|" * len(next(iter(rows.values()))))
    for name, row in rows.items():
        print(f"| {name} | " + " | ".join(str(v) for v in row.values()) + " |")
    if args.out:
        atomic_write_json(args.out, {"scenes": args.scenes, "task_mix": args.task_mix, "contrast": args.contrast,
                                     "mix": args.mix, "controls": controls, "counts": rows})


if __name__ == "__main__":
    main()
