"""The `lerobot_policy_delock` plugin: `delock_pi05` resolves through LeRobot's own plugin
discovery and factory, w = 1 is stock PI05Policy exactly, w = 0 is the negative prompt, and a
two-step `lerobot-train --policy.type=delock_pi05` runs offline and reloads."""

import json
import sys

import pytest

pytest.importorskip("lerobot", reason="LeRobot is not installed in this venv (make setup-lerobot; make test-lerobot)")
pytest.importorskip("lerobot_policy_delock", reason="the delock LeRobot plugin is not installed (make setup-lerobot)")

import torch  # noqa: E402

from delock.backends.lerobot.cpg import MASK, TOKENS  # noqa: E402
from delock.backends.lerobot.testing import raw_batch, tiny_config, tiny_lerobot, tiny_processors  # noqa: E402

POS, NEG = "put mug on right plate", "put mug on left plate"
CAMS = ("third_person", "wrist")
VISION = "model.paligemma_with_expert.paligemma.model.vision_tower."


@pytest.fixture(scope="module")
def tokenizer_dir(tmp_path_factory):
    from delock.backends.lerobot.testing import tiny_tokenizer

    out = tmp_path_factory.mktemp("tok")
    tiny_tokenizer().save_pretrained(out)
    return str(out)


def _plugin_config(tokenizer_dir, w=1.0, neg=NEG):
    return tiny_config("delock_pi05", cameras=CAMS,
                       plugin={"guidance_scale": w, "negative_prompt": neg, "tokenizer_name": tokenizer_dir})


@pytest.fixture(scope="module")
def pair(tokenizer_dir):
    """A delock_pi05 policy built by LeRobot's factory and a stock PI05Policy with the same weights."""
    from lerobot.policies.factory import get_policy_class
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()  # what lerobot-train / lerobot-eval do at start-up
    torch.manual_seed(0)
    with tiny_lerobot():
        plugin = get_policy_class("delock_pi05")(_plugin_config(tokenizer_dir)).eval()
        stock = PI05Policy(tiny_config("pi05", cameras=CAMS)).eval()
    stock.load_state_dict(plugin.state_dict())
    return plugin, stock, tiny_processors(stock)[0]


def test_the_type_resolves_through_lerobots_factory(tokenizer_dir):
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_policy_config, make_pre_post_processors
    from lerobot.utils.import_utils import register_third_party_plugins
    from lerobot_policy_delock.configuration_delock_pi05 import DelockPI05Config
    from lerobot_policy_delock.modeling_delock_pi05 import DelockPI05Policy

    register_third_party_plugins()
    assert "delock_pi05" in PreTrainedConfig.get_known_choices()
    assert get_policy_class("delock_pi05") is DelockPI05Policy
    cfg = make_policy_config("delock_pi05", guidance_scale=2.0, negative_prompt=NEG, tokenizer_name=tokenizer_dir)
    assert isinstance(cfg, DelockPI05Config) and cfg.type == "delock_pi05"
    with tiny_lerobot():  # pi0.5's factory builds its hub tokenizer step first; the plugin then swaps it
        pre, _ = make_pre_post_processors(_plugin_config(tokenizer_dir))  # the plugin's processor module
    assert any(getattr(s, "tokenizer_name", None) == tokenizer_dir for s in pre.steps)
    with pytest.raises(ValueError, match="needs --policy.negative_prompt"):
        make_policy_config("delock_pi05", guidance_scale=2.0)
    with pytest.raises(ValueError, match="vision_anchor_lambda must be >= 0"):
        make_policy_config("delock_pi05", vision_anchor_lambda=-1.0)


def _inputs(pre, rows=2, seed=0, prompt=POS):
    raw = raw_batch(rows, seed, prompt, cameras=CAMS)
    noise = torch.randn(rows, 10, 8, generator=torch.Generator().manual_seed(seed + 11))
    return raw, pre(dict(raw)), noise


def test_negative_tokens_are_the_preprocessors(pair):
    plugin, _, pre = pair
    raw, batch, _ = _inputs(pre)
    (tokens, mask), = plugin.negative_tokens(batch)
    ref = pre({**raw, "task": [NEG] * 2})
    assert torch.equal(tokens, ref[TOKENS]) and torch.equal(mask, ref[MASK])


def test_w1_is_stock_pi05_exactly(pair):
    plugin, stock, pre = pair
    assert plugin.config.guidance_scale == 1.0
    _, batch, noise = _inputs(pre)
    assert torch.equal(plugin.predict_action_chunk(batch, noise=noise), stock.predict_action_chunk(batch, noise=noise))
    plugin.reset(), stock.reset()
    for _ in range(3):  # select_action (what lerobot-eval calls): the queue refills from the same chunks
        torch.manual_seed(5)
        a = plugin.select_action(batch)
        torch.manual_seed(5)
        assert torch.equal(a, stock.select_action(batch))


def test_w0_is_the_negative_prompt_and_w2_is_guided(pair):
    plugin, stock, pre = pair
    raw, batch, noise = _inputs(pre, rows=3)
    neg_batch = pre({**raw, "task": [NEG] * 3})
    try:
        plugin.config.guidance_scale = 0.0
        # to float rounding: the negative's rows run in the stacked 2B batch (another BLAS kernel on some CPUs)
        torch.testing.assert_close(plugin.predict_action_chunk(batch, noise=noise),
                                   stock.predict_action_chunk(neg_batch, noise=noise), atol=1e-5, rtol=1e-5)
        plugin.config.guidance_scale = 2.0
        # one Euler step: a_w = a⁻ + w·(a⁺ − a⁻) in closed form
        a_pos = stock.predict_action_chunk(batch, noise=noise, num_steps=1)
        a_neg = stock.predict_action_chunk(neg_batch, noise=noise, num_steps=1)
        torch.testing.assert_close(plugin.predict_action_chunk(batch, noise=noise, num_steps=1),
                                   a_neg + 2.0 * (a_pos - a_neg), atol=1e-5, rtol=1e-5)
        # τ⁺ = τ⁻: the stock call (CPG skipped)
        assert torch.equal(plugin.predict_action_chunk(neg_batch, noise=noise), stock.predict_action_chunk(neg_batch, noise=noise))
    finally:
        plugin.config.guidance_scale = 1.0


def test_vision_anchor_in_the_training_loss(tokenizer_dir):
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy
    from lerobot_policy_delock.modeling_delock_pi05 import DelockPI05Policy

    lam = 0.25
    cfg = tiny_config("delock_pi05", cameras=CAMS, plugin={"vision_anchor_lambda": lam, "tokenizer_name": tokenizer_dir})
    torch.manual_seed(0)
    with tiny_lerobot():
        policy = DelockPI05Policy(cfg)
        stock = PI05Policy(tiny_config("pi05", cameras=CAMS))
    groups = policy.get_optim_params()  # snapshots θ_v_pre
    vision = {n for n, _ in policy.named_parameters() if n.startswith(VISION)}
    anchored = {id(p) for p in groups[0]["params"]}
    assert groups[0]["weight_decay"] == 0.0 and "weight_decay" not in groups[1]
    assert anchored == {id(p) for n, p in policy.named_parameters() if n in vision}
    assert len(groups[0]["params"]) + len(groups[1]["params"]) == len(list(policy.parameters()))
    # move one vision tensor by c: the penalty is n·c² and the loss is stock + λ·n·c²
    name = sorted(vision)[0]
    c = 0.01
    with torch.no_grad():
        dict(policy.named_parameters())[name].add_(c)
    stock.load_state_dict(policy.state_dict())
    n = dict(policy.named_parameters())[name].numel()
    raw = raw_batch(2, 3, POS, cameras=CAMS)
    raw["action"] = torch.rand(2, 10, 3) * 2 - 1
    pre = tiny_processors(stock)[0]
    batch = pre(dict(raw))
    policy.train(), stock.train()
    torch.manual_seed(9)
    loss, info = policy(batch)
    torch.manual_seed(9)
    ref, _ = stock(batch)
    assert info["vision_anchor_penalty"] == pytest.approx(n * c * c, rel=1e-4)
    torch.testing.assert_close(loss, ref + lam * n * c * c, rtol=1e-5, atol=1e-6)
    loss.backward()  # the penalty's gradient reaches θ_v: 2λ(θ_v − θ_v_pre) on top of the flow loss's
    assert dict(policy.named_parameters())[name].grad is not None


def test_two_step_lerobot_train_runs_and_reloads(posttrained, tokenizer_dir, tmp_path, monkeypatch):
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from lerobot.configs import PreTrainedConfig
    from lerobot.scripts import lerobot_train

    root, demos = posttrained
    out = tmp_path / "train"
    monkeypatch.setenv("WANDB_MODE", "disabled")
    monkeypatch.setattr(sys, "argv", [
        "lerobot-train", "--policy.type=delock_pi05", "--dataset.repo_id=delock/tabletop", f"--dataset.root={root / 'ds'}",
        "--steps=2", "--batch_size=2", "--num_workers=0", "--save_freq=2", "--log_freq=1", "--wandb.enable=false",
        f"--output_dir={out}", "--policy.device=cpu", "--policy.push_to_hub=false", "--policy.dtype=float32",
        f"--policy.tokenizer_name={tokenizer_dir}", "--policy.chunk_size=10", "--policy.n_action_steps=10",
        "--policy.max_state_dim=8", "--policy.max_action_dim=8", "--policy.image_resolution=[28,28]",
        "--policy.tokenizer_max_length=48", "--policy.vision_anchor_lambda=1e-3"])
    with tiny_lerobot():
        lerobot_train.main()  # the console script's entry point, in process (the tiny builders are patched here)
    ckpt = out / "checkpoints" / "000002" / "pretrained_model"
    saved = json.loads((ckpt / "config.json").read_text())
    assert saved["type"] == "delock_pi05" and saved["vision_anchor_lambda"] == 1e-3
    # load it as lerobot-eval does (config from the checkpoint, a guidance override, the factory)
    cfg = PreTrainedConfig.from_pretrained(ckpt)
    cfg.pretrained_path, cfg.guidance_scale, cfg.negative_prompt = ckpt, 2.0, demos.prompts[0]
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    with tiny_lerobot():
        policy = make_policy(cfg, ds_meta=LeRobotDatasetMetadata("delock/tabletop", root=root / "ds"))
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(ckpt))
    raw = raw_batch(2, 1, POS, cameras=tuple(demos.images))
    actions = post(policy.predict_action_chunk(pre(dict(raw))))
    assert actions.shape == (2, 10, 3) and torch.isfinite(actions).all()
