"""The tiny VLA as a `Backend`: its runs load as `TinySampler`s (the FlowVLA sampler, `sample_chunk`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from torch import Tensor

from delock.backends.tiny.model import TinyVLA
from delock.checkpoint import CheckpointError
from delock.guidance import GuidanceConfig
from delock.params import ParamGroups
from delock.policy import Observation, sample_chunk


class TinySampler:
    """A TinyVLA as a `ChunkSampler` (`model` stays reachable: the analysis tools read its attention)."""

    def __init__(self, model: TinyVLA):
        self.model = model.eval()
        cfg = model.cfg
        self.cameras, self.image_size, self.state_dim = tuple(cfg.cameras), cfg.image_size, cfg.state_dim
        self.horizon, self.action_dim = model.horizon, model.action_dim
        self.noise_shape = (model.horizon, model.action_dim)
        self.action_space = "the model's normalized action space (see action_repr), not robot commands"

    def check_prompt(self, prompt: str) -> None:
        self.model.tokenizer.tokenize(prompt)

    def sample(self, obs: Observation, prompts: Sequence[str], guidance: GuidanceConfig | None, noise: Tensor,
               num_steps: int = 10, compiled: bool = False) -> np.ndarray:
        return sample_chunk(self.model, obs, list(prompts), guidance, noise=noise, num_steps=num_steps,
                            compiled=compiled).numpy()


def model_dir(path: str | Path) -> Path:
    """The checkpoint directory of a run (its model/) or the path itself when it is a checkpoint."""
    path = Path(path)
    if (path / "model" / "config.json").is_file():
        return path / "model"
    if (path / "config.json").is_file():
        return path
    raise CheckpointError(f"{path} is neither a post-training run (model/, metadata.json) nor a checkpoint "
                          "(config.json)")


def tiny_param_groups(model: TinyVLA) -> ParamGroups:
    """The tiny VLA's parts: `vision.*` (θ_v) with the word gate's colour key where the model has
    one (it reads pixels: a post-training in a new light must be able to adapt it, under the anchor
    as the encoder is), `prefix.*` (the language backbone, LoRA r16), `expert.*` (the action
    expert, LoRA r32) and the projections that stay trainable under LoRA."""
    lora, projections = model.lora_groups(), model.projection_patterns()
    vision = tuple(f"{n}*" for n in model.vision_prefixes())
    return ParamGroups(vision=vision, vlm_lora=lora["vlm"], expert_lora=lora["action_expert"],
                       projections=projections,
                       parts=(("vision", vision), ("projections", projections), ("vlm", ("prefix.*",)),
                              ("action_expert", ("expert.*",))))


@dataclass(frozen=True)
class TinyBackend:
    name: str = "tiny"

    def param_groups(self, model: TinyVLA) -> ParamGroups:
        return tiny_param_groups(model)

    def check_available(self) -> None:
        return None

    def load_run(self, run_dir: Path, record: Any = None, device: str | None = None) -> TinySampler:
        return TinySampler(TinyVLA.from_pretrained(model_dir(run_dir)))

    def load_base(self, path: str | Path, device: str | None = None, **options: Any) -> TinyVLA:
        return TinyVLA.from_pretrained(model_dir(path))

    def export(self, model: TinyVLA, out: Path, record: Any, **options: Any) -> Path:
        """`out`: a plain checkpoint (config.json, model.safetensors, metadata.json = the record)."""
        model.eval().save_pretrained(out, metadata=record.to_json())
        return Path(out)


TINY = TinyBackend()
