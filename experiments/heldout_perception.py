"""Does the encoder see a held-out kind × colour as its kind and its colour? The heads on the first frame.

For `delock generalize`'s colour cells of the colourable kinds (validation scenes), the kind
head's probability (`vision.kind_head`, sigmoid) that the instructed object's kind stands in the
third-person token cell of its centre, split into held-out compositions (a green ball, a purple
bowl, an orange cup: kinds pre-training never showed in that colour) and the rest; with a colour
head, its probability of the object's colour there likewise; with the word gate, also the gate's
match of the prompt's colour word and kind word on that cell, and of the colour word on the cell
of the scene's twin (the object of the same kind in the other colour: what the word must not match).
It also prints, for each held-out composition, the kinds (and colours) the heads read there most. A
held-out object the head does not call its kind is lost before any word is read: a policy that
needs the kind word (a crowd with a same-coloured other kind) then cannot find it.

    python experiments/heldout_perception.py --checkpoints runs/v7zr-stage2/model runs/v7zz-stage2/model --out perception.json

Used by docs/model_card.md, "A deeper prefix, weight averages and a word gate", "The luminance
kind loss from the start", "Colour without shape" and "Colour by construction".
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from delock.backends.tiny import TinyVLA
from delock.batches import observation_from_numpy
from delock.checkpoint import atomic_write_json
from delock.suites.tabletop import SuiteConfig
from delock.suites.tabletop.env import TabletopEnv
from delock.suites.tabletop.generalize import HELD_OUT, cell_scene, cells, scene_rng
from delock.suites.tabletop.world import COLOURS, KIND_CLASSES


def token_cell(point: np.ndarray, grid: int) -> int:
    """The index of the third-person token whose cell holds a (row, col) point given as fractions."""
    return min(int(point[0] * grid), grid - 1) * grid + min(int(point[1] * grid), grid - 1)


def read_cell(model: TinyVLA, cell, trials: int, split: str, suite: SuiteConfig) -> dict:
    scenes = [cell_scene(cell, scene_rng(cell, t, split)) for t in range(trials)]
    env = TabletopEnv("pretrain", len(scenes), suite)
    obs = observation_from_numpy(env.reset_to(scenes))
    points = env.object_points()["third_person"]
    with torch.no_grad():
        features = model.encode_images(obs)
        tokens = features.tokens
        kinds = torch.sigmoid(model.vision.kind_head(tokens)).numpy()
        colours = torch.sigmoid(model.vision.colour_head(tokens)).numpy() if model.cfg.object_colours else None
        gate = None
        if model.cfg.word_gate:
            ids = model.tokenizer([s.prompt for s in scenes])[0]
            gate = torch.sigmoid(model.gate_logits(features, ids)).numpy()
            ids = ids.tolist()
    kind_p, reads, colour_p, colour_reads, colour_match, kind_match, colour_other = [], [], [], [], [], [], []
    for i, s in enumerate(scenes):
        target = s.objects[s.goal.obj]
        at = token_cell(points[i, s.goal.obj], model.cfg.grid)
        kind_p.append(float(kinds[i, at, KIND_CLASSES.index(target.kind)]))
        reads.append(kinds[i, at])
        if colours is not None:
            colour_p.append(float(colours[i, at, COLOURS.index(target.colour)]))
            colour_reads.append(colours[i, at])
        if gate is not None:
            words = model.tokenizer.index
            colour_match.append(float(gate[i, ids[i].index(words[target.colour]), at]))
            kind_match.append(float(gate[i, ids[i].index(words[target.kind]), at]))
            # the instructed colour word on the cell's look-alike: the object of the same kind in the other colour
            twin = next(k for k, o in enumerate(s.objects) if k != s.goal.obj and o.kind == target.kind)
            colour_other.append(float(gate[i, ids[i].index(words[target.colour]), token_cell(points[i, twin], model.cfg.grid)]))
    out = {"kind_p": float(np.mean(kind_p)), "reads": np.mean(reads, 0).tolist()}
    if colours is not None:
        out |= {"colour_p": float(np.mean(colour_p)), "colour_reads": np.mean(colour_reads, 0).tolist()}
    if gate is not None:
        out |= {"gate_colour": float(np.mean(colour_match)), "gate_kind": float(np.mean(kind_match)),
                "gate_colour_on_twin": float(np.mean(colour_other))}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoints", nargs="+", required=True)
    ap.add_argument("--trials", type=int, default=40)
    ap.add_argument("--split", default="validation")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    if args.trials < 1:
        raise SystemExit("--trials must be >= 1")
    torch.set_num_threads(1)
    chosen = [c for c in cells(("colour",)) if c.group in ("ball", "bowl", "cup", "mug", "block")]
    held = {(g, v) for a, g, v in HELD_OUT if a == "colour"}
    suite, report = SuiteConfig(), {}
    print(f"{args.trials} {args.split} scenes per colour cell; the heads on the instructed object's token\n")
    print("| checkpoint | held-out: p(its kind) | seen: p(its kind) | held-out: p(its colour) | seen: p(its colour) "
          "| held-out: gate colour / kind word / colour word on the twin | seen: the same |")
    print("|---|---|---|---|---|---|---|")
    for path in args.checkpoints:
        model = TinyVLA.from_pretrained(path).eval()
        if not model.cfg.object_kinds:
            raise SystemExit(f"{path} has no kind head")
        per = {c.name: read_cell(model, c, args.trials, args.split, suite) for c in chosen}
        split = {"held": [n for n, c in zip(per, chosen) if (c.group, c.instructed) in held],
                 "seen": [n for n, c in zip(per, chosen) if (c.group, c.instructed) not in held]}
        mean = {k: {f: float(np.mean([per[n][f] for n in v])) for f in per[v[0]] if not f.endswith("reads")}
                for k, v in split.items()}
        gate = {k: f"{m['gate_colour']:.2f} / {m['gate_kind']:.2f} / {m['gate_colour_on_twin']:.2f}" if "gate_kind" in m
                else "–" for k, m in mean.items()}
        colour = {k: f"{m['colour_p']:.2f}" if "colour_p" in m else "–" for k, m in mean.items()}
        print(f"| {path} | {mean['held']['kind_p']:.2f} | {mean['seen']['kind_p']:.2f} | {colour['held']} | {colour['seen']} "
              f"| {gate['held']} | {gate['seen']} |")
        tops, colour_tops = {}, {}
        for g, v in sorted(held):
            ours = [per[c.name] for c in chosen if (c.group, c.instructed) == (g, v)]
            reads = np.mean([r["reads"] for r in ours], 0)
            tops[f"{v} {g}"] = [(KIND_CLASSES[k], round(float(reads[k]), 2)) for k in np.argsort(-reads)[:3]]
            if "colour_reads" in ours[0]:
                reads = np.mean([r["colour_reads"] for r in ours], 0)
                colour_tops[f"{v} {g}"] = [(COLOURS[k], round(float(reads[k]), 2)) for k in np.argsort(-reads)[:3]]
        print("  read as: " + "; ".join(f"{k}: {', '.join(f'{n} {p}' for n, p in t)}" for k, t in tops.items()))
        if colour_tops:
            print("  colour read as: " + "; ".join(f"{k}: {', '.join(f'{n} {p}' for n, p in t)}" for k, t in colour_tops.items()))
        report[path] = {"mean": mean, "held_out_read_as": tops, "held_out_colour_read_as": colour_tops,
                        "cells": {n: {k: v for k, v in r.items() if not k.endswith("reads")} for n, r in per.items()}}
    if args.out:
        atomic_write_json(args.out, {"trials": args.trials, "split": args.split, "checkpoints": report})


if __name__ == "__main__":
    main()
