"""The batched tabletop env: observation layout, determinism, action forms, errors, episode ends."""

import numpy as np
import pytest

from delock.suites import TASKS
from delock.suites.tabletop import ACTION_DIM, STATE_DIM, SuiteConfig, TabletopEnv, expert_actions


def rollout(source, seeds, condition=None, config=None, expert_seed=0):
    env = TabletopEnv(source, len(seeds), config or SuiteConfig())
    frames = [env.reset(seeds, condition)]
    rng = np.random.default_rng(expert_seed)
    while not env.done.all():
        obs, *_ = env.step(expert_actions(env, rng))
        frames.append(obs)
    return env, frames


def same(a, b):
    return all(np.array_equal(a["images"][c], b["images"][c]) for c in a["images"]) and np.array_equal(
        a["state"], b["state"])


def test_observation_layout_and_masks():
    for source in [*TASKS, "pretrain"]:
        env = TabletopEnv(source, 3)
        obs = env.reset([0, 1, 2])
        assert set(obs) == {"images", "image_masks", "state"}
        for cam in ("third_person", "wrist"):
            img = obs["images"][cam]
            assert img.shape == (3, 64, 64, 3) and img.dtype == np.uint8 and img.flags.c_contiguous
            assert len(np.unique(img.reshape(-1, 3), axis=0)) > 3  # something is drawn
            assert obs["image_masks"][cam].dtype == bool and obs["image_masks"][cam].shape == (3,)
        assert obs["state"].shape == (3, STATE_DIM) and obs["state"].dtype == np.float32
        assert np.abs(obs["state"]).max() <= 1.0
        assert len(env.prompts) == 3
        if source in TASKS:
            wrist_only = TASKS[source].cameras == ("wrist",)
            assert (obs["image_masks"]["third_person"] == (not wrist_only)).all()
            assert obs["image_masks"]["wrist"].all()
            assert env.prompts == [TASKS[source].train_prompt] * 3


def test_same_seeds_give_byte_identical_episodes():
    _, a = rollout("pretrain", [3, 4, 5, 6], expert_seed=1)
    _, b = rollout("pretrain", [3, 4, 5, 6], expert_seed=1)
    assert len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    _, c = rollout("pretrain", [3, 4, 5, 7], expert_seed=1)
    assert not same(a[0], c[0])


def test_an_episode_does_not_depend_on_its_batch():
    big = TabletopEnv("T4", 3).reset([10, 11, 12])
    small = TabletopEnv("T4", 1).reset([11])
    for cam in ("third_person", "wrist"):
        assert np.array_equal(big["images"][cam][1], small["images"][cam][0])


def test_novel_prompts_see_the_very_same_scene():
    for tid, task in TASKS.items():
        obs = {}
        for cond in task.conditions():
            env = TabletopEnv(tid, 4)
            obs[cond.name] = env.reset(range(4), cond)
            assert env.prompts == [cond.prompt] * 4
        base = obs["in_distribution"]
        for name, o in obs.items():
            assert same(o, base) == (name != "ood_location"), (tid, name)


@pytest.mark.parametrize("source", ["T3", "T8", "pretrain"])
def test_delta_and_absolute_actions_command_the_same_motion(source):
    env_d, frames_d = rollout(source, range(6), config=SuiteConfig(action_repr="delta"))
    env_a, frames_a = rollout(source, range(6), config=SuiteConfig(action_repr="absolute"))
    assert len(frames_d) == len(frames_a)
    assert all(same(x, y) for x, y in zip(frames_d, frames_a))


def test_action_scales_are_bounded():
    cfg = SuiteConfig(max_step=0.1)
    env = TabletopEnv("T2", 2, cfg)
    env.reset([0, 1])
    start = env.ee.copy()
    env.step(np.array([[5.0, -5.0, 0.0], [0.5, 0.0, 0.0]]))  # clipped to [-1, 1]
    np.testing.assert_allclose(env.ee - start, [[0.1, -0.1], [0.05, 0.0]], atol=1e-12)
    env = TabletopEnv("T2", 1, SuiteConfig(action_repr="absolute"))
    env.reset([0])
    start = env.ee.copy()
    env.step(np.array([[start[0, 0] + 0.03, 1.0, 0.0]]))  # far target: at most max_step per axis
    np.testing.assert_allclose(env.ee - start, [[0.03, 0.1]], atol=1e-12)


def test_episode_end_truncation_and_frozen_envs():
    env = TabletopEnv("T1", 2, SuiteConfig(max_steps=5))
    env.reset([0, 1])
    for t in range(7):
        obs, reward, term, trunc, info = env.step(np.zeros((2, ACTION_DIM)))
        assert (reward == 0).all() and not term.any()
        assert trunc.all() == (t >= 4)
    assert env.done.all() and (info["elapsed_steps"] == 5).all()
    ee = env.ee.copy()
    env.step(np.ones((2, ACTION_DIM)))  # finished environments stay frozen
    assert np.array_equal(env.ee, ee)


def test_success_terminates_and_rewards_once():
    env = TabletopEnv("T6", 8)
    env.reset(range(8))
    rng = np.random.default_rng(0)
    total = np.zeros(8)
    while not env.done.all():
        _, reward, term, trunc, info = env.step(expert_actions(env, rng))
        total += reward
        assert not (term & trunc).any()
    assert (total == 1).all() and info["is_success"].all() and not info["locked_in"].any()


def test_image_size_and_fov_are_configurable():
    for size in (16, 32, 96):
        obs = TabletopEnv("T8", 2, SuiteConfig(image_size=size, wrist_fov=1.0)).reset([0, 1])
        assert obs["images"]["wrist"].shape == (2, size, size, 3)


def test_clear_errors():
    with pytest.raises(KeyError, match="unknown source"):
        TabletopEnv("T9", 1)
    with pytest.raises(ValueError, match="num_envs"):
        TabletopEnv("T1", 0)
    env = TabletopEnv("T2", 2)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="2 seeds"):
        env.reset([0, 1, 2])
    with pytest.raises(KeyError, match="no condition"):
        env.reset([0, 1], "novel_pink")
    with pytest.raises(ValueError, match="not a condition"):
        env.reset([0, 1], TASKS["T3"].conditions()[1])
    env.reset([0, 1])
    with pytest.raises(ValueError, match=r"shape \(2, 3\)"):
        env.step(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.full((2, 3), np.nan))
    with pytest.raises(ValueError, match="condition=None"):
        TabletopEnv("pretrain", 1).reset([0], "in_distribution")
    for bad in (dict(image_size=8), dict(action_repr="joint"), dict(max_steps=0), dict(max_step=0.0),
                dict(wrist_fov=5.0), dict(wrist_ahead=-0.1), dict(pretrain_task_mix=2.0)):
        with pytest.raises(ValueError):
            SuiteConfig(**bad)


def test_every_kind_is_drawn_around_its_anchor():
    """An object's anchor is where the expert grasps it and what its grasp radius is measured
    from: it lies on the drawn thing, at its pixels' centroid. The banana was drawn 0.14 below
    its anchor, the anchor in the crescent's hollow (the test failed before the fix)."""
    from delock.suites.tabletop.shapes import icon_layers, object_shape
    from delock.suites.tabletop.world import ALL_KINDS, ICONS

    u, v = np.meshgrid(np.linspace(-0.35, 0.35, 351), np.linspace(-0.35, 0.35, 351))
    for kind, spec in ALL_KINDS.items():
        shape = object_shape(kind, "red" if spec.colourable else None)
        drawn = shape(u, v) > 0
        assert shape(np.zeros(1), np.zeros(1))[0] > 0, f"{kind}: its anchor is not on it"
        centroid = np.hypot(u[drawn].mean(), v[drawn].mean())
        assert centroid < 0.06, f"{kind}: drawn {centroid:.3f} from its anchor"
        assert np.hypot(u[drawn], v[drawn]).max() < spec.radius + 0.1, kind
    for icon in ICONS:  # a door label is centred where it is placed, the banana's as T8 always drew it
        drawn = np.zeros(u.shape, dtype=bool)
        for mask, _ in icon_layers(icon, u, v, 0.1, -0.05, 0.5):
            drawn |= mask
        drop = {"banana": 0.14}.get(icon, 0.0) * 0.5
        assert np.hypot(u[drawn].mean() - 0.1, v[drawn].mean() + 0.05 + drop) < 0.03, icon


# sha256 (first 16 hex digits) of every camera frame of expert rollouts of seeds 0-7, computed at
# commit 1cb46f8, before the banana object moved onto its anchor (None: the in-distribution scene)
BENCHMARK_FRAMES = {
    ("T1", None): "6b9504786faf1053", ("T1", "ood_location"): "886d75afbdf6b5e5", ("T2", None): "1d23e8d9cf0398ba",
    ("T3", None): "44303717dc1b9df9", ("T4", None): "6c4aca7e61896789", ("T4", "ood_location"): "c31fdf08696557d5",
    ("T5", None): "3431a876307623bc", ("T6", None): "747d773efd7b15e9", ("T7", None): "9e69c21563dd9f88",
    ("T8", None): "7b6ff09dcf483025",
}


def test_benchmark_frames_render_as_every_benchmark_run_saw_them():
    """The banana object was moved onto its anchor; the banana door label was not (`shapes.ICON_DROP`):
    every task's frames hash as they did before the move, so every benchmark table stands (T8's
    failed with the label moved too)."""
    import hashlib

    for (task, condition), expected in BENCHMARK_FRAMES.items():
        _, frames = rollout(task, list(range(8)), condition)
        digest = hashlib.sha256()
        for obs in frames:
            for cam in sorted(obs["images"]):
                digest.update(np.ascontiguousarray(obs["images"][cam]).tobytes())
        assert digest.hexdigest()[:16] == expected, (task, condition)
