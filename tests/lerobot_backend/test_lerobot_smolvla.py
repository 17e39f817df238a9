"""SmolVLA on the tiny offline model (testing.tiny_smolvlm_dir): CPG against the stock sampler,
the recipes' parameter groups, and a two-step anchored post-train through the CLI.

SmolVLA's tokenizer step pads to the longest prompt of the batch (`pad_language_to="longest"`),
so, unlike pi0/pi0.5 (padded to max_length), positive and negative prompts have different
lengths and the stacked [τ⁺; τ⁻] batch right-pads the shorter one."""

import copy
import json
import re

import pytest

pytest.importorskip("lerobot", reason="LeRobot is not installed in this venv (make setup-lerobot; make test-lerobot)")

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from torch import nn  # noqa: E402

from delock.backends.lerobot.cpg import MASK, TOKENS, negative_tokens, predict_action_chunk  # noqa: E402
from delock.backends.lerobot.families import get_family  # noqa: E402
from delock.backends.lerobot.testing import raw_batch, tiny_policy, tiny_processors  # noqa: E402
from delock.guidance import GuidanceConfig  # noqa: E402

SHORT, LONG = "pick up the red block", "push the blue cup to the left of the green plate"
VISION = "model.vlm_with_expert.vlm.model.vision_model."


@pytest.fixture(scope="module")
def smolvla():
    policy = tiny_policy("smolvla", seed=1)
    return policy, tiny_processors(policy)[0]


def _inputs(smolvla, pos, rows=3, seed=0):
    policy, pre = smolvla
    raw = raw_batch(rows, seed, pos)
    noise = torch.randn(rows, policy.config.chunk_size, policy.config.max_action_dim,
                        generator=torch.Generator().manual_seed(seed + 7))
    return policy, pre, raw, pre(dict(raw)), noise


def _g(w, neg):
    return GuidanceConfig(scale=w, negative_prompts=(neg,))


def _padded(batch, length):
    """The batch's prompt right-padded (id 0, mask False) to `length`, as `cpg.stack_tokens` pads."""
    pad = length - batch[TOKENS].shape[1]
    return {**batch, TOKENS: F.pad(batch[TOKENS], (0, pad), value=0), MASK: F.pad(batch[MASK].bool(), (0, pad), value=False)}


def test_w1_is_the_stock_sampler_exactly(smolvla):
    policy, pre, raw, batch, noise = _inputs(smolvla, SHORT)
    stock = policy.predict_action_chunk(batch, noise=noise)
    negs = negative_tokens(pre, raw, [LONG])
    assert torch.equal(predict_action_chunk(policy, batch, _g(1.0, LONG), negs, noise=noise), stock)
    assert torch.equal(predict_action_chunk(policy, batch, GuidanceConfig(), noise=noise), stock)


def test_w0_is_sampling_with_a_longer_negative(smolvla):
    # τ⁻ longer than τ⁺: the stacked batch has τ⁻'s own length, only τ⁺'s rows are re-padded.
    policy, pre, raw, batch, noise = _inputs(smolvla, SHORT)
    negs = negative_tokens(pre, raw, [LONG])
    assert negs[0][0].shape[1] > batch[TOKENS].shape[1]
    stock_neg = policy.predict_action_chunk(pre({**raw, "task": [LONG] * 3}), noise=noise)
    guided = predict_action_chunk(policy, batch, _g(0.0, LONG), negs, noise=noise)
    # to float rounding: the negative's rows run in the stacked 2B batch, and BLAS may pick another
    # kernel for that shape (it does on some CPUs); a prompt changes the chunk by far more (below)
    torch.testing.assert_close(guided, stock_neg, atol=1e-5, rtol=1e-5)
    assert (guided - policy.predict_action_chunk(batch, noise=noise)).abs().max() > 1e-3


def test_w0_with_a_shorter_negative_is_the_padded_negative(smolvla):
    # τ⁻ shorter than τ⁺: its rows are right-padded to τ⁺'s length in the stacked batch. Guided w = 0
    # is the stock sampler on the negative padded the same way (same masks, positions, cache: nothing
    # differs but the padding), to the rounding of the stacked batch's kernel (see the test above).
    policy, pre, raw, batch, noise = _inputs(smolvla, LONG)
    negs = negative_tokens(pre, raw, [SHORT])
    neg_batch = pre({**raw, "task": [SHORT] * 3})
    assert neg_batch[TOKENS].shape[1] < batch[TOKENS].shape[1]
    guided = predict_action_chunk(policy, batch, _g(0.0, SHORT), negs, noise=noise)
    stock_padded = policy.predict_action_chunk(_padded(neg_batch, batch[TOKENS].shape[1]), noise=noise)
    torch.testing.assert_close(guided, stock_padded, atol=1e-5, rtol=1e-5)
    # Against the unpadded negative the gap is float re-association only: the pads are masked
    # (probability exactly 0, real tokens' position ids unchanged), but every attention softmax
    # sum and probs·V product runs over more keys, so float32 rounding differs by a few ulps;
    # the stock sampler moves by the same amount when the same prompt is padded (measured:
    # ≤ 5e-7 on actions of size ~1, over 10 Euler steps). 1e-5 leaves margin and stays far below
    # what a prompt changes (> 1e-3, checked above).
    stock_neg = policy.predict_action_chunk(neg_batch, noise=noise)
    torch.testing.assert_close(guided, stock_neg, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(stock_padded, stock_neg, atol=1e-5, rtol=1e-5)


def test_w0_needs_no_repadding_when_prompts_pad_to_max_length(smolvla):
    # pad_language_to="max_length" (as pi0/pi0.5 tokenize) gives every prompt one length: no re-padding.
    from lerobot.policies.factory import make_pre_post_processors

    policy, _ = smolvla
    config = copy.copy(policy.config)
    config.pad_language_to = "max_length"
    pre = make_pre_post_processors(config)[0]
    raw = raw_batch(2, 3, LONG)
    batch = pre(dict(raw))
    noise = torch.randn(2, policy.config.chunk_size, policy.config.max_action_dim, generator=torch.Generator().manual_seed(2))
    negs = negative_tokens(pre, raw, [SHORT])
    assert negs[0][0].shape == batch[TOKENS].shape
    stock_neg = policy.predict_action_chunk(pre({**raw, "task": [SHORT] * 2}), noise=noise)
    torch.testing.assert_close(predict_action_chunk(policy, batch, _g(0.0, SHORT), negs, noise=noise), stock_neg,
                               atol=1e-5, rtol=1e-5)  # stacked batch: see the longer-negative test


@pytest.mark.parametrize("pos, neg", [(SHORT, LONG), (LONG, SHORT)])
def test_one_step_chunk_is_the_linear_combination(smolvla, pos, neg):
    # With one Euler step a = ε − v(ε, 1), so a_w = a⁻ + w·(a⁺ − a⁻). SmolVLA's sampler reads
    # config.num_steps (it ignores a num_steps argument), so the step count is set there.
    policy, pre, raw, batch, noise = _inputs(smolvla, pos, rows=2)
    negs = negative_tokens(pre, raw, [neg])
    saved, policy.config.num_steps = policy.config.num_steps, 1
    try:
        a_pos = policy.predict_action_chunk(batch, noise=noise)
        a_neg = policy.predict_action_chunk(pre({**raw, "task": [neg] * 2}), noise=noise)
        for w in (0.5, 2.0, 3.5):
            guided = predict_action_chunk(policy, batch, _g(w, neg), negs, noise=noise)
            torch.testing.assert_close(guided, a_neg + w * (a_pos - a_neg), atol=1e-5, rtol=1e-5)
    finally:
        policy.config.num_steps = saved


def test_num_steps_other_than_the_configs_is_a_clear_error(smolvla):
    policy, pre, raw, batch, noise = _inputs(smolvla, SHORT, rows=1)
    negs = negative_tokens(pre, raw, [LONG])
    with pytest.raises(ValueError, match="samples config.num_steps = 10 Euler steps and ignores num_steps=1"):
        predict_action_chunk(policy, batch, _g(2.0, LONG), negs, noise=noise, num_steps=1)
    # the config's own count is accepted (what delock eval passes by default)
    predict_action_chunk(policy, batch, _g(2.0, LONG), negs, noise=noise, num_steps=10)


def test_vision_encoder_runs_once_per_observation(smolvla):
    policy, pre, raw, batch, noise = _inputs(smolvla, SHORT, rows=2)
    negs = negative_tokens(pre, raw, [LONG])
    rows = []
    tower = policy.model.vlm_with_expert.vlm.model.vision_model
    handle = tower.register_forward_hook(lambda m, args, kw, out: rows.append(kw["pixel_values"].shape[0]),
                                         with_kwargs=True)
    try:
        predict_action_chunk(policy, batch, _g(2.0, LONG), negs, noise=noise)
    finally:
        handle.remove()
    assert rows == [2, 2]  # two cameras, B rows each (not 2B)


def _expected_lora(model: nn.Module, pattern: str, rank: int) -> int:
    return sum(rank * (m.in_features + m.out_features) for n, m in model.named_modules()
               if isinstance(m, nn.Linear) and re.fullmatch(pattern, n))


def test_param_table_counts_match_the_model():
    from delock.anchor import optimizer_param_groups
    from delock.params import param_table
    from delock.recipes import get_recipe, prepare

    family = get_family("lerobot-smolvla")
    plain = tiny_policy("smolvla")
    n_plain = sum(p.numel() for p in plain.parameters())
    n_vision = sum(p.numel() for n, p in plain.named_parameters() if n.startswith(VISION))
    lora_vlm = _expected_lora(plain, family.vlm_lora, 16)
    lora_expert = _expected_lora(plain, family.expert_lora, 32)
    # attention + FFN: 7 Linear layers per block in each backbone (2 blocks; the expert's second
    # is a cross-attention block, its k/v projections read the VLM's keys/values)
    for pattern in (family.vlm_lora, family.expert_lora):
        assert sum(bool(re.fullmatch(pattern, n)) for n, _ in plain.named_modules()) == 7 * 2
    policy, anchor = prepare(get_recipe("delock"), tiny_policy("smolvla"), family.groups)
    table, counts = param_table(policy, family.groups, anchor)
    print(table)
    assert n_vision > 0
    assert counts["vision_tower"]["params"] == counts["vision_tower"]["trainable"] == n_vision
    assert counts["vision_tower"]["anchored"] == anchor.numel == n_vision
    assert all(n.startswith(VISION) for n in anchor.names)
    assert counts["vlm"]["lora"] == lora_vlm and counts["action_expert"]["lora"] == lora_expert
    assert counts["vlm"]["trainable"] == lora_vlm and counts["action_expert"]["trainable"] == lora_expert
    assert counts["projector"]["params"] > 0 and counts["projector"]["trainable"] == 0
    assert counts["projections"]["params"] > 0 and counts["projections"]["frozen"] == 0
    assert sum(c["params"] for c in counts.values()) == n_plain + lora_vlm + lora_expert
    groups = {g["name"]: g for g in optimizer_param_groups(policy, anchor=anchor, weight_decay=0.01)}
    assert {id(p) for p in groups["anchored"]["params"]} == {id(p) for p in anchor.params}
    assert groups["anchored"]["weight_decay"] == 0.0


def test_two_step_anchored_posttrain_and_cpg_on_the_export(posttrained, tmp_path):
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    from delock import cli
    from delock.backends.lerobot.checkpoints import load_processors
    from delock.backends.lerobot.testing import save_tiny_checkpoint

    root, demos = posttrained  # reuses the exported LeRobotDataset
    ckpt = save_tiny_checkpoint(tmp_path / "ckpt", "smolvla", seed=3, cameras=tuple(demos.images))
    cli.main(["lerobot", "posttrain", "--backend", "lerobot-smolvla", "--policy-path", str(ckpt),
              "--dataset", str(root / "ds"), "--out", str(tmp_path / "run"), "--steps", "2", "--batch-size", "2",
              "--log-every", "1", "--lr", "1e-3", "--tokenizer", str(ckpt / "tokenizer"), "--threads", "1",
              "--device", "cpu", "--num-workers", "0"])
    rows = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2]
    assert rows[0]["anchor_penalty"] == 0.0 < rows[1]["anchor_penalty"]  # θ_v = θ_pre before the first step
    assert all(r["vision_drift"] > 0 for r in rows)
    assert "vision_tower" in (tmp_path / "run" / "param_groups.txt").read_text()
    # the merged export loads in stock LeRobot; the vision tower moved, CPG holds on it
    merged = SmolVLAPolicy.from_pretrained(tmp_path / "run" / "model").eval()
    base = SmolVLAPolicy.from_pretrained(ckpt).eval()
    moved = {n: not torch.equal(p, dict(base.named_parameters())[n]) for n, p in merged.named_parameters()}
    assert any(v for n, v in moved.items() if n.startswith(VISION))
    pre, _ = load_processors(merged, str(tmp_path / "run" / "model"), tokenizer=str(ckpt / "tokenizer"))
    raw = raw_batch(2, 5, "put mug on right plate", cameras=tuple(demos.images))
    batch = pre(dict(raw))
    noise = torch.randn(2, merged.config.chunk_size, merged.config.max_action_dim, generator=torch.Generator().manual_seed(1))
    negs = negative_tokens(pre, raw, [demos.prompts[0]])
    g = lambda w: _g(w, demos.prompts[0])  # noqa: E731
    assert torch.equal(predict_action_chunk(merged, batch, g(1.0), negs, noise=noise),
                       merged.predict_action_chunk(batch, noise=noise))
    stock_neg = merged.predict_action_chunk(pre({**raw, "task": [demos.prompts[0]] * 2}), noise=noise)
    torch.testing.assert_close(predict_action_chunk(merged, batch, g(0.0), negs, noise=noise), stock_neg,
                               atol=1e-5, rtol=1e-5)  # tolerance: see the shorter-negative test
