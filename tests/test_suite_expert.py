"""The scripted expert: >= 98% success on every task and prompt, and demos that differ."""

import numpy as np
import pytest

from delock.suites import TASKS
from delock.suites.tabletop.demos import generate_demos
from delock.suites.tabletop import SuiteConfig, TabletopEnv, expert_actions
from delock.suites.tabletop.expert import slip_grip

N = 300
CASES = [(tid, c.name) for tid, t in TASKS.items() for c in t.conditions()] + [("pretrain", None)]


def _expert_rollout(source, condition, config=None):
    """The final info of the expert's episodes on N seeds."""
    env = TabletopEnv(source, N, config)
    env.reset(range(1000, 1000 + N), condition)
    rng = np.random.default_rng(0)
    while not env.done.all():
        _, _, _, _, info = env.step(expert_actions(env, rng))
    return info


@pytest.mark.parametrize("source,condition", CASES)
def test_expert_succeeds_on_every_prompt(source, condition):
    info = _expert_rollout(source, condition)
    rate = info["is_success"].mean()
    assert rate >= 0.98, f"{source} {condition}: {rate:.3f}"
    assert info["elapsed_steps"].max() <= SuiteConfig().max_steps


def test_demos_differ_between_episodes_and_noise_draws():
    def path(seeds, noise_seed):
        env = TabletopEnv("T2", len(seeds))
        env.reset(seeds)
        rng = np.random.default_rng(noise_seed)
        ee = [env.ee.copy()]
        while not env.done.all():
            env.step(expert_actions(env, rng))
            ee.append(env.ee.copy())
        return np.stack(ee), env.elapsed_steps

    a, steps = path(list(range(40)), 0)
    b, _ = path(list(range(40)), 1)
    n = min(len(a), len(b))  # the longest episode may differ by a step between noise draws
    assert not np.allclose(a[:n], b[:n])  # per-step jitter
    assert len(set(steps.tolist())) > 5  # per-episode speed and path variation


@pytest.mark.parametrize("source,condition", [("T3", "novel_green_on_blue"), ("T7", "novel_left"), ("T8", None), ("pretrain", None)])
def test_settle_timing_succeeds_too(source, condition):
    assert _expert_rollout(source, condition, SuiteConfig(grip_timing="settle"))["is_success"].mean() >= 0.98


def _closing_moves(config):
    """Per T4 demo, the move of the frame that closes the gripper (in max_step units), and all frames."""
    ds = generate_demos("T4", 60, seed=0, config=config)
    moves, frames = [], 0
    for e in ds.episodes:
        a = ds.actions_delta[ds.episode_index == e["index"]]
        moves.append(np.linalg.norm(a[np.flatnonzero(a[:, 2] > 0)[0], :2]))
        frames += len(a)
    return np.array(moves), frames


def test_settle_timing_grips_a_step_after_landing():
    """"arrive" closes in the landing step (a move of up to a full step); "settle" one step later,
    when the hand already sits on the object (a move of at most 0.2 max_step plus jitter)."""
    arrive, n_arrive = _closing_moves(SuiteConfig(grip_timing="arrive"))
    settle, n_settle = _closing_moves(SuiteConfig(grip_timing="settle"))
    assert settle.max() < 0.35 and np.median(arrive) > 0.35
    assert n_settle - n_arrive >= 60  # a step more per grasp (and per release)
    with pytest.raises(ValueError, match="grip_timing"):
        SuiteConfig(grip_timing="late")


def test_landing_speed_lands_the_last_stretch_in_shorter_steps():
    """At landing_speed 0.5 the closing step covers at most half the episode's step (plus the
    landing jitter); at 1 it covers up to a whole one, as before the option."""
    full, n_full = _closing_moves(SuiteConfig())
    half, n_half = _closing_moves(SuiteConfig(landing_speed=0.5))
    assert np.median(full) > 0.35 and full.max() > 0.6
    assert half.max() < 0.6 and np.median(half) < 0.3
    assert n_half > n_full  # the shorter steps cost frames


@pytest.mark.parametrize("source,condition", [("T2", "novel_red"), ("T5", None), ("T7", "novel_left"), ("pretrain", None)])
def test_landing_speed_succeeds_too(source, condition):
    assert _expert_rollout(source, condition, SuiteConfig(landing_speed=0.5))["is_success"].mean() >= 0.98


@pytest.mark.parametrize("bad", [0.0, 0.1, 1.5, float("nan")])
def test_landing_speed_out_of_range_is_refused(bad):
    with pytest.raises(ValueError, match="landing_speed"):
        SuiteConfig(landing_speed=bad)


def _slip(env, armed=True, phase=0, reach=0.2):
    n = env.num_envs
    return slip_grip(env, np.zeros((n, 2)), np.full(n, -1.0), np.full(n, phase), np.full(n, reach), np.full(n, armed))


def test_a_grasp_slip_closes_only_short_of_the_objects_radius_and_within_reach():
    env = TabletopEnv("T4", 3)
    env.reset([0, 1, 2])
    r, obj = np.arange(3), env.goal[:, 1]
    radius = env.obj_radius[r, obj]
    gap = radius + np.array([0.05, -0.02, 0.5])  # short of the radius, inside it, beyond reach
    env.ee = env.obj_pos[r, obj] - np.stack([gap, np.zeros(3)], axis=1)
    executed, slips = _slip(env)
    assert slips.tolist() == [True, False, False] and executed.tolist() == [1.0, -1.0, -1.0]
    executed, slips = _slip(env, armed=False)
    assert not slips.any() and (executed == -1.0).all()
    executed, slips = _slip(env, phase=1)  # a release slip needs the object in hand
    assert not slips.any()
    # a late grasp keeps the hand open where the expert closes it (arrived: grip +1)
    env.ee = env.obj_pos[r, obj].copy()
    executed, slips = slip_grip(env, np.zeros((3, 2)), np.array([1.0, 1.0, -1.0]), np.full(3, 2), np.zeros(3),
                                np.array([True, False, True]))
    assert slips.tolist() == [True, False, False] and executed.tolist() == [-1.0, 1.0, -1.0]


def test_a_release_slip_opens_only_while_carrying_short_of_the_target():
    env = TabletopEnv("T4", 2)
    env.reset([0, 1])
    r, obj, fix = np.arange(2), env.goal[:, 1], env.goal[:, 2]
    env.held_obj[:] = obj
    env.grip_closed[:] = True
    gap = env.fix_tol[r, fix] + np.array([0.05, -0.02])
    env.ee = env.fix_pos[r, fix] - np.stack([gap, np.zeros(2)], axis=1)
    executed, slips = slip_grip(env, np.zeros((2, 2)), np.ones(2), np.ones(2, int), np.full(2, 0.2), np.ones(2, bool))
    assert slips.tolist() == [True, False] and executed.tolist() == [-1.0, 1.0]
    # a late release keeps the hand closed where the expert opens it (grip -1)
    executed, slips = slip_grip(env, np.zeros((2, 2)), np.array([-1.0, 1.0]), np.full(2, 3), np.zeros(2), np.ones(2, bool))
    assert slips.tolist() == [True, False] and executed.tolist() == [1.0, 1.0]


def test_recovery_demos_show_the_slipped_states_and_the_experts_way_out():
    cfg = SuiteConfig(pretrain_recovery=1.0, pretrain_instructions=2)
    ds = generate_demos("pretrain", 80, seed=0, config=cfg, batch_size=40)
    kinds = [e["slip"] for e in ds.episodes]
    assert all(kinds.count(k) >= 5 for k in ("early_grasp", "early_release", "late_grasp", "late_release"))
    on_nothing = []
    for e in ds.episodes:
        rows = ds.episode_index == e["index"]
        nothing = ds.state[rows, 2] < -0.5  # the gripper closed on nothing
        # only an early grasp closes the hand on nothing, for one frame, where the expert opens it
        assert nothing.sum() <= (e["slip"] == "early_grasp")
        assert (ds.actions_absolute[rows][nothing, 2] < 0).all()
        if e["slip"] == "late_grasp":  # held open at the object: frames where the expert closes and stays
            grip, aperture = ds.actions_absolute[rows][:, 2], ds.state[rows, 2]
            assert ((grip > 0) & (aperture > 0.5)).sum() >= 2
        if e["slip"] == "early_grasp":
            on_nothing.append(bool(nothing.any()))
    # the rest closed on a neighbouring object (let go of at once by the expert)
    assert np.mean(on_nothing) >= 0.8
    # benchmark demos (post-training data) never slip
    a = generate_demos("T4", 12, seed=0, config=SuiteConfig(pretrain_recovery=1.0))
    b = generate_demos("T4", 12, seed=0)
    assert all(e["slip"] is None for e in a.episodes)
    np.testing.assert_array_equal(a.actions_delta, b.actions_delta)
    with pytest.raises(ValueError, match="pretrain_recovery"):
        SuiteConfig(pretrain_recovery=1.5)


def _scripted(env_of, grip=None, still=False, target="prompt", let_go=False):
    """A chunk policy from the expert (10 copies of its next action) on the env `env_of()` returns:
    optionally never closing, never moving, acting for the trained prompt, or opening the hand
    once it has held something and never closing it again."""
    rng = np.random.default_rng(0)
    has_held = False

    def act(obs, prompts, step):
        nonlocal has_held
        env = env_of()
        a = expert_actions(env, rng, target)
        if grip is not None:
            a[:, 2] = grip
        if still:
            a[:, :2] = env.ee
        if let_go:
            has_held = has_held | (env.held_obj >= 0)
            a[:, 2] = np.where(has_held, -1.0, a[:, 2])
        return np.repeat(a[:, None], 10, axis=1)
    return act


def test_failure_modes_name_what_the_gripper_did():
    from delock.evaluate import EvalConfig, run_condition
    from delock.suites.tabletop.failures import GraspWatch

    def modes(task, condition=0, trials=12, **kw):
        watch = GraspWatch(trace=True)
        cond = TASKS[task].conditions()[condition]
        result = run_condition(_scripted(lambda: watch.env, **kw), task, cond, SuiteConfig(action_repr="absolute"),
                               EvalConfig(trials=trials, split="validation", execute_steps=1), observer=watch)
        assert len(watch.trace) == max(t["steps"] for t in result.per_trial)  # one entry per executed step
        watches.append(watch)
        return watch.modes([t["success"] for t in result.per_trial])

    watches = []
    assert modes("T4") == [None] * 12                                 # the expert succeeds
    expert = watches[-1]  # lands within a third of the radius of the centre (its grasp points), grasps at once
    radius = expert.env.obj_radius[expert.rows, expert.obj]
    assert expert.first_close_grasped.all() and not expert.closed_on_nothing.any()
    assert (expert.first_close <= radius / 3 + 0.02).all() and (expert.first_close > 0).any()
    assert np.nanmax(np.abs(expert.first_close_toward)) < 0.25  # beside its goal, nowhere near the other object
    assert set(modes("T4", grip=1.0)) <= {"never reached", "closed short"}  # closed from the first step, on nothing
    assert watches[-1].closed_on_nothing.all() and not watches[-1].first_close_grasped.any()
    assert set(modes("T4", grip=-1.0)) == {"passed over"}             # reaches every object, never closes
    assert set(modes("T4", grip=-1.0, still=True)) == {"never reached"}
    assert set(modes("T4", condition=1, target="trained")) == {"wrong object"}  # carrot asked, bread moved
    assert set(modes("T4", let_go=True)) == {"dropped"}               # grasps it once, lets go at once
    assert set(modes("T8", trials=4, grip=-1.0)) == {"door"}
    with pytest.raises(RuntimeError, match="not observed"):
        GraspWatch().modes([False])


def test_a_close_between_two_objects_reads_halfway_toward_the_other():
    from delock.suites.tabletop.failures import toward

    goal, other = np.array([[0.0, 0.0], [1.0, 1.0]]), np.array([[1.0, 0.0], [1.0, 3.0]])
    point = np.array([[0.5, 0.2], [1.0, 1.0]])
    np.testing.assert_allclose(toward(goal, other, point, np.array([True, True])), [0.5, 0.0])
    assert np.isnan(toward(goal, other, point, np.array([True, False]))[1])
