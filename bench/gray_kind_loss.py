"""Cost of the luminance kind loss (`delock pretrain --gray-kind-weight`, `--gray-share`) in one
pre-training step of v7's model (8 × 8 merged to 4 × 4, kind head; one process's share of a
batch of 32 over `--processes 2`, one CPU thread; flow + kind loss, forward + backward + AdamW).
Arms: no gray loss; the gray copies of every row; of a quarter of the rows (`--gray-share 0.25`).
Prints medians and the ratio to the step without the gray loss.

    python bench/gray_kind_loss.py [--steps 25] [--batch 16]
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


def step_times(loss_of, steps: int, batch: int) -> list[float]:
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
    times = []
    for _ in range(steps + 5):  # the first 5 warm up the allocator
        t0 = time.perf_counter()
        loss_of(model, data).backward()
        optimizer.step()
        optimizer.zero_grad()
        times.append(time.perf_counter() - t0)
    return times[5:]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=25)
    ap.add_argument("--batch", type=int, default=16)
    args = ap.parse_args()
    torch.set_num_threads(1)
    arms = {"no gray loss": co_trained(None), "gray, every row": co_trained(1.0),
            "gray, a quarter of the rows": co_trained(0.25)}
    base = None
    for name, loss_of in arms.items():
        median = statistics.median(step_times(loss_of, args.steps, args.batch)) * 1e3
        base = base or median
        print(f"{name:28s} {median:7.1f} ms/step  ×{median / base:.2f}")


if __name__ == "__main__":
    main()
