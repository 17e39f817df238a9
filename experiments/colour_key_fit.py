"""Can the colour key tell orange from red and yellow? A fresh key fitted alone, and trained keys, on the palette.

The colour key (`ColourKey`, `TinyVLAConfig.colour_key`) reads pixels only, so its training can
be studied without the rest of the model: this script renders the first frames of pre-training
scenes drawn as stage 2 draws them (contrast share 0.7, held-out compositions redrawn, the
look-alike mix, the training range of set-ups; both cameras), fits a fresh key on them under
each loss variant with Adam at stage 2's rate, and reads every fitted key, and the keys of the
`--checkpoints` given, on the palette's colours: p(colour word) on each colour's base, dark and
light shade, on the foods that wear a colour (carrot, banana, apple), on the gripper and the table;
with `--setups`, also as a set-up's cameras see them (benchmark v2's deployment light).

Variants (`--variants`):
- "word": the colour rows of the word-cell loss as `TinyVLA.word_cell_loss` counts them with a
  key: only the colour words the prompt names, on the cells that hold an object's centre;
- "key": `TinyVLA.key_colour_loss`, every colour on the cells that hold a coloured thing;
- "both": the two summed (what `--key-colour-weight` adds to stage 2's word loss);
each at every `--gains` (`TinyVLAConfig.colour_key_gain`, the key's input gain).

    python experiments/colour_key_fit.py --checkpoints runs/v7gh-stage2/model --out key_fit.json
    python experiments/colour_key_fit.py --variants --checkpoints runs/v7gs-stage2/model   # read only
    python experiments/colour_key_fit.py --variants --setups default deployment --checkpoints runs/v7gs-stage2/model

Used by docs/model_card.md, "The key's own colour loss" (why stage 2 got `--key-colour-weight`
and `--colour-key-gain 8`).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from delock.backends.tiny import TinyVLA
from delock.backends.tiny.model import ColourKey, colour_targets, occupied_cells
from delock.checkpoint import atomic_write_json
from delock.suites.tabletop import SuiteConfig
from delock.suites.tabletop.env import TabletopEnv
from delock.suites.tabletop.palette import INDEX, RGB
from delock.suites.tabletop.setup import SETUPS, Setup
from delock.suites.tabletop.world import COLOURS

GRID = 8  # the model's token grid at 64 px with --stem-channels 16 48 --token-merge 2
READ = [*(f"{c}{s}" for c in COLOURS for s in ("", "_dark", "_light")), "carrot", "banana", "apple", "gripper", "table"]
VARIANTS = ("word", "key", "both")


def frames(scenes: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Both cameras' first frames of `scenes` pre-training scenes: images (2·scenes, 3, 64, 64) in
    [-1, 1], object points (2·scenes, M, 4), and which colour words each one's prompt names."""
    suite = SuiteConfig(pretrain_contrast=0.7, pretrain_hold_out=True, pretrain_mix="lookalike_pairs",
                        pretrain_setups="training")
    env = TabletopEnv("pretrain", scenes, suite)
    obs = env.reset(list(range(seed * 1_000_000, seed * 1_000_000 + scenes)))
    points = env.object_points()
    cams = ("third_person", "wrist")
    images = torch.cat([torch.from_numpy(np.ascontiguousarray(obs["images"][c])).permute(0, 3, 1, 2).float() / 127.5 - 1
                        for c in cams])
    named = torch.zeros(scenes, len(COLOURS))
    for i, scene in enumerate(env.scenes):
        for word in scene.prompt.split():
            if word in COLOURS:
                named[i, COLOURS.index(word)] = 1.0
    return images, torch.cat([torch.from_numpy(points[c]) for c in cams]), named.repeat(2, 1)


def fit(variant: str, gain: float, images, points, named, steps: int, lr: float, batch: int, seed: int) -> ColourKey:
    """A fresh key trained alone under `variant` (see the module docstring)."""
    torch.manual_seed(seed)
    targets = colour_targets(points, GRID, len(COLOURS))      # (N, g², colours)
    any_object = occupied_cells(points, GRID)                  # the word loss's cells with a key
    coloured = targets.amax(-1)                                 # the key loss's cells
    terms = {"word": [("named", any_object)], "key": [("all", coloured)],
             "both": [("named", any_object), ("all", coloured)]}[variant]
    key = ColourKey(len(COLOURS), gain=gain)
    opt = torch.optim.AdamW(key.parameters(), lr)
    for _ in range(steps):
        rows = torch.randint(len(images), (batch,))
        bce = F.binary_cross_entropy_with_logits(key(images[rows], GRID), targets[rows], reduction="none")
        loss = 0.0
        for which, cells in terms:
            words = named[rows][:, None, :] if which == "named" else torch.ones(1, 1, len(COLOURS))
            weight = cells[rows][:, :, None] * words
            loss = loss + (bce * weight).sum() / weight.sum().clamp_min(1.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return key


def palette_read(key: ColourKey, setup: Setup = SETUPS["default"]) -> dict[str, list[float]]:
    """p(each colour word) on one uniform block of each palette colour in `READ`, as `setup`'s
    cameras see it (its light, tint and haze; a reference key sees the table's colour as its image's mean)."""
    seen = setup.appearance(np.array([RGB[INDEX[n]] for n in [*READ, "table"]], dtype=np.uint8))
    rgb = torch.tensor(seen[:-1], dtype=torch.float32) / 127.5 - 1
    if key.reference:
        table = torch.tensor(seen[-1], dtype=torch.float32) / 127.5 - 1
        rgb = torch.cat([rgb, table.expand_as(rgb)], dim=-1)
    with torch.no_grad():
        p = torch.sigmoid(key.block_logits(rgb))
    return {n: [round(float(v), 3) for v in row] for n, row in zip(READ, p)}


def summary(read: dict[str, list[float]]) -> dict[str, dict[str, float]]:
    """Per colour word: p on its own base colour, the largest p on another colour's base shade, and on
    the foods and the gripper."""
    out = {}
    for i, c in enumerate(COLOURS):
        others = [read[o][i] for o in COLOURS if o != c]
        out[c] = {"own": read[c][i], "other_colours_max": max(others),
                  "foods_gripper_max": max(read[n][i] for n in ("carrot", "banana", "apple", "gripper"))}
    return out


def table(name: str, read: dict[str, list[float]]) -> str:
    rows = [f"\n{name}\n", "| palette colour | " + " | ".join(COLOURS) + " |", "|---" * (len(COLOURS) + 1) + "|"]
    rows += [f"| {n} | " + " | ".join(f"{v:.2f}" for v in read[n]) + " |" for n in READ]
    return "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=int, default=1500)
    ap.add_argument("--steps", type=int, default=6000)
    ap.add_argument("--lr", type=float, default=3e-4, help="stage 2's rate")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=VARIANTS,
                    help="none: only read the --checkpoints' keys")
    ap.add_argument("--gains", nargs="+", type=float, default=[1.0, 8.0])
    ap.add_argument("--checkpoints", nargs="*", default=[], help="models whose colour keys to read as well")
    ap.add_argument("--setups", nargs="+", default=["default"], choices=sorted(SETUPS),
                    help="the set-ups' appearance (light, tint, haze) under which the checkpoints' keys are read")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    if args.scenes < 1 or args.steps < 0 or not args.lr > 0 or args.batch < 1 or any(not g > 0 for g in args.gains):
        raise SystemExit("--scenes and --batch must be >= 1, --steps >= 0, --lr and --gains > 0")
    models = []
    for path in args.checkpoints:  # before any compute: a checkpoint without a key is an error, not a blank row
        model = TinyVLA.from_pretrained(path)
        if not model.cfg.colour_key:
            raise SystemExit(f"{path} has no colour key")
        models.append((path, model.prefix.word_gate.colour_key))
    torch.set_num_threads(1)
    report = {"scenes": args.scenes, "steps": args.steps, "lr": args.lr, "batch": args.batch, "seed": args.seed,
              "colours": list(COLOURS), "fitted": {}, "checkpoints": {}}
    for path, key in models:
        for name in args.setups:
            read = palette_read(key, SETUPS[name])
            label = path if name == "default" else f"{path}, {name} set-up"
            report["checkpoints"][label] = {"palette": read, "summary": summary(read)}
            print(table(f"checkpoint {label}", read))
    if args.variants:
        t0 = time.time()
        images, points, named = frames(args.scenes, args.seed)
        print(f"\n{len(images)} frames rendered in {time.time() - t0:.1f} s; each key: {args.steps} steps of {args.batch} at lr {args.lr}")
    for variant in args.variants:
        for gain in args.gains:
            t0 = time.time()
            read = palette_read(fit(variant, gain, images, points, named, args.steps, args.lr, args.batch, args.seed))
            name = f"{variant}, gain {gain:g}"
            report["fitted"][name] = {"palette": read, "summary": summary(read), "seconds": round(time.time() - t0, 1)}
            print(table(f"fitted: {name} ({time.time() - t0:.0f} s)", read))
    print("\n| key | " + " | ".join(f"{c}: own / other colour / food, gripper" for c in COLOURS) + " |")
    print("|---" * (len(COLOURS) + 1) + "|")
    for name, entry in [*report["checkpoints"].items(), *report["fitted"].items()]:
        s = entry["summary"]
        print(f"| {name} | " + " | ".join(f"{s[c]['own']:.2f} / {s[c]['other_colours_max']:.2f} / {s[c]['foods_gripper_max']:.2f}"
                                         for c in COLOURS) + " |")
    if args.out:
        atomic_write_json(args.out, report)


if __name__ == "__main__":
    main()
