"""The served policy: a checkpoint, its CPG defaults, request checks and chunk sampling.

Stock OpenPI clients send only the observation and `prompt`, so τ⁻ (the negative prompts) and w
are server configuration. Their defaults come from the checkpoint: post-training records the
trained prompt as metadata["negative_prompts"], and metadata["guidance_scale"] when a w was
chosen; without one w = 1 (plain sampling), as `delock eval` does. Optional request keys (delock
extensions, which stock clients never send) override them for one request:

    negative_prompt   str or list of str    τ⁻ for this request
    guidance_scale    number >= 0           w for this request
    seed              int in [0, 2^63)      flow noise from torch.Generator().manual_seed(seed);
                                            without it the server's own generator is used
    noise_scale       number >= 0           the flow starts from noise_scale · that noise (default 1,
                                            pi0's sampling; `delock eval --remote` sends the suite's)

The engine serves any backend's run through its `ChunkSampler` (`backends.base`): the tiny VLA's
runs and checkpoints, and LeRobot pi0.5 / pi0 / SmolVLA runs of `delock lerobot posttrain` (in
the LeRobot venv), whose τ⁻ are the dataset's task strings the run records. It needs what the
sampler says of the model: its cameras, image size, state size, horizon and action size.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from delock import __version__
from delock.backends.base import as_sampler
from delock.guidance import GuidanceConfig
from delock.run import LoadedRun, RunRecord, as_record, load_run
from delock.serve.presets import DROID, LIBERO, BadRequest, PresetArrays, choose, tabletop, to_observation

PRESETS = ("auto", "droid", "libero", "tabletop")
MAX_PROMPT_CHARS = 1000
OPTIONAL_KEYS = {
    "negative_prompt": "str or list of str: overrides the server's negative prompts for this request",
    "guidance_scale": "number >= 0: overrides the server's w for this request",
    "seed": "int in [0, 2^63): the flow noise of this request (same seed, same chunk)",
    "noise_scale": "number >= 0: the flow starts from noise_scale times the noise (default 1)",
}


def load_checkpoint(path: str | Path) -> LoadedRun:
    """A post-training run of any backend (model/ + metadata.json) or a bare tiny checkpoint
    (config.json, metadata.json?): its sampler and record (`run.load_run`)."""
    return load_run(path)


@dataclass(frozen=True)
class Request:
    """A checked request: observation arrays, prompts (τ⁺), this request's guidance and seed."""

    arrays: PresetArrays
    prompts: tuple[str, ...]
    guidance: GuidanceConfig
    seed: int | None
    noise_scale: float = 1.0


class ServedPolicy:
    """Request checks (cheap, on the event loop) and inference (on the one inference thread)."""

    def __init__(self, model: Any, metadata: RunRecord | Mapping[str, Any], *, guidance_scale: float | None = None,
                 negative_prompts: Sequence[str] = (), interval: tuple[float, float] = (0.0, 1.0),
                 rescale: float = 0.0, preset: str = "auto", flow_steps: int = 10, seed: int = 0,
                 max_batch: int = 64, checkpoint: str = "", compiled: bool = False):
        if preset not in PRESETS:
            raise ValueError(f"unknown preset {preset!r}; choose from {PRESETS}")
        if flow_steps < 1 or max_batch < 1:
            raise ValueError("flow_steps and max_batch must be >= 1")
        self.sampler = as_sampler(model)  # a backend's sampler, or a bare tiny-VLA model
        self.record = record = as_record(metadata)
        negatives = tuple(negative_prompts) or record.negative_prompts
        scale = float(record.get("guidance_scale", 1.0)) if guidance_scale is None else float(guidance_scale)
        self.guidance = GuidanceConfig(scale=scale, negative_prompts=negatives, interval=tuple(interval),
                                       rescale=rescale)
        for p in negatives:
            self._check_prompt(p, "negative prompt")
        s = self.sampler
        known = {"droid": DROID, "libero": LIBERO, "tabletop": tabletop(s.cameras, s.image_size, s.state_dim)}
        self.presets = tuple(known.values()) if preset == "auto" else (known[preset],)
        self.preset = preset
        self.flow_steps = flow_steps
        self.max_batch = max_batch
        self.checkpoint = checkpoint
        self.compiled = compiled  # the Euler loop under torch.compile (sample_chunk(compiled=True))
        self._generator = torch.Generator().manual_seed(seed)  # used by the inference thread only

    @classmethod
    def load(cls, path: str | Path, **kwargs: Any) -> "ServedPolicy":
        sampler, record = load_checkpoint(path)
        return cls(sampler, record, checkpoint=Path(path).name, **kwargs)  # the name: no server paths sent

    # ---- request checks --------------------------------------------------------------------
    def _check_prompt(self, prompt: Any, what: str = "prompt") -> str:
        if not isinstance(prompt, str) or not prompt.strip():
            raise BadRequest(f"{what}: expected a non-empty str, got {type(prompt).__name__}")
        if len(prompt) > MAX_PROMPT_CHARS:
            raise BadRequest(f"{what}: {len(prompt)} characters; at most {MAX_PROMPT_CHARS}")
        try:
            self.sampler.check_prompt(prompt)
        except ValueError as err:
            raise BadRequest(f"{what}: {err}") from None
        return prompt

    def _prompts(self, obs: Mapping[str, Any]) -> tuple[tuple[str, ...], int | None]:
        if "prompt" not in obs:
            raise BadRequest("missing key 'prompt': expected str (or a list of B str for a batch)")
        value = obs["prompt"]
        if isinstance(value, list):
            if not 1 <= len(value) <= self.max_batch:
                raise BadRequest(f"'prompt': a batch holds 1 to {self.max_batch} prompts, got {len(value)}")
            return tuple(self._check_prompt(p, f"prompt[{i}]") for i, p in enumerate(value)), len(value)
        return (self._check_prompt(value),), None

    def _guidance(self, obs: Mapping[str, Any]) -> GuidanceConfig:
        scale, negatives = self.guidance.scale, self.guidance.negative_prompts
        if "guidance_scale" in obs:
            value = obs["guidance_scale"]
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
                raise BadRequest(f"'guidance_scale': expected a number >= 0, got {type(value).__name__}")
            scale = float(value)
        if "negative_prompt" in obs:
            value = obs["negative_prompt"]
            values = value if isinstance(value, list) else [value]
            if not 1 <= len(values) <= 8:
                raise BadRequest(f"'negative_prompt': 1 to 8 prompts, got {len(values)}")
            negatives = tuple(self._check_prompt(p, "negative_prompt") for p in values)
        try:
            return dataclasses.replace(self.guidance, scale=scale, negative_prompts=negatives)
        except (ValueError, TypeError) as err:
            raise BadRequest(str(err)) from None

    @staticmethod
    def _seed(obs: Mapping[str, Any]) -> int | None:
        if "seed" not in obs:
            return None
        value = obs["seed"]
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 0 <= int(value) < 2**63:
            raise BadRequest(f"'seed': expected an int in [0, 2^63), got {value!r:.40}")
        return int(value)

    @staticmethod
    def _noise_scale(obs: Mapping[str, Any]) -> float:
        value = obs.get("noise_scale", 1.0)
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
                or not np.isfinite(value) or value < 0:
            raise BadRequest(f"'noise_scale': expected a finite number >= 0, got {value!r:.40}")
        return float(value)

    def parse(self, obs: Any) -> Request:
        """Check a decoded request; every problem is a `BadRequest` naming the key."""
        if not isinstance(obs, dict):
            raise BadRequest(f"expected a map of observation keys, got {type(obs).__name__}")
        if not all(isinstance(k, str) for k in obs):
            raise BadRequest("request keys must be strings")
        prompts, batch = self._prompts(obs)
        preset = choose(obs, self.presets)
        return Request(preset.parse(obs, batch), prompts, self._guidance(obs), self._seed(obs), self._noise_scale(obs))

    # ---- inference ---------------------------------------------------------------------------
    def infer(self, request: Request) -> tuple[np.ndarray, float]:
        """The action chunk(s), float32 (horizon, action_dim) or (B, horizon, action_dim), and the
        sampling time in ms. Call from one thread at a time (the server's inference thread)."""
        s = self.sampler
        obs = to_observation(request.arrays, s.cameras, s.image_size, s.state_dim)
        generator = self._generator if request.seed is None else torch.Generator().manual_seed(request.seed)
        noise = torch.randn(obs.batch_size, *s.noise_shape, generator=generator)
        noise = noise * request.noise_scale
        guidance = request.guidance
        # τ⁺ = τ⁻ makes CPG exactly plain sampling: skip the negative pass (as the evaluator does).
        if guidance.never_active or all(p in guidance.negative_prompts for p in request.prompts):
            guidance = None
        start = time.perf_counter()
        chunk = s.sample(obs, list(request.prompts), guidance, noise, num_steps=self.flow_steps, compiled=self.compiled)
        infer_ms = (time.perf_counter() - start) * 1000
        actions = np.asarray(chunk).astype(np.float32, copy=False)
        return (actions if request.arrays.batch is not None else actions[0]), infer_ms

    def warm_up(self) -> float:
        """Run one batch-1 request with the server's guidance and one without, so that a compiled
        server compiles both graphs before its first client instead of stalling that request by
        tens of seconds. Returns the seconds it took."""
        s = self.sampler
        image = np.zeros((1, s.image_size, s.image_size, 3), np.uint8)
        arrays = PresetArrays(tuple(image for _ in s.cameras), np.zeros((1, s.state_dim), np.float32),
                              tuple(None for _ in s.cameras), batch=None)
        start = time.perf_counter()
        for guidance in {self.guidance, dataclasses.replace(self.guidance, scale=1.0)}:
            self.infer(Request(arrays, ("warm up",), guidance, seed=0))
        return time.perf_counter() - start

    # ---- the metadata frame --------------------------------------------------------------------
    def metadata(self) -> dict[str, Any]:
        """Sent on connect. OpenPI clients ignore keys they do not know."""
        meta, s = self.record, self.sampler
        return {
            "server": "delock", "version": __version__, "checkpoint": self.checkpoint, "backend": meta.backend,
            "suite": meta.suite, "task": meta.task, "recipe": meta.recipe, "trained_prompt": meta.trained_prompt,
            "guidance_scale": self.guidance.scale, "negative_prompts": list(self.guidance.negative_prompts),
            "guidance_interval": list(self.guidance.interval), "guidance_rescale": self.guidance.rescale,
            "flow_steps": self.flow_steps,
            "action_horizon": s.horizon, "action_dim": s.action_dim,
            "action_repr": meta.action_repr,
            "action_space": s.action_space,
            "cameras": list(s.cameras), "image_size": s.image_size, "state_dim": s.state_dim,
            "preset": self.preset, "presets": {p.name: p.describe() for p in self.presets},
            "optional_request_keys": OPTIONAL_KEYS, "max_batch": self.max_batch,
            "errors": "a bad request is answered by a text frame naming the problem and the connection stays "
                      "open; an internal error sends the traceback as a text frame, then closes (1011)",
        }
