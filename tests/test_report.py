"""The report's multi-seed views, on hand-built job records."""

import pytest

from types import SimpleNamespace

from delock.report import (NothingToPlot, collect, lockin_table, markdown_table, missing_jobs, per_seed_table,
                           plot_success_bars, summary_table)


def _job(recipe, seed, task, novel, trained, trials=20):
    return {"job": {"recipe": recipe, "task": task, "seed": seed},
            "conditions": [{"task": task, "condition": "in_distribution", "successes": trained, "trials": trials,
                            "locked_in": 0},
                           {"task": task, "condition": "novel_right", "successes": novel, "trials": trials,
                            "locked_in": 0}]}


def test_per_seed_table_sums_novel_prompts_of_the_run_tasks_per_seed():
    jobs = [_job("sft", 0, "T6", 1, 19), _job("sft", 1, "T6", 3, 18), _job("delock", 0, "T6", 12, 17),
            _job("delock", 1, "T6", 15, 20), _job("delock", 0, "T5", 7, 20),
            _job("pretrained", 0, "T6", 20, 20)]
    table = per_seed_table(jobs, tasks=("T5", "T6"))
    assert "| recipe | seed 0 | seed 1 |" in table
    assert "| sft | 1/20 | 3/20 |" in table
    assert "| delock | 19/40 | 15/20 |" in table  # T5 only ran on seed 0
    assert "pretrained" not in table
    assert "| delock | 12/20 | 15/20 |" in per_seed_table(jobs, tasks=("T6",))


def test_summary_sums_concept_spatial_ood_trained_and_lock_in_over_the_run_tasks():
    jobs = [_job("sft", 0, "T6", 1, 19), _job("sft", 0, "T2", 5, 18), _job("sft", 1, "T6", 3, 20),
            _job("sft", 1, "T2", 6, 17), _job("delock", 0, "T6", 12, 17), _job("delock", 0, "T8", 9, 20)]
    jobs[0]["conditions"][1]["locked_in"] = 15
    jobs[0]["conditions"].append({"task": "T6", "condition": "ood_location", "successes": 4, "trials": 20,
                                  "locked_in": 0})
    table = summary_table(jobs, tasks=("T2", "T6"))  # T8 is not a task of this run
    assert "| recipe | novel | concept | spatial | OOD | trained | lock-in |" in table
    # seed 0: novel 1 + 5, concept (T2) 5, spatial (T6) 1, OOD 4, trained 37, lock-in 15; seed 1: 9, 6, 3, –, 37, 0
    assert "| sft | 7.5/40 (6–9) | 5.5/20 (5–6) | 2.0/20 (1–3) | 4/20 | 37.0/40 (37–37) | 7.5/40 (0–15) |" in table
    assert "| delock | 12/20 | – | 12/20 | – | 17/20 | 0/20 |" in table


def test_lock_in_table_of_a_run_without_novel_prompts_says_so():
    jobs = [_job("sft", 0, "T6", 1, 19)]
    assert "| sft | 0/20 |" in lockin_table(collect(jobs))
    jobs[0]["conditions"] = [c for c in jobs[0]["conditions"] if c["condition"] == "in_distribution"]
    assert lockin_table(collect(jobs)) == "(no novel prompts in this run)"


def test_cells_of_several_seeds_are_mean_and_range():
    jobs = [_job("sft", 0, "T6", 1, 19), _job("sft", 1, "T6", 4, 18), _job("sft", 2, "T6", 4, 20)]
    table = markdown_table(collect(jobs), "table2")
    assert "| sft | 3.0/20 (1–4) |" in table


def test_success_bars_plot_seeds_with_equal_rates_and_refuse_an_empty_run(tmp_path):
    """Three seeds at 19/20 have a mean that differs from 0.95 in the last bit: the error bar must
    not come out negative (matplotlib refuses it, and the figure would silently go stale)."""
    jobs = [_job("frozen_vis", s, "T2", 19, 19) for s in range(3)] + [_job("sft", s, "T2", 3, 18) for s in range(3)]
    plot_success_bars(collect(jobs), tmp_path / "bars.png")
    assert (tmp_path / "bars.png").stat().st_size > 0
    with pytest.raises(NothingToPlot):
        plot_success_bars({}, tmp_path / "empty.png")


def test_missing_jobs_names_the_runs_jobs_without_a_result():
    """A run in progress (or shards not all merged) sums each recipe over different tasks and seeds:
    the report names what is missing (jobs of another task or recipe left in the folder do not count)."""
    cfg = SimpleNamespace(seeds=2, tasks=("T5", "T6"), recipes=("sft", "delock"))
    jobs = [_job(r, s, t, 1, 1) for s in (0, 1) for t in ("T5", "T6") for r in ("sft", "delock")]
    assert missing_jobs(jobs, cfg) == []
    partial = [j for j in jobs if (j["job"]["seed"], j["job"]["task"]) != (1, "T6")] + [_job("retain", 0, "T8", 1, 1)]
    assert missing_jobs(partial, cfg) == ["T6-sft-s1", "T6-delock-s1"]
