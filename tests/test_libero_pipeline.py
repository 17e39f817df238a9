"""The LIBERO suite end to end through the CLI: pretrain -> posttrain -> eval (-> reproduce).

Needs the `delock[libero]` extra (make test-libero). Tiny on purpose: the debug model at 32 px,
2 pre-training episodes, 2 demos, 2 training steps, 1 trial per condition, one simulator process.
What it checks is the wiring (the suite's generator, the model sized from LIBERO data, the suite
recorded with the run), not success rates.
"""

import json

import pytest

from delock.cli import main
from delock.suites.libero import available

pytestmark = [
    pytest.mark.skipif(not available(), reason="LIBERO extra not installed (pip install 'delock[libero]' / make setup-libero)"),
    pytest.mark.slow,
]

SIZE = "32"


@pytest.fixture(scope="module")
def generalist(tmp_path_factory):
    out = tmp_path_factory.mktemp("libero") / "generalist"
    main(["pretrain", "--suite", "libero", "--episodes", "2", "--steps", "3", "--batch-size", "4",
          "--warmup-steps", "1", "--size", "debug", "--image-size", SIZE, "--sim-workers", "1", "--out", str(out)])
    return out / "model"


def test_pretrain_sizes_the_model_from_libero_data(generalist):
    cfg = json.loads((generalist / "config.json").read_text())
    meta = json.loads((generalist / "metadata.json").read_text())
    assert (cfg["state_dim"], cfg["action_dim"], cfg["image_size"]) == (8, 7, 32)
    assert cfg["cameras"] == ["third_person", "wrist"]
    assert meta["suite"] == "libero" and meta["frames"] > 50


def test_posttrain_then_eval_on_libero(generalist, tmp_path):
    run = tmp_path / "t6"
    main(["posttrain", "--suite", "libero", "--task", "T6", "--recipe", "delock", "--base", str(generalist),
          "--demos", "2", "--steps", "2", "--batch-size", "4", "--sim-workers", "1", "--out", str(run)])
    meta = json.loads((run / "metadata.json").read_text())
    assert meta["suite"] == "libero" and meta["task"] == "T6" and meta["trained_prompt"] == "put mug on left plate"
    main(["eval", "--run", str(run), "--trials", "1"])  # the recorded suite picks LiberoEnv
    report = json.loads((run / "eval_test_w1.json").read_text())
    assert [c["condition"] for c in report["conditions"]] == ["in_distribution", "novel_right"]
    assert all(c["trials"] == 1 and c["per_trial"][0]["steps"] >= 1 for c in report["conditions"])


def test_reproduce_on_libero_tiny(generalist, tmp_path):
    out = tmp_path / "repro"
    main(["reproduce", "--suite", "libero", "--quick", "--tasks", "T6", "--recipes", "delock", "--base", str(generalist),
          "--demos", "2", "--steps", "2", "--trials", "1", "--val-trials", "1", "--guidance-scales", "2.0",
          "--workers", "1", "--out", str(out)])
    job = json.loads((out / "jobs" / "T6-delock-s0.json").read_text())
    assert job["selection"]["guidance_sweep"].keys() == {"2"}  # CPG's w chosen on validation seeds
    assert {c["condition"] for c in job["conditions"]} == {"in_distribution", "novel_right"}
    assert json.loads((out / "runs" / "T6-delock-s0" / "metadata.json").read_text())["suite"] == "libero"
    assert "libero suite" in (out / "tables.md").read_text()
