"""Success predicates, lock-in detection, OOD regions, camera conventions and the scene rules."""

import numpy as np
import pytest

from delock.suites import TASKS
from delock.suites.tabletop import OOD_REGIONS, SuiteConfig, TabletopEnv, expert_actions
from delock.suites.tabletop import palette
from delock.suites.tabletop.pretrain import pretrain_scene
from delock.suites.tabletop.scene import Fixture, Goal, Obj, Scene
from delock.suites.tabletop.sprites import OBJECT_KEYS, atlas
from delock.suites.tabletop.world import FIXTURES, HANDLE_TOL, STACK_TOL

TRAINED_ACT = {"T2": "green mug", "T3": "blue block", "T4": "bread", "T5": "lower microwave", "T6": "left plate",
               "T7": "right cup", "T8": "banana door"}
NOVEL_ACT = {"novel_red": "red mug", "novel_blue": "blue mug", "novel_green_on_blue": "green block",
             "novel_apple": None, "novel_carrot": "carrot", "novel_upper": "upper microwave", "novel_right": "right plate",
             "novel_left": "left cup"}


def run_expert(env, target="prompt", seed=0):
    rng = np.random.default_rng(seed)
    info = None
    while not env.done.all():
        _, _, _, _, info = env.step(expert_actions(env, rng, target=target))
    return info


@pytest.mark.parametrize("tid", [t for t in TASKS if TASKS[t].novel_prompts])
def test_trained_behaviour_under_a_novel_prompt_fails_and_is_reported(tid):
    for cond in TASKS[tid].conditions()[1:]:
        if not cond.is_novel:
            continue
        env = TabletopEnv(tid, 24)
        env.reset(range(24), cond)
        info = run_expert(env, target="trained")
        assert not info["is_success"].any(), cond.name
        assert info["locked_in"].all(), cond.name
        assert set(info["acted_on"]) == {TRAINED_ACT[tid]}, cond.name
        env.reset(range(24), cond)  # the prompt's own behaviour succeeds and is not lock-in
        info = run_expert(env)
        assert info["is_success"].all() and not info["locked_in"].any()
        expected = NOVEL_ACT[cond.name] or ("apple door" if tid == "T8" else "apple")
        assert set(info["acted_on"]) == {expected}


def test_trained_condition_never_reports_lock_in():
    for tid in TASKS:
        env = TabletopEnv(tid, 8)
        env.reset(range(8))
        info = run_expert(env)
        assert info["is_success"].all() and not info["locked_in"].any()
        if tid in TRAINED_ACT:
            assert set(info["acted_on"]) == {TRAINED_ACT[tid]}
    with pytest.raises(ValueError, match="novel-prompt condition"):
        expert_actions(env, np.random.default_rng(0), target="trained")


# -- predicates by hand --------------------------------------------------------------------------
def drive(env, xy, grip, steps=40):
    """Absolute-action moves of a one-env batch to xy with the given grip."""
    info = None
    for _ in range(steps):
        _, _, _, _, info = env.step(np.array([[xy[0], xy[1], grip]]))
        if np.allclose(env.ee[0], xy) or env.done[0]:
            break
    return info


def hand_env(objects, fixtures=(), goal=Goal("place", 0, 0)):
    env = TabletopEnv("T2", 1, SuiteConfig(action_repr="absolute"))
    env.reset_to([Scene(tuple(objects), tuple(fixtures), (), (), (0.0, -0.8), "put green mug on plate", goal,
                        ("third_person", "wrist"), "test")])
    return env


@pytest.mark.parametrize("offset,ok", [(0.0, True), (FIXTURES["plate"].place_tol - 0.01, True),
                                       (FIXTURES["plate"].place_tol + 0.01, False)])
def test_place_succeeds_within_the_target_threshold(offset, ok):
    env = hand_env([Obj("mug", "green", (-0.5, -0.4), "green mug")], [Fixture("plate", (0.3, 0.3), "plate")])
    drive(env, (-0.5, -0.4), -1)
    info = drive(env, (-0.5, -0.4), +1)
    assert info["grasped"] == ["green mug"] and env.held_obj[0] == 0
    drive(env, (0.3 + offset, 0.3), +1)
    assert not info["is_success"][0]  # held over the plate is not "on" it
    info = drive(env, (0.3 + offset, 0.3), -1)
    assert info["is_success"][0] == ok and env.done[0] == ok


def test_grasping_needs_an_open_gripper_closing_over_the_object():
    env = hand_env([Obj("mug", "green", (-0.5, -0.4), "green mug")], [Fixture("plate", (0.3, 0.3), "plate")])
    drive(env, (-0.5, 0.1), +1)  # closes on nothing
    info = drive(env, (-0.5, -0.4), +1)  # a closed gripper passing over does not grasp
    assert env.held_obj[0] == -1 and info["grasped"] == [None] and env.state()[0, 2] == -1.0
    drive(env, (-0.5, -0.4), -1)
    drive(env, (-0.5, -0.4), +1)
    assert env.held_obj[0] == 0 and env.state()[0, 2] == 0.0
    env = hand_env([Obj("mug", "green", (-0.5, -0.4), "green mug")], [Fixture("plate", (0.3, 0.3), "plate")])
    drive(env, (-0.5 + 0.16, -0.4), -1)  # beyond the mug's grasp radius (0.15)
    drive(env, (-0.5 + 0.16, -0.4), +1)
    assert env.held_obj[0] == -1


@pytest.mark.parametrize("offset,stacked", [(STACK_TOL - 0.01, True), (STACK_TOL + 0.01, False)])
def test_stacking_order_matters(offset, stacked):
    blocks = [Obj("block", "blue", (-0.5, -0.4), "blue block"), Obj("block", "green", (0.4, 0.2), "green block")]
    for goal, ok in ((Goal("stack", 0, 1), stacked), (Goal("stack", 1, 0), False)):
        env = hand_env(blocks, goal=goal)
        drive(env, (-0.5, -0.4), -1)
        drive(env, (-0.5, -0.4), +1)
        drive(env, (0.4 + offset, 0.2), +1)
        info = drive(env, (0.4 + offset, 0.2), -1)
        assert (env.obj_below[0, 0] == 1) == stacked
        assert info["is_success"][0] == ok
    if stacked:  # the covered block cannot be grasped: closing there takes the top one
        env2 = hand_env(blocks, goal=Goal("stack", 1, 0))
        for xy, g in (((-0.5, -0.4), -1), ((-0.5, -0.4), 1), ((0.4 + offset, 0.2), 1), ((0.4 + offset, 0.2), -1),
                      ((0.4, 0.2), -1), ((0.4, 0.2), 1)):
            drive(env2, xy, g)
        assert env2.held_obj[0] == 0


def test_doors_open_only_by_pulling_the_handle_along_the_arc():
    env = TabletopEnv("T5", 1, SuiteConfig(action_repr="absolute"))
    env.reset([0])
    knob = env.handle_pos()[0, 0].copy()
    drive(env, knob + [0.0, -0.3], -1)  # sweep through the knob with an open gripper: nothing moves
    drive(env, knob + [0.0, 0.05], -1)
    assert env.door_angle[0, 0] == 0.0
    drive(env, knob + [HANDLE_TOL + 0.02, 0.0], -1)
    drive(env, knob + [HANDLE_TOL + 0.02, 0.0], 1)  # closing too far from the knob grasps nothing
    assert env.held_door[0] == -1
    drive(env, knob, -1)
    info = drive(env, knob, 1)
    assert env.held_door[0] == 0 and info["grasped"] == ["lower microwave"]
    hinge = env.door_hinge[0, 0]
    radius = np.linalg.norm(knob - hinge)
    for angle, ok in ((0.5, False), (0.85, False), (1.0, True)):
        ahead = env.door_angle.copy()
        ahead[0, 0] = angle
        info = drive(env, env.handle_pos(ahead)[0, 0], 1, steps=3)
        assert np.isclose(np.linalg.norm(env.ee[0] - hinge), radius)  # the ee stays on the arc
        assert info["is_success"][0] == ok
    assert env.door_angle[0, 1] == 0.0  # the other microwave is untouched


# -- regions and conventions -----------------------------------------------------------------------
def _inside(p, region):
    x0, x1, y0, y1 = region
    return x0 <= p[0] <= x1 and y0 <= p[1] <= y1


def test_ood_regions_are_disjoint_and_used():
    for tid, reg in OOD_REGIONS.items():
        assert TASKS[tid].has_ood
        (a0, a1, b0, b1), (c0, c1, d0, d1) = reg.train, reg.ood
        assert a1 < c0 or c1 < a0 or b1 < d0 or d1 < b0
        for cond in TASKS[tid].conditions():
            env = TabletopEnv(tid, 100)
            env.reset(range(100), cond)
            for sc in env.scenes:
                thing = [o.pos for o in sc.objects if o.label == reg.thing] + [f.pos for f in sc.fixtures
                                                                                 if f.label == reg.thing]
                assert len(thing) == 1 and _inside(thing[0], reg.ood if cond.ood else reg.train)
    # The generalist's data covers the shifted regions too.
    rng = np.random.default_rng(0)
    scenes = [pretrain_scene(rng, 0.0) for _ in range(400)]
    for reg in OOD_REGIONS.values():
        pos = [o.pos for sc in scenes for o in sc.objects] + [f.pos for sc in scenes for f in sc.fixtures]
        assert sum(_inside(p, reg.ood) for p in pos) >= 10


def _rgb(name):
    return palette.RGB[palette.idx(name)]


def test_left_right_and_upper_lower_in_the_named_camera():
    n = 64
    env = TabletopEnv("T6", n)
    obs = env.reset(range(n))
    px = env.project("wrist", env.fix_pos)  # (n, 2 plates, (row, col))
    img = obs["images"]["wrist"]
    assert [f.label for f in env.scenes[0].fixtures] == ["left plate", "right plate"]
    assert (px[:, 0, 1] < 32).all() and (px[:, 1, 1] >= 32).all()
    for k in range(2):
        assert (img[np.arange(n), px[:, k, 0], px[:, k, 1]] == _rgb("plate")).all()
    env = TabletopEnv("T7", n)
    obs = env.reset(range(n))
    px = env.project("third_person", env.obj_pos[:, :2])
    assert (px[:, 0, 1] < px[:, 1, 1]).all()  # objects[0] is the "left cup"
    env = TabletopEnv("T5", n)
    obs = env.reset(range(n))
    px = env.project("wrist", env.handle_pos())
    assert [d.label for d in env.scenes[0].doors] == ["lower microwave", "upper microwave"]
    assert (px[:, 1, 0] < px[:, 0, 0]).all()  # upper is higher in the image
    assert ((px >= 0) & (px < 64)).all()  # both handles are in view at the first frame
    img = obs["images"]["wrist"]
    for k in range(2):
        assert (img[np.arange(n), px[:, k, 0], px[:, k, 1]] == _rgb("handle")).all()


def test_wrist_camera_follows_the_end_effector():
    env = TabletopEnv("T2", 4)
    env.reset(range(4))
    before = env.project("wrist", env.ee[:, None])
    env.step(np.tile([[1.0, 0.5, 0.0]], (4, 1)))
    after = env.project("wrist", env.ee[:, None])
    assert np.array_equal(before, after)  # the gripper stays put in the wrist image
    assert (before[:, 0, 1] == 32).all() and (before[:, 0, 0] > 32).all()  # centred, in the lower half


def test_scene_rules():
    for tid, names in (("T2", {"green mug", "red mug", "blue mug"}), ("T4", {"bread", "apple", "carrot"})):
        env = TabletopEnv(tid, 100)
        env.reset(range(100))
        assert all({o.label for o in sc.objects} == names for sc in env.scenes)
        target = np.array([sc.objects[sc.goal.obj].pos for sc in env.scenes])
        assert target.std(axis=0).min() > 0.15  # the trained target appears at diverse positions
    env = TabletopEnv("T6", 50)
    env.reset(range(50))
    assert all([o.label for o in sc.objects] == ["mug"] and len(sc.fixtures) == 2 for sc in env.scenes)
    env = TabletopEnv("T8", 50)
    env.reset(range(50))
    sides = {sc.bodies[0].icons for sc in env.scenes}
    assert sides == {("banana", "apple"), ("apple", "banana")}  # the label, not the side, names the door


def test_objects_are_large_and_visually_distinct():
    a = atlas(32.0)  # the third-person scale at 64 px
    sigs = set()
    for i, key in enumerate(OBJECT_KEYS):
        width = a.dx[i].max() - a.dx[i].min() + 1
        height = a.dy[i].max() - a.dy[i].min() + 1
        assert max(width, height) >= 9 and min(width, height) >= 6, key
        sigs.add(tuple(sorted(set(zip(a.dy[i].tolist(), a.dx[i].tolist(), a.colour[i].tolist())))))
    assert len(sigs) == len(OBJECT_KEYS)


def _layout(sc: Scene):
    return ([(o.kind, o.colour, o.pos) for o in sc.objects], [f.pos for f in sc.fixtures],
            [d.hinge for d in sc.doors], sc.ee, sc.family, sc.cameras)


def test_pretrain_variants_keep_the_layout_and_name_another_candidate():
    from delock.suites.tabletop.env import _seed_rng

    changed = {}
    for seed in range(300):
        base = pretrain_scene(_seed_rng(seed), 0.5)
        assert _layout(pretrain_scene(_seed_rng(seed), 0.5, variant=0)) == _layout(base)
        assert pretrain_scene(_seed_rng(seed), 0.5, variant=0).prompt == base.prompt
        other = pretrain_scene(_seed_rng(seed), 0.5, variant=1)
        assert _layout(other) == _layout(base)
        if other.prompt != base.prompt:
            assert other.goal != base.goal  # another instruction names another goal
        changed.setdefault(base.family, []).append(other.prompt != base.prompt)
    # Every family with two or more candidates always changes its instruction; T1 has one prompt.
    for family in ("T2", "T3", "T5", "T6", "T7", "T8", "spatial_object", "side_plate", "stack", "microwave", "door"):
        assert all(changed[family]), family
    assert not any(changed["T1"])
    with pytest.raises(ValueError, match="variant"):
        pretrain_scene(_seed_rng(0), 0.5, variant=-1)


def test_pretrain_instructions_record_each_scene_under_two_prompts():
    from delock.suites.tabletop.demos import generate_demos

    ds = generate_demos("pretrain", 24, seed=3, config=SuiteConfig(pretrain_instructions=2), batch_size=12)
    starts = np.flatnonzero(ds.frame_index == 0)
    seeds = [ep["seed"] for ep in ds.episodes]
    pairs = 0
    for i in range(len(seeds) - 1):
        a, b = ds.episodes[i], ds.episodes[i + 1]
        if seeds[i + 1] == seeds[i] + 2**40:  # the same scene under its second instruction
            pairs += 1
            for cam in ds.images:  # identical first images: only the words differ
                assert np.array_equal(ds.images[cam][starts[i]], ds.images[cam][starts[i + 1]])
            assert a["family"] == b["family"]
    assert pairs >= 8  # expert failures can break a few pairs
    single = generate_demos("pretrain", 6, seed=3, config=SuiteConfig(), batch_size=6)
    assert all(ep["seed"] < 2**40 for ep in single.episodes)
    with pytest.raises(ValueError, match="pretrain_instructions"):
        SuiteConfig(pretrain_instructions=0)
