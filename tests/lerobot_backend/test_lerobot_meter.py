"""The offline lock-in meter on a LeRobot run: frames of its own LeRobotDataset, its base checkpoint
as the reference, no simulator (`delock analyze meter --checkpoint <run> --prompt …`)."""

import json
import math

import pytest

pytest.importorskip("lerobot", reason="LeRobot is not installed in this venv (make setup-lerobot; make test-lerobot)")

from delock.analysis.commands import MeterConfig, meter  # noqa: E402

NOVEL = "put mug on right plate"


def test_the_meter_runs_on_a_lerobot_runs_own_frames(posttrained, tmp_path):
    from delock.backends.lerobot.testing import tiny_lerobot

    root, _ = posttrained
    with tiny_lerobot():
        rows = meter(MeterConfig(checkpoint=root / "run", prompt=(NOVEL,), frames=4, out=tmp_path / "m.json"))
        # the run against itself: the same sampler, frames and noise give a ratio of exactly 1
        own = meter(MeterConfig(checkpoint=root / "run", reference=root / "run", prompt=(NOVEL,), frames=4))
    (r,) = rows
    assert (r["prompt"], r["frames"]) == (NOVEL, 4)
    assert r["shift"] > 0 and r["reference_shift"] > 0 and math.isfinite(r["ratio"])
    assert own[0]["ratio"] == 1.0 and own[0]["shift"] == r["shift"]
    report = json.loads((tmp_path / "m.json").read_text())
    assert report["trained"] == "put mug on left plate" and report["rows"][0]["prompt"] == NOVEL


def test_the_meter_on_a_lerobot_run_says_what_it_needs(posttrained):
    root, _ = posttrained
    with pytest.raises(ValueError, match="pass --prompt"):
        meter(MeterConfig(checkpoint=root / "run"))
    with pytest.raises(ValueError, match="is the trained one"):  # before any weights load
        meter(MeterConfig(checkpoint=root / "run", prompt=("put mug on left plate",), frames=2))
