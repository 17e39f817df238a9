"""Shared by the bench scripts that compare arms of one training step: the arms take turns, round
by round, because this VM's speed drifts between minutes by more than the differences measured."""

from __future__ import annotations

import statistics
from typing import Callable


def interleaved_medians(steps: dict[str, Callable[[], float]], rounds: int, per_round: int,
                        warm_up: int = 3) -> dict[str, float]:
    """Each arm's median seconds per step over `rounds` rounds of `per_round` steps, the arms taking
    turns within each round, after `warm_up` steps each (the allocator's first steps)."""
    for step in steps.values():
        for _ in range(warm_up):
            step()
    times: dict[str, list[float]] = {name: [] for name in steps}
    for _ in range(rounds):
        for name, step in steps.items():
            times[name] += [step() for _ in range(per_round)]
    return {name: statistics.median(t) for name, t in times.items()}


def print_ratios(medians: dict[str, float], base: str, width: int = 30) -> None:
    """One line per arm: its median in ms per step and its ratio to the `base` arm's."""
    for name, median in medians.items():
        print(f"{name:{width}s} {median * 1e3:7.1f} ms/step  ×{median / medians[base]:.2f}")
