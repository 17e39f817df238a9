"""Can the tiny VLA's prefix learn "where is the object the words name" at all?

Trains a scratch TinyVLA on the grounding loss alone (no flow loss): from the prompt tokens, predict
the position of the object the prompt names (T2's mug, T8's door knob), on the first six frames of
each demo (before it is grasped), where that object is still where the scene put it. Prints the mean absolute error on
held-out scenes (data seed 99) every 500 steps, next to the spread of the labels (what a model that
ignores the words scores). Separates "the architecture cannot do the lookup" from "the flow loss
does not ask for it" (the generalist's concept-word problem, docs/model_card.md).

    python experiments/grounding_probe.py                            # base size, 4,000 steps
    python experiments/grounding_probe.py --set stem_channels=16,48  # 8x8 tokens per camera
    python experiments/grounding_probe.py --checkpoint src/delock/assets/generalist  # a trained head, no training

--checkpoint measures a pre-trained model's grounding head instead (every task whose prompt names
one of several candidates, plus T6): the error on the named object's position at the first frames
of held-out scenes. An error near the spread means the prefix does not know which object the words name.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from delock.backends.tiny import TinyVLA, TinyVLAConfig
from delock.batches import observation_from_numpy
from delock.suites.tabletop.demos import generate_demos
from delock.pretrain import vocabulary
from delock.suites.spec import TASKS
from delock.suites.tabletop import SuiteConfig

BINDING_TASKS = ("T2", "T8")
FIRST_FRAMES = 6


def _override(text: str) -> tuple[str, object]:
    key, _, value = text.partition("=")
    return key, tuple(int(v) for v in value.split(",")) if "," in value else int(value)


def first_frames(seed: int, episodes: int, suite: SuiteConfig, tasks=BINDING_TASKS) -> list[dict]:
    """Per (task, prompt): the first frames of its demos and the named object's position."""
    out = []
    for task in tasks:
        for cond in TASKS[task].conditions():
            if cond.name.startswith("ood"):
                continue
            d = generate_demos(task, episodes, seed=seed, config=suite, condition=cond)
            f = np.flatnonzero((d.frame_index < FIRST_FRAMES) & ~np.isnan(d.grounding[:, 0]))  # not yet grasped
            out.append({"name": f"{task}/{cond.name}", "images": {c: v[f] for c, v in d.images.items()},
                        "masks": {c: v[f] for c, v in d.image_masks.items()}, "state": d.state[f],
                        "where": d.grounding[f, :2], "prompts": [d.episodes[e]["prompt"] for e in d.episode_index[f]]})
    return out


def predict(model: TinyVLA, part: dict, idx: np.ndarray) -> torch.Tensor:
    obs = observation_from_numpy({"images": {c: v[idx] for c, v in part["images"].items()}, "state": part["state"][idx],
                                  "image_masks": {c: v[idx] for c, v in part["masks"].items()}})
    tokens, mask, _ = model.prefix_tokens(model.encode_images(obs), [part["prompts"][i] for i in idx], obs.state)
    return model.ground(tokens, mask)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--episodes", type=int, default=150, help="training demos per prompt (held-out: 40)")
    ap.add_argument("--set", nargs="*", default=[], help="TinyVLAConfig overrides, key=value")
    ap.add_argument("--checkpoint", default=None, help="measure this model's grounding head (no training)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    suite = SuiteConfig(action_repr="absolute")
    if args.checkpoint is not None:
        model = TinyVLA.from_pretrained(args.checkpoint)
        print("| task/condition | error on the named object (x, y mean) | spread of its position |\n|---|---|---|")
        for p in first_frames(99, 40, suite, ("T2", "T3", "T4", "T8", "T6")):
            with torch.no_grad():
                err = (predict(model, p, np.arange(len(p["state"])))[:, :2] - torch.from_numpy(p["where"])).abs().mean()
            print(f"| {p['name']} | {err.item():.3f} | {np.abs(p['where'] - p['where'].mean(0)).mean():.3f} |")
        return
    train, held_out = first_frames(7, args.episodes, suite), first_frames(99, 40, suite)
    words = vocabulary([p for part in train for p in part["prompts"]])
    cfg = TinyVLAConfig.preset("base", words=words, image_size=suite.image_size, state_dim=3, grounding_dim=2,
                               **dict(_override(s) for s in args.set))
    model = TinyVLA(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr)
    rng = np.random.default_rng(0)
    rows = [(i, j) for i, part in enumerate(train) for j in range(len(part["state"]))]
    spread = " ".join(f"{p['name']} {np.abs(p['where'] - p['where'].mean(0)).mean():.3f}" for p in held_out)
    print(f"label spread (held out): {spread}")
    t0 = time.time()
    for step in range(1, args.steps + 1):
        by_part: dict[int, list[int]] = {}
        for k in rng.integers(0, len(rows), 32):
            i, j = rows[k]
            by_part.setdefault(i, []).append(j)
        pred = torch.cat([predict(model, train[i], np.array(js)) for i, js in by_part.items()])
        label = torch.cat([torch.from_numpy(train[i]["where"][np.array(js)]) for i, js in by_part.items()])
        loss = (pred - label).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        if step % 500 == 0:
            with torch.no_grad():
                errs = [(predict(model, p, np.arange(len(p["state"]))) - torch.from_numpy(p["where"])).abs().mean().item()
                        for p in held_out]
            print(f"step {step} ({time.time() - t0:.0f} s): train mse {loss.item():.4f} | held-out abs error "
                  + " ".join(f"{p['name']} {e:.3f}" for p, e in zip(held_out, errs)), flush=True)


if __name__ == "__main__":
    main()
