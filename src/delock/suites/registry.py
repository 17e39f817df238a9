"""Suite registry: a suite name -> its environment, config and demo generator.

The evaluator, the dataset command and the CLI route through here, so `--suite libero` works where
`--suite tabletop` (the default) does. LIBERO modules are imported only when that suite is used
(they need the `delock[libero]` extra).
"""

from __future__ import annotations

SUITES: tuple[str, ...] = ("tabletop", "libero")


def _check(name: str) -> None:
    if name not in SUITES:
        raise ValueError(f"unknown suite {name!r}; expected one of {list(SUITES)}")
    if name == "libero":
        from delock.suites.libero import available

        if not available():
            raise ImportError("the LIBERO suite needs the libero extra: pip install 'delock[libero]' (make setup-libero)")


def suite_tasks(name: str) -> tuple[str, ...]:
    """The task ids a suite has (tabletop: T1..T8, libero: T1, T2, T5, T6). Needs no simulator."""
    if name not in SUITES:
        raise ValueError(f"unknown suite {name!r}; expected one of {list(SUITES)}")
    if name == "libero":
        from delock.suites.libero.scenes import TASK_IDS

        return TASK_IDS
    from delock.suites.spec import TASKS

    return tuple(TASKS)


def suite_config(name: str, **kwargs):
    """The suite's frozen config (tabletop: SuiteConfig, libero: LiberoConfig) from shared fields."""
    _check(name)
    if name == "libero":
        from delock.suites.libero.config import LiberoConfig

        return LiberoConfig(**kwargs)
    from delock.suites.tabletop import SuiteConfig

    return SuiteConfig(**kwargs)


def suite_of(config) -> str:
    from delock.suites.libero.config import LiberoConfig

    return "libero" if isinstance(config, LiberoConfig) else "tabletop"


def make_env(task: str, num_envs: int, config):
    """A batched environment of `task` for the suite the config belongs to."""
    if suite_of(config) == "libero":
        _check("libero")
        from delock.suites.libero.env import LiberoEnv

        return LiberoEnv(task, num_envs, config)
    from delock.suites.tabletop import TabletopEnv

    return TabletopEnv(task, num_envs=num_envs, config=config)


def generate_demos(name: str, source: str, episodes: int, seed: int, config, condition=None):
    _check(name)
    if name == "libero":
        from delock.suites.libero.data import generate_demos as gen
    else:
        from delock.data import generate_demos as gen
    return gen(source, episodes, seed, config, condition)
