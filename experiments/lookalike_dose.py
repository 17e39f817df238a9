"""How often a pre-training mix names a target by colour and kind beside a same-coloured other kind.

Draws `--scenes` contrast scenes of each mix (`generalize.contrast_scene`, with the recipe's
contrast focus) and counts those whose prompt names the target's colour and kind while another
kind in that colour stands in the scene: the one situation in which only the kind word beside a
colour word picks the target out.

    python experiments/lookalike_dose.py --mixes shapes lookalikes named_kinds

Used by docs/model_card.md, "Screening stage-2 changes by fine-tuning" (the same dose, another form).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from delock.suites.tabletop.generalize import contrast_scene, focus_weights
from delock.suites.tabletop.pretrain import broad_mix

FOCUS = [f"docs/results/generalize-{r}-val/generalize.json" for r in ("v7m", "v7mr", "v7o", "v7p", "v7q", "v7s")]


def named_beside_lookalike(scene) -> bool:
    if scene.goal.kind == "open" or not scene.objects:
        return False
    goal = scene.objects[scene.goal.obj]
    return (goal.colour is not None and scene.prompt.startswith(f"put {goal.colour} {goal.kind}")
            and any(o.colour == goal.colour and o.kind != goal.kind for o in scene.objects))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--mixes", nargs="+", default=["shapes", "lookalikes", "named_kinds"])
    ap.add_argument("--scenes", type=int, default=3000)
    ap.add_argument("--focus", nargs="*", default=FOCUS, help="generalize.json reports (the recipe's contrast focus)")
    ap.add_argument("--focus-share", type=float, default=0.5)
    args = ap.parse_args()
    focus = focus_weights(*(json.loads(Path(p).read_text()) for p in args.focus)) if args.focus else ()
    print("| mix | contrast scenes | named by colour and kind beside a same-coloured other kind |\n|---|---|---|")
    for name in args.mixes:
        mix, rng = broad_mix(name), np.random.default_rng(0)
        hits = sum(named_beside_lookalike(contrast_scene(
            rng, 0, mix.contrast_weights, focus, args.focus_share if focus else 0.0, mix.distractor_pairs,
            mix.kind_colour_share, mix.conjunction_share, mix.lookalike_share)) for _ in range(args.scenes))
        print(f"| {name} | {args.scenes} | {hits} ({hits / args.scenes:.1%}) |", flush=True)


if __name__ == "__main__":
    main()
