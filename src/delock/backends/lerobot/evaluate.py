"""A LeRobot policy as delock's `ChunkPolicy`, so `delock eval` rolls it out on the embedded suite.

The observation mapping is the inverse of `delock data export-lerobot`: camera `c`'s uint8
(B, H, W, 3) frames become `observation.images.c` as float (B, 3, H, W) in [0, 1] (what a
LeRobotDataset returns for the exported PNG frames), the state is `observation.state`, the
prompt is `task`. The policy's own preprocessor (normalise, tokenize) and postprocessor
(unnormalise) run around `predict_action_chunk`, with CPG when w ≠ 1. Image masks are not passed:
the export does not store them either (the policy sees the frames it was trained on).

Chunk noise is drawn like `delock.evaluate.model_policy` draws it, from (noise_seed, decision
step), at LeRobot's padded shape (B, chunk_size, max_action_dim): every method and every w sees
the same noise.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch


IMAGE_KEY = "observation.images."
STATE_KEY = "observation.state"


@dataclass(frozen=True)
class LerobotRun:
    """A post-trained LeRobot run loaded for evaluation: the merged policy and its processors."""

    policy: Any
    preprocessor: Any
    postprocessor: Any
    # dataset camera key → policy camera key (the run's metadata; None: the policy's own names)
    camera_map: dict[str, str] | None = None

    @property
    def cameras(self) -> tuple[str, ...]:
        """The env's camera names the run was trained on (the dataset's, before any renaming;
        the preprocessor's rename step maps them onto the policy's)."""
        keys = self.camera_map if self.camera_map is not None else self.policy.config.image_features
        return tuple(k[len(IMAGE_KEY):] for k in keys)

    @property
    def image_size(self) -> int:
        """The side of the camera frames the policy was trained on (the suite renders at this size)."""
        used = self.camera_map.values() if self.camera_map is not None else self.policy.config.image_features
        shapes = {tuple(self.policy.config.image_features[k].shape[1:]) for k in used}
        if len(shapes) != 1 or len(next(iter(shapes))) != 2 or len(set(next(iter(shapes)))) != 1:
            raise ValueError(f"the embedded suite renders square cameras of one size; the policy expects {shapes}")
        return int(next(iter(shapes))[0])


def raw_observation(obs: dict, prompts: Sequence[str], cameras: Sequence[str]) -> dict:
    """The env's numpy observation as a raw LeRobot batch (the layout the exported dataset loads as)."""
    try:
        images, state = obs["images"], obs["state"]
    except KeyError as err:
        raise ValueError(f"observation lacks key {err}; expected 'images' and 'state'") from err
    missing = [c for c in cameras if c not in images]
    if missing:
        raise ValueError(f"the policy needs cameras {list(cameras)}; the observation has no {missing}")
    raw = {}
    for cam in cameras:
        frames = np.asarray(images[cam])
        if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
            raise ValueError(f"camera {cam!r}: expected uint8 (B, H, W, 3) frames, got {frames.dtype} {frames.shape}")
        raw[IMAGE_KEY + cam] = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float() / 255
    raw[STATE_KEY] = torch.from_numpy(np.asarray(state, dtype=np.float32))
    if len(prompts) != raw[STATE_KEY].shape[0]:
        raise ValueError(f"{len(prompts)} prompts for a batch of {raw[STATE_KEY].shape[0]} observations")
    raw["task"] = list(prompts)
    return raw


def chunk_noise(policy, rows: int, noise_seed: int, step: int) -> torch.Tensor:
    """The flow noise of one decision step (the seed formula of `delock.evaluate.model_policy`)."""
    cfg = policy.config
    g = torch.Generator().manual_seed(noise_seed * 1_000_003 + step)
    return torch.randn(rows, cfg.chunk_size, cfg.max_action_dim, generator=g)


def load_lerobot_run(run_dir: str | Path, meta, device: str | None = None) -> LerobotRun:
    """The run's merged export (`model/`) with its processors; a tokenizer saved with the run
    (`model/tokenizer/`) replaces the checkpoint's hub one, so a run evaluates offline."""
    from delock.backends.lerobot.checkpoints import load_policy, load_processors

    model_dir = Path(run_dir) / "model"
    if not (model_dir / "config.json").exists():
        raise FileNotFoundError(f"{model_dir} holds no merged LeRobot export (config.json); "
                                "is this a `delock lerobot posttrain` run?")
    policy, _ = load_policy(meta.get("backend"), str(model_dir), device)  # meta: the run's RunRecord (or its JSON)
    tokenizer = model_dir / "tokenizer"
    pre, post = load_processors(policy, str(model_dir), tokenizer=str(tokenizer) if tokenizer.is_dir() else None,
                                rename_map=meta.get("rename_map"))
    return LerobotRun(policy.eval(), pre, post, meta.get("cameras"))


def load_lerobot_base(record, device: str | None = None) -> LerobotRun:
    """The checkpoint a run was post-trained from (`policy_path`), loaded as the run's training loaded
    it: features matched to the run's dataset (with its rename map), the dataset's statistics in its
    normaliser, the run's tokenizer (the offline lock-in meter's reference)."""
    from delock.backends.lerobot.checkpoints import load_config, load_policy, load_processors
    from delock.backends.lerobot.data import open_metadata
    from delock.backends.lerobot.features import match_features

    policy_path, dataset = record.get("policy_path"), record.get("dataset")
    if policy_path is None or dataset is None:
        raise ValueError("the run records no policy_path / dataset: is it a `delock lerobot posttrain` run?")
    meta = open_metadata(dataset)
    config = load_config(record.backend, policy_path)
    match = match_features(config, meta.features, record.get("rename_map") or {})
    config.input_features, config.output_features = match.input_features, match.output_features
    policy, _ = load_policy(record.backend, policy_path, device, config)
    tokenizer = (record.get("config") or {}).get("tokenizer")
    pre, post = load_processors(policy, policy_path, meta.stats, None if tokenizer in (None, "None") else tokenizer,
                                match.rename_map)
    return LerobotRun(policy.eval(), pre, post, record.get("cameras"))


def dataset_frames(record, cameras, count: int, seed: int = 0) -> tuple[dict, list[str]]:
    """`count` frames of the run's own LeRobotDataset (drawn without replacement from `seed`) as the
    env's numpy observation (uint8 HWC images, float state), with their task strings."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from delock.backends.lerobot.data import _repo_and_root

    repo_id, root = _repo_and_root(record.get("dataset"))
    ds = LeRobotDataset(repo_id, root=root)
    rows = np.random.default_rng(seed).choice(len(ds), size=min(count, len(ds)), replace=False)
    items = [ds[int(i)] for i in sorted(rows)]
    images = {c: np.stack([(it[IMAGE_KEY + c].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8) for it in items])
              for c in cameras}
    state = np.stack([it[STATE_KEY].numpy() for it in items]).astype(np.float32)
    return {"images": images, "state": state}, [it["task"] for it in items]
