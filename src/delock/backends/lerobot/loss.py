"""LeRobot's flow loss as delock's trainer calls it, with each row's noise and flow time a function
of (seed, step, row), and what a LoRA run changed (its adapters + fully trained parameters)."""

from __future__ import annotations

import contextlib

import torch

from delock.lora import lora_state_dict


@contextlib.contextmanager
def row_noise(model, batch: dict):
    """While open, the policy's flow noise and flow times are those of the batch's rows in the
    step's global batch (`data.ROW`): drawn by LeRobot's own samplers for all `GLOBAL_ROWS` rows
    from the step's seed, then sliced, so a row's noise is the same on one process or several,
    whole or in micro-batches. `model` is the flow model (`policy.model`), shadowed for the call."""
    from delock.backends.lerobot.cpg import shadowed
    from delock.backends.lerobot.data import GLOBAL_ROWS, NOISE_SEED, ROW

    rows, seed, total = batch.pop(ROW), int(batch.pop(NOISE_SEED)), int(batch.pop(GLOBAL_ROWS))
    sample_noise, sample_time = model.sample_noise, model.sample_time

    def drawn(fn, *args):
        with torch.random.fork_rng(devices=[]):  # the global RNG LeRobot draws from, forked and seeded
            torch.manual_seed(seed + (fn is sample_time))
            return fn(*args)

    noise = lambda shape, device: drawn(sample_noise, (total, *shape[1:]), "cpu")[rows].to(device)  # noqa: E731
    time = lambda bsize, device: drawn(sample_time, total, "cpu")[rows].to(device)  # noqa: E731
    with shadowed(model, "sample_noise", noise), shadowed(model, "sample_time", time):
        yield


def lerobot_loss(model, batch: dict, generator: torch.Generator):
    """LeRobot's own flow loss (`policy.forward(batch)`), its noise and flow times a function of
    (seed, step, row) (`row_noise`). `model` may be DDP-wrapped."""
    policy = getattr(model, "module", model)
    batch = dict(batch)
    with row_noise(policy.model, batch):
        loss, info = model(batch)
    return loss, {"lerobot_loss": float(info["loss"])} if "loss" in info else {}


def trained_state_dict(policy) -> dict:
    """What a LoRA run changed: the adapters plus the fully trained parameters (vision tower when
    trainable, projections), under the LoRA model's names; the base checkpoint holds the rest."""
    names = {n for n, p in policy.named_parameters() if p.requires_grad}
    return {**lora_state_dict(policy),
            **{k: v.detach().clone() for k, v in policy.state_dict().items() if k in names}}
