"""LeRobot policies through delock's evaluator: the observation mapping is the export's, w = 1 is
stock sampling, w = 0 is the trained prompt, and `delock eval` rolls a post-trained tiny pi0.5 out
on the embedded suite."""

import json

import numpy as np
import pytest

pytest.importorskip("lerobot", reason="LeRobot is not installed in this venv (make setup-lerobot; make test-lerobot)")

import torch  # noqa: E402

from delock.backends.lerobot.backend import lerobot_chunk_policy  # noqa: E402
from delock.backends.lerobot.evaluate import chunk_noise, load_lerobot_run, raw_observation  # noqa: E402
from delock.guidance import GuidanceConfig  # noqa: E402


@pytest.fixture(scope="module")
def run(posttrained):
    from delock.backends.lerobot.testing import tiny_lerobot

    root, demos = posttrained
    meta = json.loads((root / "run" / "metadata.json").read_text())
    with tiny_lerobot():
        return load_lerobot_run(root / "run", meta), meta


def test_run_records_the_suite_task_and_saves_its_tokenizer(posttrained, run, tmp_path):
    from delock.evaluate import load_run
    from delock.run import read_record

    root, _ = posttrained
    _, meta = run
    assert (meta["suite"], meta["task"], meta["action_repr"]) == ("tabletop", "T6", "absolute")
    record = read_record(root / "run")
    assert (record.backend, record.suite, record.task, record.schema) == ("lerobot-pi05", "tabletop", "T6", 1)
    assert record.negative_prompts == tuple(meta["trained_prompts"]) and record.get("rename_map") is not None
    assert (root / "run" / "model" / "tokenizer" / "tokenizer.json").exists()
    # a run on a dataset no delock suite wrote records no task: `delock eval` says so before loading weights
    bare = tmp_path / "bare"
    bare.mkdir()
    (bare / "metadata.json").write_text(json.dumps({k: v for k, v in meta.items() if k not in ("task", "suite")}))
    with pytest.raises(ValueError, match="records no embedded-suite task"):
        load_run(bare)


def test_observation_mapping_is_the_exports(posttrained, run):
    from delock.backends.lerobot.data import open_dataset

    root, demos = posttrained
    lr, _ = run
    ds = open_dataset(root / "ds", chunk_size=2)
    frames = [3, 4]
    obs = {"images": {c: demos.images[c][frames] for c in demos.images}, "state": demos.state[frames]}
    raw = raw_observation(obs, [demos.prompts[0]] * 2, lr.cameras)
    for i, f in enumerate(frames):
        item = ds[f]
        for cam in lr.cameras:
            key = f"observation.images.{cam}"
            assert torch.equal(raw[key][i], item[key])  # bit-exact: the same uint8 → [0, 1] decode
        assert torch.equal(raw["observation.state"][i], item["observation.state"])
    with pytest.raises(ValueError, match="expected uint8"):
        raw_observation({"images": {c: v.astype(np.float32) for c, v in obs["images"].items()}, "state": obs["state"]},
                        ["p", "p"], lr.cameras)
    with pytest.raises(ValueError, match="has no \\['wrist'\\]"):
        raw_observation({"images": {"third_person": obs["images"]["third_person"]}, "state": obs["state"]},
                        ["p", "p"], lr.cameras)


def _env_obs(lr, meta, condition, n=2):
    from delock.suites.tabletop import SuiteConfig, TabletopEnv

    env = TabletopEnv(meta["task"], num_envs=n, config=SuiteConfig(image_size=lr.image_size,
                                                                    action_repr=meta["action_repr"]))
    obs = env.reset(list(range(900_000, 900_000 + n)), condition=condition)
    return obs, list(env.prompts)


def _stock(lr, obs, prompts, step, num_steps=None):
    """Stock LeRobot sampling on the same inputs (preprocess → predict_action_chunk → postprocess)."""
    raw = raw_observation(obs, prompts, lr.cameras)
    noise = chunk_noise(lr.policy, len(prompts), 0, step)
    kw = {} if num_steps is None else {"num_steps": num_steps}
    return lr.postprocessor(lr.policy.predict_action_chunk(lr.preprocessor(dict(raw)), noise=noise, **kw)).numpy()


def test_chunk_policy_w1_is_stock_and_w0_is_the_trained_prompt(run):
    lr, meta = run
    trained = meta["negative_prompts"][0]
    obs, prompts = _env_obs(lr, meta, "novel_right")
    assert prompts == ["put mug on right plate"] * 2
    g = lambda w: GuidanceConfig(scale=w, negative_prompts=(trained,))  # noqa: E731
    step = 3
    w1 = lerobot_chunk_policy(lr, g(1.0))(obs, prompts, step)
    assert w1.shape == (2, lr.policy.config.chunk_size, 3) and w1.dtype == np.float32
    np.testing.assert_array_equal(w1, _stock(lr, obs, prompts, step))
    # w = 0: the trained prompt's chunk, to float rounding (its velocity comes from the stacked
    # 2B batch, whose BLAS kernel may differ from the stock call's on some CPUs)
    np.testing.assert_allclose(lerobot_chunk_policy(lr, g(0.0))(obs, prompts, step),
                               _stock(lr, obs, [trained] * 2, step), atol=1e-5, rtol=1e-5)
    # one Euler step: a = ε − v, and the unnormaliser is affine, so a_w = a⁻ + w·(a⁺ − a⁻) in closed form
    a_pos, a_neg = _stock(lr, obs, prompts, step, 1), _stock(lr, obs, [trained] * 2, step, 1)
    w2 = lerobot_chunk_policy(lr, g(2.0), flow_steps=1)(obs, prompts, step)
    np.testing.assert_allclose(w2, a_neg + 2.0 * (a_pos - a_neg), atol=1e-5, rtol=1e-5)
    assert not np.allclose(w2, a_pos, atol=1e-3)
    # the trained prompt itself: CPG is skipped (exactly stock), as delock's own evaluator does
    obs_id, prompts_id = _env_obs(lr, meta, "in_distribution")
    np.testing.assert_array_equal(lerobot_chunk_policy(lr, g(2.0))(obs_id, prompts_id, step),
                                  _stock(lr, obs_id, prompts_id, step))


def test_delock_eval_cli_rolls_out_a_lerobot_run(posttrained):
    from delock import cli
    from delock.backends.lerobot.testing import tiny_lerobot
    from delock.suites.spec import TASKS

    root, _ = posttrained
    with tiny_lerobot():
        cli.main(["eval", "--run", str(root / "run"), "--trials", "2", "--guidance-scale", "2"])
    report = json.loads((root / "run" / "eval_test_w2.json").read_text())
    assert report["guidance_scale"] == 2.0
    assert [c["condition"] for c in report["conditions"]] == [c.name for c in TASKS["T6"].conditions()]
    for c in report["conditions"]:
        assert c["trials"] == 2 and 0 <= c["successes"] <= 2
        assert [t["seed"] for t in c["per_trial"]] == [900_000, 900_001]
        assert all(t["steps"] >= 1 for t in c["per_trial"])
