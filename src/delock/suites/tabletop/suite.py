"""The tabletop suite as a `Suite` (the registry's default)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

from delock.suites.tabletop.config import SuiteConfig
from delock.suites.tabletop.setup import DEFAULT, Setup, get_setup

# PretrainConfig field -> SuiteConfig field: the broad pre-training data's options
PRETRAIN_OPTIONS = {"instructions_per_scene": "pretrain_instructions", "recovery_share": "pretrain_recovery",
                    "grip_timing": "grip_timing", "landing_speed": "landing_speed",
                    "contrast_share": "pretrain_contrast",
                    "hold_out": "pretrain_hold_out", "hold_out_scenes": "pretrain_hold_out_scenes",
                    "broad_mix": "pretrain_mix", "setup_range": "pretrain_setups",
                    "contrast_focus": "pretrain_focus", "contrast_focus_share": "pretrain_focus_share",
                    "contrast_focus_mirrors": "pretrain_focus_mirrors"}


@dataclass(frozen=True)
class TabletopSuite:
    name: str = "tabletop"
    # The sampler starts every chunk at the noise's mean: the tabletop suite's default sampler
    # (docs/model_card.md, "Sampler").
    noise_scale: float = 0.0
    pretrain_options: dict = field(default_factory=lambda: dict(PRETRAIN_OPTIONS))
    # CLI commands this suite implements itself (`delock suite show --suite NAME`): command -> target
    commands: dict = field(default_factory=lambda: {"suite show": "delock.suites.tabletop.show:ShowConfig:run"})
    default_instructions_per_scene: int = 2
    demo_labels: frozenset = frozenset({"grounding", "objects", "goal_places"})
    # benchmark v2: post-training in a set-up outside the generalist's training range (docs/suite.md "Set-ups")
    benchmark_setup: str | None = "deployment"

    def check_available(self) -> None:
        return None

    def tasks(self) -> tuple[str, ...]:
        from delock.suites.spec import TASKS

        return tuple(TASKS)

    def config(self, image_size: int = 64, action_repr: str | None = None, sim_workers: int = 2,
               setup: Any = None, **options: Any) -> SuiteConfig:
        extra = {} if action_repr is None else {"action_repr": action_repr}
        extra |= {} if setup is None else {"setup": setup}
        return SuiteConfig(image_size=image_size, **extra, **options)

    def setup(self, spec: str | Mapping[str, Any] | None) -> Setup:
        if spec is None:
            return DEFAULT
        return get_setup(spec) if isinstance(spec, str) else Setup.from_dict(dict(spec))

    def setup_record(self, setup: Setup) -> Mapping[str, Any] | None:
        return None if setup == DEFAULT else asdict(setup)

    def owns(self, config: Any) -> bool:
        return isinstance(config, SuiteConfig)

    def make_env(self, task: str, num_envs: int, config: SuiteConfig):
        from delock.suites.tabletop.env import TabletopEnv

        return TabletopEnv(task, num_envs=num_envs, config=config)

    def generate_demos(self, source: str, episodes: int, seed: int, config: SuiteConfig, condition=None):
        from delock.suites.tabletop.demos import generate_demos

        return generate_demos(source, episodes, seed, config, condition)


TABLETOP = TabletopSuite()
