"""`delock suite show T5 --out t5.png`: first frames of a few seeds (both cameras) + an expert GIF.

`delock suite show all --out overview.png` puts the first frame of every task in one image.
A camera the task does not give the policy (T5/T6: third-person) is shown dimmed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro

from delock.suites import spec
from delock.suites.tabletop.config import SuiteConfig
from delock.suites.tabletop.env import SOURCES, TabletopEnv
from delock.suites.tabletop.expert import expert_actions
from delock.suites.tabletop.setup import get_setup

_CAPTION = 12  # caption strip height in (upscaled) pixels


@dataclass(frozen=True)
class ShowConfig:
    """Render a task's first frames for a few seeds and a rollout GIF of the expert."""

    task: Annotated[str, tyro.conf.Positional]
    """task id (T1..T8), "pretrain", or "all" (one frame of every task, no GIF)"""
    out: Path = Path("suite.png")
    """PNG of the first frames; the GIF goes next to it (same name, .gif) unless --gif is given"""
    gif: Path | None = None
    condition: str | None = None
    """condition name (default: the trained prompt, in distribution)"""
    seeds: int = 4
    seed: int = 0
    """first seed"""
    scale: int = 3
    """nearest-neighbour upscaling of the 64 px images"""
    no_gif: bool = False
    image_size: int = 64
    setup: str = "default"
    """a set-up of `setup.SETUPS` (the light the cameras see, the robot's frame the expert commands in)"""

    def __post_init__(self) -> None:
        get_setup(self.setup)  # raises on an unknown name
        if self.task not in (*SOURCES, "all"):
            raise ValueError(f"unknown task {self.task!r}; expected one of {[*SOURCES, 'all']}")
        if not 1 <= self.seeds <= 16:
            raise ValueError("seeds must be in [1, 16]")
        if not 1 <= self.scale <= 8:
            raise ValueError("scale must be in [1, 8]")

    @property
    def suite_config(self) -> SuiteConfig:
        return SuiteConfig(image_size=self.image_size, setup=get_setup(self.setup))


def _panel(obs: dict, i: int, scale: int) -> np.ndarray:
    """Both cameras of env i side by side; a masked camera (not given to the policy) is dimmed."""
    tiles = []
    for cam in spec.CAMERAS:
        img = obs["images"][cam][i]
        if not obs["image_masks"][cam][i]:
            img = (img.astype(np.uint16) * 2 // 5 + 40).astype(np.uint8)
        tiles.append(np.kron(img, np.ones((scale, scale, 1), dtype=np.uint8)))
        tiles.append(np.full((tiles[-1].shape[0], 2 * scale, 3), 255, dtype=np.uint8))
    return np.concatenate(tiles[:-1], axis=1)


def _captioned(img: np.ndarray, text: str):
    from PIL import Image, ImageDraw

    h, w = img.shape[:2]
    canvas = Image.new("RGB", (w, h + _CAPTION), (255, 255, 255))
    canvas.paste(Image.fromarray(img), (0, _CAPTION))
    ImageDraw.Draw(canvas).text((2, 0), text, fill=(0, 0, 0))
    return canvas


def first_frames(cfg: ShowConfig) -> "Image.Image":  # noqa: F821
    from PIL import Image

    env = TabletopEnv(cfg.task, cfg.seeds, cfg.suite_config)
    obs = env.reset(range(cfg.seed, cfg.seed + cfg.seeds), cfg.condition)
    where = "" if cfg.setup == "default" else f" [{cfg.setup}]"
    rows = [_captioned(_panel(obs, i, cfg.scale), f"seed {cfg.seed + i}: {p}{where}") for i, p in enumerate(env.prompts)]
    out = Image.new("RGB", (rows[0].width, sum(r.height for r in rows) + 4 * (len(rows) - 1)), (255, 255, 255))
    y = 0
    for r in rows:
        out.paste(r, (0, y))
        y += r.height + 4
    return out


def overview(cfg: ShowConfig, per_row: int = 2) -> "Image.Image":  # noqa: F821
    """The first frame of every task (seed `cfg.seed`), `per_row` tasks per row."""
    from PIL import Image

    tiles = []
    for tid in spec.TASKS:
        env = TabletopEnv(tid, 1, cfg.suite_config)
        obs = env.reset([cfg.seed])
        tiles.append(_captioned(_panel(obs, 0, cfg.scale), f"{tid}: {env.prompts[0]}"))
    w, h, gap = tiles[0].width, tiles[0].height, 8
    rows = -(-len(tiles) // per_row)
    out = Image.new("RGB", (per_row * w + (per_row - 1) * gap, rows * h + (rows - 1) * gap), (255, 255, 255))
    for i, t in enumerate(tiles):
        out.paste(t, ((i % per_row) * (w + gap), (i // per_row) * (h + gap)))
    return out


def rollout_frames(cfg: ShowConfig) -> list:
    env = TabletopEnv(cfg.task, 1, cfg.suite_config)
    obs = env.reset([cfg.seed], cfg.condition)
    rng = np.random.default_rng(cfg.seed)
    frames = [_captioned(_panel(obs, 0, cfg.scale), env.prompts[0])]
    while not env.done[0]:
        obs, _, term, _, info = env.step(expert_actions(env, rng))
        note = "success" if term[0] else f"step {int(info['elapsed_steps'][0])}"
        frames.append(_captioned(_panel(obs, 0, cfg.scale), f"{env.prompts[0]} ({note})"))
    return frames


def run(cfg: ShowConfig) -> None:
    cfg.out.parent.mkdir(parents=True, exist_ok=True)
    (overview(cfg) if cfg.task == "all" else first_frames(cfg)).save(cfg.out)
    print(f"wrote {cfg.out}")
    if not cfg.no_gif and cfg.task != "all":
        gif = cfg.gif or cfg.out.with_suffix(".gif")
        frames = rollout_frames(cfg)
        frames[0].save(gif, save_all=True, append_images=frames[1:] + [frames[-1]] * 5, duration=120, loop=0)
        print(f"wrote {gif} ({len(frames)} frames)")
