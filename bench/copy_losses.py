"""Cost of the copy losses in one pre-training step of v7's model (8 × 8 merged to 4 × 4, kind and
colour heads; one process's share of a batch of 32 over `--processes 2`, one CPU thread; flow +
kind + colour loss, forward + backward + AdamW): the luminance kind loss (`delock pretrain
--gray-kind-weight`, `--gray-share`) and the flattened-colour loss (`--flat-colour-weight`,
`--flat-share`). Arms: no copies; gray copies of every row; of a quarter of the rows; flattened
copies of a quarter; both copies, a quarter each. The arms take turns, round by round; prints
medians and the ratio to the step without copies.

    python bench/copy_losses.py [--steps 5] [--rounds 16] [--batch 16]
"""

from __future__ import annotations

import argparse
import time

import torch

from delock.backends.tiny import TinyVLA, TinyVLAConfig
from delock.policy import Observation, TrainBatch
from delock.pretrain import vocabulary
from delock.train import adamw
from interleaved import interleaved_medians, print_ratios  # bench/, beside this script

KINDS = 8
COLOURS = 8


def co_trained(gray_share: float | None, flat_share: float | None):
    heads = ("kinds", "colours") + (("gray_kinds",) if gray_share else ()) + (("flat_colours",) if flat_share else ())

    def loss(model: TinyVLA, batch: TrainBatch):
        out = model(batch, None, heads=heads, gray_share=gray_share or 1.0, flat_share=flat_share or 1.0)
        return sum(v.mean() for v in out.values())
    return loss


def make_step(loss_of, batch: int):
    """One arm's model, optimiser and batch; returns a function that times one training step."""
    torch.manual_seed(0)
    cfg = TinyVLAConfig.preset("base", words=vocabulary([]), grounding_dim=4, stem_channels=(16, 48),
                               token_merge=2, object_kinds=KINDS, object_colours=COLOURS)
    model = TinyVLA(cfg).train()
    optimizer = adamw([{"params": list(model.parameters())}], lr=1e-3)
    images = {c: torch.randint(0, 256, (batch, cfg.image_size, cfg.image_size, 3), dtype=torch.uint8)
              for c in cfg.cameras}
    objects = {c: torch.tensor([[0.3, 0.4, 1.0, 2.0], [0.7, 0.6, 2.0, 5.0]]).expand(batch, 2, 4).clone() for c in cfg.cameras}
    data = TrainBatch(Observation(images, torch.randn(batch, cfg.state_dim)), ("put red mug on plate",) * batch,
                      torch.randn(batch, cfg.horizon, cfg.action_dim), objects=objects)

    def step() -> float:
        t0 = time.perf_counter()
        loss_of(model, data).backward()
        optimizer.step()
        optimizer.zero_grad()
        return time.perf_counter() - t0
    return step


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=5, help="steps per arm per round")
    ap.add_argument("--rounds", type=int, default=16, help="rounds over the arms (interleaved: this VM's speed drifts)")
    ap.add_argument("--batch", type=int, default=16)
    args = ap.parse_args()
    torch.set_num_threads(1)
    arms = {"no copies": co_trained(None, None), "gray, every row": co_trained(1.0, None),
            "gray, a quarter of the rows": co_trained(0.25, None), "flat, a quarter of the rows": co_trained(None, 0.25),
            "gray and flat, a quarter each": co_trained(0.25, 0.25)}
    steps = {name: make_step(loss_of, args.batch) for name, loss_of in arms.items()}
    print_ratios(interleaved_medians(steps, args.rounds, args.steps), "no copies", width=30)


if __name__ == "__main__":
    main()
