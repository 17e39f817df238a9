"""LeRobotDataset in and out: training batches for delock's trainer, and the embedded suite's
demos written as a LeRobotDataset v3 (`delock data export-lerobot`), so one set of demos trains
both the tiny backend and a LeRobot policy.

Feature names follow LeRobot: `observation.images.<camera>` (H, W, 3 uint8 frames, stored as
images, not video), `observation.state`, `action`, and the episode's prompt as its task. The
export also writes `meta/delock.json` (suite, task, action representation): a run trained on it
records them, so `delock eval` knows which suite task and action space to roll the policy out in.
"""

from __future__ import annotations

from dataclasses import dataclass, field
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

    source = demos.meta.get("source")
    atomic_write_json(out / SUITE_META, {"suite": demos.meta.get("suite", "tabletop"), "source": source,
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


def open_dataset(dataset: str | Path, chunk_size: int, fps: int | None = None):
    """A LeRobotDataset by local root or hub repo id, returning `chunk_size` future actions per frame."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    local = Path(dataset)
    repo_id, root = (local.name, local) if local.exists() else (str(dataset), None)
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    fps = fps or meta.fps
    return LeRobotDataset(repo_id, root=root, delta_timestamps={"action": [i / fps for i in range(chunk_size)]})


@dataclass(frozen=True)
class LeRobotBatches:
    """A BatchSource over a LeRobotDataset: the frames of a step depend only on (seed, step); the
    batch is collated and run through the policy's preprocessor (normalise, tokenize, device)."""

    dataset: Any
    preprocessor: Any
    task_override: str | None = None   # train every frame on this prompt instead of the dataset's task
    _n: int = field(init=False, default=0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_n", len(self.dataset))
        if self._n == 0:
            raise ValueError("the LeRobotDataset has no frames")

    def batch(self, step: int, batch_size: int, seed: int) -> dict:
        rng = np.random.default_rng([seed, step])
        items = [self.dataset[int(i)] for i in rng.integers(0, self._n, size=batch_size)]
        batch = torch.utils.data.default_collate(items)
        if self.task_override is not None:
            batch["task"] = [self.task_override] * batch_size
        return self.preprocessor(batch)


def dataset_tasks(dataset) -> list[str]:
    """The dataset's task strings (the prompts it was recorded with)."""
    tasks = dataset.meta.tasks
    return list(tasks.index) if hasattr(tasks, "index") else list(tasks)
