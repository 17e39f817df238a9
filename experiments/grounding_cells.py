"""Does the prefix know which object the words name, in `delock generalize`'s cells?

For each cell of the chosen attributes, the first frame of `--trials` validation scenes: the
grounding head's predicted position of the thing to grasp (`TinyVLA.ground`), and whether it lies
nearer the instructed object than the look-alike. A cell whose rollouts fail while the head
points at the right object fails in acting; one where the head points at the look-alike (or
half-way) fails in reading the scene. Kind cells are also summed by pair type: colourable (C)
or food/moka pot (F), instructed first ("CF": a cup named beside a carrot).

    python experiments/grounding_cells.py --checkpoint runs/v7e-stage2/model
    python experiments/grounding_cells.py --checkpoint src/delock/assets/generalist --attributes colour kind

Used by docs/model_card.md, "Contrast scenes in pre-training".
"""

from __future__ import annotations

import argparse
from collections import defaultdict

import numpy as np
import torch

from delock.backends.tiny import TinyVLA
from delock.batches import observation_from_numpy
from delock.suites.tabletop import SuiteConfig
from delock.suites.tabletop.env import TabletopEnv
from delock.suites.tabletop.generalize import cell_scene, cells, scene_rng
from delock.suites.tabletop.world import KINDS


def nearer_target(model: TinyVLA, scenes, suite: SuiteConfig) -> np.ndarray:
    """Per scene: is the head's predicted point of the thing to grasp (an object; a door's knob)
    nearer the goal's than any other candidate's?"""
    env = TabletopEnv("pretrain", len(scenes), suite)
    obs = observation_from_numpy(env.reset_to(scenes))
    knobs = env.handle_pos()
    with torch.no_grad():
        tokens, mask, _ = model.prefix_tokens(model.encode_images(obs), [s.prompt for s in scenes], obs.state)
        where = model.ground(tokens, mask)[:, :2].numpy()
    out = []
    for i, (s, p) in enumerate(zip(scenes, where)):
        if s.goal.kind == "open":
            points, goal = [knobs[i, k] for k in range(len(s.doors))], s.goal.target
        else:
            points, goal = [np.asarray(o.pos) for o in s.objects], s.goal.obj
        dist = [np.linalg.norm(q - p) for q in points]
        out.append(dist[goal] < min(d for k, d in enumerate(dist) if k != goal))
    return np.array(out)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--attributes", nargs="*", default=["kind", "colour"], choices=["kind", "colour", "side", "height", "label", "distractors"])
    ap.add_argument("--trials", type=int, default=20)
    args = ap.parse_args()
    torch.set_num_threads(1)
    model = TinyVLA.from_pretrained(args.checkpoint).eval()
    suite = SuiteConfig(action_repr="absolute")
    by_group: dict[str, list[float]] = defaultdict(list)
    print("| cell | head nearer the instructed object |\n|---|---|")
    for cell in cells(tuple(args.attributes)):
        if cell.attribute == "side" and cell.group.endswith("/plates"):
            continue  # the plates carry the values: the object to grasp is the same one
        scenes = [cell_scene(cell, scene_rng(cell, t, "validation")) for t in range(args.trials)]
        rate = float(nearer_target(model, scenes, suite).mean())
        print(f"| {cell.name} | {rate:.2f} |")
        group = cell.attribute
        if cell.attribute == "kind":
            group += ":" + "".join("C" if KINDS[k].colourable else "F" for k in (cell.instructed, cell.other))
        by_group[group].append(rate)
    print("\n| group | cells | mean | cells ≥ 0.85 |\n|---|---|---|---|")
    for group, rates in sorted(by_group.items()):
        print(f"| {group} | {len(rates)} | {np.mean(rates):.2f} | {sum(r >= 0.85 for r in rates)} |")


if __name__ == "__main__":
    main()
