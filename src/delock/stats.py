"""Paired comparisons of two recipes' trials: the difference in success and its bootstrap interval.

Two recipes of a `delock reproduce` run share, per (task, training seed), their post-training
data, and per condition their test seeds and noise, so their trials pair up one to one. The
interval comes from a two-stage bootstrap that follows how the data were made: the training
seeds of each task are resampled (post-training is the larger source of variation), then the
paired trials within each chosen (task, seed). Pure functions; `report.pairwise_table` prints them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PairedDifference:
    mean: float          # mean of A − B over the paired trials (success 1/0: a rate difference)
    low: float           # the 95% interval's ends (percentile bootstrap)
    high: float
    trials: int          # paired trials
    seeds: int           # training seeds (the fewest of any task)

    @property
    def verdict(self) -> str:
        """"A" or "B" when the interval excludes 0 and there are >= 3 training seeds, else "level"."""
        if self.seeds >= 3 and self.low > 0:
            return "A"
        if self.seeds >= 3 and self.high < 0:
            return "B"
        return "level"


def paired_bootstrap(diffs: Mapping[tuple[str, int], np.ndarray], samples: int = 4000, seed: int = 0,
                     level: float = 0.95) -> PairedDifference:
    """`diffs[(task, training seed)]`: the paired trials' A − B (one value per trial). Each
    bootstrap sample draws, per task, as many training seeds as it has (with replacement), and for
    each drawn seed as many of its trials as it has; the statistic is the mean over the drawn trials."""
    if not diffs:
        raise ValueError("no paired trials to compare")
    by_task: dict[str, list[np.ndarray]] = {}
    for (task, _), d in sorted(diffs.items()):
        d = np.asarray(d, dtype=np.float64)
        if d.ndim != 1 or not d.size:
            raise ValueError(f"paired differences of {task!r} must be a non-empty 1-D array")
        by_task.setdefault(task, []).append(d)
    rng = np.random.default_rng(seed)
    total, count = np.zeros(samples), np.zeros(samples)
    for groups in by_task.values():  # vectorized over the bootstrap samples
        sizes = np.array([d.size for d in groups])
        padded = np.zeros((len(groups), sizes.max()))
        for i, d in enumerate(groups):
            padded[i, : d.size] = d
        k = rng.integers(0, len(groups), size=(samples, len(groups)))
        n = sizes[k][..., None]
        idx = np.floor(rng.random((samples, len(groups), sizes.max())) * n).astype(np.int64)
        keep = np.arange(sizes.max()) < n
        total += (padded[k[..., None], idx] * keep).sum(axis=(1, 2))
        count += sizes[k].sum(axis=1)
    stats = total / count
    alpha = (1 - level) / 2
    every = np.concatenate([d for groups in by_task.values() for d in groups])
    return PairedDifference(float(every.mean()), float(np.quantile(stats, alpha)), float(np.quantile(stats, 1 - alpha)),
                            int(every.size), min(len(g) for g in by_task.values()))
