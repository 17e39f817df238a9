"""What a recipe tunes on validation seeds (`delock.selection`): ties go to the safe value, a recipe
that tunes nothing evaluates nothing, RETAIN's merge is exact at its ends."""

import pytest
import torch

from delock.backends.tiny import TinyVLA, TinyVLAConfig
from delock.pretrain import vocabulary
from delock.recipes import get_recipe
from delock.selection import (
    LAMBDA_EXTENSION,
    W_EXTENSION,
    GridExtension,
    Selection,
    choose,
    extended_sweep,
    merged,
    past_the_edge,
    select,
)


def test_choose_takes_the_best_and_breaks_ties_toward_the_safe_value():
    assert choose({1.0: 0.5, 1.5: 0.7, 2.0: 0.7}, prefer=1.0) == 1.5
    assert choose({1.0: 0.5, 2.0: 0.5}, prefer=1.0) == 1.0
    assert choose({1e-6: 0.6, 1e-2: 0.73, 1.0: 0.73}, prefer=1e-6) == 1e-2  # λ: ties to the smallest


def test_a_choice_at_the_edge_of_its_grid_extends_the_grid_until_it_lies_inside():
    # a score that peaks at 5: the grid 1..3 chooses its edge, so 6 is tried, then the choice (6) is
    # the edge again and 12 is tried: 6 wins and lies inside
    peak = lambda w: -abs(w - 5.0)  # noqa: E731
    scores = extended_sweep(peak, (1.0, 1.25, 1.5, 2.0, 3.0), 1.0, W_EXTENSION)
    assert sorted(scores) == [1.0, 1.25, 1.5, 2.0, 3.0, 6.0, 12.0] and choose(scores, 1.0) == 6.0
    # inside the grid: nothing is added; at w = 1, CPG's lower bound, nothing is added either
    assert sorted(extended_sweep(lambda w: -abs(w - 1.5), (1.0, 1.5, 2.0), 1.0, W_EXTENSION)) == [1.0, 1.5, 2.0]
    assert sorted(extended_sweep(lambda w: -w, (1.0, 2.0), 1.0, W_EXTENSION)) == [1.0, 2.0]
    # λ grows both ways by decades of 100, at most twice: a score that keeps rising stops at the limit
    assert past_the_edge((1e-6, 1e-4, 1e-2, 1.0), 1.0, LAMBDA_EXTENSION, 0) == 100.0
    assert past_the_edge((1e-6, 1e-4, 1e-2, 1.0), 1e-6, LAMBDA_EXTENSION, 0) == pytest.approx(1e-8)
    assert past_the_edge((1e-6, 1e-4, 1e-2, 1.0), 1e-2, LAMBDA_EXTENSION, 0) is None
    rising = extended_sweep(lambda lam: lam, (1e-4, 1.0), 1e-4, LAMBDA_EXTENSION)
    assert sorted(rising) == [1e-4, 1.0, 100.0, 1e4]
    # the bound holds: nothing past it
    assert past_the_edge((1.0, 8.0), 8.0, GridExtension(2.0, 1.0, 12.0), 0) is None
    with pytest.raises(ValueError, match="factor > 1"):
        GridExtension(1.0, 0.0, 1.0)


def test_a_recipe_that_tunes_nothing_evaluates_nothing():
    # policy and base are never touched: sft has no w and no α to choose
    assert select(get_recipe("sft"), None, None, {"task": "T6"}, (1.0, 2.0), trials=2) == Selection()
    assert Selection().to_json() == {"guidance_scale": 1.0}
    full = Selection(2.0, {1.0: 0.5, 2.0: 0.75}, 0.5, {0.25: 0.6, 0.5: 0.7})
    assert full.to_json() == {"guidance_sweep": {"1": 0.5, "2": 0.75}, "alpha_sweep": {"0.25": 0.6, "0.5": 0.7},
                              "alpha": 0.5, "guidance_scale": 2.0}


def test_the_merge_is_the_base_at_zero_and_the_fine_tune_at_one():
    torch.manual_seed(0)
    base = TinyVLA(TinyVLAConfig.preset("debug", words=vocabulary([])))
    tuned = TinyVLA(base.cfg)
    for a, b in ((0.0, base), (1.0, tuned)):
        m = merged(tuned, base, a)
        assert not m.training and all(torch.equal(m.state_dict()[k], b.state_dict()[k]) for k in b.state_dict())
    half = merged(tuned, base, 0.5).state_dict()
    k = next(k for k in half if k.startswith("vision."))
    torch.testing.assert_close(half[k], (tuned.state_dict()[k] + base.state_dict()[k]) / 2)


@pytest.mark.parametrize("name, tunes", [("delock", "w"), ("retain", "alpha"), ("delock_no_cpg", None)])
def test_each_recipe_says_what_it_tunes(name, tunes):
    recipe = get_recipe(name)
    assert bool(recipe.cpg) == (tunes == "w") and bool(recipe.merge_alphas) == (tunes == "alpha")


def test_every_tuned_recipe_gets_the_same_validation_budget():
    """RETAIN's α grid has as many candidates as the CPG recipes' w grid, and reaches past the
    value the last benchmark picked at its old edge (0.25) on both sides of the middle."""
    from delock.recipes import RECIPES
    from delock.reproduce import ReproduceConfig

    budget = len(ReproduceConfig.guidance_scales)
    for recipe in RECIPES.values():
        if recipe.merge_alphas:
            assert len(recipe.merge_alphas) == budget, recipe.name
            assert min(recipe.merge_alphas) <= 0.1 and max(recipe.merge_alphas) >= 0.9, recipe.name
