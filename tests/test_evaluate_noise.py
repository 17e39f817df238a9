"""The evaluator's starting-noise scale: 1 is the sampler as it always was, 0 the noise's mean."""

import json

import numpy as np
import pytest
import torch

from delock.backends.tiny import TinyVLA, TinyVLAConfig
from delock.evaluate import EvalConfig, model_policy
from delock.guidance import GuidanceConfig
from delock.policy import sample_chunk
from delock.pretrain import vocabulary

PROMPT = "put red mug on plate"


@pytest.fixture(scope="module")
def model() -> TinyVLA:
    torch.manual_seed(0)
    m = TinyVLA(TinyVLAConfig.preset("debug", words=("put", "red", "mug", "on", "plate"))).eval()
    for block in m.expert.blocks:  # non-zero adaLN, so the velocity depends on x_t and t
        torch.nn.init.normal_(block.modulation.weight, std=0.2)
    return m


def _obs(cfg: TinyVLAConfig, batch: int = 2) -> dict:
    rng = np.random.default_rng(0)
    s = cfg.image_size
    return {"images": {c: rng.integers(0, 256, (batch, s, s, 3), dtype=np.uint8) for c in cfg.cameras},
            "state": rng.normal(size=(batch, cfg.state_dim)).astype(np.float32)}


def test_noise_scale_must_be_finite_and_non_negative():
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="noise_scale must be a finite number >= 0"):
            EvalConfig(noise_scale=bad)
    # None: the suite's own; the embedded suite samples from the noise's mean, others as pi0
    assert EvalConfig().noise_scale_for("tabletop") == 0.0 and EvalConfig().noise_scale_for("libero") == 1.0
    assert EvalConfig(noise_scale=0.5).noise_scale_for("tabletop") == 0.5


def test_scale_one_is_the_seeded_noise_and_scale_zero_the_noise_mean(model):
    obs, guidance = _obs(model.cfg), GuidanceConfig(scale=1.0, negative_prompts=("put mug on plate",))
    from delock.batches import observation_from_numpy

    o = observation_from_numpy(obs)
    g = torch.Generator().manual_seed(3 * 1_000_003 + 7)  # noise seed 3, decision step 7
    seeded = torch.randn(2, model.horizon, model.action_dim, generator=g)
    expected = sample_chunk(model, o, [PROMPT] * 2, None, noise=seeded).numpy()
    np.testing.assert_array_equal(model_policy(model, guidance, noise_seed=3)(obs, [PROMPT] * 2, 7), expected)
    half = model_policy(model, guidance, noise_seed=3, noise_scale=0.5)(obs, [PROMPT] * 2, 7)
    np.testing.assert_allclose(half, sample_chunk(model, o, [PROMPT] * 2, None, noise=0.5 * seeded).numpy(), atol=1e-6)
    zero = sample_chunk(model, o, [PROMPT] * 2, None, noise=torch.zeros_like(seeded)).numpy()
    for seed in (0, 3):
        np.testing.assert_allclose(model_policy(model, guidance, noise_seed=seed, noise_scale=0.0)(obs, [PROMPT] * 2, 7),
                                   zero, atol=1e-6)
    assert not np.allclose(expected, zero, atol=1e-3)  # the scale does act


def test_quality_records_its_noise_scale(tmp_path):
    """`delock quality --noise-scale/--execute-steps` reach the evaluator and its JSON (one trial per condition)."""
    from delock.cli import main

    torch.manual_seed(0)
    cfg = TinyVLAConfig.preset("debug", words=vocabulary([]), image_size=64, stem_channels=(8, 8, 8))
    TinyVLA(cfg).save_pretrained(tmp_path / "m", metadata={"kind": "generalist", "action_repr": "absolute"})
    main(["quality", "--checkpoint", str(tmp_path / "m"), "--trials", "1", "--noise-scale", "0.5", "--execute-steps", "3",
          "--out", str(tmp_path / "q.json")])
    report = json.loads((tmp_path / "q.json").read_text())
    assert report["noise_scale"] == 0.5 and report["execute_steps"] == 3 and len(report["conditions"]) == 19
    main(["quality", "--checkpoint", str(tmp_path / "m"), "--trials", "1", "--out", str(tmp_path / "d.json")])
    assert json.loads((tmp_path / "d.json").read_text())["noise_scale"] == 0.0  # the embedded suite's own
