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


@pytest.fixture(scope="session")
def posttrained(tmp_path_factory):
    """Export 2 embedded demos as a LeRobotDataset, write a tiny pi0.5 checkpoint, run a two-step
    DeLock post-train through the CLI (shared by the training and evaluation tests)."""
    from delock import cli
    from delock.backends.lerobot.testing import save_tiny_checkpoint, tiny_lerobot
    from delock.suites.tabletop.demos import generate_demos

    root = tmp_path_factory.mktemp("lerobot")
    demos = generate_demos("T6", 2, 0)
    cli.main(["data", "export-lerobot", "--dataset", str(demos.save(root / "demos")), "--out", str(root / "ds")])
    ckpt = save_tiny_checkpoint(root / "ckpt", "pi05", seed=3, cameras=tuple(demos.images))
    with tiny_lerobot():
        cli.main(["lerobot", "posttrain", "--policy-path", str(ckpt), "--dataset", str(root / "ds"),
                  "--out", str(root / "run"), "--steps", "2", "--batch-size", "2", "--log-every", "1",
                  "--lr", "1e-3", "--tokenizer", str(ckpt / "tokenizer"), "--threads", "1",
                  "--device", "cpu", "--num-workers", "0", "--dtype", "float32"])
    return root, demos
