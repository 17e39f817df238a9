"""Backend registry: a backend name -> its `Backend` (the tiny VLA, LeRobot's pi0.5 / pi0 / SmolVLA).

A run records its backend's name (`RunRecord.backend`); loading, evaluating and serving a run go
through here. The LeRobot backends import LeRobot only when a run of theirs is loaded (they need
the `delock[lerobot]` extra, Python >= 3.12).
"""

from __future__ import annotations

from delock.backends.base import Backend
from delock.backends.lerobot.backend import LEROBOT_BACKENDS
from delock.backends.tiny.backend import TINY

BACKENDS: dict[str, Backend] = {b.name: b for b in (TINY, *LEROBOT_BACKENDS)}
DEFAULT_BACKEND = TINY.name


def get_backend(name: str) -> Backend:
    """The backend called `name`; a clear error listing the known ones otherwise."""
    try:
        return BACKENDS[name]
    except KeyError:
        raise ValueError(f"unknown backend {name!r}; expected one of {list(BACKENDS)}") from None
