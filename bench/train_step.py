"""Time of one pre-training step of the tiny VLA (batch 32, flow + grounding loss, forward +
backward + AdamW, one CPU thread) for the image-token grids `delock pretrain` can build:
v4's 4 × 4, 8 × 8 (`--stem-channels 16 48`) and 8 × 8 merged to 4 × 4 (`--token-merge 2`), and
the last with a 128-wide action expert (`--expert-width 128`).
Prints medians and the ratio to 4 × 4 (the ratio is what carries across machines), then v5's
step with torch's default CPU AdamW (the per-tensor loop) against the fused one the trainer uses.

    python bench/train_step.py [--steps 25] [--batch 32]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from delock.backends.tiny import TinyVLA, TinyVLAConfig
from delock.policy import Observation, TrainBatch
from delock.pretrain import grounded_flow_loss, vocabulary
from delock.train import adamw

GRIDS = {
    "4x4 (v4)": {},
    "8x8": {"stem_channels": (16, 48)},
    "8x8 merged to 4x4 (v5)": {"stem_channels": (16, 48), "token_merge": 2},
    "v5, expert width 128": {"stem_channels": (16, 48), "token_merge": 2, "expert_width": 128},
}
V5 = "8x8 merged to 4x4 (v5)"


def step_times(overrides: dict, steps: int, batch: int, fused: bool = True) -> tuple[int, list[float]]:
    torch.manual_seed(0)
    cfg = TinyVLAConfig.preset("base", words=vocabulary([]), grounding_dim=4, **overrides)
    model = TinyVLA(cfg).train()
    groups = [{"params": list(model.parameters())}]
    optimizer = adamw(groups, lr=1e-3) if fused else torch.optim.AdamW(groups, lr=1e-3)
    images = {c: torch.randint(0, 256, (batch, cfg.image_size, cfg.image_size, 3), dtype=torch.uint8)
              for c in cfg.cameras}
    data = TrainBatch(Observation(images, torch.randn(batch, cfg.state_dim)), ("put red mug on plate",) * batch,
                      torch.randn(batch, cfg.horizon, cfg.action_dim), grounding=torch.randn(batch, 4))
    loss_fn = grounded_flow_loss(5.0)  # delock pretrain's loss at its default weight
    times = []
    for _ in range(steps + 5):  # the first 5 warm up the allocator
        t0 = time.perf_counter()
        loss_fn(model, data, None)[0].backward()
        optimizer.step()
        optimizer.zero_grad()
        times.append(time.perf_counter() - t0)
    return sum(p.numel() for p in model.parameters()), times[5:]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=25)
    ap.add_argument("--batch", type=int, default=32)
    args = ap.parse_args()
    torch.set_num_threads(1)
    base = None
    for name, overrides in GRIDS.items():
        params, times = step_times(overrides, args.steps, args.batch)
        median = statistics.median(times) * 1e3
        base = base or median
        print(f"{name:24s} {params:8,d} parameters  median {median:6.1f} ms/step  ratio to 4x4 {median / base:.2f}")
    # interleaved rounds, so machine load hits both optimizers alike
    fused, loop = [], []
    for _ in range(3):
        fused += step_times(GRIDS[V5], args.steps, args.batch)[1]
        loop += step_times(GRIDS[V5], args.steps, args.batch, fused=False)[1]
    f, lp = statistics.median(fused) * 1e3, statistics.median(loop) * 1e3
    print(f"{V5}: fused AdamW {f:.1f} ms/step, per-tensor loop (torch's CPU default) {lp:.1f} ms/step, "
          f"ratio {f / lp:.2f}")


if __name__ == "__main__":
    main()
