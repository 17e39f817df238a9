"""The LIBERO suite's task table and BDDL files agree with the benchmark spec (no simulator needed)."""

import re

import pytest

from delock.demos import GenerateConfig
from delock.suites import registry, spec
from delock.suites.libero import scenes
from delock.suites.libero.config import LiberoConfig


@pytest.mark.parametrize("task", scenes.TASK_IDS)
def test_every_condition_has_a_scene_with_the_benchmark_prompt(task):
    t = spec.TASKS[task]
    table = scenes.task_scenes(task)
    assert sorted(table) == sorted(c.name for c in t.conditions())
    for c in t.conditions():
        sc = table[c.name]
        assert sc.prompt == c.prompt
        assert scenes.bddl_language(sc.path) == c.prompt  # the BDDL file says exactly the benchmark's prompt
        assert sc.cameras == t.cameras


def _without_language_and_goal(text: str) -> str:
    text = re.sub(r"\(:language [^)]*\)", "", text)
    return text[: text.index("(:goal")]


@pytest.mark.parametrize("task", scenes.TASK_IDS)
def test_only_the_instruction_and_goal_differ_between_conditions(task):
    t = spec.TASKS[task]
    plain = [scenes.task_scenes(task)[c.name].path.read_text() for c in t.conditions() if not c.ood]
    assert len({_without_language_and_goal(x) for x in plain}) == 1


def test_ood_file_moves_only_the_pot():
    a = scenes.task_scenes("T1")["in_distribution"].path.read_text()
    b = scenes.task_scenes("T1")["ood_location"].path.read_text()
    diff = [(x, y) for x, y in zip(a.splitlines(), b.splitlines()) if x != y]
    assert len(diff) == 1 and diff[0][0].strip().startswith("(")  # one ranges line


def test_pretrain_mix_covers_every_benchmark_prompt():
    from delock.suites.libero.env import pretrain_scene

    seen = {pretrain_scene(s)[1].prompt for s in range(3000)}
    for task in scenes.TASK_IDS:
        assert set(spec.TASKS[task].prompts) <= seen
    assert {s.prompt for s in scenes.PRETRAIN_EXTRA} <= seen


def test_bad_input_is_a_clear_error():
    with pytest.raises(KeyError, match="LIBERO suite has tasks"):
        scenes.task_scenes("T3")
    with pytest.raises(ValueError, match="action_repr"):
        LiberoConfig(action_repr="joint")
    with pytest.raises(ValueError, match="workers"):
        LiberoConfig(workers=0)
    with pytest.raises(ValueError, match="unknown suite"):
        registry.suite_config("mujoco")
    with pytest.raises(ValueError, match="unknown suite"):
        GenerateConfig(suite="robosuite", task="T2")
    GenerateConfig(suite="libero", task="T2", episodes=1)


def test_tabletop_stays_the_default():
    from delock.suites.tabletop import SuiteConfig, TabletopEnv

    cfg = registry.suite_config("tabletop", image_size=64)
    assert isinstance(cfg, SuiteConfig) and registry.suite_of(cfg).name == "tabletop"
    assert isinstance(registry.make_env("T2", 2, cfg), TabletopEnv)


def test_libero_training_commands_need_a_libero_generalist(tmp_path):
    """No LIBERO generalist is shipped: posttrain / reproduce on LIBERO say so before any simulator starts."""
    from delock.cli import main
    from delock.reproduce import ReproduceConfig

    with pytest.raises(ValueError, match="no libero generalist is shipped.*--base"):
        main(["posttrain", "--suite", "libero", "--task", "T6", "--out", str(tmp_path / "r")])
    with pytest.raises(ValueError, match="unknown task 'T3' for the libero suite"):
        main(["posttrain", "--suite", "libero", "--task", "T3", "--out", str(tmp_path / "r")])
    with pytest.raises(ValueError, match="no libero generalist is shipped"):
        ReproduceConfig(suite="libero", quick=True).resolved()
    with pytest.raises(ValueError, match="'T7' is not in the libero suite"):
        ReproduceConfig(suite="libero", base=tmp_path, tasks=("T7",)).resolved()
    r = ReproduceConfig(suite="libero", base=tmp_path).resolved()
    assert r.tasks == scenes.TASK_IDS and r.lam_tasks == ("T2", "T6") and not r.analysis
    assert registry.suite_tasks("libero") == scenes.TASK_IDS


def test_libero_chunks_past_the_episode_end_hold_still():
    """Padding of 7-d OSC_POSE chunks: delta holds with zero motion (position and rotation) and the
    last grip; absolute keeps the last position target with a zero rotation delta."""
    import numpy as np

    from delock.data import DemoDataset

    f = 3
    last = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 1.0], np.float32)
    acts = np.stack([last * 0.5, last * 0.7, last])
    img = {c: np.zeros((f, 16, 16, 3), np.uint8) for c in spec.CAMERAS}
    ds = DemoDataset(images=img, image_masks={c: np.ones(f, bool) for c in spec.CAMERAS},
                     state=np.zeros((f, 8), np.float32), actions_delta=acts, actions_absolute=acts.copy(),
                     episode_index=np.zeros(f, np.int32), frame_index=np.arange(f, dtype=np.int32),
                     episodes=[{"prompt": "put mug on left plate", "length": f}], meta={"suite": "libero"})
    rng = np.random.default_rng(0)
    for repr_, hold in (("delta", [0, 0, 0, 0, 0, 0, 1.0]), ("absolute", [0.1, 0.2, 0.3, 0, 0, 0, 1.0])):
        b = ds.sample_batch(rng, 8, horizon=5, action_repr=repr_)
        assert b["action_is_pad"].any()
        np.testing.assert_allclose(b["actions"][b["action_is_pad"]], np.broadcast_to(hold, (b["action_is_pad"].sum(), 7)))


def test_the_asset_cache_is_keyed_by_the_asset_tree_it_points_into(tmp_path, monkeypatch):
    """The generated mug / microwave XML name the installed tree's meshes by absolute path: a venv
    rebuilt elsewhere must not reuse a cache that points into the old one (it failed with 'Error
    opening file …/old-venv/…/porcelain_mug_vis.msh')."""
    from delock.suites.libero.assets import ASSET_VERSION, cache_dir

    monkeypatch.setenv("DELOCK_LIBERO_ASSETS", str(tmp_path))
    old, new = cache_dir(tmp_path / "old-venv" / "assets"), cache_dir(tmp_path / "new-venv" / "assets")
    assert old != new and old.parent == new.parent == tmp_path
    assert old.name.startswith(f"v{ASSET_VERSION}-") and cache_dir(tmp_path / "old-venv" / "assets") == old
