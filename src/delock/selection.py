"""What a recipe tunes on validation seeds, and how: CPG's w, RETAIN's α, the vision anchor's λ.

The recipe says what it tunes (`Recipe.cpg`: w over the guidance scales, on the novel prompts;
`Recipe.merge_alphas`: α over its grid, on every condition); the benchmark's λ is chosen once per
run from a sweep of delock_no_cpg (`choose`, ties to the smallest λ). A w or λ chosen at the edge
of its grid extends the grid (`extended_sweep`: w upward, λ both ways) until the choice lies
inside. Every choice is made on validation seeds and ties go to the safe value (w = 1, α = 1: the
unmerged fine-tune), so the test seeds only ever report it.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from delock.evaluate import EvalConfig, evaluate_policy, novel_conditions
from delock.merge import interpolate_state_dicts
from delock.recipes import Recipe
from delock.run import as_record


@dataclass(frozen=True)
class Selection:
    """A job's choices and the validation scores they came from (None: the recipe tunes nothing there)."""

    guidance_scale: float = 1.0
    guidance_sweep: dict[float, float] | None = None
    alpha: float | None = None
    alpha_sweep: dict[float, float] | None = None

    def to_json(self) -> dict:
        """The job file's "selection" block."""
        out: dict = {}
        if self.guidance_sweep is not None:
            out["guidance_sweep"] = {f"{k:g}": v for k, v in self.guidance_sweep.items()}
        if self.alpha_sweep is not None:
            out["alpha_sweep"] = {f"{k:g}": v for k, v in self.alpha_sweep.items()}
            out["alpha"] = self.alpha
        out["guidance_scale"] = self.guidance_scale
        return out


def choose(scores: dict[float, float], prefer: float) -> float:
    """Highest validation score; ties go to the value closest to `prefer` (the safe default)."""
    return max(scores, key=lambda k: (round(scores[k], 9), -abs(k - prefer)))


@dataclass(frozen=True)
class GridExtension:
    """How a grid grows when its choice lands on an edge: one value `factor` times past the largest
    (or 1/`factor` before the smallest), within [low, high], at most `limit` values in all."""

    factor: float
    low: float
    high: float
    limit: int = 2

    def __post_init__(self) -> None:
        if not (self.factor > 1 and 0 <= self.low < self.high and self.limit >= 0):
            raise ValueError(f"a grid extension needs factor > 1, 0 <= low < high, limit >= 0: {self}")


# CPG's w grows upward only: w = 1 (plain sampling) is its lower bound, not an edge to pass.
W_EXTENSION = GridExtension(factor=2.0, low=1.0, high=12.0)
# the anchor's λ (a log-spaced grid): 100 times past an edge, two values at most
LAMBDA_EXTENSION = GridExtension(factor=100.0, low=1e-10, high=1e4)


def past_the_edge(grid: Sequence[float], chosen: float, extension: GridExtension, added: int) -> float | None:
    """The next value to try when `chosen` sits on an edge of `grid` (None: inside the grid, at a
    bound of the extension, or `added` values already tried). Pure."""
    if added >= extension.limit or len(grid) < 2:
        return None
    if chosen == max(grid) and chosen * extension.factor <= extension.high:
        return chosen * extension.factor
    if chosen == min(grid) and chosen / extension.factor >= extension.low and chosen > extension.low:
        return chosen / extension.factor
    return None


def extended_sweep(score: Any, grid: Sequence[float], prefer: float, extension: GridExtension) -> dict[float, float]:
    """`score(value)` over `grid`, then past whichever edge the choice lands on, until it lands inside
    (or the extension's bounds or limit): a value chosen at the edge of its grid is not a choice."""
    scores = {v: score(v) for v in grid}
    added = 0
    while (nxt := past_the_edge(sorted(scores), choose(scores, prefer), extension, added)) is not None:
        scores[nxt] = score(nxt)
        added += 1
    return scores


def success_rate(results) -> float:
    return sum(r.successes for r in results) / sum(r.trials for r in results)


def guidance_sweep(policy, record, scales: Sequence[float], trials: int) -> dict[float, float]:
    """Validation success on the novel prompts for each w (w only acts when τ⁺ ≠ τ⁻)."""
    record = as_record(record)
    names = novel_conditions(record.task)
    if not names:
        return {}
    cfg = EvalConfig(trials=trials, split="validation")
    return {w: success_rate(evaluate_policy(policy, record, cfg, w, conditions=names)) for w in scales}


def merged(finetuned: Any, base: Any, alpha: float) -> Any:
    """RETAIN's θ = α·θ_ft + (1−α)·θ_pre as a model of the base's class (LoRA-exact, `merge`)."""
    model = copy.deepcopy(base)
    model.load_state_dict(interpolate_state_dicts(finetuned.state_dict(), base.state_dict(), alpha))
    return model.eval()


def alpha_sweep(finetuned: Any, base: Any, record, alphas: Sequence[float], trials: int) -> dict[float, float]:
    """Validation success on every condition of the task for each merge α."""
    cfg = EvalConfig(trials=trials, split="validation")
    return {a: success_rate(evaluate_policy(merged(finetuned, base, a), record, cfg)) for a in alphas}


def select(recipe: Recipe, policy: Any, base: Any, record, scales: Sequence[float], trials: int) -> Selection:
    """Everything `recipe` tunes, chosen on `trials` validation trials per condition."""
    w, sweep = 1.0, None
    if recipe.cpg and novel_conditions(record.task):
        sweep = extended_sweep(lambda w: guidance_sweep(policy, record, (w,), trials)[w], scales, 1.0, W_EXTENSION)
        w = choose(sweep, prefer=1.0)
    alpha, scores = None, None
    if recipe.merge_alphas:
        scores = alpha_sweep(policy, base, record, recipe.merge_alphas, trials)
        alpha = choose(scores, prefer=1.0)
    return Selection(w, sweep, alpha, scores)
