"""LeRobotDataset in and out: training batches for delock's trainer, and the embedded suite's
demos written as a LeRobotDataset v3 (`delock data export-lerobot`), so one set of demos trains
both the tiny backend and a LeRobot policy.

Feature names follow LeRobot: `observation.images.<camera>` (H, W, 3 uint8 frames, stored as
images, not video), `observation.state`, `action`, and the episode's prompt as its task. The
export also writes `meta/delock.json` (suite, task, action representation): a run trained on it
records them, so `delock eval` knows which suite task and action space to roll the policy out in.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

DEFAULT_FPS = 10
SUITE_META = "meta/delock.json"


@dataclass(frozen=True)
class ExportConfig:
    """Write a demo dataset (`delock data generate`) as a LeRobotDataset v3."""

    dataset: Path                    # a delock demo dataset directory
    out: Path                        # the LeRobotDataset root (must not exist)
    repo_id: str = "delock/tabletop"
    action_repr: str = "absolute"    # which of the demo's action columns becomes `action`
    fps: int = DEFAULT_FPS

    def __post_init__(self) -> None:
        if self.action_repr not in ("delta", "absolute"):
            raise ValueError(f"action_repr must be 'delta' or 'absolute', got {self.action_repr!r}")
        if self.fps < 1:
            raise ValueError(f"fps must be >= 1, got {self.fps}")


def lerobot_features(demos) -> dict:
    h, w = next(iter(demos.images.values())).shape[1:3]
    feats = {f"observation.images.{cam}": {"dtype": "image", "shape": (h, w, 3), "names": ["height", "width", "channels"]}
             for cam in demos.images}
    feats["observation.state"] = {"dtype": "float32", "shape": (demos.state.shape[1],),
                                  "names": [f"state_{i}" for i in range(demos.state.shape[1])]}
    acts = demos.actions_absolute
    feats["action"] = {"dtype": "float32", "shape": (acts.shape[1],), "names": [f"action_{i}" for i in range(acts.shape[1])]}
    return feats


def export_lerobot(demos, out: str | Path, repo_id: str = "delock/tabletop", action_repr: str = "absolute",
                   fps: int = DEFAULT_FPS):
    """The demos as a LeRobotDataset v3 at `out`; returns the (finalized) dataset."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = Path(out)
    if out.exists():
        raise FileExistsError(f"{out} exists; LeRobotDataset.create writes a new dataset root")
    ds = LeRobotDataset.create(repo_id=repo_id, fps=fps, features=lerobot_features(demos), root=out,
                               robot_type="delock-tabletop", use_videos=False)
    actions = demos.actions(action_repr)
    for ep, start, length in zip(demos.episodes, demos.episode_start, demos.episode_length):
        for f in range(int(start), int(start + length)):
            frame = {f"observation.images.{cam}": im[f] for cam, im in demos.images.items()}
            frame["observation.state"] = demos.state[f].astype(np.float32)
            frame["action"] = actions[f].astype(np.float32)
            frame["task"] = ep["prompt"]
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    from delock.checkpoint import atomic_write_json
    from delock.suites.registry import DEFAULT_SUITE

    source = demos.meta.get("source")
    atomic_write_json(out / SUITE_META, {"suite": demos.meta.get("suite", DEFAULT_SUITE), "source": source,
                                         "task": source if source != "pretrain" else None,
                                         "action_repr": action_repr,
                                         "condition": demos.meta.get("condition")})
    return ds


def suite_meta(dataset_root: str | Path) -> dict:
    """What the export recorded about the embedded suite ({} for any other LeRobotDataset)."""
    from delock.checkpoint import read_json

    path = Path(dataset_root) / SUITE_META
    return read_json(path) if path.exists() else {}


def run_export(cfg: ExportConfig) -> Path:
    from delock.data import DemoDataset

    demos = DemoDataset.load(cfg.dataset)
    export_lerobot(demos, cfg.out, cfg.repo_id, cfg.action_repr, cfg.fps)
    print(f"wrote {demos.num_episodes} episodes ({demos.num_frames} frames) as a LeRobotDataset v3 at {cfg.out}")
    return cfg.out


def _repo_and_root(dataset: str | Path) -> tuple[str, Path | None]:
    local = Path(dataset)
    return (local.name, local) if local.exists() else (str(dataset), None)


def open_metadata(dataset: str | Path):
    """A LeRobotDataset's metadata (features, stats, tasks) by local root or hub repo id, without its frames."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    repo_id, root = _repo_and_root(dataset)
    return LeRobotDatasetMetadata(repo_id, root=root)


def open_dataset(dataset: str | Path, chunk_size: int, fps: int | None = None):
    """A LeRobotDataset by local root or hub repo id, returning `chunk_size` future actions per frame."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    repo_id, root = _repo_and_root(dataset)
    fps = fps or open_metadata(dataset).fps
    return LeRobotDataset(repo_id, root=root, delta_timestamps={"action": [i / fps for i in range(chunk_size)]})


# Keys the batch source adds after preprocessing, read (and removed) by the loss: the global
# batch's row of each sample and the step's noise seed, so flow noise and times are a function
# of (seed, step, row) whatever the number of processes and micro-batches.
ROW = "delock.row"
NOISE_SEED = "delock.noise_seed"
GLOBAL_ROWS = "delock.global_rows"


class _StepIndices:
    """A DataLoader batch sampler: process `rank`'s share of each step's rows, from `first` on."""

    def __init__(self, source: LeRobotBatches, first: int, batch_size: int, seed: int, rank: int, world: int):
        self.source, self.first, self.args = source, first, (batch_size, seed, rank, world)

    def __iter__(self):
        step = self.first
        while True:
            yield self.source.share_indices(step, *self.args).tolist()
            step += 1


class LeRobotBatches:
    """A BatchSource over a LeRobotDataset: the frames of a step depend only on (seed, step); a
    process loads its own share only (`shard`), collated and run through the policy's
    preprocessor (rename, normalise, tokenize, device). With `num_workers` > 0 a DataLoader
    decodes the coming steps' frames in worker processes while the current step trains.
    `fill_task` is the prompt of frames whose task string is empty (the dataset's own otherwise)."""

    def __init__(self, dataset, preprocessor, num_workers: int = 0, fill_task: str | None = None,
                 pin_memory: bool = False) -> None:
        if num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {num_workers}")
        self.dataset, self.preprocessor, self.num_workers = dataset, preprocessor, num_workers
        self.fill_task, self.pin_memory = fill_task, pin_memory
        self._n = len(dataset)
        if self._n == 0:
            raise ValueError("the LeRobotDataset has no frames")
        self._stream: tuple[tuple, int, Any] | None = None  # (args, next step, iterator)

    def indices(self, step: int, batch_size: int, seed: int) -> np.ndarray:
        return np.random.default_rng([seed, step]).integers(0, self._n, size=batch_size)

    def share_indices(self, step: int, batch_size: int, seed: int, rank: int, world: int) -> np.ndarray:
        if batch_size % world or not 0 <= rank < world:
            raise ValueError(f"cannot give process {rank} of {world} an equal share of {batch_size} rows")
        share = batch_size // world
        return self.indices(step, batch_size, seed)[rank * share:(rank + 1) * share]

    def batch(self, step: int, batch_size: int, seed: int) -> dict:
        return self.shard(step, batch_size, seed, 0, 1)

    def shard(self, step: int, batch_size: int, seed: int, rank: int, world: int) -> dict:
        if self.num_workers == 0:
            items = [self.dataset[int(i)] for i in self.share_indices(step, batch_size, seed, rank, world)]
            raw = torch.utils.data.default_collate(items)
        else:
            raw = self._prefetched(step, (batch_size, seed, rank, world))
        if self.fill_task is not None:
            raw["task"] = [t if t.strip() else self.fill_task for t in raw["task"]]
        batch = self.preprocessor(raw)
        share = batch_size // world
        batch[ROW] = torch.arange(rank * share, (rank + 1) * share)
        batch[NOISE_SEED] = int(np.random.default_rng([seed, step, 7]).integers(2**62))
        batch[GLOBAL_ROWS] = batch_size
        return batch

    def _prefetched(self, step: int, args: tuple) -> dict:
        if self._stream is None or self._stream[0] != args or self._stream[1] != step:
            loader = torch.utils.data.DataLoader(self.dataset, batch_sampler=_StepIndices(self, step, *args),
                                                 num_workers=self.num_workers, pin_memory=self.pin_memory,
                                                 persistent_workers=False)
            self._stream = (args, step, iter(loader))
        args, _, it = self._stream
        raw = next(it)
        self._stream = (args, step + 1, it)
        return raw


def dataset_tasks(dataset) -> list[str]:
    """The task strings (the prompts the frames were recorded with) of a dataset or its metadata."""
    tasks = getattr(dataset, "meta", dataset).tasks
    return list(tasks.index) if hasattr(tasks, "index") else list(tasks)
