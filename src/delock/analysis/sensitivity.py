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


def prompt_shift(sampler, frames: dict, trained: str, novel: str, scale: float = 1.0, noise_seed: int = 0) -> float:
    """Mean distance between the actions sampled under `novel` (CPG at `scale`) and under `trained`."""
    n = len(frames["state"])
    act = chunk_policy(sampler, GuidanceConfig(scale=scale, negative_prompts=(trained,)), noise_seed=noise_seed)
    a_trained = np.asarray(act(frames, [trained] * n, 0), dtype=np.float64)
    a_novel = np.asarray(act(frames, [novel] * n, 0), dtype=np.float64)
    return float(np.linalg.norm(a_novel - a_trained, axis=-1).mean())


def prompt_sensitivity(run, reference, frames: dict, trained: str, novels: Sequence[str], scale: float = 1.0,
                       noise_seed: int = 0, floor: float = 1e-6) -> list[Sensitivity]:
    """Per new prompt: the run's shift, its base's (plain sampling: the base was not post-trained), the ratio."""
    out = []
    for novel in novels:
        if novel == trained:
            raise ValueError(f"the new prompt {novel!r} is the trained one: nothing to measure")
        mine = prompt_shift(run, frames, trained, novel, scale, noise_seed)
        ref = prompt_shift(reference, frames, trained, novel, 1.0, noise_seed)
        out.append(Sensitivity(novel, mine, ref, mine / ref if ref > floor else math.nan, len(frames["state"])))
    return out
