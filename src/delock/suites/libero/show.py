"""`delock suite show --suite libero T5`: first frames of a LIBERO task, both cameras (a camera the
task does not give the policy is rendered anyway and shown dimmed)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro

from delock.suites import spec
from delock.suites.libero import scenes


@dataclass(frozen=True)
class ShowConfig:
    task: Annotated[str, tyro.conf.Positional]
    """T1, T2, T5 or T6"""
    out: Path = Path("libero.png")
    condition: str | None = None
    """condition name (default: every condition of the task, one row each)"""
    seed: int = 0
    image_size: int = 128

    def __post_init__(self) -> None:
        scenes.task_scenes(self.task)


def run(cfg: ShowConfig) -> Path:
    from PIL import Image

    from delock.suites.libero.config import LiberoConfig
    from delock.suites.libero.env import LiberoEnv

    conds = [cfg.condition] if cfg.condition else [c.name for c in spec.TASKS[cfg.task].conditions()]
    rows = []
    with LiberoEnv(cfg.task, 1, LiberoConfig(image_size=cfg.image_size, workers=1, render_all_cameras=True)) as env:
        for c in conds:
            obs = env.reset([cfg.seed], c)
            tiles = []
            for cam in spec.CAMERAS:
                img = obs["images"][cam][0]
                if not obs["image_masks"][cam][0]:
                    img = (img.astype(np.uint16) * 2 // 5 + 40).astype(np.uint8)
                tiles += [img, np.full((img.shape[0], 4, 3), 255, np.uint8)]
            rows.append(np.concatenate(tiles[:-1], axis=1))
            print(f"{cfg.task} {c}: {env.prompts[0]!r}")
    grid = np.concatenate([np.concatenate([r, np.full((4, r.shape[1], 3), 255, np.uint8)]) for r in rows])
    cfg.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = cfg.out.with_name(f".{cfg.out.name}.tmp")
    Image.fromarray(grid).save(tmp, format="PNG")
    tmp.replace(cfg.out)
    print(f"wrote {cfg.out}")
    return cfg.out
