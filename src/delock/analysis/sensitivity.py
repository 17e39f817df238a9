"""The lock-in meter without a simulator: does a run's chunk still move when only the prompt changes,
as much as its base's does? On frames of the run's own training data, for any backend.

For each frame, sample one chunk with the trained prompt τ⁻ and one with the new prompt τ⁺ from
the same noise (CPG at w for τ⁺ when w ≠ 1), and take the mean over the chunk's steps of the
distance between the two actions (in the actions' own units: a LeRobot run's are the dataset's,
unnormalised). The run's shift over its base's on the same frames and noise is its prompt
sensitivity: ~1 = the new prompt moves the policy as much as before post-training, ~0 = locked in
(the words no longer change the actions). Unlike the tabletop meter (`meter.py`) it needs no goal
points, so it says how much the prompt moves the chunk, not whether toward the right object: the
check a user without a simulator of their robot can make before deploying.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from delock.backends.base import chunk_policy
from delock.guidance import GuidanceConfig


@dataclass(frozen=True)
class Sensitivity:
    prompt: str
    shift: float            # mean |a(τ⁺) − a(τ⁻)| of the run
    reference_shift: float  # the same for its base
    ratio: float            # shift / reference_shift (NaN when the base does not move either)
    frames: int

    def to_dict(self) -> dict:
        return asdict(self)


def chunks(sampler, frames: dict, prompt: str, trained: str, scale: float = 1.0, noise_seed: int = 0) -> np.ndarray:
    """The actions sampled for every frame under `prompt` (CPG at `scale` against `trained`; the
    trained prompt itself is plain sampling), from the noise of (noise_seed, step 0)."""
    n = len(frames["state"])
    act = chunk_policy(sampler, GuidanceConfig(scale=scale, negative_prompts=(trained,)), noise_seed=noise_seed)
    return np.asarray(act(frames, [prompt] * n, 0), dtype=np.float64)


def prompt_shift(novel_chunks: np.ndarray, trained_chunks: np.ndarray) -> float:
    """Mean distance between the actions under the new prompt and under the trained one."""
    return float(np.linalg.norm(novel_chunks - trained_chunks, axis=-1).mean())


def prompt_sensitivity(run, reference, frames: dict, trained: str, novels: Sequence[str], scale: float = 1.0,
                       noise_seed: int = 0, floor: float = 1e-6) -> list[Sensitivity]:
    """Per new prompt: the run's shift, its base's (plain sampling: the base was not post-trained), the ratio.
    Each model's trained-prompt chunks are sampled once and shared by every new prompt."""
    if trained in novels:
        raise ValueError(f"the new prompt {trained!r} is the trained one: nothing to measure")
    base_run = chunks(run, frames, trained, trained, noise_seed=noise_seed)
    base_ref = chunks(reference, frames, trained, trained, noise_seed=noise_seed)
    out = []
    for novel in novels:
        mine = prompt_shift(chunks(run, frames, novel, trained, scale, noise_seed), base_run)
        ref = prompt_shift(chunks(reference, frames, novel, trained, 1.0, noise_seed), base_ref)
        out.append(Sensitivity(novel, mine, ref, mine / ref if ref > floor else math.nan, len(frames["state"])))
    return out
