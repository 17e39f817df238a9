"""The post-training budget (steps, learning rate) is the set-up's, the same for every recipe, and a
run directory keeps the one it started with."""

import json

import pytest

from delock.posttrain import POSTTRAIN_BUDGETS, PosttrainBudget, PosttrainConfig, posttrain_budget
from delock.posttrain import run as posttrain
from delock.reproduce import ReproduceConfig, check_budget


def test_each_set_up_has_a_budget_and_an_unlisted_one_gets_the_defaults():
    assert posttrain_budget(None) == posttrain_budget("default") == POSTTRAIN_BUDGETS["default"]
    assert (posttrain_budget("default").steps, posttrain_budget("default").lr) == (1000, 1e-3)  # the v1–v7 benchmark's
    # benchmark v2's: chosen with SFT on v7, its check met on v8 (docs/model_card.md)
    assert (posttrain_budget("deployment").steps, posttrain_budget("deployment").lr) == (2000, 3e-4)
    assert posttrain_budget("no such set-up") == POSTTRAIN_BUDGETS["default"]
    # a candidate or stored set-up (a mapping, as `setup_calibration --override` passes one) by its name
    assert posttrain_budget({"name": "deployment", "light": 0.85}) == posttrain_budget("deployment")
    assert posttrain_budget({"name": "deployment+rotation_deg=15"}) == POSTTRAIN_BUDGETS["default"]
    for budget in POSTTRAIN_BUDGETS.values():
        assert budget.where  # each names the study that chose it
    with pytest.raises(ValueError, match="steps > 0 and lr > 0"):
        PosttrainBudget(0, 1e-3, "x")
    with pytest.raises(ValueError, match="steps > 0 and lr > 0"):
        PosttrainBudget(1000, -1.0, "x")


def test_reproduce_post_trains_every_recipe_with_its_set_ups_budget_unless_told(tmp_path):
    for setup in ("default", "deployment"):
        cfg = ReproduceConfig(setup=setup, out=tmp_path).resolved()
        assert (cfg.steps, cfg.lr) == (posttrain_budget(setup).steps, posttrain_budget(setup).lr)
    cfg = ReproduceConfig(setup="deployment", steps=50, lr=2e-4, out=tmp_path).resolved()
    assert (cfg.steps, cfg.lr) == (50, 2e-4)
    # 0 is no budget: refused, not read as "the default" (it was, before `is None`)
    for bad in ({"steps": 0}, {"lr": 0.0}, {"lr": -1e-3}):
        with pytest.raises(ValueError, match="set-up's budget"):
            ReproduceConfig(out=tmp_path, **bad).resolved()
        with pytest.raises(ValueError, match="set-up's budget"):
            PosttrainConfig(**bad)


def test_a_run_directory_refuses_another_budget_before_any_work(tmp_path):
    first = ReproduceConfig(out=tmp_path, steps=300, lr=1e-3).resolved()
    check_budget(tmp_path, first)
    check_budget(tmp_path, first)  # the same budget resumes
    assert json.loads((tmp_path / "budget.json").read_text()) == {"steps": 300, "lr": 1e-3, "demos": 100}
    with pytest.raises(ValueError, match="choose another --out"):
        check_budget(tmp_path, ReproduceConfig(out=tmp_path, steps=300, lr=3e-4).resolved())


def test_posttrain_records_the_budget_it_trained_with(tmp_path):
    run = posttrain(PosttrainConfig(task="T6", recipe="sft", demos=2, steps=4, batch_size=8, setup="deployment",
                                    out=tmp_path / "run"))
    train = json.loads((run / "metadata.json").read_text())["train"]
    assert (train["steps"], train["lr"]) == (4, posttrain_budget("deployment").lr)
