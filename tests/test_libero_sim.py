"""LIBERO suite in the simulator: every task loads, renders, steps and evaluates its predicates.

Needs the `delock[libero]` extra (make setup-libero; CI runs these in .venv-libero). The smoke
tests take ~1-2 min on 2 CPU cores; the full expert episodes (marked slow) ~1-2 min more.
"""

import numpy as np
import pytest

from delock.suites.libero import available

pytestmark = pytest.mark.skipif(not available(), reason="LIBERO extra not installed (pip install 'delock[libero]' / make setup-libero)")

SIZE = 64


@pytest.fixture(scope="module")
def sims():
    from delock.suites.libero import scenes
    from delock.suites.libero.sim import LiberoSim

    made = {}

    def get(task, cond="in_distribution", cameras=None):
        sc = scenes.task_scenes(task)[cond]
        key = (sc.bddl, cameras or sc.cameras)
        if key not in made:
            made[key] = LiberoSim(sc.path, SIZE, cameras or sc.cameras, sc.init_qpos, shuffle=sc.shuffle)
        return made[key], sc

    yield get
    for s in made.values():
        s.close()


@pytest.mark.parametrize("task", ["T1", "T2", "T5", "T6"])
def test_smoke_load_reset_expert_steps_predicate(sims, task):
    from delock.suites.libero.expert import make_expert

    sim, sc = sims(task)
    obs = sim.reset(7)
    for cam in sc.cameras:
        img = obs["images"][cam]
        assert img.shape == (SIZE, SIZE, 3) and img.std() > 5  # a real rendered image, not a blank
    assert obs["state"].shape == (8,)
    ex = make_expert(sim, sc, np.random.default_rng(0))
    start = sim.eef_pos
    for _ in range(15):
        obs, success = sim.step(ex.act())
    assert not success  # 15 steps are too few to solve it...
    assert np.linalg.norm(sim.eef_pos - start) > 0.03  # ...but the expert moves toward its object


def test_t5_predicates_follow_each_door(sims):
    sim, sc = sims("T5")
    sim.reset(3)
    lower, upper = [("open", "microwave_1")], [("open", "microwave_2")]
    assert not sim.holds(lower) and not sim.holds(upper)
    sim.env.sim.data.set_joint_qpos("microwave_2_microjoint", -1.6)
    sim.env.sim.forward()
    assert sim.holds(upper) and not sim.holds(lower)  # the raised microwave has its own door
    assert sim.body_xpos("microwave_2_microdoorroot")[2] > sim.body_xpos("microwave_1_microdoorroot")[2] + 0.15


def test_t5_wrist_first_frame_shows_both_doors_upper_on_top(sims):
    from delock.suites.libero.expert import door_handle

    sim, _ = sims("T5")
    obs = sim.reset(5)
    assert obs["state"][2] > 1.25  # the raised, pitched start pose, not LIBERO's home
    (r_lo, c_lo), (r_up, c_up) = (sim.camera_pixel("wrist", door_handle(sim, m)) for m in ("microwave_1", "microwave_2"))
    for r, c in ((r_lo, c_lo), (r_up, c_up)):
        assert 0 < r < SIZE and 0 < c < SIZE  # both handles are in the first frame
    assert r_up < r_lo - SIZE / 8  # the upper door is higher in the image


def test_t6_left_plate_is_left_in_the_wrist_image(sims):
    sim, _ = sims("T6")
    for seed in range(3):
        sim.reset(seed)
        _, c_left = sim.camera_pixel("wrist", sim.body_pos("plate_1"))
        _, c_right = sim.camera_pixel("wrist", sim.body_pos("plate_2"))
        assert c_left < SIZE / 2 < c_right


def test_same_seed_same_first_frame_across_conditions(sims):
    a, _ = sims("T2", "in_distribution")
    b, _ = sims("T2", "novel_red")
    mugs = ("green_porcelain_mug_1", "red_porcelain_mug_1", "blue_porcelain_mug_1")
    orders = set()
    for seed in (11, 12, 13, 14):  # seed 11 used to push a mug out of a shared region
        fa, fb = a.reset(seed), b.reset(seed)
        for cam in ("third_person", "wrist"):
            assert np.array_equal(fa["images"][cam], fb["images"][cam])
        pos = np.array([a.body_pos(m) for m in mugs])
        gaps = [np.linalg.norm(pos[i, :2] - pos[j, :2]) for i in range(3) for j in range(i + 1, 3)]
        assert min(gaps) > 0.1  # one region per mug: no two overlap
        orders.add(tuple(np.argsort(pos[:, 1])))
    assert len(orders) > 1  # which mug starts where changes with the seed


def test_env_interface_in_worker_processes():
    from delock.suites.libero.config import LiberoConfig
    from delock.suites.libero.env import LiberoEnv

    with LiberoEnv("T6", 2, LiberoConfig(image_size=SIZE, workers=2, max_steps=4)) as env:
        obs = env.reset([900_000, 900_001], "novel_right")
        assert env.prompts == ["put mug on right plate"] * 2
        assert obs["images"]["wrist"].shape == (2, SIZE, SIZE, 3) and obs["state"].shape == (2, 8)
        assert not obs["image_masks"]["third_person"].any() and obs["image_masks"]["wrist"].all()
        with pytest.raises(ValueError, match="shape"):
            env.step(np.zeros((2, 3)))
        for _ in range(4):
            obs, reward, term, trunc, info = env.step(env.expert_actions())
        assert trunc.all() and not term.any() and env.done.all()  # max_steps=4 truncates
        assert set(info) >= {"is_success", "locked_in", "acted_on", "elapsed_steps"}


@pytest.mark.slow
@pytest.mark.parametrize("task,cond", [("T1", "in_distribution"), ("T2", "novel_blue"), ("T5", "novel_upper"),
                                       ("T6", "novel_right")])
def test_full_expert_episode_succeeds(sims, task, cond):
    from delock.suites.libero.expert import make_expert

    sim, sc = sims(task, cond)
    sim.reset(2026)
    ex = make_expert(sim, sc, np.random.default_rng(1))
    for _ in range(sc.max_steps):
        _, success = sim.step(ex.act())
        if success:
            break
    assert success
    if task == "T5":  # only the named door opened
        assert sim.joint_qpos("microwave_1_microjoint") > -0.3
