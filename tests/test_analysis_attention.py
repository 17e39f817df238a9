"""Prompt→patch attention: the backend's weights equal SDPA's, maps sum to one, mass follows a
constructed salient patch, uniform attention gives the chance mass, the figure is drawn."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from delock.analysis.attention import attention_mass, attention_shift, image_attention, plot_attention
from delock.analysis.scenes import disc_patch_mask, region_patch_mask
from delock.backends.tiny import TinyVLA, TinyVLAConfig
from delock.backends.tiny.model import ImageFeatures
from delock.policy import AttentionVLA
from delock.pretrain import vocabulary
from delock.suites import TASKS
from delock.suites.tabletop import SuiteConfig

PROMPTS = ["stack blue block on green block", "stack green block on blue block"]
SUITE = SuiteConfig(image_size=16, action_repr="absolute")


def debug_model(**overrides) -> TinyVLA:
    torch.manual_seed(0)
    return TinyVLA(TinyVLAConfig.preset("debug", words=vocabulary([]), **overrides)).eval()


def random_inputs(m: TinyVLA, batch: int = 2):
    g = torch.Generator().manual_seed(1)
    tokens = torch.randn(batch, len(m.cfg.cameras) * m.cfg.grid ** 2, m.cfg.width, generator=g)
    mask = torch.ones(tokens.shape[:2], dtype=torch.bool)
    mask[1, m.cfg.grid ** 2:] = False  # the second row lacks its wrist camera
    return ImageFeatures(tokens, mask), PROMPTS[:batch], torch.randn(batch, m.cfg.state_dim, generator=g)


def test_recomputed_probabilities_are_the_ones_sdpa_applies():
    m = debug_model(prefix_depth=2)
    assert isinstance(m, AttentionVLA)
    feats, prompts, state = random_inputs(m)
    inputs = []
    hooks = [b.register_forward_pre_hook(lambda mod, args: inputs.append(args)) for b in m.prefix.blocks]
    m.prefix_tokens(feats, prompts, state)
    for h in hooks:
        h.remove()
    per_layer = []
    for block, (x, bias) in zip(m.prefix.blocks, inputs):  # the key mask as the additive bias SDPA gets
        h = block.norm1(x)
        q, k = block.attn._split(block.attn.q_proj(h)), block.attn._split(block.attn.k_proj(h))
        eye = torch.eye(x.shape[1]).expand(x.shape[0], m.cfg.heads, -1, -1)  # values = one-hot: output = weights
        per_layer.append(F.scaled_dot_product_attention(q, k, eye, attn_mask=bias))
    for i in range(2):
        att = m.prefix_attention(feats, prompts, state, layers=[i])
        assert torch.allclose(att.probs, per_layer[i], atol=1e-6)
    both = m.prefix_attention(feats, prompts, state)
    assert torch.allclose(both.probs, (per_layer[0] + per_layer[1]) / 2, atol=1e-6)
    assert torch.allclose(both.probs.sum(-1), torch.ones(2, m.cfg.heads, both.probs.shape[-1]), atol=1e-5)
    assert (both.probs[1, :, :, both.image["wrist"]] == 0).all()  # an absent camera gets no attention
    assert both.text.stop - both.text.start == m.cfg.max_prompt_len and both.grid == (m.cfg.grid, m.cfg.grid)
    with pytest.raises(ValueError, match="layers"):
        m.prefix_attention(feats, prompts, state, layers=[2])


def test_maps_sum_to_one_and_an_absent_camera_is_an_error():
    m = debug_model()
    feats, prompts, state = random_inputs(m)
    att = m.prefix_attention(feats, prompts, state)
    maps = image_attention(att, "third_person")
    assert maps.shape == (2, m.cfg.grid, m.cfg.grid)
    assert torch.allclose(maps.sum((1, 2)), torch.ones(2), atol=1e-6)
    with pytest.raises(ValueError, match="absent"):
        image_attention(att, "wrist")
    with pytest.raises(KeyError, match="no camera"):
        image_attention(att, "top")


def salient_model() -> TinyVLA:
    """Prompt queries aligned with one feature pattern, keys = the normalized token: the prompt
    attends to whichever patch carries the pattern, and to nothing else in the image."""
    m = debug_model()
    w = m.cfg.width
    pattern = torch.cat([torch.ones(w // 2), -torch.ones(w // 2)])  # zero mean, unit std: LayerNorm keeps it
    attn = m.prefix.blocks[0].attn
    with torch.no_grad():
        m.prefix.camera_embed.zero_()
        attn.k_proj.weight.copy_(3 * torch.eye(w))
        attn.k_proj.bias.zero_()
        attn.q_proj.weight.zero_()
        attn.q_proj.bias.copy_(3 * pattern)
    m.pattern = pattern
    return m


def features_with_object_at(m: TinyVLA, patch: int) -> ImageFeatures:
    tokens = torch.zeros(1, len(m.cfg.cameras) * m.cfg.grid ** 2, m.cfg.width)
    tokens[0, patch] = 2 * m.pattern
    return ImageFeatures(tokens, torch.ones(tokens.shape[:2], dtype=torch.bool))


def test_attention_mass_follows_the_object_when_it_moves():
    m = salient_model()
    g = m.cfg.grid
    size = m.cfg.image_size
    px = size // g
    state = torch.zeros(1, m.cfg.state_dim)

    def mask_of(patch):  # the object drawn as a disc centred in that patch
        r, c = divmod(patch, g)
        return disc_patch_mask(np.array([[r * px + px / 2, c * px + px / 2]]), np.array([1.5]), size, (g, g))

    masses = {}
    for at in (5, 10):
        maps = image_attention(m.prefix_attention(features_with_object_at(m, at), PROMPTS[:1], state),
                               "third_person").numpy()
        assert maps.sum() == pytest.approx(1.0, abs=1e-6)
        masses[at] = {where: float(attention_mass(maps, mask_of(where))[0]) for where in (5, 10)}
    assert masses[5][5] > 0.99 and masses[5][10] < 0.01
    assert masses[10][10] > 0.99 and masses[10][5] < 0.01


def test_disc_patch_mask_and_errors():
    mask = disc_patch_mask(np.array([[6.0, 6.0], [6.0, 8.0]]), np.array([1.0, 1.0]), 16, (4, 4))  # 4-px patches
    assert mask[0].sum() == 1 and mask[0, 1, 1]
    assert mask[1].sum() == 2 and mask[1, 1, 1] and mask[1, 1, 2]  # on a patch border: both sides
    with pytest.raises(ValueError, match="tile"):
        disc_patch_mask(np.zeros((1, 2)), np.ones(1), 15, (4, 4))
    with pytest.raises(ValueError, match="shape"):
        attention_mass(np.zeros((1, 4, 4)), np.zeros((1, 2, 2), dtype=bool))


def test_uniform_attention_puts_the_chance_mass_on_the_instructed_blocks(tmp_path):
    m = debug_model()
    attn = m.prefix.blocks[0].attn
    with torch.no_grad():
        attn.q_proj.weight.zero_()
        attn.q_proj.bias.zero_()  # q = 0: every real key gets the same weight
    conds = TASKS["T3"].conditions()[:2]
    shift = attention_shift(m, "T3", conds, range(6), SUITE)
    assert shift.things[0] == ["blue block"] * 6 and shift.things[1] == ["green block"] * 6
    for p in "ab":
        assert np.allclose(shift.maps[p].sum(axis=(1, 2)), 1.0)
        for q in "ab":
            assert np.allclose(shift.mass[p][q], shift.chance[q])
    assert 0 < shift.chance["a"].min() and shift.chance["a"].max() < 0.5
    assert shift.shift == pytest.approx(0.0, abs=1e-9)
    plot_attention([("uniform", shift)], tmp_path / "att.png")
    assert (tmp_path / "att.png").stat().st_size > 0


def test_the_instructed_patches_move_with_the_object():
    from dataclasses import replace

    from delock.analysis.scenes import Region
    from delock.suites.tabletop import TabletopEnv

    env = TabletopEnv("T3", 1, SuiteConfig(image_size=64))
    env.reset([3])
    blue = next(o for o in env.scenes[0].objects if o.label == "blue block")
    a = region_patch_mask(env, "third_person", [Region(blue.pos, 0.14, "blue")], (4, 4))
    moved = replace(env.scenes[0], objects=tuple(replace(o, pos=(-o.pos[0], -o.pos[1])) if o is blue else o
                                                 for o in env.scenes[0].objects))
    env.reset_to([moved])
    b = region_patch_mask(env, "third_person", [Region((-blue.pos[0], -blue.pos[1]), 0.14, "blue")], (4, 4))
    row, col = env.project("third_person", np.array([[blue.pos]]))[0, 0] // 16
    assert a[0, row, col] and not np.array_equal(a, b)
