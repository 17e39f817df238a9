"""Cost of the word gate's colour key (`delock pretrain --colour-key`: the colour words matched on
each cell's pixels by a per-pixel MLP) in one pre-training step of v7's model (8 × 8 merged to
4 × 4, kind head, word gate; one process's share of a batch of 32 over `--processes 2`, one CPU
thread; flow + kind + word-cell loss, forward + backward + AdamW). Arms: the gate; the gate with
the key. The arms take turns, round by round; prints medians and the ratio to the gate alone.

    python bench/colour_key.py [--steps 5] [--rounds 16] [--batch 16]
"""

from __future__ import annotations

import argparse
import time

import torch

from delock.backends.tiny import TinyVLA, TinyVLAConfig
from delock.policy import Observation, TrainBatch
from delock.pretrain import vocabulary
from delock.suites.tabletop.world import COLOURS, KIND_CLASSES
from interleaved import interleaved_medians, print_ratios  # bench/, beside this script


def make_step(colour_key: bool, batch: int):
    """One arm's model, optimiser and batch; returns a function that times one training step."""
    from delock.train import adamw

    torch.manual_seed(0)
    cfg = TinyVLAConfig.preset("base", words=vocabulary([]), grounding_dim=4, stem_channels=(16, 48), token_merge=2,
                               object_kinds=len(KIND_CLASSES), kind_words=KIND_CLASSES, colour_words=COLOURS,
                               word_gate=True, colour_key=colour_key)
    model = TinyVLA(cfg).train()
    optimizer = adamw([{"params": list(model.parameters())}], lr=1e-3)
    images = {c: torch.randint(0, 256, (batch, cfg.image_size, cfg.image_size, 3), dtype=torch.uint8)
              for c in cfg.cameras}
    objects = {c: torch.tensor([[0.3, 0.4, 1.0, 2.0], [0.7, 0.6, 2.0, 5.0]]).expand(batch, 2, 4).clone() for c in cfg.cameras}
    data = TrainBatch(Observation(images, torch.randn(batch, cfg.state_dim)), ("put red mug on blue plate",) * batch,
                      torch.randn(batch, cfg.horizon, cfg.action_dim), objects=objects)

    def step() -> float:
        t0 = time.perf_counter()
        out = model(data, None, heads=("kinds", "words"))
        sum(v.mean() for v in out.values()).backward()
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
    steps = {"word gate": make_step(False, args.batch), "word gate + colour key": make_step(True, args.batch)}
    print_ratios(interleaved_medians(steps, args.rounds, args.steps), "word gate", width=24)


if __name__ == "__main__":
    main()
