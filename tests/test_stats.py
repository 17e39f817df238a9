"""Paired comparisons: the bootstrap's closed forms, its verdict rule, and the report's pairwise table."""

import numpy as np
import pytest

from delock.report import pairwise_table, paired_trials
from delock.stats import PairedDifference, paired_bootstrap


def test_a_constant_difference_has_a_point_interval_and_needs_three_seeds_to_rank():
    three = {("T2", s): np.ones(20) for s in range(3)}
    d = paired_bootstrap(three)
    assert (d.mean, d.low, d.high, d.trials, d.seeds) == (1.0, 1.0, 1.0, 60, 3) and d.verdict == "A"
    two = {("T2", s): -np.ones(20) for s in range(2)}
    assert paired_bootstrap(two).verdict == "level"  # two seeds never carry a ranking
    assert PairedDifference(-0.2, -0.3, -0.1, 60, 3).verdict == "B"
    assert PairedDifference(0.2, -0.01, 0.4, 60, 3).verdict == "level"


def test_the_interval_covers_the_truth_and_zero_when_there_is_no_difference():
    rng = np.random.default_rng(0)
    noise = {(t, s): rng.choice([-1.0, 0.0, 1.0], size=40) for t in ("T2", "T6") for s in range(3)}
    d = paired_bootstrap(noise)
    assert d.low < 0 < d.high and d.verdict == "level"
    shifted = {k: (rng.random(40) < 0.6).astype(float) - (rng.random(40) < 0.3) for k in noise}
    d = paired_bootstrap(shifted)
    assert d.low < 0.3 < d.high and d.verdict == "A"
    assert paired_bootstrap(shifted, seed=1) != d and paired_bootstrap(shifted) == d  # seeded
    # a seed whose trials all went one way widens the interval: seeds are resampled, not pooled
    mixed = {("T2", 0): np.ones(40), ("T2", 1): np.zeros(40), ("T2", 2): np.zeros(40)}
    pooled = {("T2", 0): np.r_[np.ones(13), np.zeros(27)]}
    assert paired_bootstrap(mixed).high - paired_bootstrap(mixed).low > paired_bootstrap(pooled).high - paired_bootstrap(pooled).low
    with pytest.raises(ValueError, match="no paired trials"):
        paired_bootstrap({})


def _job(recipe, seed, trials):
    """A job dict as reproduce writes it: T2's novel_red and in_distribution, trial seed -> success."""
    conds = []
    for cond, outcome in trials.items():
        per = [{"seed": k, "success": bool(v)} for k, v in outcome.items()]
        conds.append({"task": "T2", "condition": cond, "per_trial": per, "successes": sum(outcome.values()),
                      "trials": len(outcome)})
    return {"job": {"recipe": recipe, "seed": seed}, "conditions": conds}


def test_the_pairwise_table_pairs_trials_by_condition_and_test_seed():
    jobs = []
    for s in range(3):
        jobs.append(_job("delock", s, {"novel_red": {k: 1 for k in range(10)}, "in_distribution": {k: 1 for k in range(10)}}))
        jobs.append(_job("sft", s, {"novel_red": {k: int(k < 2) for k in range(10)},
                                    "in_distribution": {k: 1 for k in range(5, 15)}}))  # only trials 5-9 shared
    diffs = paired_trials(jobs, "sft", "delock", "novel", ("T2",))
    assert set(diffs) == {("T2", 0), ("T2", 1), ("T2", 2)}
    np.testing.assert_array_equal(diffs[("T2", 0)], [0, 0] + [-1] * 8)
    assert paired_trials(jobs, "sft", "delock", "trained", ("T2",))[("T2", 1)].size == 5
    table = pairwise_table(jobs, ("T2",), samples=500)
    row = next(line for line in table.splitlines() if line.startswith("| sft | delock |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[2].startswith("-80.0 [") and cells[2].endswith("] delock")  # novel: delock ahead on every seed
    assert cells[3] == cells[2]                       # concept (T2's colour words) is all of it here
    assert cells[4] == "–" and cells[5] == "–"        # no spatial or OOD condition in these jobs
    assert cells[6].endswith("level") and cells[6].startswith("+0.0")


def test_the_claims_table_reads_each_claim_on_its_pair_and_says_holds_reversed_or_level():
    from delock.report import CLAIMS, claims_table

    ahead = {k: 1 for k in range(10)}
    behind = {k: int(k < 2) for k in range(10)}
    jobs = []
    for s in range(3):  # (b) on T2's colour word: the anchor ahead on every seed; (d) frozen level with it
        jobs.append(_job("delock_no_cpg", s, {"novel_red": ahead}))
        jobs.append(_job("no_vis_anchor", s, {"novel_red": behind}))
        jobs.append(_job("frozen_vis", s, {"novel_red": ahead}))
    rows = {line.split("|")[1].strip()[:3]: [c.strip() for c in line.strip("|").split("|")]
            for line in claims_table(jobs, ("T2",), samples=500).splitlines()[2:]}
    assert set(rows) == {c.label for c in CLAIMS}
    assert rows["(b)"][2].startswith("+80.0 [") and rows["(b)"][3:] == ["3", "holds"]
    assert rows["(d)"][2].startswith("+0.0") and rows["(d)"][4] == "level"
    assert rows["(a)"][2:] == ["–", "–", "–"] and rows["(c)"][2:] == ["–", "–", "–"]  # recipes not in the run
    two = [j for j in jobs if j["job"]["seed"] < 2]  # two seeds never carry a claim
    assert claims_table(two, ("T2",), samples=500).splitlines()[3].endswith("| 2 | level |")
    reversed_ = [_job("delock_no_cpg", s, {"novel_red": behind}) for s in range(3)] + \
        [_job("no_vis_anchor", s, {"novel_red": ahead}) for s in range(3)]
    assert "| reversed |" in claims_table(reversed_, ("T2",), samples=500)
