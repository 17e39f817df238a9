"""`delock data generate`: expert demos of any suite's task (or its pre-training data), saved to disk."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from delock.suites.registry import DEFAULT_SUITE, get_suite


@dataclass(frozen=True)
class GenerateConfig:
    """Generate expert demos: post-training data of one task (--task T2 --episodes 100) or
    pre-training data (--pretrain 2000)."""

    suite: str = DEFAULT_SUITE
    """tabletop or libero (suites.registry.SUITES)"""
    task: str | None = None
    """T1..T8: demos of the task's trained prompt (or of --condition)"""
    episodes: int = 100
    """number of post-training episodes (with --task)"""
    pretrain: int | None = None
    """number of pre-training episodes (instead of --task)"""
    condition: str | None = None
    """condition name of the task (default: the trained prompt, in distribution)"""
    seed: int = 0
    out: Path | None = None
    """output directory (default: data/<suite>/<task or pretrain>-<episodes>-s<seed>)"""
    image_size: int = 64
    setup: str | None = None
    """the suite's set-up the demos are in (docs/suite.md "Set-ups"; None: its default); each episode records it"""
    overwrite: bool = False

    def __post_init__(self) -> None:
        suite = get_suite(self.suite)
        suite.setup(self.setup)  # an unknown set-up is named before any episode
        if (self.task is None) == (self.pretrain is None):
            raise ValueError("pass exactly one of --task T1..T8 or --pretrain N")
        if self.task is not None:
            if self.task not in suite.tasks():
                raise ValueError(f"unknown task {self.task!r} for the {self.suite} suite; choose from {list(suite.tasks())}")
            if self.episodes < 1:
                raise ValueError("--episodes must be positive")
        if self.pretrain is not None and self.pretrain < 1:
            raise ValueError("--pretrain must be positive")
        if self.condition is not None and self.task is None:
            raise ValueError("--condition needs --task")

    @property
    def source(self) -> str:
        return self.task if self.task is not None else "pretrain"

    @property
    def count(self) -> int:
        return self.episodes if self.task is not None else int(self.pretrain)

    def out_dir(self) -> Path:
        where = "" if self.setup is None else f"-{self.setup}"
        return self.out or Path("data") / self.suite / f"{self.source}-{self.count}-s{self.seed}{where}"


def run(cfg: GenerateConfig) -> None:
    t0 = time.perf_counter()
    suite = get_suite(cfg.suite)
    config = suite.config(image_size=cfg.image_size, setup=suite.setup(cfg.setup))
    ds = suite.generate_demos(cfg.source, cfg.count, cfg.seed, config, cfg.condition)
    t1 = time.perf_counter()
    path = ds.save(cfg.out_dir(), overwrite=cfg.overwrite)
    t2 = time.perf_counter()
    print(f"{cfg.source}: {ds.num_episodes} episodes ({ds.meta['expert_failures']} expert failures dropped), {ds.num_frames} frames, "
          f"{ds.nbytes() / 2**20:.0f} MiB in memory; generated in {t1 - t0:.1f} s, saved in {t2 - t1:.1f} s -> {path}")
