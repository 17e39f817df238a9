"""The Backend protocol, and the chunk sampler every backend hands the evaluator and the server.

A backend is a family of models delock post-trains and serves: the embedded tiny VLA, or one of
LeRobot's pi0.5 / pi0 / SmolVLA. The evaluator (`delock eval`, `delock reproduce`) and the
server (`delock serve`) need the same thing from any of them, a `ChunkSampler`: what it sees
(cameras, image size, state size), what it returns (horizon × action_dim) and one call that
samples a chunk for an observation and prompts with CPG, from noise the caller draws — so the
same seeds give the same chunks whichever command asks.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor

from delock.batches import observation_from_numpy
from delock.guidance import GuidanceConfig
from delock.policy import Observation


@runtime_checkable
class ChunkSampler(Protocol):
    cameras: tuple[str, ...]      # the camera names it takes (the env's / dataset's names)
    image_size: int               # side of the square frames it was trained on
    state_dim: int
    horizon: int                  # actions per chunk
    action_dim: int
    noise_shape: tuple[int, int]  # the flow noise per row (a backend may pad the action dims)
    action_space: str             # what the returned actions are, in words (the server advertises it)

    def check_prompt(self, prompt: str) -> None:
        """Raise ValueError naming the problem when the model cannot take the prompt (too long…)."""

    def sample(self, obs: Observation, prompts: Sequence[str], guidance: GuidanceConfig | None, noise: Tensor,
               num_steps: int = 10, compiled: bool = False) -> np.ndarray:
        """(B, horizon, action_dim) float actions for the B rows of `obs` and their prompts (τ⁺),
        CPG against `guidance.negative_prompts` (None: plain sampling), the flow starting at `noise`."""


@runtime_checkable
class Backend(Protocol):
    name: str

    def check_available(self) -> None:
        """Raise ImportError with the install command when the backend's extra is missing."""

    def load_run(self, run_dir: Path, record: Any, device: str | None = None) -> ChunkSampler:
        """A post-trained run (or a checkpoint directory with a record) as a chunk sampler."""

    def param_groups(self, model: Any) -> Any:
        """The model's parts (`params.ParamGroups`): what the anchor and LoRA act on, the table's rows."""

    def load_base(self, path: str | Path, device: str | None = None, **options: Any) -> Any:
        """A pre-trained model to post-train (the tiny generalist; a LeRobot checkpoint)."""

    def export(self, model: Any, out: Path, record: Any, **options: Any) -> Path:
        """Write a post-trained model (LoRA merged in) where `load_run` finds it, with its record."""


def as_sampler(policy: Any) -> ChunkSampler:
    """A backend's sampler as it is; a bare tiny-VLA model (a FlowVLA) wrapped in its `TinySampler`."""
    if isinstance(policy, ChunkSampler):
        return policy
    from delock.backends.tiny.backend import TinySampler

    return TinySampler(policy)


# (observation dict, prompts, decision step) -> (N, horizon, action_dim) numpy chunk: what the
# evaluator rolls out (`evaluate.roll_out`)
ChunkPolicy = Callable[[dict, Sequence[str], int], np.ndarray]


def chunk_policy(sampler: ChunkSampler, guidance: GuidanceConfig, flow_steps: int = 10, noise_seed: int = 0,
                 noise_scale: float = 1.0) -> ChunkPolicy:
    """The evaluator's policy from any backend's sampler. Each chunk starts from noise_scale · N(0, I)
    drawn from (noise_seed, step) at the sampler's noise shape (`EvalConfig`), so every method and
    every w sees the same noise; guidance is skipped for a batch whose prompts are all negatives
    (τ⁺ = τ⁻: in distribution, OOD location), where CPG is exactly plain sampling."""

    def act(obs: dict, prompts: Sequence[str], step: int) -> np.ndarray:
        o = observation_from_numpy(obs)
        g = torch.Generator().manual_seed(noise_seed * 1_000_003 + step)
        noise = torch.randn(o.batch_size, *sampler.noise_shape, generator=g) * noise_scale
        same = all(p in guidance.negative_prompts for p in prompts)
        use = None if guidance.never_active or same else guidance
        return sampler.sample(o, list(prompts), use, noise, num_steps=flow_steps)

    return act
