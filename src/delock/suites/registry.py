"""Suite registry: a suite name -> its `Suite` (environment, config, tasks, demo generator).

The evaluator, the data command, pre- and post-training and the CLI route through here, so
`--suite libero` works where `--suite tabletop` (the default) does. LIBERO's simulator modules are
imported only when that suite is used (they need the `delock[libero]` extra).
"""

from __future__ import annotations

from typing import Any

from delock.suites.base import Suite
from delock.suites.libero.suite import LIBERO
from delock.suites.tabletop.suite import TABLETOP

SUITES: dict[str, Suite] = {s.name: s for s in (TABLETOP, LIBERO)}
DEFAULT_SUITE = TABLETOP.name


def get_suite(name: str) -> Suite:
    """The suite called `name`; a clear error listing the known ones otherwise."""
    try:
        return SUITES[name]
    except KeyError:
        raise ValueError(f"unknown suite {name!r}; expected one of {list(SUITES)}") from None


def suite_of(config: Any) -> Suite:
    """The suite a config object belongs to."""
    for suite in SUITES.values():
        if suite.owns(config):
            return suite
    raise TypeError(f"{type(config).__name__} is no suite's config (known suites: {list(SUITES)})")


def suite_tasks(name: str) -> tuple[str, ...]:
    """The task ids a suite has (tabletop: T1..T8, libero: T1, T2, T5, T6). Needs no simulator."""
    return get_suite(name).tasks()


def suite_config(name: str, **kwargs):
    """The suite's frozen config (tabletop: SuiteConfig, libero: LiberoConfig)."""
    return get_suite(name).config(**kwargs)


def make_env(task: str, num_envs: int, config):
    """A batched environment of `task` for the suite the config belongs to."""
    return suite_of(config).make_env(task, num_envs, config)


def generate_demos(name: str, source: str, episodes: int, seed: int, config, condition=None):
    return get_suite(name).generate_demos(source, episodes, seed, config, condition)
