"""The tiny VLA on its debug size: protocol shapes, prefix reuse, CPG identities, bad input."""

import time

import pytest
import torch
import torch.nn.functional as F

from delock.backends.tiny import TinyVLA, TinyVLAConfig
from delock.backends.tiny.model import key_bias
from delock.checkpoint import CheckpointError
from delock.flow import euler_sample
from delock.guidance import GuidanceConfig
from delock.policy import FlowVLA, Observation, TrainBatch, sample_chunk

WORDS = ("put", "green", "red", "mug", "on", "plate", "left", "right")
TRAINED, NOVEL = "put green mug on plate", "put red mug on plate"


@pytest.fixture(scope="module")
def model() -> TinyVLA:
    torch.manual_seed(0)
    m = TinyVLA(TinyVLAConfig.preset("debug", words=WORDS)).eval()
    # Give the adaLN modulations non-zero weights so time conditioning is exercised.
    for block in m.expert.blocks:
        torch.nn.init.normal_(block.modulation.weight, std=0.2)
    return m


def make_obs(cfg: TinyVLAConfig, batch: int, seed: int = 0) -> Observation:
    g = torch.Generator().manual_seed(seed)
    s = cfg.image_size
    images = {c: torch.randint(0, 256, (batch, s, s, 3), generator=g, dtype=torch.uint8) for c in cfg.cameras}
    return Observation(images, torch.randn(batch, cfg.state_dim, generator=g))


def test_debug_size_builds_fast_and_implements_protocol():
    t0 = time.perf_counter()
    m = TinyVLA(TinyVLAConfig.preset("debug", words=WORDS))
    assert time.perf_counter() - t0 < 1.0
    assert isinstance(m, FlowVLA)


def test_shapes(model):
    obs = make_obs(model.cfg, 3)
    feats = model.encode_images(obs)
    n_img = len(model.cfg.cameras) * model.cfg.grid**2
    assert feats.tokens.shape == (3, n_img, model.cfg.width)
    prefix = model.build_prefix(feats, [NOVEL] * 3, obs.state)
    v = model.velocity(prefix, torch.randn(3, 10, 3), 0.7)
    assert v.shape == (3, model.horizon, model.action_dim)
    loss = model.flow_loss(TrainBatch(obs, (NOVEL,) * 3, torch.randn(3, 10, 3)))
    assert loss.shape == (3,) and torch.all(loss > 0)


def test_cached_prefix_equals_recomputing_it(model):
    obs = make_obs(model.cfg, 2)
    noise = torch.randn(2, 10, 3, generator=torch.Generator().manual_seed(1))

    def recomputed(x, t):
        return model.velocity(model.build_prefix(model.encode_images(obs), [NOVEL] * 2, obs.state), x, t)

    with torch.no_grad():
        reference = euler_sample(recomputed, noise)
    assert torch.allclose(sample_chunk(model, obs, [NOVEL] * 2, noise=noise), reference, atol=1e-6)


def test_cpg_identities(model):
    obs = make_obs(model.cfg, 2)
    noise = torch.randn(2, 10, 3, generator=torch.Generator().manual_seed(2))
    plain = sample_chunk(model, obs, [NOVEL] * 2, noise=noise)
    neg = sample_chunk(model, obs, [TRAINED] * 2, noise=noise)
    w1 = sample_chunk(model, obs, [NOVEL] * 2, GuidanceConfig(1.0, (TRAINED,)), noise=noise)
    w0 = sample_chunk(model, obs, [NOVEL] * 2, GuidanceConfig(0.0, (TRAINED,)), noise=noise)
    w2 = sample_chunk(model, obs, [NOVEL] * 2, GuidanceConfig(2.0, (TRAINED,)), noise=noise)
    assert torch.equal(w1, plain)
    assert torch.allclose(w0, neg, atol=1e-5)
    assert not torch.allclose(plain, neg, atol=1e-4), "the prompt must change the actions"
    assert not torch.allclose(w2, plain, atol=1e-4)


def test_rows_are_independent_under_guidance(model):
    obs = make_obs(model.cfg, 3)
    noise = torch.randn(3, 10, 3, generator=torch.Generator().manual_seed(3))
    g = GuidanceConfig(1.5, (TRAINED,))
    full = sample_chunk(model, obs, [NOVEL, TRAINED, NOVEL], g, noise=noise)
    one = Observation({c: v[1:2] for c, v in obs.images.items()}, obs.state[1:2])
    alone = sample_chunk(model, one, [TRAINED], g, noise=noise[1:2])
    assert torch.allclose(full[1:2], alone, atol=1e-5)


def test_compiled_sampling_equals_eager_sampling(model):
    # 3 steps with guidance on for t <= 0.5 only: the compiled loop holds both a plain and a guided step
    obs = make_obs(model.cfg, 1)
    noise = torch.randn(1, 10, 3, generator=torch.Generator().manual_seed(4))
    g = GuidanceConfig(2.0, (TRAINED,), interval=(0.0, 0.5))
    eager = sample_chunk(model, obs, [NOVEL], g, noise=noise, num_steps=3)
    compiled = sample_chunk(model, obs, [NOVEL], g, noise=noise, num_steps=3, compiled=True)
    assert torch.allclose(compiled, eager, atol=1e-5)
    assert not torch.allclose(eager, sample_chunk(model, obs, [NOVEL], noise=noise, num_steps=3), atol=1e-4)


def test_masked_camera_is_ignored(model):
    obs = make_obs(model.cfg, 2)
    masks = {"third_person": torch.tensor([False, False]), "wrist": torch.tensor([True, True])}
    other = dict(obs.images)
    other["third_person"] = torch.zeros_like(other["third_person"])
    a = Observation(obs.images, obs.state, masks)
    b = Observation(other, obs.state, masks)
    noise = torch.randn(2, 10, 3)
    assert torch.allclose(sample_chunk(model, a, [NOVEL] * 2, noise=noise),
                          sample_chunk(model, b, [NOVEL] * 2, noise=noise), atol=1e-6)


def test_bad_images_get_clear_errors(model):
    obs = make_obs(model.cfg, 1)
    s = model.cfg.image_size
    with pytest.raises(ValueError, match="shape"):
        model.encode_images(Observation({**obs.images, "wrist": torch.zeros(1, s, s + 1, 3, dtype=torch.uint8)}, obs.state))
    with pytest.raises(ValueError, match="uint8"):
        model.encode_images(Observation({**obs.images, "wrist": torch.zeros(1, s, s, 3)}, obs.state))
    with pytest.raises(ValueError, match="lacks camera"):
        model.encode_images(Observation({"wrist": obs.images["wrist"]}, obs.state))
    with pytest.raises(ValueError, match="state"):
        model.encode_images(Observation(obs.images, torch.zeros(1, model.cfg.state_dim + 1)))


def test_tokenizer_fallback_and_length(model):
    tok = model.tokenizer
    assert len(tok.tokenize("put mug on left plate")) == 5  # known words: one token each
    ids = tok.tokenize("put mug on write plate")  # misspelt word: characters, never a crash
    assert len(ids) == 4 + len("write") + 2
    with pytest.raises(ValueError, match="at most"):
        tok.tokenize("put " * 40)
    with pytest.raises(ValueError, match="no words"):
        tok.tokenize("  ")


def test_parameter_groups(model):
    names = [n for n, _ in model.named_parameters()]
    vision = model.vision_parameters()
    assert vision and all(n.startswith("vision.") for n in vision)
    assert {n.split(".")[0] for n in names} == {"vision", "prefix", "expert"}
    import re

    modules = [n for n, m in model.named_modules() if isinstance(m, torch.nn.Linear)]
    for group, pattern in model.lora_groups().items():
        hit = [n for n in modules if re.fullmatch(pattern, n)]
        assert hit, group
        assert all(not n.startswith("vision.") for n in hit)
    vlm = [n for n in modules if re.fullmatch(model.lora_groups()["vlm"], n)]
    assert all(n.startswith("prefix.") for n in vlm)


def test_key_bias_is_the_bool_mask_as_an_additive_bias():
    mask = torch.tensor([[True, False, True], [False, True, True]])
    bias = key_bias(mask)
    assert bias.shape == (2, 1, 1, 3)
    assert bias[0, 0, 0].tolist() == [0.0, float("-inf"), 0.0]
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(2, 2, 4, 8, generator=g) for _ in range(3))
    k, v = torch.cat([k, k[:, :, :1]], 2)[:, :, :3], torch.cat([v, v[:, :, :1]], 2)[:, :, :3]
    assert torch.equal(F.scaled_dot_product_attention(q, k, v, attn_mask=bias),
                       F.scaled_dot_product_attention(q, k, v, attn_mask=mask[:, None, None, :]))


def test_saved_weights_are_the_parameters_only(model):
    # The cached time periods and modulation offsets are functions of the config, not weights:
    # checkpoints (the shipped generalist's too) hold exactly the parameters.
    assert set(model.state_dict()) == {name for name, _ in model.named_parameters()}
    assert {name for name, _ in model.named_buffers()} >= {"expert.time_periods", "expert.blocks.0.modulation_offset"}


def test_checkpoint_round_trip_and_corruption(model, tmp_path):
    model.save_pretrained(tmp_path / "ck")
    loaded = TinyVLA.from_pretrained(tmp_path / "ck")
    obs = make_obs(model.cfg, 1)
    noise = torch.randn(1, 10, 3)
    assert torch.equal(sample_chunk(model, obs, [NOVEL], noise=noise), sample_chunk(loaded, obs, [NOVEL], noise=noise))
    weights = tmp_path / "ck" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:100])
    with pytest.raises(CheckpointError, match="corrupt"):
        TinyVLA.from_pretrained(tmp_path / "ck")
    with pytest.raises(CheckpointError):
        TinyVLA.from_pretrained(tmp_path / "nothing")


def test_grounding_head_loss_skips_unlabelled_coordinates_and_trains_the_prefix():
    torch.manual_seed(0)
    m = TinyVLA(TinyVLAConfig.preset("debug", words=WORDS, grounding_dim=4))
    obs = make_obs(m.cfg, 3)
    labels = torch.tensor([[0.1, 0.2, 0.3, 0.4], [float("nan"), float("nan"), -0.5, 0.5], [0.0, 0.0, 0.0, 0.0]])
    batch = TrainBatch(obs, (NOVEL,) * 3, torch.randn(3, 10, 3), grounding=labels)
    flow, ground = m(batch, torch.Generator().manual_seed(0), with_grounding=True)
    assert flow.shape == ground.shape == (3,)
    # The same flow loss as the plain forward (same generator draws).
    torch.testing.assert_close(flow, m(batch, torch.Generator().manual_seed(0)))
    tokens, mask, _ = m.prefix_tokens(m.encode_images(obs), [NOVEL] * 3, obs.state)
    pred = m.ground(tokens, mask)
    torch.testing.assert_close(ground[1], (pred[1, 2:] - labels[1, 2:]).pow(2).mean())  # NaN coords left out
    torch.testing.assert_close(ground[0], (pred[0] - labels[0]).pow(2).mean())
    ground.sum().backward()
    assert m.prefix.blocks[0].attn.q_proj.weight.grad.abs().sum() > 0
    assert m.vision.stem[0].weight.grad.abs().sum() > 0
    assert m.expert.action_out.weight.grad is None  # the head does not touch the expert


def test_grounding_bad_input_is_a_clear_error(model):
    obs = make_obs(model.cfg, 2)
    batch = TrainBatch(obs, (NOVEL,) * 2, torch.randn(2, 10, 3), grounding=torch.zeros(2, 4))
    with pytest.raises(ValueError, match="no grounding head"):
        model(batch, with_grounding=True)
    m = TinyVLA(TinyVLAConfig.preset("debug", words=WORDS, grounding_dim=4))
    with pytest.raises(ValueError, match="no grounding labels"):
        m(TrainBatch(obs, (NOVEL,) * 2, torch.randn(2, 10, 3)), with_grounding=True)
    with pytest.raises(ValueError, match="grounding labels of shape"):
        m(TrainBatch(obs, (NOVEL,) * 2, torch.randn(2, 10, 3), grounding=torch.zeros(2, 2)), with_grounding=True)
    with pytest.raises(ValueError, match="grounding_dim"):
        TinyVLAConfig.preset("debug", grounding_dim=-1)


def test_token_merge_hands_on_each_block_of_the_encoder_grid_as_one_token():
    torch.manual_seed(0)
    cfg = TinyVLAConfig.preset("debug", words=WORDS, token_merge=2)
    assert (cfg.vision_grid, cfg.grid) == (4, 2)
    m = TinyVLA(cfg).eval()
    obs = make_obs(cfg, 2)
    assert m.encode_images(obs).tokens.shape == (2, len(cfg.cameras) * 4, cfg.width)
    # The merged token (i, j) is the projection of the encoder's tokens (2i, 2j), (2i, 2j+1),
    # (2i+1, 2j), (2i+1, 2j+1), concatenated in that order.
    pixels = torch.rand(1, 3, cfg.image_size, cfg.image_size) * 2 - 1
    captured = {}
    m.vision.merge.register_forward_hook(lambda mod, args, out: captured.update(x=args[0]))
    fine_tokens = {}
    m.vision.norm.register_forward_hook(lambda mod, args, out: fine_tokens.update(x=out))
    merged = m.vision(pixels)
    x = fine_tokens["x"][0].view(4, 4, cfg.width)
    i, j = 1, 0
    block = torch.cat([x[2 * i, 2 * j], x[2 * i, 2 * j + 1], x[2 * i + 1, 2 * j], x[2 * i + 1, 2 * j + 1]])
    torch.testing.assert_close(captured["x"][0, i * 2 + j], block)
    torch.testing.assert_close(merged[0, i * 2 + j], m.vision.merge(block))
    # The merge projection is part of the visual encoder: the anchor's weights.
    assert {"vision.merge.weight", "vision.merge.bias"} <= set(m.vision_parameters())
    # The prefix's attention map is laid out on the merged grid.
    att = m.prefix_attention(m.encode_images(obs), [NOVEL] * 2, obs.state)
    assert att.grid == (2, 2)


def test_token_merge_must_divide_the_encoder_grid():
    with pytest.raises(ValueError, match="token_merge"):
        TinyVLAConfig.preset("debug", words=WORDS, token_merge=3)
    with pytest.raises(ValueError, match="token_merge"):
        TinyVLAConfig.preset("debug", words=WORDS, token_merge=0)
