"""Where the gripper first closes in each trial of a `delock generalize` cell, successes and
failures apart: how far from the instructed object's anchor (its grasp point, what the grasp
radius is measured from), and in which direction on the table.

`first_close.py` reads the first chunk's plan; this reads what was executed: the end effector at
the first step whose gripper closes, offset from the instructed object's anchor in table units
(+x right, +y away from the robot, as every camera here is placed). A policy that lands on the
object's drawn pixels rather than its anchor shows a mean offset of the size of the gap between
the two (`--centroids` prints each kind's gap); one that skips the grasp on its way to the place
closes part of the way toward the fixture (`toward the fixture`: the median share of the line from
the object to the fixture, 0 at the object, 1 at the fixture).

    python experiments/executed_closes.py --checkpoint runs/v7gy-stage2/model \
        --cells "side:banana/objects:left>right" "side:apple/objects:left>right" "kind:same colour:banana>bowl"
    python experiments/executed_closes.py --centroids

Used by docs/model_card.md, "The banana's anchor" (docs/results/banana-anchor/).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from delock.evaluate import EvalConfig
from delock.generalize import checkpoint_policy, evaluate_cells
from delock.suites.tabletop.generalize import cells


def drawn_centroids(step: float = 0.002) -> dict[str, list[float]]:
    """Each kind's drawn pixels' centroid, from its anchor (table units), and whether the anchor
    itself is drawn."""
    from delock.suites.tabletop.shapes import object_shape
    from delock.suites.tabletop.world import ALL_KINDS

    u, v = np.meshgrid(np.arange(-0.35, 0.35, step), np.arange(-0.35, 0.35, step))
    out = {}
    for kind, spec in ALL_KINDS.items():
        shape = object_shape(kind, "red" if spec.colourable else None)
        drawn = shape(u, v) > 0
        out[kind] = [round(float(u[drawn].mean()), 3), round(float(v[drawn].mean()), 3),
                     bool(shape(np.zeros(1), np.zeros(1))[0] > 0)]
    return out


def first_closes(policy, suite, cell, trials: int, split: str, cfg: EvalConfig) -> tuple[int, list[tuple[bool, np.ndarray]]]:
    """(successes, [(success, offset of the first executed close from the goal's anchor)] for the
    trials whose gripper closed)."""
    seen: dict = {}

    def observer(env, live):
        if "env" not in seen:
            seen.update(env=env, closed=env.grip_closed.copy(), first={})
            return
        for i in np.flatnonzero(env.grip_closed & ~seen["closed"]):
            seen["first"].setdefault(int(i), env.ee[i].copy())
        seen["closed"] = env.grip_closed.copy()

    result = evaluate_cells(policy, [cell], trials, suite, cfg, split=split, observer=observer)[0]
    env, rows = seen["env"], []
    for i, ok in enumerate(result.per_trial):
        goal = int(env.goal[i, 1])
        if goal < 0 or i not in seen["first"]:
            continue
        centre, scene = np.asarray(env.scenes[i].objects[goal].pos), env.scenes[i]
        offset = seen["first"][i] - centre
        # how far along the line from the goal to the fixture it goes (0 the goal, 1 the fixture)
        to = np.asarray(scene.fixtures[0].pos) - centre if scene.fixtures else None
        along = float(offset @ to / (to @ to)) if to is not None and to @ to > 0 else float("nan")
        rows.append((bool(ok), offset, along))
    return result.successes, rows


def _summary(rows: list[tuple[np.ndarray, float]]) -> dict:
    if not rows:
        return {"n": 0}
    a, along = np.asarray([o for o, _ in rows]), np.asarray([t for _, t in rows])
    return {"n": len(a), "mean_dx": round(float(a[:, 0].mean()), 3), "mean_dy": round(float(a[:, 1].mean()), 3),
            "median_distance": round(float(np.median(np.linalg.norm(a, axis=1))), 3),
            "toward_fixture_median": round(float(np.nanmedian(along)), 3) if np.isfinite(along).any() else None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", default=None, help="default: the shipped generalist")
    ap.add_argument("--cells", nargs="+", default=None)
    ap.add_argument("--centroids", action="store_true", help="print each kind's drawn centroid and stop")
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--split", default="validation")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=None, help="a JSON of the table")
    args = ap.parse_args()
    if args.centroids:
        print("| kind | drawn centroid from the anchor, x | y | anchor drawn |\n|---|---|---|---|")
        for kind, (x, y, on) in drawn_centroids().items():
            print(f"| {kind} | {x:+.3f} | {y:+.3f} | {'yes' if on else 'no'} |")
        return
    if not args.cells:
        ap.error("give --cells or --centroids")
    by_name = {c.name: c for c in cells()}
    unknown = [n for n in args.cells if n not in by_name]
    if unknown:
        ap.error(f"unknown cells {unknown}")
    torch.set_num_threads(args.threads)
    cfg = EvalConfig(trials=args.trials, split=args.split)
    policy, suite = checkpoint_policy(Path(args.checkpoint) if args.checkpoint else None, cfg)
    print(f"checkpoint {args.checkpoint or 'shipped'}, {args.trials} {args.split} trials per cell; the first executed "
          f"close, from the instructed object's anchor (table units, +x right, +y away from the robot)\n")
    print("| cell | success | closes: successes (mean dx, dy; median distance) | failures |\n|---|---|---|---|")
    table = {}
    for name in args.cells:
        ok, rows = first_closes(policy, suite, by_name[name], args.trials, args.split, cfg)
        good, bad = _summary([(o, t) for s, o, t in rows if s]), _summary([(o, t) for s, o, t in rows if not s])
        table[name] = {"successes": ok, "trials": args.trials, "succeeded": good, "failed": bad}

        def cell_text(s):
            if not s["n"]:
                return "0"
            toward = "" if s["toward_fixture_median"] is None else f"; toward the fixture {s['toward_fixture_median']:+.2f}"
            return f"{s['n']} ({s['mean_dx']:+.3f}, {s['mean_dy']:+.3f}; {s['median_distance']:.3f}{toward})"
        print(f"| `{name}` | {ok}/{args.trials} | {cell_text(good)} | {cell_text(bad)} |", flush=True)
    if args.out:
        record = {"checkpoint": args.checkpoint, "split": args.split, "trials": args.trials, "cells": table,
                  "drawn_centroids": drawn_centroids()}
        Path(args.out).write_text(json.dumps(record, indent=1) + "\n")


if __name__ == "__main__":
    main()
