"""DeLock for LeRobot's pi0.5, pi0 and SmolVLA (the optional extra `delock[lerobot]`).

    families.py   what differs between the three policies (ParamGroups for anchor/LoRA, two model seams)
    cpg.py        CPG inside LeRobot's `euler_integrate` (one prefix pass, one expert pass per step)
    data.py       LeRobotDataset → training batches; the embedded suite's demos → LeRobotDataset v3
    loss.py       LeRobot's flow loss with per-row noise (seed, step, row); what a LoRA run changed
    checkpoints.py  load a policy and its processors as lerobot-train does; the merged export
    backend.py    a run as a ChunkSampler (`delock eval`, `delock serve`)
    testing.py    tiny offline pi0.5/pi0 models and a local tokenizer (tests and the CPU benchmark only)

`delock lerobot posttrain` itself is orchestration: `delock/lerobot_posttrain.py`, on the shared
`posttrain.train_recipe`. LeRobot needs Python >= 3.12; `make setup-lerobot` builds its own venv.
"""

from __future__ import annotations


def require_lerobot() -> None:
    """Raise a clear error when LeRobot is not installed (it lives in its own venv)."""
    try:
        import lerobot  # noqa: F401
    except ImportError as err:
        raise ImportError("the LeRobot backends need LeRobot 0.6 (Python >= 3.12): `make setup-lerobot`, "
                          "then use .venv-lerobot/bin/delock") from err
