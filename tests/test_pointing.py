"""The action expert's pointing loss: goal places from the env, through the dataset format, the
cells they mark, the loss against the head's own attention, `delock pretrain --pointing-weight`."""

import json
import math

import numpy as np
import pytest
import torch

from delock.backends.tiny import TinyVLA, TinyVLAConfig
from delock.data import DemoDataset
from delock.policy import Observation, TrainBatch
from delock.suites.tabletop.env import TabletopEnv
from delock.suites.tabletop.scene import Fixture, Goal, Obj, Scene

NAN = float("nan")
WORDS = ("put", "mug", "cup", "on", "plate")


def _scene(objects, goal_object=0, ee=(0.0, -0.5)):
    return Scene(tuple(objects), (Fixture("plate", (0.6, 0.6), "plate"),), (), (), ee, "put mug on plate",
                 Goal("place", goal_object, 0), ("third_person", "wrist"), "test")


def test_goal_places_are_the_instructed_objects_place_in_each_image():
    scenes = [_scene([Obj("cup", "red", (0.4, -0.4), "a"), Obj("mug", "red", (-0.7, 0.7), "b")], goal_object=1,
                     ee=(0.7, -0.8)),
              _scene([Obj("ball", "blue", (0.05, -0.45), "a")], ee=(0.0, -0.5))]
    env = TabletopEnv("pretrain", 2)
    obs = env.reset_to(scenes)
    places, points = env.goal_places(), env.object_points()
    assert set(places) == set(obs["images"])
    for cam, p in places.items():
        assert p.shape == (2, 2) and p.dtype == np.float32
    # the goal's place is its object's point (the second object in scene 0), NaN where it is out of view
    np.testing.assert_array_equal(places["third_person"][0], points["third_person"][0, 1, :2])
    np.testing.assert_array_equal(places["third_person"][1], points["third_person"][1, 0, :2])
    assert np.isnan(places["wrist"][0]).all() and not np.isnan(places["wrist"][1]).any()
    np.testing.assert_array_equal(places["wrist"][1], points["wrist"][1, 0, :2])


def _batch(cfg: TinyVLAConfig, places: dict[str, list[tuple[float, float]]], masks=None) -> TrainBatch:
    g = torch.Generator().manual_seed(0)
    rows, s = len(next(iter(places.values()))), cfg.image_size
    images = {c: torch.randint(0, 256, (rows, s, s, 3), generator=g, dtype=torch.uint8) for c in cfg.cameras}
    obs = Observation(images, torch.randn(rows, cfg.state_dim, generator=g), image_masks=masks)
    return TrainBatch(obs, ("put mug on plate",) * rows, torch.randn(rows, cfg.horizon, cfg.action_dim, generator=g),
                      goal_places={c: torch.tensor(v, dtype=torch.float32) for c, v in places.items()})


def test_pointing_cells_mark_the_goal_in_every_camera_that_sees_it_and_the_policy_gets():
    cfg = TinyVLAConfig.preset("debug", words=WORDS, token_merge=2)  # 4 tokens per camera, then state, prompt
    m = TinyVLA(cfg)
    assert cfg.grid == 2
    batch = _batch(cfg, {"third_person": [(0.1, 0.9), (NAN, NAN), (0.6, 0.6)],
                         "wrist": [(0.7, 0.2), (0.3, 0.3), (0.99, 0.99)]},
                   masks={"third_person": torch.tensor([True, True, True]),
                          "wrist": torch.tensor([True, True, False])})
    features = m.encode_images(batch.obs)
    cells = m.pointing_cells(batch.goal_places, features.mask)
    assert cells.shape == (3, 8 + 1 + cfg.max_prompt_len)
    assert cells[0].nonzero().flatten().tolist() == [1, 4 + 2]  # row 0 col 1; wrist row 1 col 0
    assert cells[1].nonzero().flatten().tolist() == [4 + 0]     # held/out of view in one camera
    assert cells[2].nonzero().flatten().tolist() == [3]         # the wrist image is not given: its cell is no key


def test_pointing_loss_is_minus_log_the_heads_mass_on_the_goal_and_can_be_learnt():
    torch.manual_seed(0)
    cfg = TinyVLAConfig.preset("debug", words=WORDS, token_merge=2)
    m = TinyVLA(cfg)
    batch = _batch(cfg, {"third_person": [(0.1, 0.9), (NAN, NAN)], "wrist": [(0.7, 0.2), (NAN, NAN)]})
    out = m(batch, torch.Generator().manual_seed(0), heads=("pointing",))
    assert set(out) == {"flow", "pointing"} and out["pointing"].shape == (2,)
    torch.testing.assert_close(out["flow"], m(batch, torch.Generator().manual_seed(0)))  # the same flow loss
    assert out["pointing"][1] == 0  # no label: nothing to point at
    # by hand: the first head of the (one) expert block, its query from the block's own input
    pointer: list[torch.Tensor] = []
    gen = torch.Generator().manual_seed(0)
    m._flow_pass(batch, gen, pointer=pointer)
    assert len(pointer) == cfg.expert_depth and pointer[0].shape == (2, cfg.horizon, 8 + 1 + cfg.max_prompt_len)
    torch.testing.assert_close(pointer[0].sum(-1), torch.ones(2, cfg.horizon))
    mass = pointer[0][0, :, [1, 6]].sum(-1)
    torch.testing.assert_close(out["pointing"][0], -mass.log().mean())
    real_keys = 8 + 1 + int(m.tokenizer(["put mug on plate"])[1].sum())  # image tokens, state, the prompt's
    assert abs(out["pointing"][0] - -math.log(2 / real_keys)) < 0.6  # untrained: about uniform over them
    # the head can be taught to point (a few steps on its loss alone), and only the expert's
    # cross-attention queries and the prefix's keys get its gradient
    out["pointing"].sum().backward()
    assert m.expert.blocks[0].cross_attn.q_proj.weight.grad.abs().sum() > 0
    assert m.expert.action_out.weight.grad is None and m.expert.blocks[0].cross_attn.o_proj.weight.grad is None
    opt = torch.optim.Adam(m.parameters(), 1e-2)
    first = None
    for _ in range(40):
        opt.zero_grad()
        loss = m(batch, heads=("pointing",))["pointing"].mean()
        first = loss.item() if first is None else first
        loss.backward()
        opt.step()
    assert loss.item() < 0.3 * first


def test_pointing_bad_input_is_a_clear_error():
    cfg = TinyVLAConfig.preset("debug", words=WORDS, token_merge=2)
    m = TinyVLA(cfg)
    batch = _batch(cfg, {"third_person": [(0.1, 0.9)], "wrist": [(0.7, 0.2)]})
    with pytest.raises(ValueError, match="no goal places \\(data"):
        m(TrainBatch(batch.obs, batch.prompts, batch.actions), heads=("pointing",))
    with pytest.raises(ValueError, match="cameras \\['wrist'\\]"):
        m(TrainBatch(batch.obs, batch.prompts, batch.actions,
                     goal_places={"third_person": batch.goal_places["third_person"]}), heads=("pointing",))


def test_tabletop_demos_carry_goal_places_through_save_load_and_batches(tmp_path):
    from delock.batches import DatasetBatches
    from delock.suites.tabletop.demos import generate_demos

    data = generate_demos("pretrain", 6, seed=3)
    assert set(data.goal_places) == set(data.images)
    for cam, g in data.goal_places.items():
        assert g.shape == (data.num_frames, 2) and g.dtype == np.float32
    seen = ~np.isnan(data.goal_places["third_person"][:, 0])
    assert 0.3 < seen.mean() < 1.0  # in view until grasped (a door's knob too), then held
    back = DemoDataset.load(data.save(tmp_path / "d"))
    for cam in data.goal_places:
        np.testing.assert_array_equal(back.goal_places[cam], data.goal_places[cam])
    batch = DatasetBatches([back, back], weights=[1, 1]).batch(0, 6, seed=0)
    assert batch.goal_places["wrist"].shape == (6, 2)
    kwargs = dict(images=data.images, image_masks=data.image_masks, state=data.state, actions_delta=data.actions_delta,
                  actions_absolute=data.actions_absolute, episode_index=data.episode_index,
                  frame_index=data.frame_index, episodes=data.episodes, meta=data.meta)
    with pytest.raises(ValueError, match="goal places are given for cameras"):
        DemoDataset(**kwargs, goal_places={"wrist": data.goal_places["wrist"]})


def test_pretrain_pointing_weight_trains_the_head_and_keeps_the_checkpoint_format(tmp_path):
    from delock.cli import main
    from delock.pretrain import PretrainConfig

    main(["pretrain", "--episodes", "4", "--batch-size", "4", "--warmup-steps", "1", "--size", "debug",
          "--steps", "3", "--pointing-weight", "0.5", "--out", str(tmp_path / "p")])
    rows = [json.loads(line) for line in (tmp_path / "p" / "metrics.jsonl").read_text().splitlines()]
    assert rows and all(r["pointing_loss"] > 0 for r in rows)
    model = TinyVLA.from_pretrained(tmp_path / "p" / "model")  # no parameters of its own: the same format
    assert set(model.state_dict()) == set(TinyVLA(model.cfg).state_dict())
    assert json.loads((tmp_path / "p" / "model" / "metadata.json").read_text())["pretrain"]["pointing_weight"] == 0.5
    with pytest.raises(ValueError, match="pointing_weight"):
        PretrainConfig(pointing_weight=-1.0)
    # a suite whose demos carry no such labels is refused before any data are generated
    with pytest.raises(ValueError, match="libero demos carry no goal places"):
        PretrainConfig(suite="libero", pointing_weight=0.5)
    with pytest.raises(ValueError, match="libero demos carry no object labels"):
        PretrainConfig(suite="libero", kind_weight=1.0)
