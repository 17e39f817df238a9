"""Does the visual encoder tell same-colour kinds apart, and at which stage does it lose them?

`probe`: the objects of `delock generalize`'s colourable kind pairs (mug, cup, block, bowl, ball;
the two of a scene share their colour, so only shape tells them apart), third-person camera.
For each object, features at its place — the raw 12 × 12 pixel patch around its centre, the
stem's output at its encoder cell (before the position embedding and the ViT block), the
encoder's own grid after the ViT block, and the tokens handed on to the prefix (after the merge)
— and an MLP probe (one hidden layer of 256, 1,500 Adam steps) trained on 75% of the objects,
scored on the rest: the share whose kind it names (chance 0.2).

`place`: how precisely each stage still says *where* an object stands inside the handed-on
token's cell (the precision a grasp needs: a cup's grasp radius is about half a third-person
cell): on frames of pre-training demos (both cameras, every visible object), an MLP regression
from the features of the object's handed-on cell — the stem's and the encoder grid's
token_merge² fine cells side by side (what the merge reads), the handed-on token, the same
token after the prefix transformer (what the action expert attends to) — to the
object's centre within that cell; the held-out mean error in cells, beside the error of
naming the cell's centre for every object.

`fit`: a fresh encoder of the generalist's config (optionally another stem) trained on the kind
loss alone (`TinyVLA.kind_loss`: which kinds stand in each handed-on token's cell) on pre-training
demos, then probed: whether the architecture can carry the kinds at all, and how fast.

    python experiments/encoder_kinds.py probe --checkpoint src/delock/assets/generalist
    python experiments/encoder_kinds.py place --checkpoint src/delock/assets/generalist
    python experiments/encoder_kinds.py fit --stem-channels 16 48 --steps 800 --out runs/kinds-16-48
    python experiments/encoder_kinds.py fit --stem-channels 32 96 --steps 800 --out runs/kinds-32-96

Used by docs/model_card.md, "What the encoder hands on".
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
import torch

from delock.backends.tiny import TinyVLA
from delock.batches import observation_from_numpy
from delock.suites.tabletop.env import TabletopEnv
from delock.suites.tabletop.generalize import COLOURABLE, Cell, cell_scene
from delock.suites.tabletop.world import KIND_CLASSES

PATCH = 12  # pixels around an object's centre for the raw-pixel probe
GENERALIST = "src/delock/assets/generalist"


def _objects(per_pair: int):
    """Same-colour scenes of every colourable kind pair, `per_pair` each (fixed seeds)."""
    pairs = [(a, b) for a in COLOURABLE for b in COLOURABLE if a < b]
    return [cell_scene(Cell("kind", "plain", a, b), np.random.default_rng(7919 * i + t))
            for i, (a, b) in enumerate(pairs) for t in range(per_pair)]


def features(model: TinyVLA, scenes) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Per object of `scenes`: features at its place at each stage, and its kind's index in COLOURABLE."""
    vision, cfg = model.vision, model.cfg
    out: dict[str, list] = {"pixels": [], "stem": [], "encoder grid": [], "handed-on tokens": []}
    kinds = []
    for start in range(0, len(scenes), 256):
        part = scenes[start:start + 256]
        env = TabletopEnv("pretrain", len(part))
        obs = observation_from_numpy(env.reset_to(part))
        img = obs.images["third_person"].permute(0, 3, 1, 2).float().div(127.5).sub(1.0)
        with torch.no_grad():
            stem = vision.stem(img)  # (B, W, G, G)
            x = stem.flatten(2).transpose(1, 2) + vision.pos
            for block in vision.blocks:
                x = block(x)
            grid = vision.norm(x).view(len(part), cfg.vision_grid, cfg.vision_grid, -1)
            handed = model.encode_images(obs).tokens[:, : cfg.grid ** 2].view(len(part), cfg.grid, cfg.grid, -1)
        for i, scene in enumerate(part):
            for o in scene.objects:
                u, v = (o.pos[0] + 1) / 2, (1 - o.pos[1]) / 2  # image col, row as fractions
                fine = (min(int(v * cfg.vision_grid), cfg.vision_grid - 1), min(int(u * cfg.vision_grid), cfg.vision_grid - 1))
                coarse = (min(int(v * cfg.grid), cfg.grid - 1), min(int(u * cfg.grid), cfg.grid - 1))
                r0, c0 = int(v * cfg.image_size) - PATCH // 2, int(u * cfg.image_size) - PATCH // 2
                patch = torch.zeros(3, PATCH, PATCH)
                crop = img[i, :, max(r0, 0):r0 + PATCH, max(c0, 0):c0 + PATCH]
                patch[:, :crop.shape[1], :crop.shape[2]] = crop
                out["pixels"].append(patch.flatten().numpy())
                out["stem"].append(stem[i, :, fine[0], fine[1]].numpy())
                out["encoder grid"].append(grid[i, fine[0], fine[1]].numpy())
                out["handed-on tokens"].append(handed[i, coarse[0], coarse[1]].numpy())
                kinds.append(COLOURABLE.index(o.kind))
    return {k: np.stack(v) for k, v in out.items()}, np.array(kinds)


def held_out_fit(x: np.ndarray, y: np.ndarray, outputs: int, loss, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """An MLP (one hidden layer of 256, 1,500 Adam steps) on standardized features, fitted on a
    random 75% of the rows: its outputs and the targets on the other 25%."""
    torch.manual_seed(seed)
    X = torch.tensor(x, dtype=torch.float32)
    X = (X - X.mean(0)) / X.std(0).clamp_min(1e-6)
    Y = torch.tensor(y)
    perm = torch.randperm(len(Y), generator=torch.Generator().manual_seed(seed))
    train, test = perm[: int(0.75 * len(Y))], perm[int(0.75 * len(Y)):]
    mlp = torch.nn.Sequential(torch.nn.Linear(X.shape[1], 256), torch.nn.ReLU(), torch.nn.Linear(256, outputs))
    opt = torch.optim.Adam(mlp.parameters(), 3e-3, weight_decay=1e-4)
    for _ in range(1500):
        opt.zero_grad()
        loss(mlp(X[train]), Y[train]).backward()
        opt.step()
    with torch.no_grad():
        return mlp(X[test]), Y[test]


def probe_accuracy(x: np.ndarray, y: np.ndarray, seed: int = 0) -> float:
    """Held-out accuracy of an MLP probe naming the kind."""
    out, target = held_out_fit(x, y, len(COLOURABLE), torch.nn.functional.cross_entropy, seed)
    return float((out.argmax(1) == target).float().mean())


def probe(model: TinyVLA, label: str, per_pair: int) -> None:
    feats, kinds = features(model, _objects(per_pair))
    print(f"{label}: kind probe accuracy on {len(kinds) // 4} held-out objects (chance 0.2)")
    for stage, x in feats.items():
        print(f"  {stage:18s} {probe_accuracy(x, kinds):.3f}")


def place_features(model: TinyVLA, frames: int, seed: int = 5) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Per visible object of `frames` random pre-training demo frames (both cameras): features of
    its handed-on cell at each stage, and its centre's offset from that cell's centre (cells)."""
    from delock.suites.tabletop.demos import generate_demos

    cfg, vision = model.cfg, model.vision
    g, m = cfg.grid, cfg.token_merge
    data = generate_demos("pretrain", max(frames // 20, 50), seed=seed)
    batch = data.sample_batch(np.random.default_rng(seed), frames)
    out: dict[str, list] = {"stem": [], "encoder grid": [], "handed-on tokens": [], "prefix output": []}
    offsets = []
    obs = observation_from_numpy(batch)
    with torch.no_grad():  # the image tokens after the prefix transformer (what the action expert reads)
        tokens, _, _ = model.prefix_tokens(model.encode_images(obs), batch["prompts"], obs.state)
    for k, cam in enumerate(cfg.cameras):
        after = tokens[:, k * g * g:(k + 1) * g * g].reshape(len(tokens), g, g, -1)
        img = torch.from_numpy(batch["images"][cam]).permute(0, 3, 1, 2).float().div(127.5).sub(1.0)
        with torch.no_grad():
            stem = vision.stem(img)
            x = stem.flatten(2).transpose(1, 2) + vision.pos
            for block in vision.blocks:
                x = block(x)
            fine = vision.norm(x).view(len(img), cfg.vision_grid, cfg.vision_grid, -1)
            handed = vision(img).view(len(img), g, g, -1)
        stem = stem.permute(0, 2, 3, 1)
        points = batch["objects"][cam]
        for i, j in zip(*np.nonzero(~np.isnan(points[..., 0]))):
            rc = points[i, j, :2] * g
            r, c = np.minimum(rc.astype(int), g - 1)
            block = (slice(r * m, (r + 1) * m), slice(c * m, (c + 1) * m))
            out["stem"].append(stem[i][block].flatten().numpy())
            out["encoder grid"].append(fine[i][block].flatten().numpy())
            out["handed-on tokens"].append(handed[i, r, c].numpy())
            out["prefix output"].append(after[i, r, c].numpy())
            offsets.append(rc - (r, c) - 0.5)
    return {k: np.stack(v) for k, v in out.items()}, np.array(offsets, dtype=np.float32)


def place_error(x: np.ndarray, y: np.ndarray, seed: int = 0) -> tuple[float, float]:
    """Held-out mean Euclidean error of an MLP regression of the offsets, and that of naming the
    cell's centre (offset 0) on the same rows."""
    out, target = held_out_fit(x, y, 2, lambda p, t: (p - t).pow(2).sum(-1).mean(), seed)
    return float((out - target).norm(dim=-1).mean()), float(target.norm(dim=-1).mean())


def place(model: TinyVLA, label: str, frames: int) -> None:
    feats, offsets = place_features(model, frames)
    errors = {stage: place_error(x, offsets) for stage, x in feats.items()}
    centre = next(iter(errors.values()))[1]  # one split for every stage
    print(f"{label}: where an object stands in its handed-on cell, {len(offsets) - int(0.75 * len(offsets))} "
          f"held-out objects, mean error in cells (the cell's centre: {centre:.3f})")
    for stage, (err, _) in errors.items():
        print(f"  {stage:18s} {err:.3f}")


def fit(args) -> TinyVLA:
    from delock.suites.tabletop.demos import generate_demos

    base = TinyVLA.from_pretrained(GENERALIST)
    changes = {"object_kinds": len(KIND_CLASSES)}
    if args.stem_channels:
        changes["stem_channels"] = tuple(args.stem_channels)
    torch.manual_seed(0)
    model = TinyVLA(dataclasses.replace(base.cfg, **changes))
    data = generate_demos("pretrain", args.episodes, seed=5)
    opt = torch.optim.Adam(model.vision.parameters(), args.lr)
    rng, t0 = np.random.default_rng(0), time.time()
    for step in range(args.steps):
        batch = data.sample_batch(rng, args.batch_size)
        obs = observation_from_numpy(batch)
        loss = model.kind_loss(model.encode_images(obs), {c: torch.from_numpy(o) for c, o in batch["objects"].items()}).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 200 == 0 or step == args.steps - 1:
            print(f"step {step}: kind loss {loss.item():.3f} ({time.time() - t0:.0f} s)", flush=True)
    if args.out:
        model.save_pretrained(args.out)
    return model


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("probe")
    p.add_argument("--checkpoint", nargs="+", default=[GENERALIST])
    p.add_argument("--per-pair", type=int, default=160)
    q = sub.add_parser("place")
    q.add_argument("--checkpoint", nargs="+", default=[GENERALIST])
    q.add_argument("--frames", type=int, default=2000)
    f = sub.add_parser("fit")
    f.add_argument("--stem-channels", type=int, nargs="+")
    f.add_argument("--steps", type=int, default=800)
    f.add_argument("--batch-size", type=int, default=64)
    f.add_argument("--lr", type=float, default=1e-3)
    f.add_argument("--episodes", type=int, default=600)
    f.add_argument("--per-pair", type=int, default=160)
    f.add_argument("--out")
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.command == "probe":
        for path in args.checkpoint:
            probe(TinyVLA.from_pretrained(path), path, args.per_pair)
    elif args.command == "place":
        for path in args.checkpoint:
            place(TinyVLA.from_pretrained(path), path, args.frames)
    else:
        probe(fit(args), f"a fresh encoder, stem {args.stem_channels or 'as the generalist'}, {args.steps} steps of the kind loss", args.per_pair)


if __name__ == "__main__":
    main()
