"""LeRobot backend tests: they run in .venv-lerobot (`make setup-lerobot`, `make test-lerobot`) and
are skipped, with that reason, where LeRobot is not installed (the main .venv is Python 3.11)."""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # nothing may come from a hub
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(scope="session")
def tiny_models():
    from delock.backends.lerobot.testing import tiny_policy, tiny_processors

    out = {}
    for kind in ("pi05", "pi0"):
        policy = tiny_policy(kind, seed=1)
        out[kind] = (policy, tiny_processors(policy)[0])
    return out
