"""The FlowVLA protocol every backend implements, and the one sampler that uses it.

A flow-matching VLA is split the way pi0/pi0.5 are, because CPG and the anchor act on the parts:

    encode_images(obs)                    prompt-independent visual features (θ_v lives here)
    build_prefix(features, prompts, state)  prompt-dependent context, batch-stackable
    velocity(prefix, x_t, t)              the action expert
    prefix_attention(features, prompts, state, layers)   optional (`AttentionVLA`): the prefix's
                                          attention probabilities, for `delock analyze attention`

`sample_chunk` runs the visual encoder once, builds the prefix once for the stacked
[positive; negative…] prompt batch, and integrates the (guided) velocity field over the Euler
steps, reusing that prefix at every step.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import torch
from torch import Tensor

from delock.flow import euler_sample
from delock.guidance import GuidanceConfig, guided_velocity


@dataclass(frozen=True)
class Observation:
    """What a policy sees at one decision step, batched.

    images: camera name -> uint8 tensor (B, H, W, 3), as cameras deliver them.
    state:  float tensor (B, state_dim), normalized proprioception.
    image_masks: camera name -> bool tensor (B,), False where that camera is absent for the
        row (its image is then ignored, as pi0's image masks); None means all present.
    """

    images: Mapping[str, Tensor]
    state: Tensor
    image_masks: Mapping[str, Tensor] | None = None

    @property
    def batch_size(self) -> int:
        return int(self.state.shape[0])

    def repeat(self, n: int) -> "Observation":
        """The same observation stacked n times along the batch (for several prompts)."""
        return Observation(
            images={k: v.repeat(n, *([1] * (v.dim() - 1))) for k, v in self.images.items()},
            state=self.state.repeat(n, 1),
            image_masks=None
            if self.image_masks is None
            else {k: v.repeat(n) for k, v in self.image_masks.items()},
        )

    def rows(self, index: Tensor) -> "Observation":
        """The observation's rows at `index` (a long tensor of batch positions)."""
        return Observation(
            images={k: v[index.to(v.device)] for k, v in self.images.items()},
            state=self.state[index.to(self.state.device)],
            image_masks=None
            if self.image_masks is None
            else {k: v[index.to(v.device)] for k, v in self.image_masks.items()},
        )


@dataclass(frozen=True)
class PrefixAttention:
    """Attention probabilities inside the prefix, with where each kind of token sits.

    probs:    (B, heads, L, L) float, row = query token, column = key token, each row summing to
              one over the real keys; averaged over the layers asked for.
    key_mask: (B, L) bool, True for real tokens (absent cameras and prompt padding are False).
    image:    camera name -> the slice of its patch tokens along L (row-major over `grid`).
    grid:     (rows, cols) of patch tokens per camera image.
    text:     the slice of the prompt tokens along L.
    """

    probs: Tensor
    key_mask: Tensor
    image: Mapping[str, slice]
    grid: tuple[int, int]
    text: slice


@dataclass(frozen=True)
class TrainBatch:
    """A behaviour-cloning batch: observations, their prompts and the expert action chunks.

    actions: float tensor (B, horizon, action_dim) in the model's normalized action space.
    grounding: optional float tensor (B, G): where the prompt's goal is in the scene (tabletop:
    the thing to grasp and where it goes, x, y each), the label of a grounding co-training loss.
    objects: optional, per camera a float tensor (B, M, 3): each object's place in that image (row,
    col as fractions of its side) and its kind's index, NaN where none: the label of the encoder's
    kind co-training loss.
    goal_places: optional, per camera a float tensor (B, 2): where the thing to grasp is in that
    image (row, col as fractions), NaN where held or out of view: the label of the action expert's
    pointing loss.
    """

    obs: Observation
    prompts: tuple[str, ...]
    actions: Tensor
    grounding: Tensor | None = None
    objects: Mapping[str, Tensor] | None = None
    goal_places: Mapping[str, Tensor] | None = None


@runtime_checkable
class FlowVLA(Protocol):
    """What CPG, the anchor, LoRA and the trainer need from a backend."""

    horizon: int
    action_dim: int

    def encode_images(self, obs: Observation) -> Any:
        """Prompt-independent visual features; must support `stack_features(f, n)`."""

    def build_prefix(self, features: Any, prompts: Sequence[str], state: Tensor) -> Any:
        """Context for the action expert. Rows follow `prompts`; features/state have len(prompts) rows."""

    def stack_features(self, features: Any, n: int) -> Any:
        """Visual features repeated n times along the batch (shared by n prompt groups)."""

    def slice_prefix(self, prefix: Any, rows: int) -> Any:
        """The first `rows` rows of a prefix (the positive group when guidance is off)."""

    def velocity(self, prefix: Any, x_t: Tensor, t: float | Tensor) -> Tensor:
        """Velocity field v(x_t, t) of shape (B, horizon, action_dim); t = 1 is noise."""

    def flow_loss(self, batch: TrainBatch) -> Tensor:
        """Per-sample flow-matching loss, shape (B,)."""

    def vision_parameters(self) -> list[str]:
        """Names of the visual encoder's parameters (θ_v, the anchored ones)."""

    def lora_groups(self) -> dict[str, str]:
        """LoRA group name -> regex over module names (e.g. {"vlm": ..., "action_expert": ...})."""

    def projection_patterns(self) -> tuple[str, ...]:
        """Globs of the small input/output projections outside the transformer backbones
        (action in/out, time MLP, state). Under LoRA they stay fully trainable, as OpenPI's
        freeze filter (it freezes only the non-LoRA weights of the language model) leaves them."""


@runtime_checkable
class AttentionVLA(FlowVLA, Protocol):
    """A FlowVLA that also exposes its prefix attention (for the analysis tools)."""

    def prefix_attention(self, features: Any, prompts: Sequence[str], state: Tensor,
                         layers: Sequence[int] | None = None) -> PrefixAttention:
        """Attention probabilities of the prefix layers `layers` (default: all), averaged over them."""


@torch.inference_mode()
def sample_chunk(
    policy: FlowVLA,
    obs: Observation,
    prompts: Sequence[str],
    guidance: GuidanceConfig | None = None,
    noise: Tensor | None = None,
    num_steps: int = 10,
    generator: torch.Generator | None = None,
    compiled: bool = False,
) -> Tensor:
    """Sample one action chunk per row of `obs` for `prompts` (τ⁺), optionally with CPG.

    With guidance, the negative prompts (τ⁻, e.g. the trained prompt) are taken from the
    config; every row uses the same negatives. The noise is shared by all prompt groups.

    compiled: run the Euler loop (the expert's steps, CPG included) through `torch.compile`
    (`compiled_integrate`). Same result to float rounding; at batch 1 on a CPU the loop is
    dispatch-bound and compiling it removes most of that (bench/inference.py). The first call
    for each new batch size, guidance setting, step count or policy compiles (tens of seconds on
    a CPU, which needs a C++ compiler); past torch's recompile limit those calls run eagerly.
    """
    guidance = guidance or GuidanceConfig()
    batch = obs.batch_size
    if len(prompts) != batch:
        raise ValueError(f"got {len(prompts)} prompts for a batch of {batch} observations")
    if noise is None:
        noise = torch.randn(batch, policy.horizon, policy.action_dim, generator=generator)
    features = policy.encode_images(obs)
    groups = 1 if guidance.never_active else 1 + len(guidance.negative_prompts)
    stacked_prompts = list(prompts)
    for negative in guidance.negative_prompts[: groups - 1]:
        stacked_prompts += [negative] * batch
    prefix = policy.build_prefix(
        policy.stack_features(features, groups), stacked_prompts, obs.state.repeat(groups, 1)
    )
    integrate = compiled_integrate() if compiled else integrate_chunk
    return integrate(policy, prefix, noise, guidance, groups, num_steps)


def integrate_chunk(policy: FlowVLA, prefix: Any, noise: Tensor, guidance: GuidanceConfig, groups: int,
                    num_steps: int) -> Tensor:
    """The Euler loop of `sample_chunk`: the (guided) velocity field over a prefix built for
    `groups` stacked prompt groups, from `noise` (B rows) to the action chunk. Tensors only past
    the prefix, so `torch.compile` can trace the whole loop (prompts are tokenized before)."""
    batch = noise.shape[0]

    def velocity_fn(x: Tensor, t: float) -> Tensor:
        # x has k·B rows for the first k prompt groups (only the positive when guidance is off).
        rows = x.shape[0]
        return policy.velocity(prefix if rows == groups * batch else policy.slice_prefix(prefix, rows), x, t)

    field = guided_velocity(velocity_fn, guidance, batch) if groups > 1 else velocity_fn
    return euler_sample(field, noise, num_steps=num_steps)


@functools.cache
def compiled_integrate():
    """`integrate_chunk` under `torch.compile` (inductor), built on first use: importing dynamo
    costs a second that eager users should not pay. Static shapes: at batch 1 a dynamic-shape
    graph would give back part of what compiling gains."""
    return torch.compile(integrate_chunk, dynamic=False)
