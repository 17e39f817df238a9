"""Demo datasets: generation, both action forms, atomic save/load with clear errors, chunk sampling."""

import json

import numpy as np
import pytest

from delock import cli
from delock.data import DemoDataset
from delock.demos import GenerateConfig
from delock.suites.tabletop.demos import generate_demos
from delock.suites import TASKS
from delock.suites.tabletop import SuiteConfig, TabletopEnv
from delock.suites.tabletop.setup import Setup, get_setup


@pytest.fixture(scope="module")
def t2():
    return generate_demos("T2", 6, seed=3)


def test_generated_layout(t2):
    f = t2.num_frames
    assert t2.num_episodes == 6 and f == sum(e["length"] for e in t2.episodes)
    for cam in ("third_person", "wrist"):
        assert t2.images[cam].shape == (f, 64, 64, 3) and t2.images[cam].dtype == np.uint8
        assert t2.image_masks[cam].shape == (f,) and t2.image_masks[cam].all()
    assert t2.state.shape == (f, 3) and t2.state.dtype == np.float32
    assert t2.actions_delta.shape == t2.actions_absolute.shape == (f, 3)
    assert np.array_equal(t2.episode_index, np.repeat(np.arange(6), [e["length"] for e in t2.episodes]))
    assert all(e["prompt"] == TASKS["T2"].train_prompt and e["acted_on"] == "green mug" for e in t2.episodes)
    assert all(e["seed"] >= 2**31 for e in t2.episodes)  # disjoint from evaluation seeds
    assert (np.abs(t2.actions_delta) <= 1).all() and set(np.unique(t2.actions_delta[:, 2])) <= {-1.0, 1.0}


def test_generation_is_deterministic(t2):
    again = generate_demos("T2", 6, seed=3)
    assert all(np.array_equal(a, b, equal_nan=True) for a, b in zip(t2._arrays().values(), again._arrays().values()))
    other = generate_demos("T2", 6, seed=4)
    assert not np.array_equal(t2.state[:5], other.state[:5])


def test_both_action_forms_replay_the_same_episode(t2):
    ms = SuiteConfig().max_step
    np.testing.assert_allclose(t2.actions_absolute[:, :2], np.clip(t2.state[:, :2] + t2.actions_delta[:, :2] * ms, -1, 1),
                               atol=1e-6)
    np.testing.assert_array_equal(t2.actions_absolute[:, 2], t2.actions_delta[:, 2])
    ep = t2.episodes[0]
    env = TabletopEnv("T2", 1, SuiteConfig(action_repr="absolute"))
    obs = env.reset([ep["seed"]])
    for t in range(ep["length"]):
        assert np.array_equal(obs["images"]["wrist"][0], t2.images["wrist"][t])
        obs, _, term, _, _ = env.step(t2.actions_absolute[t][None].astype(np.float64))
    assert term[0]


def test_sample_batch_pads_with_hold_still(t2):
    rng = np.random.default_rng(0)
    b = t2.sample_batch(rng, 256, horizon=10)
    assert b["images"]["wrist"].shape == (256, 64, 64, 3) and b["state"].shape == (256, 3)
    assert b["actions"].shape == (256, 10, 3) and b["actions"].dtype == np.float32 and len(b["prompts"]) == 256
    last = t2.episode_start + t2.episode_length - 1
    for i in range(256):
        e, fr = b["episode_index"][i], b["frame_index"][i]
        start = t2.episode_start[e] + fr
        n_real = min(10, last[e] - start + 1)
        assert not b["action_is_pad"][i, :n_real].any() and b["action_is_pad"][i, n_real:].all()
        np.testing.assert_array_equal(b["actions"][i, :n_real], t2.actions_delta[start: start + n_real])
        for pad in b["actions"][i, n_real:]:
            np.testing.assert_array_equal(pad, [0.0, 0.0, t2.actions_delta[last[e], 2]])
    assert b["action_is_pad"].any()
    b = t2.sample_batch(np.random.default_rng(0), 256, horizon=10, action_repr="absolute")
    pads = np.argwhere(b["action_is_pad"])
    for i, k in pads[:20]:
        np.testing.assert_array_equal(b["actions"][i, k], t2.actions_absolute[last[b["episode_index"][i]]])
    with pytest.raises(ValueError, match="action_repr"):
        t2.sample_batch(rng, 2, action_repr="joint")


def test_save_load_roundtrip_is_atomic(t2, tmp_path):
    path = t2.save(tmp_path / "ds")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]  # no temporary directory left
    assert sorted(p.name for p in path.iterdir()) == ["data.npz", "manifest.json"]
    back = DemoDataset.load(path)
    assert back.episodes == t2.episodes and back.meta == json.loads(json.dumps(t2.meta))
    assert list(back._arrays()) == list(t2._arrays())
    assert all(np.array_equal(a, b, equal_nan=True) for a, b in zip(t2._arrays().values(), back._arrays().values()))
    with pytest.raises(FileExistsError):
        t2.save(path)
    t2.save(path, overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_a_mappable_dataset_loads_mapped_read_only_and_the_same(t2, tmp_path):
    path = t2.save(tmp_path / "ds", mappable=True)
    assert sorted(p.name for p in path.iterdir()) == ["arrays", "manifest.json"]
    for mmap in (False, True):
        back = DemoDataset.load(path, mmap=mmap)
        assert back.episodes == t2.episodes and list(back._arrays()) == list(t2._arrays())
        assert all(np.array_equal(a, b, equal_nan=True) for a, b in zip(t2._arrays().values(), back._arrays().values()))
        assert all(isinstance(a, np.memmap) == mmap for a in back._arrays().values())
    assert not back.state.flags.writeable  # mapped read-only: a shared copy nobody can change
    batch = back.sample_batch(np.random.default_rng(0), 4)
    assert batch["images"][next(iter(batch["images"]))].flags.writeable  # a batch is its own copy
    with pytest.raises(ValueError, match="cannot be mapped"):
        DemoDataset.load(t2.save(tmp_path / "packed"), mmap=True)
    (path / "arrays" / "state.npy").write_bytes(b"\x93NUMPY broken")
    with pytest.raises(ValueError, match="arrays/state.npy is corrupt"):
        DemoDataset.load(path, mmap=True)
    (path / "arrays" / "state.npy").unlink()
    with pytest.raises(ValueError, match="'state' is missing from arrays/"):
        DemoDataset.load(path)


def test_load_errors_are_clear(t2, tmp_path):
    with pytest.raises(FileNotFoundError, match="no dataset directory"):
        DemoDataset.load(tmp_path / "missing")
    path = t2.save(tmp_path / "ds")
    data = (path / "data.npz").read_bytes()
    (path / "data.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="data.npz is corrupt"):
        DemoDataset.load(path)
    (path / "data.npz").unlink()
    with pytest.raises(FileNotFoundError, match="data.npz is missing"):
        DemoDataset.load(path)
    path = t2.save(tmp_path / "ds2")
    manifest = json.loads((path / "manifest.json").read_text())
    manifest["arrays"]["state"]["shape"][0] += 1
    (path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="'state'"):
        DemoDataset.load(path)
    (path / "manifest.json").write_text("{not json")
    with pytest.raises(ValueError, match="manifest.json is corrupt"):
        DemoDataset.load(path)


def test_pretrain_data_covers_families_and_masks():
    ds = generate_demos("pretrain", 40, seed=0, batch_size=16)
    families = {e["family"] for e in ds.episodes}
    assert len(families) >= 6
    wrist_only = np.array([e["cameras"] == ["wrist"] for e in ds.episodes])[ds.episode_index]
    assert (ds.image_masks["third_person"] == ~wrist_only).all() and ds.image_masks["wrist"].all()
    assert len(set(ds.prompts)) > 20


def test_generate_config_and_cli(tmp_path, monkeypatch, capsys):
    with pytest.raises(ValueError, match="exactly one"):
        GenerateConfig(task="T2", pretrain=10)
    with pytest.raises(ValueError, match="exactly one"):
        GenerateConfig()
    with pytest.raises(ValueError, match="unknown suite"):
        GenerateConfig(suite="robosuite", task="T2")
    with pytest.raises(ValueError, match="unknown task .T9. for the tabletop suite"):
        GenerateConfig(task="T9")
    monkeypatch.chdir(tmp_path)
    cli.main(["data", "generate", "--task", "T5", "--episodes", "3", "--condition", "novel_upper"])
    ds = DemoDataset.load(tmp_path / "data" / "tabletop" / "T5-3-s0")
    assert ds.prompts == ["open upper microwave"] * 3 and ds.meta["condition"] == "novel_upper"
    cli.main(["data", "generate", "--pretrain", "4", "--out", "pre"])
    assert DemoDataset.load(tmp_path / "pre").num_episodes == 4
    # demos in a set-up: each episode records it (before: no --setup, every demo in the default)
    with pytest.raises(KeyError, match="unknown set-up 'nowhere'"):
        GenerateConfig(task="T6", setup="nowhere")
    cli.main(["data", "generate", "--task", "T6", "--episodes", "2", "--setup", "deployment"])
    deployed = DemoDataset.load(tmp_path / "data" / "tabletop" / "T6-2-s0-deployment")
    assert [Setup.from_dict(e["setup"]) for e in deployed.episodes] == [get_setup("deployment")] * 2
    cli.main(["suite", "show", "T5", "--out", "t5.png", "--seeds", "2"])
    assert (tmp_path / "t5.png").stat().st_size > 0 and (tmp_path / "t5.gif").stat().st_size > 0
    assert "wrote t5.gif" in capsys.readouterr().out


def test_grounding_labels_say_where_the_prompted_things_are(t2):
    """Frame 0: the prompted mug's and the plate's positions; the mug's label is NaN once it is held."""
    env = TabletopEnv("T2", 6)
    env.reset([e["seed"] for e in t2.episodes])
    first = t2.grounding[t2.episode_start]
    for i, sc in enumerate(env.scenes):
        np.testing.assert_allclose(first[i, :2], sc.objects[sc.goal.obj].pos, atol=1e-6)
        np.testing.assert_allclose(first[i, 2:], sc.fixtures[sc.goal.target].pos, atol=1e-6)
    assert t2.grounding.shape == (t2.num_frames, 4) and t2.grounding.dtype == np.float32
    carrying = t2.state[:, 2] == 0.0  # aperture 0: closed on something (the expert grasps only the goal)
    assert carrying.any() and np.isnan(t2.grounding[carrying, :2]).all()
    assert not np.isnan(t2.grounding[~carrying]).any() and not np.isnan(t2.grounding[:, 2:]).any()
    batch = t2.sample_batch(np.random.default_rng(0), 5)
    assert batch["grounding"].shape == (5, 4)


def test_datasets_without_grounding_still_load_and_sample(t2, tmp_path):
    import dataclasses

    bare = dataclasses.replace(t2, grounding=None)
    back = DemoDataset.load(bare.save(tmp_path / "bare"))
    assert back.grounding is None and "grounding" not in back.sample_batch(np.random.default_rng(0), 3)


def test_first_frame_share_draws_episode_starts(t2):
    rng = np.random.default_rng(0)
    batch = t2.sample_batch(rng, 8, first_frame_share=0.5)
    assert (batch["frame_index"][:4] == 0).all()
    assert len(batch["prompts"]) == 8
    plain = t2.sample_batch(np.random.default_rng(0), 8)
    assert plain["frame_index"].any()
    with pytest.raises(ValueError, match="first_frame_share"):
        t2.sample_batch(rng, 8, first_frame_share=1.5)


def test_grip_frames_are_the_frames_before_each_gripper_toggle(t2):
    frames = t2.grip_frames(lead=2)
    grip = t2.actions_delta[:, -1] > 0
    for e in range(t2.num_episodes):  # T2 is pick and place: the expert closes once and opens once
        s, n = t2.episode_start[e], t2.episode_length[e]
        toggles = np.flatnonzero(np.diff(grip[s:s + n])) + 1
        assert len(toggles) == 2
        want = {int(s + t - k) for t in toggles for k in range(3) if t - k >= 0}
        assert set(frames[(frames >= s) & (frames < s + n)].tolist()) == want
    batch = t2.sample_batch(np.random.default_rng(0), 8, first_frame_share=0.25, grip_frame_share=0.5)
    rows = t2.episode_start[batch["episode_index"][2:6]] + batch["frame_index"][2:6]
    assert np.isin(rows, frames).all()
    with pytest.raises(ValueError, match="grip_frame_share"):
        t2.sample_batch(np.random.default_rng(0), 8, first_frame_share=0.5, grip_frame_share=0.6)
