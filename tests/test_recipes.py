"""Every recipe on the debug model: what trains, what is frozen, anchor and CPG on or off."""

import copy

import pytest
import torch

from delock.backends.tiny import TinyVLA, TinyVLAConfig
from delock.backends.tiny.backend import tiny_param_groups
from delock.recipes import RECIPES, get_recipe, prepare

WORDS = ("put", "mug", "on", "left", "right", "plate")

# recipe -> (vision trains, backbone trains fully, LoRA present, anchor, CPG)
EXPECTED = {
    "sft": (True, True, False, False, False),
    "no_vis_anchor": (True, False, True, False, True),
    "frozen_vis": (False, False, True, False, True),
    "delock_no_cpg": (True, False, True, True, False),
    "delock": (True, False, True, True, True),
    "retain": (True, True, False, False, False),
    "generalist_reference": (True, True, False, False, False),
    "spatial_forcing": (True, True, False, False, False),
}

@pytest.fixture(scope="module")
def base():
    torch.manual_seed(0)
    return TinyVLA(TinyVLAConfig.preset("debug", words=WORDS))

def test_every_recipe_is_covered():
    assert set(EXPECTED) == set(RECIPES)

@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_recipe_setup(base, name):
    vision_trains, backbone_full, has_lora, has_anchor, cpg = EXPECTED[name]
    recipe = get_recipe(name)
    model, anchor = prepare(recipe, copy.deepcopy(base), tiny_param_groups(base))
    params = dict(model.named_parameters())
    trains = {n for n, p in params.items() if p.requires_grad}
    vision = [n for n in params if n.startswith("vision.")]
    assert all((n in trains) == vision_trains for n in vision)
    lora = [n for n in params if "lora_" in n]
    assert bool(lora) == has_lora and all(n in trains for n in lora)
    backbone = [n for n in params if n.startswith(("prefix.blocks", "expert.blocks")) and "lora_" not in n]
    assert backbone and all((n in trains) == backbone_full for n in backbone)
    if has_lora:  # the small projections outside the backbones stay trainable, as in OpenPI
        assert all(n in trains for n in params if n.startswith(("expert.action_in", "expert.action_out")))
    assert (anchor is not None) == has_anchor
    if anchor is not None:
        assert set(anchor.names) == set(vision)
        assert anchor.penalty().item() == 0.0
    assert recipe.cpg == cpg
    # the pre-trained model itself is never modified
    assert all(p.requires_grad for p in base.parameters()) and not any("lora_" in n for n, _ in base.named_parameters())

def test_unknown_recipe():
    with pytest.raises(ValueError, match="unknown recipe"):
        get_recipe("delock2")

def test_post_train_is_deterministic_whatever_ran_before(tmp_path):
    """Two identical LoRA post-trainings give identical weights even if the global RNG moved."""
    from delock.suites.tabletop.demos import generate_demos
    from delock.posttrain import post_train
    from delock.pretrain import vocabulary
    from delock.suites.tabletop import SuiteConfig
    from delock.train import TrainConfig

    torch.manual_seed(0)
    gen = TinyVLA(TinyVLAConfig.preset("debug", words=vocabulary([])))
    data = [generate_demos("T6", 2, 0, SuiteConfig(image_size=16, action_repr="absolute"))]
    cfg = TrainConfig(steps=2, batch_size=2, warmup_steps=0, anchor_lambda=0.01)
    outs = []
    for i in range(2):
        torch.rand(17 + i)  # something else used the global RNG in between
        outs.append(post_train(get_recipe("delock"), gen, data, cfg, tmp_path / f"r{i}", {"task": "T6"}, "absolute",
                               progress=False))
    for (k, a), (_, b) in zip(outs[0].state_dict().items(), outs[1].state_dict().items()):
        assert torch.equal(a, b), k


@pytest.mark.parametrize("name", ["delock", "frozen_vis", "no_vis_anchor", "sft"])
def test_the_colour_key_is_part_of_the_visual_encoder_for_every_recipe(name):
    """The word gate's colour key reads pixels: a post-training in a new light must be able to adapt
    it, under the anchor with the encoder (and frozen with it for frozen_vis)."""
    torch.manual_seed(0)
    words = ("put", "green", "red", "ball", "cup", "on", "plate")
    keyed = TinyVLA(TinyVLAConfig.preset("debug", words=words, kind_words=("ball", "cup"), colour_words=("green", "red"),
                                         word_gate=True, colour_key=True))
    key = [n for n, _ in keyed.named_parameters() if n.startswith("prefix.word_gate.colour_key.")]
    assert key and set(key) <= set(keyed.vision_parameters())
    vision_trains, _, _, has_anchor, _ = EXPECTED[name]
    model, anchor = prepare(get_recipe(name), copy.deepcopy(keyed), tiny_param_groups(keyed))
    trains = {n.replace("base_model.model.", "") for n, p in model.named_parameters() if p.requires_grad}
    assert all((n in trains) == vision_trains for n in key)
    if has_anchor:
        assert set(key) <= set(anchor.names)
    # a model without a key: θ_v is the encoder alone (no glob that matches nothing)
    assert not any(n.startswith("prefix.") for n in TinyVLA(TinyVLAConfig.preset("debug", words=words)).vision_parameters())
