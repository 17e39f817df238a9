"""The Suite protocol: what the evaluator, the data command and pre-/post-training need from a suite.

A suite is a set of lock-in tasks with an environment, a config type and an expert that writes
demos in the dataset format of `delock.data`. The registry (`suites.registry.SUITES`) maps a name
to its suite object; nothing outside the registry compares a suite's name as a string.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable


@runtime_checkable
class Suite(Protocol):
    name: str
    # the evaluator's default starting-noise scale for the sampler on this suite (EvalConfig)
    noise_scale: float
    # pre-training options this suite understands: PretrainConfig field -> config field
    pretrain_options: Mapping[str, str]
    # CLI commands the suite implements itself: command name -> "module:Config:function"
    commands: Mapping[str, str]
    # instructions each pre-training scene is recorded under by default (contrast pairs need 2)
    default_instructions_per_scene: int
    # the privileged labels its demos carry for co-training losses (DemoDataset fields:
    # "grounding", "objects", "goal_places"), so a loss that needs one is refused before any data
    demo_labels: frozenset[str]
    # the set-up `delock reproduce` runs the benchmark in unless told (None: the suite's default)
    benchmark_setup: str | None

    def check_available(self) -> None:
        """Raise ImportError with the install command when the suite's extra is missing."""

    def tasks(self) -> tuple[str, ...]:
        """The suite's task ids (needs no simulator)."""

    def config(self, image_size: int = 64, action_repr: str | None = None, sim_workers: int = 2,
               setup: Any = None, **options: Any) -> Any:
        """The suite's frozen config (action_repr None: the config's own default; setup None: the
        suite's default set-up, else one `setup()` returned); `options` are config fields of this
        suite's own."""

    def setup(self, spec: str | Mapping[str, Any] | None) -> Any:
        """The suite's set-up (what the cameras see, how commands are executed): by name, from the
        dict a run record or dataset stored, or None for the default; a clear error for one it has not."""

    def setup_record(self, setup: Any) -> Mapping[str, Any] | None:
        """What a run record stores of a set-up (None: the default, so older records read the same)."""

    def owns(self, config: Any) -> bool:
        """Whether `config` is this suite's config type."""

    def make_env(self, task: str, num_envs: int, config: Any) -> Any:
        """A batched environment of `task` (gymnasium-style reset / step over num_envs rows)."""

    def generate_demos(self, source: str, episodes: int, seed: int, config: Any, condition: Any = None) -> Any:
        """`episodes` successful expert demos of a task ("T1"...) or of "pretrain" (a DemoDataset)."""
