"""Observation presets (checks, errors, the shape adapter) and the served policy's CPG, in process."""

import numpy as np
import pytest
import torch
from PIL import Image

from delock.backends.tiny import TinyVLA, TinyVLAConfig
from delock.checkpoint import CheckpointError
from delock.guidance import GuidanceConfig
from delock.policy import Observation, sample_chunk
from delock.pretrain import vocabulary
from delock.serve.engine import ServedPolicy, load_checkpoint
from delock.serve.presets import DROID, LIBERO, BadRequest, choose, resize_with_pad, tabletop, to_observation

torch.set_num_threads(1)
TRAINED, NOVEL = "put mug on left plate", "put mug on right plate"


def droid_obs(**over):
    rng = np.random.default_rng(0)
    obs = {"observation/exterior_image_1_left": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
           "observation/wrist_image_left": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
           "observation/joint_position": rng.normal(size=7), "observation/gripper_position": np.array([0.3]),
           "prompt": NOVEL}
    return {**obs, **over}


def libero_obs(**over):
    obs = {"observation/image": np.zeros((224, 224, 3), np.uint8), "observation/wrist_image": np.zeros((224, 224, 3), np.uint8),
           "observation/state": np.arange(8, dtype=np.float32), "prompt": NOVEL}
    return {**obs, **over}


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return TinyVLA(TinyVLAConfig.preset("debug", words=vocabulary([]))).eval()


@pytest.fixture(scope="module")
def served(model):
    return ServedPolicy(model, {"task": "T6", "trained_prompt": TRAINED, "negative_prompts": [TRAINED],
                                "action_repr": "absolute"}, guidance_scale=2.0)


def tabletop_obs(model, rows=None, prompt=NOVEL, **over):
    rng = np.random.default_rng(1)
    lead = () if rows is None else (rows,)
    size, cams = model.cfg.image_size, model.cfg.cameras
    obs = {f"observation/images/{c}": rng.integers(0, 256, (*lead, size, size, 3), dtype=np.uint8) for c in cams}
    obs["observation/state"] = rng.normal(size=(*lead, model.cfg.state_dim)).astype(np.float32)
    obs["prompt"] = prompt if rows is None else [prompt] * rows
    return {**obs, **over}


# ---- presets -------------------------------------------------------------------------------


def test_droid_and_libero_parse_into_batched_arrays():
    d = DROID.parse(droid_obs(), batch=None)
    assert [i.shape for i in d.images] == [(1, 224, 224, 3)] * 2 and d.state.shape == (1, 8) and d.batch is None
    assert d.state[0, 7] == pytest.approx(0.3)  # joints then gripper
    lib = LIBERO.parse(libero_obs(), batch=None)
    assert lib.state.dtype == np.float32 and np.array_equal(lib.state[0], np.arange(8))


def test_images_as_openpi_parses_them_float_and_channels_first():
    obs = droid_obs()
    img = obs["observation/wrist_image_left"]
    as_float_chw = np.moveaxis(img.astype(np.float32) / 255, -1, 0)
    parsed = DROID.parse({**obs, "observation/wrist_image_left": as_float_chw}, batch=None)
    assert parsed.images[1].dtype == np.uint8 and np.abs(parsed.images[1][0].astype(int) - img).max() <= 1


@pytest.mark.parametrize("key, value, message", [
    ("observation/joint_position", np.zeros(6), r"'observation/joint_position': expected float vector \(7,\), got float64 array of shape \(6,\)"),
    ("observation/gripper_position", 0.5, r"'observation/gripper_position': expected float vector \(1,\)"),
    ("observation/joint_position", np.zeros(7, bool), "float vector"),
    ("observation/joint_position", np.full(7, np.nan), "finite"),
    ("observation/joint_position", "seven", "got str"),
    ("observation/joint_position", [1, "a"], "float vector"),
    ("observation/joint_position", [[1, 2], [3]], "ragged"),
    ("observation/exterior_image_1_left", np.zeros((224, 224), np.uint8), r"expected uint8 image \(H, W, 3\).*got uint8 array of shape \(224, 224\)"),
    ("observation/exterior_image_1_left", np.zeros((224, 224, 4), np.uint8), "expected uint8 image"),
    ("observation/exterior_image_1_left", np.zeros((224, 224, 3), np.int64), "expected uint8 image"),
    ("observation/exterior_image_1_left", np.full((8, 8, 3), 2.0), r"\[0, 1\]"),
    ("observation/exterior_image_1_left", np.zeros((5000, 1, 3), np.uint8), "expected uint8 image"),
    ("observation/exterior_image_1_left", {"not": "an image"}, "got dict"),
    ("observation/exterior_image_1_left", None, "got NoneType"),
])
def test_mis_shaped_and_wrong_typed_keys_name_the_key_and_expectation(key, value, message):
    with pytest.raises(BadRequest, match=message):
        DROID.parse(droid_obs(**{key: value}), batch=None)


def test_missing_keys_are_named_with_their_expected_shape():
    obs = droid_obs()
    del obs["observation/wrist_image_left"]
    with pytest.raises(BadRequest, match=r"missing key 'observation/wrist_image_left': expected uint8 image \(H, W, 3\)"):
        DROID.parse(obs, batch=None)


def test_batched_requests_need_the_leading_dimension():
    obs = droid_obs(**{k: np.stack([v, v]) for k, v in droid_obs().items() if k != "prompt"})
    assert DROID.parse(obs, batch=2).rows == 2
    with pytest.raises(BadRequest, match=r"expected uint8 image \(3, H, W, 3\)"):
        DROID.parse(obs, batch=3)


def test_tabletop_preset_takes_exactly_the_models_size():
    preset = tabletop(("third_person", "wrist"), 16, 3)
    ok = {"observation/images/third_person": np.zeros((16, 16, 3), np.uint8),
          "observation/images/wrist": np.zeros((16, 16, 3), np.uint8),
          "observation/state": np.zeros(3), "observation/image_masks/wrist": np.bool_(False), "prompt": "x"}
    parsed = preset.parse(ok, batch=None)
    assert parsed.masks[0] is None and parsed.masks[1].tolist() == [False]
    with pytest.raises(BadRequest, match=r"'observation/images/wrist': expected uint8 image \(16, 16, 3\)"):
        preset.parse({**ok, "observation/images/wrist": np.zeros((32, 32, 3), np.uint8)}, batch=None)
    with pytest.raises(BadRequest, match="observation/image_masks/wrist"):
        preset.parse({**ok, "observation/image_masks/wrist": np.array([0.5])}, batch=None)


def test_auto_preset_follows_the_keys_and_explains_when_it_cannot():
    presets = (DROID, LIBERO, tabletop(("third_person", "wrist"), 16, 3))
    assert choose(droid_obs(), presets) is DROID
    assert choose(libero_obs(), presets) is LIBERO
    assert choose({"observation/state": 1, "observation/images/wrist": 1}, presets).name == "tabletop"
    with pytest.raises(BadRequest, match="droid: observation/exterior_image_1_left"):
        choose({"prompt": "x", "image": 1}, presets)


def test_resize_with_pad_keeps_the_aspect_ratio():
    img = np.random.default_rng(0).integers(0, 256, (1, 224, 224, 3), dtype=np.uint8)
    expected = np.asarray(Image.fromarray(img[0]).resize((16, 16), Image.BILINEAR))
    assert np.array_equal(resize_with_pad(img, 16)[0], expected)
    wide = np.full((1, 8, 16, 3), 200, np.uint8)
    out = resize_with_pad(wide, 16)[0]
    assert (out[4:12] == 200).all() and (out[:4] == 0).all() and (out[12:] == 0).all()
    assert resize_with_pad(img, 224) is img


def test_shape_adapter_maps_cameras_by_order_and_cuts_or_pads_the_state():
    parsed = LIBERO.parse(libero_obs(), batch=None)
    obs = to_observation(parsed, ("third_person", "wrist", "top"), 16, 3)
    assert obs.images["third_person"].shape == (1, 16, 16, 3) and obs.state.tolist() == [[0.0, 1.0, 2.0]]
    assert obs.image_masks["wrist"].tolist() == [True] and obs.image_masks["top"].tolist() == [False]
    assert to_observation(parsed, ("a",), 16, 10).state[0, 8:].tolist() == [0.0, 0.0]


# ---- the served policy --------------------------------------------------------------------


def reference(model, obs_dict, prompt, guidance, seed):
    """The in-process chunk for a tabletop request, built without the presets' code."""
    cams = model.cfg.cameras
    obs = Observation(images={c: torch.from_numpy(obs_dict[f"observation/images/{c}"][None].copy()) for c in cams},
                      state=torch.from_numpy(obs_dict["observation/state"][None].copy()))
    noise = torch.randn(1, model.horizon, model.action_dim, generator=torch.Generator().manual_seed(seed))
    return sample_chunk(model, obs, [prompt], guidance, noise=noise).numpy()[0]


def test_trained_prompt_equals_unguided_sampling_and_novel_prompts_get_cpg(model, served):
    obs = tabletop_obs(model, prompt=TRAINED, seed=7)
    actions, ms = served.infer(served.parse(obs))
    assert actions.shape == (model.horizon, model.action_dim) and actions.dtype == np.float32 and ms > 0
    np.testing.assert_allclose(actions, reference(model, obs, TRAINED, None, 7), rtol=0, atol=1e-6)
    novel = tabletop_obs(model, seed=7)
    guided = served.infer(served.parse(novel))[0]
    cpg = GuidanceConfig(scale=2.0, negative_prompts=(TRAINED,))
    np.testing.assert_allclose(guided, reference(model, novel, NOVEL, cpg, 7), rtol=0, atol=1e-6)
    plain = served.infer(served.parse({**novel, "guidance_scale": 1}))[0]
    np.testing.assert_allclose(plain, reference(model, novel, NOVEL, None, 7), rtol=0, atol=1e-6)
    assert np.abs(guided - plain).max() > 1e-4
    other = served.infer(served.parse({**novel, "negative_prompt": ["put mug on table"]}))[0]
    cpg_other = GuidanceConfig(scale=2.0, negative_prompts=("put mug on table",))
    np.testing.assert_allclose(other, reference(model, novel, NOVEL, cpg_other, 7), rtol=0, atol=1e-6)


def test_a_compiled_server_warms_up_and_samples_what_the_eager_one_does(model):
    compiled = ServedPolicy(model, {"negative_prompts": [TRAINED]}, guidance_scale=2.0, flow_steps=2, compiled=True)
    eager = ServedPolicy(model, {"negative_prompts": [TRAINED]}, guidance_scale=2.0, flow_steps=2)
    assert compiled.warm_up() > 0
    for over in ({}, {"guidance_scale": 1}):
        obs = {**tabletop_obs(model, seed=3), **over}
        np.testing.assert_allclose(compiled.infer(compiled.parse(obs))[0], eager.infer(eager.parse(obs))[0],
                                   rtol=0, atol=1e-5)


def test_batched_request_returns_one_chunk_per_row(model, served):
    actions, _ = served.infer(served.parse(tabletop_obs(model, rows=3, seed=1)))
    assert actions.shape == (3, model.horizon, model.action_dim)


def test_seedless_requests_draw_fresh_noise(model, served):
    obs = tabletop_obs(model)
    assert not np.array_equal(served.infer(served.parse(obs))[0], served.infer(served.parse(obs))[0])


@pytest.mark.parametrize("over, message", [
    ({"guidance_scale": "two"}, "'guidance_scale': expected a number"), ({"guidance_scale": -1.0}, ">= 0"),
    ({"guidance_scale": float("nan")}, "finite"), ({"guidance_scale": True}, "guidance_scale"),
    ({"negative_prompt": ""}, "negative_prompt"), ({"negative_prompt": []}, "1 to 8"), ({"negative_prompt": 3}, "str"),
    ({"seed": -1}, "'seed'"), ({"seed": "1"}, "'seed'"), ({"seed": 2.0}, "'seed'"),
    ({"prompt": 3}, "prompt: expected a non-empty str"), ({"prompt": " "}, "non-empty"),
    ({"prompt": "x" * 2000}, "at most 1000"), ({"prompt": "zzzzzzzzzz " * 5}, "tokens"),
    ({"prompt": []}, "1 to 64"), ({"prompt": [NOVEL, 3]}, r"prompt\[1\]"),
])
def test_bad_request_options_are_refused_with_the_reason(model, served, over, message):
    with pytest.raises(BadRequest, match=message):
        served.parse(tabletop_obs(model, **over))


def test_a_scale_without_negatives_is_refused(model):
    plain = ServedPolicy(model, {})
    assert plain.guidance.scale == 1.0 and plain.guidance.negative_prompts == ()
    with pytest.raises(BadRequest, match="needs at least one negative prompt"):
        plain.parse(tabletop_obs(model, guidance_scale=2.0))
    assert plain.parse(tabletop_obs(model, guidance_scale=2.0, negative_prompt=TRAINED)).guidance.scale == 2.0


def test_defaults_come_from_the_checkpoint_and_are_advertised(model, tmp_path):
    run = tmp_path / "run"
    meta = {"task": "T6", "trained_prompt": TRAINED, "negative_prompts": [TRAINED], "action_repr": "delta",
            "guidance_scale": 1.5, "recipe": "delock"}
    model.save_pretrained(run / "model", metadata=meta)
    (run / "metadata.json").write_text(__import__("json").dumps(meta))
    served = ServedPolicy.load(run)
    assert served.guidance == GuidanceConfig(scale=1.5, negative_prompts=(TRAINED,))
    m = served.metadata()
    assert (m["guidance_scale"], m["negative_prompts"], m["trained_prompt"]) == (1.5, [TRAINED], TRAINED)
    assert m["action_repr"] == "delta" and m["checkpoint"] == "run"  # the name only: no server paths
    assert (m["action_horizon"], m["action_dim"], m["image_size"]) == (model.horizon, model.action_dim, 16)
    assert set(m["presets"]) == {"droid", "libero", "tabletop"}
    flagged = ServedPolicy.load(run / "model", guidance_scale=3.0, negative_prompts=("a",))
    assert flagged.guidance == GuidanceConfig(scale=3.0, negative_prompts=("a",))
    assert ServedPolicy.load(run, preset="droid").presets == (DROID,)
    with pytest.raises(CheckpointError, match="neither a post-training run"):
        load_checkpoint(tmp_path)
