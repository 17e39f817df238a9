"""LeRobot's pi0.5, pi0 and SmolVLA as `Backend`s: a `delock lerobot posttrain` run loads as a
`LerobotSampler` (the run's merged policy with its processors; CPG inside LeRobot's sampler).

Importable without LeRobot: LeRobot is imported when a run is loaded.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from torch import Tensor

from delock.backends.base import chunk_policy
from delock.backends.lerobot.families import FAMILIES
from delock.guidance import GuidanceConfig
from delock.policy import Observation



class LerobotSampler:
    """A loaded LeRobot run (`evaluate.LerobotRun`) as a `ChunkSampler`. The observation reaches the
    policy as `delock data export-lerobot` wrote it (`raw_observation`), through the policy's own
    preprocessor (normalise, tokenize) and postprocessor (unnormalise)."""

    def __init__(self, run: Any):
        from delock.backends.lerobot.evaluate import STATE_KEY

        self.run = run
        config = run.policy.config
        self.cameras, self.image_size = run.cameras, run.image_size
        self.state_dim = int(config.input_features[STATE_KEY].shape[0])
        self.horizon = int(config.chunk_size)
        self.action_dim = int(config.output_features["action"].shape[0])
        self.noise_shape = (int(config.chunk_size), int(config.max_action_dim))
        self.action_space = "the dataset's action space (the policy's postprocessor unnormalises)"
        self._tokenizer = _tokenizer_step(run.preprocessor)

    def check_prompt(self, prompt: str) -> None:
        if self._tokenizer is None:
            return
        n = len(self._tokenizer.input_tokenizer(prompt)["input_ids"])
        if n > self._tokenizer.max_length:
            raise ValueError(f"{n} tokens; the policy's tokenizer keeps {self._tokenizer.max_length} "
                             "(the rest would be cut off silently)")

    def sample(self, obs: Observation, prompts: Sequence[str], guidance: GuidanceConfig | None, noise: Tensor,
               num_steps: int = 10, compiled: bool = False) -> np.ndarray:
        from delock.backends.lerobot.cpg import negative_tokens, predict_action_chunk
        from delock.backends.lerobot.evaluate import raw_observation

        run = self.run
        images = {c: obs.images[c].numpy() for c in self.cameras if c in obs.images}
        raw = raw_observation({"images": images, "state": obs.state.numpy()}, prompts, self.cameras)
        batch = run.preprocessor(dict(raw))
        noise = noise.to(next(run.policy.parameters()).device)
        if guidance is None:
            actions = run.policy.predict_action_chunk(batch, noise=noise, num_steps=num_steps)
        else:
            negatives = negative_tokens(run.preprocessor, raw, guidance.negative_prompts)
            actions = predict_action_chunk(run.policy, batch, guidance, negatives, noise=noise, num_steps=num_steps)
        return run.postprocessor(actions).detach().float().cpu().numpy()


def lerobot_chunk_policy(run: Any, guidance: GuidanceConfig, flow_steps: int = 10, noise_seed: int = 0,
                         noise_scale: float = 1.0):
    """`ChunkPolicy` (obs, prompts, step) -> (B, chunk_size, action_dim) numpy, unnormalised actions
    (`backends.base.chunk_policy` over the run's `LerobotSampler`)."""
    return chunk_policy(LerobotSampler(run), guidance, flow_steps, noise_seed, noise_scale)


def _tokenizer_step(preprocessor: Any) -> Any:
    """The preprocessor's tokenizer step (LeRobot's TokenizerProcessorStep), if it has one."""
    for step in getattr(preprocessor, "steps", ()):
        if hasattr(step, "input_tokenizer") and hasattr(step, "max_length"):
            return step
    return None


@dataclass(frozen=True)
class LerobotBackend:
    name: str

    def check_available(self) -> None:
        from delock.backends.lerobot import require_lerobot

        require_lerobot()

    def param_groups(self, policy: Any = None) -> Any:
        return FAMILIES[self.name].groups

    def load_base(self, path: str | Path, device: str | None = None, config: Any = None, **options: Any) -> Any:
        """The checkpoint's policy on `device`, with `config` in place of its own when given."""
        from delock.backends.lerobot.checkpoints import load_policy

        self.check_available()
        return load_policy(self.name, str(path), device, config)[0]

    def export(self, model: Any, out: Path, record: Any, preprocessor: Any = None, postprocessor: Any = None,
               tokenizer: str | None = None, **options: Any) -> Path:
        """`out`: LeRobot's checkpoint layout with the LoRA folded in, its processors and tokenizer
        (the stock `from_pretrained` loads it); the record goes beside it, in the run directory."""
        from delock.backends.lerobot.checkpoints import export_merged

        return export_merged(model, out, preprocessor, postprocessor, tokenizer)

    def load_reference(self, record: Any, device: str | None = None) -> LerobotSampler:
        """The checkpoint the run was post-trained from, as the run's training loaded it."""
        from delock.backends.lerobot.evaluate import load_lerobot_base

        self.check_available()
        return LerobotSampler(load_lerobot_base(record, device))

    def dataset_frames(self, record: Any, sampler: LerobotSampler, count: int, seed: int = 0):
        """Frames of the run's own dataset (numpy observation) and their task strings."""
        from delock.backends.lerobot.evaluate import dataset_frames

        return dataset_frames(record, sampler.cameras, count, seed)

    def load_run(self, run_dir: Path, record: Any, device: str | None = None) -> LerobotSampler:
        from delock.backends.lerobot.evaluate import load_lerobot_run

        self.check_available()
        return LerobotSampler(load_lerobot_run(run_dir, record, device))


# one backend per family (families.py needs torch, not LeRobot)
LEROBOT_BACKENDS = tuple(LerobotBackend(name) for name in FAMILIES)
