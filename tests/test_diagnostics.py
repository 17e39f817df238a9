"""Per-phase direction cosine on real expert demos: an oracle scores 1, a reversed policy −1."""

import numpy as np
import pytest

from delock.suites.tabletop.demos import generate_demos
from delock.diagnostics import PHASES, chunk_motion, phase_cosines, phase_labels
from delock.suites.tabletop import SuiteConfig


@pytest.mark.parametrize("action_repr", ["delta", "absolute"])
def test_oracle_and_reversed_policy(action_repr):
    data = generate_demos("T2", 12, seed=3, config=SuiteConfig(action_repr=action_repr))
    batch = data.sample_batch(np.random.default_rng(0), 256, horizon=10, action_repr=action_repr)
    oracle = phase_cosines(lambda b: b["actions"], batch, action_repr)
    assert all(oracle[p]["frames"] > 0 for p in ("reach", "carry"))
    for p in PHASES:
        if oracle[p]["frames"]:
            assert oracle[p]["cosine"] == pytest.approx(1.0, abs=1e-6)

    def reversed_policy(b):
        out = b["actions"].copy()
        if action_repr == "absolute":  # mirror each target through the current position
            out[..., :2] = 2 * b["state"][:, None, :2] - out[..., :2]
        else:
            out[..., :2] *= -1
        return out

    rev = phase_cosines(reversed_policy, batch, action_repr)
    assert rev["reach"]["cosine"] == pytest.approx(-1.0, abs=1e-6)


def test_phase_labels_from_gripper():
    a = np.zeros((3, 10, 3))
    a[0, :, 2] = -1          # open throughout: reach
    a[1, :, 2] = 1           # closed throughout: carry
    a[2, :, 2] = -1
    a[2, 3:, 2] = 1          # closes within the first steps: grasp
    assert list(phase_labels(a)) == ["reach", "carry", "grasp"]
    with pytest.raises(ValueError):
        chunk_motion(a, np.zeros((3, 3)), "polar")
