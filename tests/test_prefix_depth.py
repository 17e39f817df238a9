"""A deeper prefix grown from a checkpoint: `pretrain.with_deeper_prefix` and `delock pretrain
--prefix-depth` with `--init`."""

import json

import pytest
import torch

from delock.backends.tiny import TinyVLA, TinyVLAConfig
from delock.policy import Observation
from delock.pretrain import PretrainConfig, with_deeper_prefix

WORDS = ("put", "mug", "cup", "on", "plate")


def _outputs(model: TinyVLA, obs: Observation, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    prefix = model.build_prefix(model.encode_images(obs), ["put mug on plate", "put cup on plate"], obs.state)
    return prefix.tokens, model.velocity(prefix, x, 0.3)


def test_a_grown_prefix_computes_the_checkpoints_function_and_its_new_blocks_learn():
    torch.manual_seed(0)
    m = TinyVLA(TinyVLAConfig.preset("debug", words=WORDS, grounding_dim=4)).eval()
    obs = Observation(images={c: torch.randint(0, 256, (2, 16, 16, 3), dtype=torch.uint8) for c in m.cfg.cameras},
                      state=torch.randn(2, 3))
    x = torch.randn(2, m.cfg.horizon, m.cfg.action_dim)
    grown = with_deeper_prefix(m, 3)
    assert grown.cfg.prefix_depth == 3 and len(grown.prefix.blocks) == 3 and not grown.training
    for a, b in zip(_outputs(m, obs, x), _outputs(grown, obs, x)):
        torch.testing.assert_close(a, b)
    # the old blocks are the checkpoint's, the new ones not copies of them
    torch.testing.assert_close(grown.prefix.blocks[0].attn.q_proj.weight, m.prefix.blocks[0].attn.q_proj.weight)
    assert not torch.equal(grown.prefix.blocks[1].attn.q_proj.weight, m.prefix.blocks[0].attn.q_proj.weight)
    # a zero output projection still gets a gradient, so the new blocks leave the identity
    _outputs(grown, obs, x)[1].square().sum().backward()
    for i in (1, 2):
        assert grown.prefix.blocks[i].attn.o_proj.weight.grad.abs().sum() > 0
        assert grown.prefix.blocks[i].mlp.down_proj.weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="shrink"):
        with_deeper_prefix(grown, 2)


def test_pretrain_prefix_depth_continues_a_shallower_checkpoint(tmp_path):
    from delock.cli import main

    common = ["pretrain", "--episodes", "4", "--batch-size", "4", "--warmup-steps", "1", "--size", "debug"]
    main([*common, "--steps", "2", "--out", str(tmp_path / "one")])
    main([*common, "--steps", "2", "--prefix-depth", "2", "--init", str(tmp_path / "one" / "model"),
          "--out", str(tmp_path / "two")])
    before = TinyVLA.from_pretrained(tmp_path / "one" / "model")
    model = TinyVLA.from_pretrained(tmp_path / "two" / "model")
    assert before.cfg.prefix_depth == 1 and model.cfg.prefix_depth == 2
    assert not torch.equal(model.prefix.blocks[1].attn.o_proj.weight, torch.zeros_like(model.prefix.blocks[1].attn.o_proj.weight))
    assert json.loads((tmp_path / "two" / "model" / "metadata.json").read_text())["pretrain"]["prefix_depth"] == 2
    # a shallower prefix than the checkpoint's is a clear error, before any training
    with pytest.raises(ValueError, match="prefix_depth"):
        main([*common, "--steps", "2", "--prefix-depth", "1", "--init", str(tmp_path / "two" / "model"),
              "--out", str(tmp_path / "back")])
    with pytest.raises(ValueError, match="prefix_depth"):
        PretrainConfig(prefix_depth=0)
