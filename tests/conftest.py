"""Fixtures shared by the main venv's tests and tests/lerobot_backend (each venv runs its own half)."""

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CLIENT_PYTHON = Path(os.environ.get("DELOCK_OPENPI_CLIENT_PYTHON", REPO / ".venv-openpi-client" / "bin" / "python"))


@pytest.fixture(scope="session")
def client_python() -> Path:
    """The stock openpi-client's python (its own venv: it pins numpy < 2; `make
    setup-openpi-client`). Missing, the test skips, except under CI, where it fails."""
    if not CLIENT_PYTHON.exists():
        reason = f"no openpi-client venv at {CLIENT_PYTHON}: run `make setup-openpi-client`"
        if os.environ.get("CI"):
            pytest.fail(reason)
        pytest.skip(reason)
    return CLIENT_PYTHON
