"""Cost of the luminance kind loss (`delock pretrain --gray-kind-weight`, `--gray-share`) in one
pre-training step of v7's model (8 × 8 merged to 4 × 4, kind head; one process's share of a
batch of 32 over `--processes 2`, one CPU thread; flow + kind loss, forward + backward + AdamW).
Arms: no gray loss; the gray copies of every row; of a quarter of the rows (`--gray-share 0.25`).
The arms take turns, round by round; prints medians and the ratio to the step without it.

    python bench/gray_kind_loss.py [--steps 5] [--rounds 8] [--batch 16]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from delock.backends.tiny import TinyVLA, TinyVLAConfig
from delock.policy import Observation, TrainBatch
from delock.pretrain import vocabulary
from delock.train import adamw

KINDS = 8


def co_trained(share: float | None):
    heads = ("kinds",) if share is None else ("kinds", "gray_kinds")

    def loss(model: TinyVLA, batch: TrainBatch):
        out = model(batch, None, heads=heads, gray_share=share or 1.0)
        return sum(v.mean() for v in out.values())
    return loss


def make_step(loss_of, batch: int):
    """One arm's model, optimiser and batch; returns a function that times one training step."""
    torch.manual_seed(0)
    cfg = TinyVLAConfig.preset("base", words=vocabulary([]), grounding_dim=4, stem_channels=(16, 48),
                               token_merge=2, object_kinds=KINDS)
    model = TinyVLA(cfg).train()
    optimizer = adamw([{"params": list(model.parameters())}], lr=1e-3)
    images = {c: torch.randint(0, 256, (batch, cfg.image_size, cfg.image_size, 3), dtype=torch.uint8)
              for c in cfg.cameras}
    objects = {c: torch.tensor([[0.3, 0.4, 1.0], [0.7, 0.6, 2.0]]).expand(batch, 2, 3).clone() for c in cfg.cameras}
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
    ap.add_argument("--rounds", type=int, default=8, help="rounds over the arms (interleaved: this VM's speed drifts)")
    ap.add_argument("--batch", type=int, default=16)
    args = ap.parse_args()
    torch.set_num_threads(1)
    arms = {"no gray loss": co_trained(None), "gray, every row": co_trained(1.0),
            "gray, a quarter of the rows": co_trained(0.25)}
    steps = {name: make_step(loss_of, args.batch) for name, loss_of in arms.items()}
    for step in steps.values():  # warm up the allocator
        for _ in range(3):
            step()
    times: dict[str, list[float]] = {name: [] for name in arms}
    for _ in range(args.rounds):
        for name, step in steps.items():
            times[name] += [step() for _ in range(args.steps)]
    base = statistics.median(times["no gray loss"])
    for name, t in times.items():
        median = statistics.median(t)
        print(f"{name:28s} {median * 1e3:7.1f} ms/step  ×{median / base:.2f}")


if __name__ == "__main__":
    main()
