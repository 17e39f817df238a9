"""CPG inside LeRobot's Euler loop, against the stock sampler: closed-form checks on tiny pi0.5 / pi0."""

import pytest

pytest.importorskip("lerobot", reason="LeRobot is not installed in this venv (make setup-lerobot; make test-lerobot)")

import torch  # noqa: E402

from delock.backends.lerobot.testing import raw_batch  # noqa: E402
from delock.backends.lerobot.cpg import MASK, TOKENS, negative_tokens, predict_action_chunk  # noqa: E402
from delock.guidance import GuidanceConfig  # noqa: E402

POS, NEG = "pick up the red block", "push the blue cup to the left of the green plate"
KINDS = ("pi05", "pi0")


def _inputs(models, kind, rows=2, seed=0):
    policy, pre = models[kind]
    raw = raw_batch(rows, seed, POS)
    batch = pre(dict(raw))
    noise = torch.randn(rows, policy.config.chunk_size, policy.config.max_action_dim,
                        generator=torch.Generator().manual_seed(seed + 7))
    return policy, pre, raw, batch, noise


def _guidance(w):
    return GuidanceConfig(scale=w, negative_prompts=(NEG,))


@pytest.mark.parametrize("kind", KINDS)
def test_w1_is_the_stock_sampler_exactly(tiny_models, kind):
    policy, pre, raw, batch, noise = _inputs(tiny_models, kind)
    stock = policy.predict_action_chunk(batch, noise=noise)
    negs = negative_tokens(pre, raw, [NEG])
    assert torch.equal(predict_action_chunk(policy, batch, _guidance(1.0), negs, noise=noise), stock)
    assert torch.equal(predict_action_chunk(policy, batch, GuidanceConfig(), noise=noise), stock)


@pytest.mark.parametrize("kind", KINDS)
def test_w0_is_sampling_with_the_negative_prompt(tiny_models, kind):
    policy, pre, raw, batch, noise = _inputs(tiny_models, kind, rows=3)
    negs = negative_tokens(pre, raw, [NEG])
    # different-length prompts: the negative has more real tokens than the positive
    assert int(negs[0][1].sum()) > int(batch[MASK].sum()) // 3
    neg_batch = pre({**raw, "task": [NEG] * 3})
    stock_neg = policy.predict_action_chunk(neg_batch, noise=noise)
    guided = predict_action_chunk(policy, batch, _guidance(0.0), negs, noise=noise)
    # w = 0 is the negative's velocity exactly, but computed in the stacked 2B batch: BLAS may pick
    # another kernel for that batch shape (it does on some CPUs), so the match is to float rounding,
    # far below what the prompt changes.
    torch.testing.assert_close(guided, stock_neg, atol=1e-5, rtol=1e-5)
    assert (guided - policy.predict_action_chunk(batch, noise=noise)).abs().max() > 1e-3


@pytest.mark.parametrize("kind", KINDS)
def test_one_step_chunk_is_the_linear_combination(tiny_models, kind):
    # With one Euler step a = ε − v(ε, 1), so a_w = a⁻ + w·(a⁺ − a⁻) in closed form.
    policy, pre, raw, batch, noise = _inputs(tiny_models, kind)
    negs = negative_tokens(pre, raw, [NEG])
    a_pos = policy.predict_action_chunk(batch, noise=noise, num_steps=1)
    a_neg = policy.predict_action_chunk(pre({**raw, "task": [NEG] * 2}), noise=noise, num_steps=1)
    for w in (0.5, 2.0, 3.5):
        guided = predict_action_chunk(policy, batch, _guidance(w), negs, noise=noise, num_steps=1)
        torch.testing.assert_close(guided, a_neg + w * (a_pos - a_neg), atol=1e-5, rtol=1e-5)


def test_negative_gets_the_same_state_string(tiny_models):
    # pi0.5 writes the discretized state into the prompt: "Task: …, State: …;\nAction: ".
    policy, pre, raw, batch, noise = _inputs(tiny_models, "pi05")
    tok = pre.steps[[type(s).__name__ for s in pre.steps].index("TokenizerProcessorStep")].input_tokenizer
    neg = negative_tokens(pre, raw, [NEG])[0][0]
    pos_text, neg_text = tok.decode(batch[TOKENS][0], skip_special_tokens=True), tok.decode(neg[0], skip_special_tokens=True)
    assert pos_text.split("State")[1] == neg_text.split("State")[1]
    assert pos_text.split("State")[0] != neg_text.split("State")[0]


def test_vision_encoder_runs_once_per_observation(tiny_models):
    policy, pre, raw, batch, noise = _inputs(tiny_models, "pi05", rows=2)
    negs = negative_tokens(pre, raw, [NEG])
    rows = []
    tower = policy.model.paligemma_with_expert.paligemma.model.vision_tower
    handle = tower.register_forward_hook(lambda m, args, out: rows.append(args[0].shape[0]))
    try:
        predict_action_chunk(policy, batch, _guidance(2.0), negs, noise=noise)
    finally:
        handle.remove()
    assert rows == [2, 2]  # two cameras, B rows each (not 2B)


def test_guidance_interval_runs_the_positive_alone_outside_it(tiny_models):
    policy, pre, raw, batch, noise = _inputs(tiny_models, "pi05")
    negs = negative_tokens(pre, raw, [NEG])
    # (0.95, 1.0) holds only the first Euler time t = 1: the other nine steps take the
    # positive-only branch (a sliced copy of the stacked KV cache).
    early = GuidanceConfig(scale=0.0, negative_prompts=(NEG,), interval=(0.95, 1.0))
    out = predict_action_chunk(policy, batch, early, negs, noise=noise, num_steps=1)
    # one step at t = 1 inside the interval: w = 0 there, i.e. the negative prompt's chunk
    a_neg = policy.predict_action_chunk(pre({**raw, "task": [NEG] * 2}), noise=noise, num_steps=1)
    torch.testing.assert_close(out, a_neg, atol=1e-5, rtol=1e-5)  # stacked batch: see the w = 0 test
    ten = predict_action_chunk(policy, batch, early, negs, noise=noise)
    stock = policy.predict_action_chunk(batch, noise=noise)
    full = predict_action_chunk(policy, batch, _guidance(0.0), negs, noise=noise)
    assert not torch.equal(ten, stock) and not torch.equal(ten, full)


def test_composes_with_rtc(tiny_models):
    from lerobot.configs.types import RTCAttentionSchedule
    from lerobot.policies.rtc.configuration_rtc import RTCConfig

    policy, pre, raw, batch, noise = _inputs(tiny_models, "pi05")
    negs = negative_tokens(pre, raw, [NEG])
    saved = policy.config.rtc_config
    policy.config.rtc_config = RTCConfig(enabled=True, execution_horizon=5,
                                         prefix_attention_schedule=RTCAttentionSchedule.LINEAR)
    policy.init_rtc_processor()
    policy.model.rtc_processor = policy.rtc_processor
    try:
        prev = torch.zeros(2, policy.config.chunk_size, policy.config.max_action_dim)
        kw = dict(noise=noise, inference_delay=2, prev_chunk_left_over=prev, execution_horizon=5)
        with torch.enable_grad():  # RTC differentiates through the (guided) velocity
            rtc_stock = policy.predict_action_chunk(batch, **kw)
            rtc_w1 = predict_action_chunk(policy, batch, _guidance(1.0), negs, **kw)
            rtc_w0 = predict_action_chunk(policy, batch, _guidance(0.0), negs, **kw)
            rtc_neg = policy.predict_action_chunk(pre({**raw, "task": [NEG] * 2}), **kw)
        assert torch.equal(rtc_w1, rtc_stock)
        torch.testing.assert_close(rtc_w0, rtc_neg, atol=1e-6, rtol=1e-6)
        assert not torch.equal(rtc_stock, policy.predict_action_chunk(batch, noise=noise))
    finally:
        policy.config.rtc_config = saved
        policy.init_rtc_processor()
        policy.model.rtc_processor = policy.rtc_processor


def test_bad_input_is_a_clear_error(tiny_models):
    policy, pre, raw, batch, noise = _inputs(tiny_models, "pi05")
    with pytest.raises(ValueError, match="scale must be finite and >= 0"):
        GuidanceConfig(scale=-1.0, negative_prompts=(NEG,))
    with pytest.raises(ValueError, match="1 negative prompts configured, 0 tokenized"):
        predict_action_chunk(policy, batch, _guidance(2.0), [], noise=noise)
