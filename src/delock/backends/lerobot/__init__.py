"""DeLock for LeRobot's pi0.5, pi0 and SmolVLA (the optional extra `delock[lerobot]`).

    families.py   what differs between the three policies (names for anchor/LoRA, two model seams)
    cpg.py        CPG inside LeRobot's `euler_integrate` (one prefix pass, one expert pass per step)
    recipes.py    delock's recipes on a LeRobot policy: LoRA groups, vision anchor, param groups
    data.py       LeRobotDataset → training batches; the embedded suite's demos → LeRobotDataset v3
    posttrain.py  `delock lerobot posttrain`: delock's trainer on a LeRobot policy, adapters + merged export
    testing.py    tiny offline pi0.5/pi0 models and a local tokenizer (tests and the CPU benchmark only)

LeRobot needs Python >= 3.12; `make setup-lerobot` builds its own venv.
"""

from __future__ import annotations


def require_lerobot() -> None:
    """Raise a clear error when LeRobot is not installed (it lives in its own venv)."""
    try:
        import lerobot  # noqa: F401
    except ImportError as err:
        raise ImportError("the LeRobot backends need LeRobot 0.6 (Python >= 3.12): `make setup-lerobot`, "
                          "then use .venv-lerobot/bin/delock") from err
