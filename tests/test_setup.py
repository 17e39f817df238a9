"""Set-ups of the tabletop suite: validation, the robot-frame maps' closed forms, what the env and
the expert do under them, the identity changing nothing, and the set-up travelling with the data."""

import dataclasses
import json
import math
import time

import numpy as np
import pytest

from delock.suites import TASKS
from delock.suites.tabletop import SuiteConfig, TabletopEnv, expert_actions
from delock.suites.tabletop.demos import generate_demos
from delock.suites.tabletop.setup import DEFAULT, DEPLOYMENT, SETUPS, Setup, get_setup

EMBODIED = Setup("turned", rotation_deg=30.0, scale=1.2, offset=(0.1, -0.2))


@pytest.mark.parametrize("bad,match", [
    (dict(light=0.1), "light"), (dict(tint=(1.0, 1.0)), "tint"), (dict(tint=(1.0, 3.0, 1.0)), "tint"),
    (dict(haze=-1.0), "haze"), (dict(rotation_deg=120.0), "rotation_deg"), (dict(scale=0.1), "scale"),
    (dict(offset=(0.9, 0.0)), "offset"), (dict(name=""), "name"),
])
def test_a_bad_setup_is_refused(bad, match):
    with pytest.raises(ValueError, match=match):
        Setup(**bad)


def test_setups_round_trip_through_asdict_and_the_suite_config():
    raw = dataclasses.asdict(SuiteConfig(setup=DEPLOYMENT))
    assert raw["setup"]["name"] == "deployment"
    assert SuiteConfig(**raw).setup == DEPLOYMENT  # a dict as asdict wrote it is read back
    assert Setup.from_dict(dataclasses.asdict(EMBODIED)) == EMBODIED
    with pytest.raises(ValueError, match="unknown set-up fields"):
        Setup.from_dict({"name": "x", "zoom": 2.0})
    with pytest.raises(ValueError, match="setup must be a Setup"):
        SuiteConfig(setup="deployment")
    assert get_setup("deployment") is DEPLOYMENT and set(SETUPS) == {"default", "deployment"}
    with pytest.raises(KeyError, match="unknown set-up 'lab'"):
        get_setup("lab")
    assert SuiteConfig().setup == DEFAULT and not DEFAULT.changes_appearance and not DEFAULT.changes_embodiment


def test_the_robot_frame_maps_are_the_declared_rotation_scale_and_offset():
    a = math.radians(30.0)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    p = np.array([[0.3, -0.4], [0.0, 0.0], [-0.7, 0.2]])
    np.testing.assert_allclose(EMBODIED.to_table(p), (1.2 * p) @ rot.T + [0.1, -0.2])
    np.testing.assert_allclose(EMBODIED.to_robot(EMBODIED.to_table(p)), p, atol=1e-12)
    np.testing.assert_allclose(EMBODIED.motion_to_table(p), (1.2 * p) @ rot.T)
    np.testing.assert_allclose(EMBODIED.motion_to_robot(EMBODIED.motion_to_table(p)), p, atol=1e-12)
    assert DEFAULT.to_table(p) is p and DEFAULT.to_robot(p) is p  # the identity touches nothing


def test_appearance_is_gain_tint_and_haze_on_every_pixel():
    frames = np.array([[[0, 100, 250], [40, 80, 120]]], dtype=np.uint8)
    s = Setup("lit", light=0.8, tint=(1.0, 0.5, 1.25), haze=10.0)
    expected = np.clip(np.rint(frames * 0.8 * np.array([1.0, 0.5, 1.25]) + 10.0), 0, 255).astype(np.uint8)
    np.testing.assert_array_equal(s.appearance(frames), expected)
    assert s.appearance(frames)[0, 0, 2] == 255  # clipped
    assert DEFAULT.appearance(frames) is frames


def test_the_env_under_a_setup_reads_and_executes_in_the_robots_frame():
    env = TabletopEnv("T2", 4, SuiteConfig(action_repr="absolute", setup=EMBODIED))
    plain = TabletopEnv("T2", 4, SuiteConfig(action_repr="absolute"))
    obs, ref = env.reset(range(4)), plain.reset(range(4))
    np.testing.assert_array_equal(obs["images"]["third_person"], ref["images"]["third_person"])  # cameras unchanged
    np.testing.assert_allclose(obs["state"][:, :2], EMBODIED.to_robot(env.ee), atol=1e-6)
    target = EMBODIED.to_robot(env.ee + np.array([0.05, -0.03]))  # a waypoint within one step, in robot frame
    before = env.ee.copy()
    env.step(np.concatenate([target, -np.ones((4, 1))], axis=1))
    np.testing.assert_allclose(env.ee, before + [0.05, -0.03], atol=1e-9)
    delta = TabletopEnv("T2", 4, SuiteConfig(action_repr="delta", setup=EMBODIED))
    delta.reset(range(4))
    before = delta.ee.copy()
    delta.step(np.tile([0.5, 0.25, -1.0], (4, 1)))
    np.testing.assert_allclose(delta.ee, before + EMBODIED.motion_to_table(np.array([0.5, 0.25]) * 0.1), atol=1e-9)


def test_the_env_under_a_setup_sees_its_light():
    lit = Setup("lit", light=DEPLOYMENT.light, tint=DEPLOYMENT.tint, haze=DEPLOYMENT.haze)
    env, plain = TabletopEnv("T6", 3, SuiteConfig(setup=lit)), TabletopEnv("T6", 3)
    obs, ref = env.reset(range(3)), plain.reset(range(3))
    for cam in ref["images"]:
        np.testing.assert_array_equal(obs["images"][cam], lit.appearance(ref["images"][cam]))
    env, plain = TabletopEnv("T6", 3, SuiteConfig(setup=DEPLOYMENT)), TabletopEnv("T6", 3)
    obs, ref = env.reset(range(3)), plain.reset(range(3))
    step = np.tile([0.5, 0.0, -1.0], (3, 1))  # the same command goes another way under the turned frame
    env.step(step)
    plain.step(step)
    assert not np.allclose(env.ee, plain.ee)


@pytest.mark.parametrize("task", ["T2", "T6", "T7"])
@pytest.mark.parametrize("setup", [EMBODIED, DEPLOYMENT], ids=["embodied", "deployment"])
def test_the_expert_succeeds_under_a_setup(task, setup):
    for repr_ in ("absolute", "delta"):
        env = TabletopEnv(task, 100, SuiteConfig(action_repr=repr_, setup=setup))
        env.reset(range(100), TASKS[task].conditions()[0])
        rng = np.random.default_rng(0)
        while not env.done.all():
            _, _, _, _, info = env.step(expert_actions(env, rng))
        assert info["is_success"].mean() >= 0.95, (task, setup.name, repr_)


def test_demos_record_the_setup_and_their_actions_in_the_robots_frame():
    data = generate_demos("T2", 4, seed=1, config=SuiteConfig(action_repr="absolute", setup=EMBODIED))
    assert data.meta["config"]["setup"] == dataclasses.asdict(EMBODIED)
    plain = generate_demos("T2", 4, seed=1, config=SuiteConfig(action_repr="absolute"))
    # the same scenes: the first frame's state is the same end-effector, seen from the robot
    starts = data.episode_start
    np.testing.assert_allclose(data.state[starts, :2], EMBODIED.to_robot(plain.state[starts, :2]), atol=1e-6)


def test_suite_show_draws_a_setup(tmp_path):
    from PIL import Image

    from delock.cli import main
    from delock.suites.tabletop.show import ShowConfig

    for name in ("default", "deployment"):
        main(["suite", "show", "T6", "--setup", name, "--seeds", "1", "--scale", "1", "--no-gif",
              "--out", str(tmp_path / f"{name}.png")])
    default, deployed = (np.asarray(Image.open(tmp_path / f"{n}.png").convert("RGB")) for n in ("default", "deployment"))
    assert default.shape == deployed.shape and not np.array_equal(default, deployed)
    with pytest.raises(KeyError, match="unknown set-up"):
        ShowConfig(task="T6", setup="lab")


@pytest.fixture(scope="module")
def debug_generalist(tmp_path_factory):
    import torch

    from delock.backends.tiny import TinyVLA, TinyVLAConfig
    from delock.pretrain import vocabulary

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("gen") / "generalist"
    TinyVLA(TinyVLAConfig.preset("debug", words=vocabulary([]))).save_pretrained(
        path, metadata={"kind": "generalist", "action_repr": "absolute"})
    return path


def test_a_run_post_trained_in_a_setup_records_it_and_is_evaluated_there(debug_generalist, tmp_path):
    from delock.cli import main
    from delock.evaluate import EvalRunConfig
    from delock.evaluate import run as evaluate
    from delock.run import read_record

    run = tmp_path / "run"
    main(["posttrain", "--task", "T2", "--recipe", "sft", "--base", str(debug_generalist), "--demos", "2",
          "--steps", "2", "--setup", "deployment", "--out", str(run)])
    record = read_record(run)
    assert Setup.from_dict(record.setup) == DEPLOYMENT
    assert read_record(run / "model").setup == record.setup  # the exported checkpoint says so too
    report = evaluate(EvalRunConfig(run=run, trials=1, split="validation"))
    assert report["setup"] == record.setup
    assert evaluate(EvalRunConfig(run=run, trials=1, split="validation", setup="default"))["setup"] is None
    assert (run / "eval_validation_w1_default.json").is_file()
    with pytest.raises(KeyError, match="unknown set-up 'lab'"):
        main(["posttrain", "--task", "T2", "--base", str(debug_generalist), "--setup", "lab", "--out", str(tmp_path / "x")])
    assert not (tmp_path / "x").exists()  # refused before any work


def test_the_suites_resolve_their_setups():
    from delock.suites.registry import get_suite

    tabletop = get_suite("tabletop")
    assert tabletop.setup(None) == DEFAULT and tabletop.setup("deployment") is DEPLOYMENT
    assert tabletop.setup_record(DEFAULT) is None  # older records read the same
    assert tabletop.setup(tabletop.setup_record(DEPLOYMENT)) == DEPLOYMENT
    assert tabletop.config(setup=DEPLOYMENT).setup == DEPLOYMENT
    libero = get_suite("libero")
    assert libero.setup(None) is None and libero.setup("default") is None
    with pytest.raises(ValueError, match="no set-up but its default"):
        libero.setup("deployment")


def test_quality_runs_the_generalist_in_a_setup(debug_generalist, tmp_path):
    from delock.evaluate import QualityConfig, quality

    out = tmp_path / "q.json"
    results = quality(QualityConfig(checkpoint=debug_generalist, trials=1, split="validation", out=out, setup="deployment"))
    assert results and json.loads(out.read_text())["setup"] == "deployment"


def test_a_setup_range_draws_within_itself_and_deployment_lies_outside_the_training_one():
    from delock.suites.tabletop.setup import TRAINING, SetupRange, get_setup_range

    rng = np.random.default_rng(0)
    drawn = [TRAINING.draw(rng) for _ in range(200)]
    assert all(TRAINING.outside(s) == () for s in drawn)
    assert len({s.rotation_deg for s in drawn}) == 200  # every axis varies
    assert min(s.rotation_deg for s in drawn) < -8 and max(s.rotation_deg for s in drawn) > 8
    assert TRAINING.draw(np.random.default_rng(5)) == TRAINING.draw(np.random.default_rng(5))
    assert set(TRAINING.outside(DEPLOYMENT)) >= {"light", "tint", "haze", "rotation_deg", "offset"}
    assert TRAINING.outside(DEFAULT) == ()
    assert SetupRange.from_dict(json.loads(json.dumps(dataclasses.asdict(TRAINING)))) == TRAINING
    assert get_setup_range("training") is TRAINING
    with pytest.raises(ValueError, match="low end above"):
        SetupRange("bad", light=(1.1, 0.9))
    with pytest.raises(ValueError, match="light"):
        SetupRange("bad", light=(0.1, 1.0))  # a corner that is no valid set-up
    with pytest.raises(KeyError, match="unknown set-up range"):
        SuiteConfig(pretrain_setups="lab")


def test_each_row_of_the_env_has_its_own_setup():
    from delock.suites.tabletop.setup import setup_arrays

    env, plain = TabletopEnv("T2", 3), TabletopEnv("T2", 3)
    ref = plain.reset(range(3))
    setups = [DEFAULT, DEPLOYMENT, EMBODIED]
    obs = env.reset_to(plain.scenes, list(range(3)), setups)
    for i, s in enumerate(setups):
        if not s.changes_view:
            for cam in ref["images"]:
                np.testing.assert_array_equal(obs["images"][cam][i], s.appearance(ref["images"][cam][i:i + 1])[0])
        np.testing.assert_allclose(obs["state"][i, :2], s.to_robot(env.ee[i]), atol=1e-6)
    arrays = setup_arrays(setups)
    np.testing.assert_allclose(arrays["linear"][2], EMBODIED.linear)
    with pytest.raises(ValueError, match="needs 3 set-ups"):
        env.reset_to(plain.scenes, None, setups[:2])


def test_pretraining_scenes_draw_their_setups_from_the_range():
    config = SuiteConfig(pretrain_setups="training", pretrain_instructions=2)
    env = TabletopEnv("pretrain", 4, config)
    from delock.suites.tabletop.env import VARIANT_STRIDE

    env.reset([11, 12, 11 + VARIANT_STRIDE, 13])
    assert env.setups[0] == env.setups[2]  # a scene's two instructions share its set-up
    assert env.setups[0] != env.setups[1] and all(s != DEFAULT for s in env.setups)
    again = TabletopEnv("pretrain", 4, config)
    again.reset([11, 12, 11 + VARIANT_STRIDE, 13])
    assert again.setups == env.setups
    data = generate_demos("pretrain", 16, seed=2, config=SuiteConfig(action_repr="absolute", pretrain_setups="training"))
    assert all("setup" in e for e in data.episodes) and data.meta["config"]["pretrain_setups"]["name"] == "training"
    rng = np.random.default_rng(0)
    env = TabletopEnv("pretrain", 200, SuiteConfig(action_repr="absolute", pretrain_setups="training"))
    env.reset(range(5000, 5200))
    while not env.done.all():
        _, _, _, _, info = env.step(expert_actions(env, rng))
    assert info["is_success"].mean() >= 0.95


def test_pretrain_setup_range_is_the_tabletop_suites():
    from delock.pretrain import PretrainConfig

    assert PretrainConfig(setup_range="training").setup_range == "training"
    with pytest.raises(ValueError, match="tabletop suite only"):
        PretrainConfig(suite="libero", setup_range="training")


def test_delock_pretrain_over_a_setup_range(tmp_path):
    from delock.cli import main

    main(["pretrain", "--episodes", "4", "--steps", "2", "--batch-size", "4", "--warmup-steps", "1", "--size", "debug",
          "--setup-range", "training", "--out", str(tmp_path / "g")])
    meta = json.loads((tmp_path / "g" / "model" / "metadata.json").read_text())
    assert meta["pretrain"]["setup_range"] == "training"
    with pytest.raises(KeyError, match="unknown set-up range"):
        main(["pretrain", "--episodes", "4", "--steps", "2", "--size", "debug", "--setup-range", "lab",
              "--out", str(tmp_path / "h")])


def test_reproduce_runs_in_a_setup_and_a_run_keeps_its_setup(debug_generalist, tmp_path):
    from delock.reproduce import ReproduceConfig
    from delock.reproduce import run as reproduce
    from delock.run import read_record

    cfg = ReproduceConfig(tasks=("T6",), recipes=("sft", "delock"), trials=1, val_trials=1, steps=2, demos=2,
                          guidance_scales=(1.0,), lam=0.01, workers=1, out=tmp_path / "v2", base=debug_generalist,
                          analysis=False, setup="deployment")
    out = reproduce(cfg)
    tables = (out / "tables.md").read_text()
    assert "set-up deployment" in tables.splitlines()[0] and "## Pairwise differences" in tables
    for recipe in ("sft", "delock"):
        assert Setup.from_dict(read_record(out / "runs" / f"T6-{recipe}-s0").setup) == DEPLOYMENT
    with pytest.raises(ValueError, match="was run in set-up 'deployment'"):
        reproduce(dataclasses.replace(cfg, setup="default"))
    with pytest.raises(KeyError, match="unknown set-up"):
        reproduce(dataclasses.replace(cfg, setup="lab", out=tmp_path / "other"))
    assert not (tmp_path / "other").exists()


def test_reproduce_runs_benchmark_v2_unless_told_and_names_another_setups_run_directory(tmp_path):
    from delock.reproduce import ReproduceConfig
    from delock.suites.registry import get_suite

    v2 = ReproduceConfig().resolved()
    assert v2.setup == get_suite("tabletop").benchmark_setup == "deployment"
    assert v2.out.name == time.strftime("%Y-%m-%d")
    v1 = ReproduceConfig(setup="default", quick=True).resolved()
    assert v1.setup == "default" and v1.out.name == time.strftime("%Y-%m-%d") + "-default-quick"
    # a suite without set-ups keeps its default: LIBERO's scenes as the benchmark renders them
    assert ReproduceConfig(suite="libero", base=tmp_path).resolved().setup == "default"


def test_a_moved_camera_shows_the_default_image_turned_zoomed_and_shifted():
    from delock.suites.tabletop.setup import IDENTITY_VIEW, view_points, view_source

    assert DEFAULT.view_map("third_person") == IDENTITY_VIEW and not DEFAULT.changes_view
    rows, cols, valid = view_source(IDENTITY_VIEW, 8)
    assert valid.all() and (rows == np.arange(8)[:, None]).all() and (cols == np.arange(8)[None, :]).all()
    shifted = Setup("s", view_shift=(0.125, 0.0))  # one pixel of 8 to the right
    rows, cols, valid = view_source(shifted.view_map("third_person"), 8)
    assert (cols[:, 1:] == np.arange(7)[None, :]).all() and not valid[:, 0].any() and valid[:, 1:].all()
    turned = Setup("t", view_rotation_deg=10.0, view_zoom=1.2)
    view = turned.view_map("third_person")
    a_view, t_view = np.reshape(view[0], (2, 2)), np.asarray(view[1])
    p = np.array([[0.3, 0.6], [0.5, 0.5]])
    np.testing.assert_allclose(view_points(a_view, t_view, p)[1], [0.5, 0.5])  # the centre stays
    a = math.radians(10.0)
    np.testing.assert_allclose(view_points(a_view, t_view, p)[0] - 0.5,
                               1.2 * np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]]) @ (p[0] - 0.5))
    assert turned.view_map("wrist") == IDENTITY_VIEW  # the wrist camera is not turned
    with pytest.raises(ValueError, match="view_rotation_deg"):
        Setup("x", view_rotation_deg=30.0)
    with pytest.raises(ValueError, match="wrist_zoom"):
        Setup("x", wrist_zoom=0.9)  # the wrist camera renders no more than its own view
    for zoom, pan in ((1.2, (1.0, -1.0)), (1.05, (-1.0, 0.3))):  # a panned wrist view stays within its render
        assert view_source(Setup("w", wrist_zoom=zoom, wrist_pan=pan).view_map("wrist"), 64)[2].all()


def test_the_env_draws_each_rows_camera_mount_and_labels_objects_where_it_shows_them():
    env, plain = TabletopEnv("pretrain", 2), TabletopEnv("pretrain", 2)
    ref = plain.reset([3, 4])
    mount = Setup("mount", view_shift=(0.0625, 0.0), wrist_zoom=1.25, wrist_pan=(1.0, 0.0))  # 4 px right in the third-person image
    obs = env.reset_to(plain.scenes, [3, 4], [DEFAULT, mount])
    for cam in ref["images"]:
        np.testing.assert_array_equal(obs["images"][cam][0], ref["images"][cam][0])  # row 0: the default
    np.testing.assert_array_equal(obs["images"]["third_person"][1, :, 4:], ref["images"]["third_person"][1, :, :-4])
    assert not np.array_equal(obs["images"]["wrist"][1], ref["images"]["wrist"][1])
    points, before = env.object_points(), plain.object_points()
    np.testing.assert_array_equal(points["third_person"][0], before["third_person"][0])
    seen = ~np.isnan(before["third_person"][1, :, 0])
    np.testing.assert_allclose(points["third_person"][1, seen, 1], before["third_person"][1, seen, 1] + 0.0625, atol=1e-6)
