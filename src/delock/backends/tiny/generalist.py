"""Where the shipped tiny generalist lives, per suite (only the tabletop suite ships one)."""

from __future__ import annotations

from pathlib import Path

# the checkpoint directory in the package's assets (docs/model_card.md)
GENERALIST = Path(__file__).parents[2] / "assets" / "generalist"
# suite name -> its shipped generalist; other suites pre-train theirs (`delock pretrain --suite ...`)
SHIPPED_GENERALISTS: dict[str, Path] = {"tabletop": GENERALIST}


def shipped_generalist(suite: str) -> Path | None:
    return SHIPPED_GENERALISTS.get(suite)
