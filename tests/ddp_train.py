"""A deterministic training run for tests/test_train.py's data-parallel check:
`python -m torch.distributed.run --standalone --nproc-per-node N tests/ddp_train.py OUT` (or plain
`python tests/ddp_train.py OUT` for one process). The loss uses no flow noise, so a run's weights
depend only on which rows each step trains on: N processes must end where one process does.
Each process writes how many rows it trained on to OUT/rows_seen.<rank>."""

import os
import sys
from pathlib import Path

import torch
from torch import nn

from delock.policy import Observation, TrainBatch
from delock.train import TrainConfig, train

CONFIG = TrainConfig(steps=6, batch_size=8, lr=1e-2, warmup_steps=2, log_every=2, checkpoint_every=6)


class Batches:
    def batch(self, step: int, batch_size: int, seed: int) -> TrainBatch:
        g = torch.Generator().manual_seed(seed * 10_000 + step)
        obs = Observation({}, torch.randn(batch_size, 4, generator=g))
        return TrainBatch(obs, tuple(f"row {i}" for i in range(batch_size)), torch.randn(batch_size, 2, 3, generator=g))


class Regressor(nn.Module):
    def __init__(self):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(4, 16), nn.Tanh(), nn.Linear(16, 6))
        self.rows_seen = 0

    def forward(self, batch: TrainBatch, generator=None) -> torch.Tensor:
        self.rows_seen += len(batch.prompts)
        return (self.net(batch.obs.state).view(-1, 2, 3) - batch.actions).pow(2).mean(dim=(1, 2))


def mse(model, batch, generator):
    return model(batch, generator).mean(), {}


def run(out: str) -> None:
    torch.manual_seed(0)
    model = Regressor()
    train(model, Batches(), CONFIG, out, loss_fn=mse, progress=False)
    (Path(out) / f"rows_seen.{os.environ.get('RANK', '0')}").write_text(str(model.rows_seen))


if __name__ == "__main__":
    run(sys.argv[1])
