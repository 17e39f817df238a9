"""numpy → torch: environment observations and dataset batches as policy inputs."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from delock.policy import Observation, TrainBatch


def observation_from_numpy(obs: Mapping[str, Any]) -> Observation:
    """{"images": {cam: uint8 (B,H,W,3)}, "state": (B,S), "image_masks": {cam: (B,)}?} → Observation."""
    try:
        images = {cam: torch.from_numpy(np.ascontiguousarray(img)) for cam, img in obs["images"].items()}
        state = torch.from_numpy(np.asarray(obs["state"], dtype=np.float32))
    except KeyError as err:
        raise ValueError(f"observation lacks key {err}; expected 'images' and 'state'") from err
    masks = obs.get("image_masks")
    if masks is not None:
        masks = {cam: torch.from_numpy(np.asarray(m, dtype=bool)) for cam, m in masks.items()}
    return Observation(images=images, state=state, image_masks=masks)


def train_batch_from_numpy(batch: Mapping[str, Any]) -> TrainBatch:
    return TrainBatch(
        obs=observation_from_numpy(batch),
        prompts=tuple(batch["prompts"]),
        actions=torch.from_numpy(np.asarray(batch["actions"], dtype=np.float32)),
        grounding=None if batch.get("grounding") is None
        else torch.from_numpy(np.asarray(batch["grounding"], dtype=np.float32)),
        objects=None if batch.get("objects") is None
        else {c: torch.from_numpy(np.asarray(o, dtype=np.float32)) for c, o in batch["objects"].items()},
        goal_places=None if batch.get("goal_places") is None
        else {c: torch.from_numpy(np.asarray(g, dtype=np.float32)) for c, g in batch["goal_places"].items()},
    )


def _length(value: Any) -> int | None:
    """Rows of a batched entry (a tensor with a batch dimension, a list or tuple), else None."""
    if isinstance(value, torch.Tensor):
        return int(value.shape[0]) if value.dim() > 0 else None
    return len(value) if isinstance(value, (list, tuple)) else None


def shard_batch(batch: TrainBatch | Mapping[str, Any], rank: int, world: int) -> TrainBatch | dict[str, Any]:
    """Process `rank`'s contiguous share of a batch split over `world` processes (data parallel).

    A TrainBatch, or a backend's own batch as a mapping (LeRobot's): its entries of one row each
    are sliced, anything else (a scalar flag) is handed on as it is."""
    if not 0 <= rank < world:
        raise ValueError(f"process {rank} is not one of {world}")
    if world == 1:
        return batch
    if isinstance(batch, TrainBatch):
        rows = len(batch.prompts)
    else:
        rows = max((n for n in map(_length, batch.values()) if n is not None), default=0)
    if rows == 0 or rows % world:
        raise ValueError(f"cannot give process {rank} of {world} an equal share of a batch of {rows} rows")
    part = slice(rank * rows // world, (rank + 1) * rows // world)
    if not isinstance(batch, TrainBatch):
        return {k: v[part] if _length(v) == rows else v for k, v in batch.items()}
    obs = batch.obs
    return TrainBatch(
        obs=Observation(images={c: v[part] for c, v in obs.images.items()}, state=obs.state[part],
                        image_masks=None if obs.image_masks is None else {c: m[part] for c, m in obs.image_masks.items()}),
        prompts=batch.prompts[part],
        actions=batch.actions[part],
        grounding=None if batch.grounding is None else batch.grounding[part],
        objects=None if batch.objects is None else {c: o[part] for c, o in batch.objects.items()},
        goal_places=None if batch.goal_places is None else {c: g[part] for c, g in batch.goal_places.items()},
    )


@dataclass(frozen=True)
class DatasetBatches:
    """A BatchSource over demo datasets: the batch of a step depends only on (seed, step).

    With several datasets, `weights` gives the share of each batch drawn from each one
    (co-training mixes); rows are drawn per dataset and concatenated.
    """

    datasets: Sequence[Any]
    action_repr: str = "delta"
    horizon: int = 10
    weights: Sequence[float] | None = None
    first_frame_share: float = 0.0  # share of each dataset's rows at episode starts (DemoDataset.sample_batch)
    grip_frame_share: float = 0.0   # share at the frames before a gripper toggle (DemoDataset.grip_frames)

    def __post_init__(self) -> None:
        if not self.datasets:
            raise ValueError("DatasetBatches needs at least one dataset")
        if self.weights is not None and (len(self.weights) != len(self.datasets) or min(self.weights) < 0
                                         or sum(self.weights) <= 0):
            raise ValueError("weights must be one non-negative number per dataset with a positive sum")

    def _counts(self, batch_size: int) -> list[int]:
        w = np.asarray(self.weights if self.weights is not None else [1.0] * len(self.datasets), dtype=float)
        counts = np.floor(w / w.sum() * batch_size).astype(int)
        counts[int(np.argmax(w))] += batch_size - counts.sum()
        return counts.tolist()

    def batch(self, step: int, batch_size: int, seed: int) -> TrainBatch:
        rng = np.random.default_rng([seed, step])
        parts = [ds.sample_batch(rng, n, horizon=self.horizon, action_repr=self.action_repr,
                                 first_frame_share=self.first_frame_share,
                                 grip_frame_share=self.grip_frame_share)
                 for ds, n in zip(self.datasets, self._counts(batch_size)) if n > 0]
        return train_batch_from_numpy(parts[0] if len(parts) == 1 else _concat(parts))


def _concat(parts: list[Mapping[str, Any]]) -> dict[str, Any]:
    return {
        "images": {c: np.concatenate([p["images"][c] for p in parts]) for c in parts[0]["images"]},
        "image_masks": {c: np.concatenate([p["image_masks"][c] for p in parts]) for c in parts[0]["image_masks"]},
        "state": np.concatenate([p["state"] for p in parts]),
        "actions": np.concatenate([p["actions"] for p in parts]),
        "prompts": [q for p in parts for q in p["prompts"]],
        # grounding labels only when every part has them (a mix with unlabelled data trains without)
        "grounding": np.concatenate([p["grounding"] for p in parts]) if all("grounding" in p for p in parts) else None,
        "objects": {c: np.concatenate([p["objects"][c] for p in parts]) for c in parts[0]["objects"]}
        if all("objects" in p for p in parts) else None,
        "goal_places": {c: np.concatenate([p["goal_places"][c] for p in parts]) for c in parts[0]["goal_places"]}
        if all("goal_places" in p for p in parts) else None,
    }
