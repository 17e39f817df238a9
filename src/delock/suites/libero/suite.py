"""The LIBERO suite as a `Suite` (T1, T2, T5, T6; the simulator needs the `delock[libero]` extra)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from delock.suites.libero.config import LiberoConfig


@dataclass(frozen=True)
class LiberoSuite:
    name: str = "libero"
    noise_scale: float = 1.0  # pi0's sampling: chunks start from N(0, I)
    pretrain_options: dict = field(default_factory=dict)
    # CLI commands this suite implements itself (`delock suite show --suite NAME`): command -> target
    commands: dict = field(default_factory=lambda: {"suite show": "delock.suites.libero.show:ShowConfig:run"})
    default_instructions_per_scene: int = 1
    demo_labels: frozenset = frozenset()
    benchmark_setup: str | None = None  # LIBERO's scenes as the benchmark renders them

    def check_available(self) -> None:
        from delock.suites.libero import available

        if not available():
            raise ImportError("the LIBERO suite needs the libero extra: pip install 'delock[libero]' (make setup-libero)")

    def tasks(self) -> tuple[str, ...]:
        from delock.suites.libero.scenes import TASK_IDS

        return TASK_IDS

    def config(self, image_size: int = 64, action_repr: str | None = None, sim_workers: int = 2,
               setup: Any = None, **options: Any) -> LiberoConfig:
        self.setup(setup)  # the default (None) only
        self.check_available()
        extra = {} if action_repr is None else {"action_repr": action_repr}
        return LiberoConfig(image_size=image_size, workers=sim_workers, **extra, **options)

    def setup(self, spec: Any) -> None:
        """LIBERO's scenes come as the benchmark renders them: its one set-up is the default (None)."""
        if spec not in (None, "default"):
            raise ValueError(f"the libero suite has no set-up but its default, got {spec!r}")
        return None

    def setup_record(self, setup: Any) -> None:
        return None

    def owns(self, config: Any) -> bool:
        return isinstance(config, LiberoConfig)

    def make_env(self, task: str, num_envs: int, config: LiberoConfig):
        self.check_available()
        from delock.suites.libero.env import LiberoEnv

        return LiberoEnv(task, num_envs, config)

    def generate_demos(self, source: str, episodes: int, seed: int, config: LiberoConfig, condition=None):
        self.check_available()
        from delock.suites.libero.data import generate_demos

        return generate_demos(source, episodes, seed, config, condition)


LIBERO = LiberoSuite()
