"""The lock-in meter on constructed cases: exact values of the pure quantities, 0 for a model that
ignores the prompt, positive (≈ 1 steerability against itself) for a steerable oracle generalist."""

import math

import numpy as np
import pytest
import torch

from delock.analysis.meter import (correlation, lockin_meter, measure, meter_frames, prompt_shift, steerability)
from delock.backends.tiny import TinyVLA, TinyVLAConfig
from delock.policy import Observation
from delock.pretrain import vocabulary
from delock.suites.tabletop import SuiteConfig, palette


def test_prompt_shift_exact_values():
    trained_xy, novel_xy = np.array([[0.0, 0.0], [1.0, 1.0]]), np.array([[0.5, 0.0], [1.0, 0.0]])
    base = np.random.default_rng(0).normal(size=(2, 10, 2))
    d = novel_xy - trained_xy
    full = prompt_shift(base + d[:, None], base, trained_xy, novel_xy)
    assert (full.toward, full.alignment, full.magnitude, full.frames) == pytest.approx((0.75, 1.0, 0.75, 2))
    away = prompt_shift(base - 0.5 * d[:, None], base, trained_xy, novel_xy)
    assert away.toward == pytest.approx(-0.375) and away.alignment == pytest.approx(-1.0)
    still = prompt_shift(base, base, trained_xy, novel_xy)
    assert (still.toward, still.alignment, still.magnitude) == (0.0, 0.0, 0.0)
    side = prompt_shift(base[:1] + np.array([0.0, 0.3]), base[:1], trained_xy[:1], novel_xy[:1])  # ⟂ d
    assert side.toward == pytest.approx(0.0, abs=1e-12) and side.magnitude == pytest.approx(0.3)
    with pytest.raises(ValueError, match="coincide"):
        prompt_shift(base, base, trained_xy, trained_xy)


def test_steerability_and_correlation():
    assert steerability(0.2, 0.4) == 0.5 and steerability(0.0, 0.4) == 0.0
    assert math.isnan(steerability(0.2, 0.0))  # a reference that does not steer gives no scale
    c = correlation([0.0, 0.5, 1.0, 2.0], [0.1, 0.2, 0.9, 1.0])
    assert c["spearman"] == pytest.approx(1.0) and 0.8 < c["pearson"] < 1.0 and c["n"] == 4
    assert math.isnan(correlation([1.0, float("nan"), 2.0], [1.0, 2.0, 3.0])["pearson"])  # < 3 finite pairs


class ColourOracle:
    """A steerable 'generalist' for T3: reads the block its prompt names first ("stack blue ...")
    from the third-person image and commands a straight path there (absolute actions). The
    velocity (x_t − a)/t is the exact flow to that chunk. With `follow_prompt=False` it always
    goes for the blue block: a model that ignores the prompt."""

    horizon, action_dim = 10, 3

    def __init__(self, follow_prompt: bool = True):
        self.follow = follow_prompt

    def encode_images(self, obs: Observation) -> Observation:
        return obs

    def stack_features(self, features: Observation, n: int) -> Observation:
        return features.repeat(n)

    def build_prefix(self, features: Observation, prompts, state):
        img = features.images["third_person"].numpy()
        size = img.shape[1]
        chunks = []
        for i, prompt in enumerate(prompts):
            colour = prompt.split()[1] if self.follow else "blue"
            rows, cols = np.nonzero((img[i] == palette.RGB[palette.idx(colour)]).all(-1))
            target = np.array([(cols.mean() + 0.5) / (size / 2) - 1, 1 - (rows.mean() + 0.5) / (size / 2)])
            start = state[i, :2].numpy()
            path = start + np.linspace(0.1, 1.0, self.horizon)[:, None] * (target - start)
            chunks.append(np.concatenate([path, -np.ones((self.horizon, 1))], axis=1))
        return torch.tensor(np.stack(chunks), dtype=torch.float32)

    def slice_prefix(self, prefix, rows):
        return prefix[:rows]

    def velocity(self, prefix, x_t, t):
        return (x_t - prefix) / float(t)


@pytest.fixture(scope="module")
def t3_frames():
    return meter_frames("T3", "novel_green_on_blue", SuiteConfig(image_size=64, action_repr="absolute"),
                        episodes=8, frames_per_episode=1)


def test_oracle_is_steerable_and_a_prompt_ignoring_model_reads_zero(t3_frames):
    oracle, ignoring = ColourOracle(), ColourOracle(follow_prompt=False)
    assert t3_frames.phase == "reach" and t3_frames.size == 8
    shift = measure(oracle, t3_frames, "absolute", 0.1)
    assert shift.toward > 0.3 and shift.alignment > 0.95
    same = lockin_meter(oracle, oracle, t3_frames, "absolute", 0.1)
    assert same["steerability"] == pytest.approx(1.0)
    locked = lockin_meter(ignoring, oracle, t3_frames, "absolute", 0.1)
    assert locked["model"]["toward"] == 0.0 and locked["model"]["magnitude"] == 0.0
    assert locked["steerability"] == 0.0
    # CPG on the oracle extrapolates past the novel block: the shift doubles at w = 2, less where
    # the path leaves the table and is clipped
    guided = lockin_meter(oracle, oracle, t3_frames, "absolute", 0.1, scale=2.0)
    assert 1.5 < guided["steerability"] <= 2.0 + 1e-6


def test_tiny_model_with_the_prompt_zeroed_reads_zero():
    m = TinyVLA(TinyVLAConfig.preset("debug", words=vocabulary([]))).eval()
    frames = meter_frames("T3", "novel_green_on_blue", SuiteConfig(image_size=16, action_repr="absolute"),
                          episodes=4, frames_per_episode=2)
    assert measure(m, frames, "absolute", 0.1).magnitude > 0  # an untrained model still reacts to the prompt
    with torch.no_grad():  # both T3 prompts have 6 tokens, so their prefixes become identical
        m.prefix.token_embed.weight.zero_()
        m.prefix.text_pos.zero_()
    for w in (1.0, 2.0):
        s = measure(m, frames, "absolute", 0.1, scale=w)
        # zero in exact arithmetic; on several CPU threads the two prompts' rows of one batch may
        # reduce in different orders (~1e-8 apart), so the check is to float rounding
        assert s.toward == pytest.approx(0.0, abs=1e-6) and s.magnitude == pytest.approx(0.0, abs=1e-6)


def test_frames_are_taken_where_the_goals_part():
    suite = SuiteConfig(image_size=16)
    t6 = meter_frames("T6", "novel_right", suite, episodes=4, frames_per_episode=2)
    assert t6.phase == "carry" and t6.size == 8
    assert (t6.obs["state"][:, 2] == 0.0).all()  # closed on the mug
    assert np.allclose(np.linalg.norm(t6.novel_xy - t6.trained_xy, axis=1), 0.6, atol=0.09)  # the two plates
    assert (t6.novel_xy[:, 0] > t6.trained_xy[:, 0]).all()  # right of the left plate
    t5 = meter_frames("T5", "novel_upper", suite, episodes=3, frames_per_episode=1)
    assert t5.phase == "reach" and (t5.novel_xy[:, 1] > t5.trained_xy[:, 1]).all()  # the upper handle
    with pytest.raises(ValueError, match="novel"):
        meter_frames("T6", "in_distribution", suite)


def test_frames_from_a_demo_dataset_need_no_rollout():
    from delock.analysis.meter import dataset_frames
    from delock.suites.tabletop.demos import generate_demos

    suite = SuiteConfig(image_size=16, action_repr="absolute")
    t6 = dataset_frames(generate_demos("T6", 4, seed=1, config=suite), "T6", "novel_right", suite, frames_per_episode=2)
    assert t6.phase == "carry" and t6.size == 8 and (t6.obs["state"][:, 2] == 0.0).all()
    assert (t6.novel_xy[:, 0] > t6.trained_xy[:, 0]).all()
    data = generate_demos("T3", 3, seed=1, config=suite)
    t3 = dataset_frames(data, "T3", "novel_green_on_blue", suite, frames_per_episode=1)
    assert t3.phase == "reach" and t3.size == 3 and np.array_equal(t3.obs["state"], data.state[data.episode_start])
    m = TinyVLA(TinyVLAConfig.preset("debug", words=vocabulary([]))).eval()
    assert measure(m, t3, "absolute", 0.1).frames == 3
    with pytest.raises(ValueError, match="not of task"):
        dataset_frames(data, "T2", "novel_red", suite)
