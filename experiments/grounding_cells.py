"""Does the prefix know which object the words name, in `delock generalize`'s cells?

For each cell of the chosen attributes, the first frame of `--trials` validation scenes: the
grounding head's predicted position of the thing to grasp (`TinyVLA.ground`), and whether it lies
nearer the instructed object than the look-alike. A cell whose rollouts fail while the head
points at the right object fails in acting; one where the head points at the look-alike (or
half-way) fails in reading the scene. Kind cells are also summed by pair type: colourable (C)
or food/moka pot (F), instructed first ("CF": a cup named beside a carrot).

    python experiments/grounding_cells.py --checkpoint runs/v7e-stage2/model
    python experiments/grounding_cells.py --checkpoint src/delock/assets/generalist --attributes colour kind
    python experiments/grounding_cells.py --checkpoint runs/v7p-stage2/model --pointer

`--pointer` adds the action expert's pointing head (the first cross-attention head of every
block, `TinyVLA.pointing_loss`; trained to point only with `delock pretrain --pointing-weight`) at
the first Euler step of the first chunk: its attention mass on the instructed object's image
cells and on the nearest other object's, mean over blocks and action tokens, and the share of
scenes where the first is larger (scenes where both share a cell left out).

Used by docs/model_card.md, "Contrast scenes in pre-training" and "Look-alikes".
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


def pointer_mass(model: TinyVLA, scenes, suite: SuiteConfig) -> np.ndarray:
    """Per scene (n, 2): the pointing head's attention mass on the thing to grasp's cells and on
    the nearest other object's cells (NaN where there is none, or where both share every cell)."""
    env = TabletopEnv("pretrain", len(scenes), suite)
    obs = observation_from_numpy(env.reset_to(scenes))
    goal_places = {c: torch.from_numpy(g) for c, g in env.goal_places().items()}
    points = env.object_points()
    out = np.full((len(scenes), 2), np.nan)
    with torch.no_grad():
        features = model.encode_images(obs)
        prefix = model.build_prefix(features, [s.prompt for s in scenes], obs.state)
        pointer: list[torch.Tensor] = []
        noise = torch.randn(len(scenes), model.horizon, model.action_dim, generator=torch.Generator().manual_seed(0))
        model.velocity(prefix, noise, 1.0, pointer)
        probs = torch.stack(pointer).mean(dim=(0, 2))  # (n, prefix length)
        goal = model.pointing_cells(goal_places, features.mask)
        for i, s in enumerate(scenes):
            if s.goal.kind == "open" or len(s.objects) < 2:
                continue
            centre = np.asarray(s.objects[s.goal.obj].pos)
            other = min((k for k in range(len(s.objects)) if k != s.goal.obj),
                        key=lambda k: float(np.linalg.norm(np.asarray(s.objects[k].pos) - centre)))
            places = {c: torch.from_numpy(p[i:i + 1, other, :2].copy()) for c, p in points.items()}
            look = model.pointing_cells(places, features.mask[i:i + 1])[0]
            if torch.equal(look, goal[i]):
                continue
            out[i] = [float(probs[i][goal[i] & ~look].sum()), float(probs[i][look & ~goal[i]].sum())]
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--attributes", nargs="*", default=["kind", "colour"], choices=["kind", "colour", "side", "height", "label", "distractors"])
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--pointer", action="store_true", help="also the action expert's pointing head (see above)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    model = TinyVLA.from_pretrained(args.checkpoint).eval()
    suite = SuiteConfig(action_repr="absolute")
    by_group: dict[str, list[float]] = defaultdict(list)
    pointed: dict[str, list[np.ndarray]] = defaultdict(list)
    if args.pointer:
        print("| cell | head nearer the instructed object | pointer mass: instructed / look-alike | pointer favours the instructed |")
        print("|---|---|---|---|")
    else:
        print("| cell | head nearer the instructed object |\n|---|---|")
    for cell in cells(tuple(args.attributes)):
        if cell.attribute == "side" and cell.group.endswith("/plates"):
            continue  # the plates carry the values: the object to grasp is the same one
        scenes = [cell_scene(cell, scene_rng(cell, t, "validation")) for t in range(args.trials)]
        rate = float(nearer_target(model, scenes, suite).mean())
        group = cell.attribute
        if cell.attribute == "kind":
            group += ":" + "".join("C" if KINDS[k].colourable else "F" for k in (cell.instructed, cell.other))
        by_group[group].append(rate)
        if not args.pointer:
            print(f"| {cell.name} | {rate:.2f} |")
            continue
        mass = pointer_mass(model, scenes, suite)
        mass = mass[~np.isnan(mass[:, 0])]
        pointed[group].append(mass)
        if len(mass):
            print(f"| {cell.name} | {rate:.2f} | {mass[:, 0].mean():.2f} / {mass[:, 1].mean():.2f} | "
                  f"{(mass[:, 0] > mass[:, 1]).mean():.2f} |", flush=True)
        else:
            print(f"| {cell.name} | {rate:.2f} | – | – |", flush=True)
    print("\n| group | cells | mean | cells ≥ 0.85 |\n|---|---|---|---|")
    for group, rates in sorted(by_group.items()):
        print(f"| {group} | {len(rates)} | {np.mean(rates):.2f} | {sum(r >= 0.85 for r in rates)} |")
    if args.pointer:
        print("\n| group | scenes | pointer mass: instructed / look-alike | pointer favours the instructed |\n|---|---|---|---|")
        for group, parts in sorted(pointed.items()):
            mass = np.concatenate(parts)
            if len(mass):
                print(f"| {group} | {len(mass)} | {mass[:, 0].mean():.2f} / {mass[:, 1].mean():.2f} | "
                      f"{(mass[:, 0] > mass[:, 1]).mean():.2f} |")


if __name__ == "__main__":
    main()
