"""The trainer: resume reproduces the uninterrupted run, the anchor acts, bad setups fail."""

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from delock.anchor import DriftAnchor
from delock.backends.tiny import TinyVLA, TinyVLAConfig
from delock.policy import Observation, TrainBatch
from delock.batches import shard_batch
from delock.checkpoint import CheckpointError, load_tensors
from delock.train import TrainConfig, read_metrics, train

WORDS = ("put", "mug", "on", "plate")


class SyntheticBatches:
    """Random tensors from (seed, step): a pure function, as the trainer requires."""

    def __init__(self, cfg: TinyVLAConfig):
        self.cfg = cfg

    def batch(self, step: int, batch_size: int, seed: int) -> TrainBatch:
        g = torch.Generator().manual_seed(seed * 10_000 + step)
        s = self.cfg.image_size
        images = {c: torch.randint(0, 256, (batch_size, s, s, 3), generator=g, dtype=torch.uint8) for c in self.cfg.cameras}
        obs = Observation(images, torch.randn(batch_size, self.cfg.state_dim, generator=g))
        return TrainBatch(obs, ("put mug on plate",) * batch_size, torch.randn(batch_size, 10, 3, generator=g).clamp(-1, 1))


def fresh_model() -> TinyVLA:
    torch.manual_seed(0)
    return TinyVLA(TinyVLAConfig.preset("debug", words=WORDS))


def test_resume_reproduces_uninterrupted_run(tmp_path):
    cfg = TrainConfig(steps=12, batch_size=4, warmup_steps=3, log_every=1, checkpoint_every=4)
    data = SyntheticBatches(fresh_model().cfg)
    full = train(fresh_model(), data, cfg, tmp_path / "full", progress=False)
    # "Kill" after 6 steps (last checkpoint at 4), then resume in a new process-like call.
    train(fresh_model(), data, cfg, tmp_path / "cut", stop_after=6, progress=False)
    resumed = train(fresh_model(), data, cfg, tmp_path / "cut", progress=False)
    a = [r["loss"] for r in read_metrics(tmp_path / "full")]
    b = [r["loss"] for r in read_metrics(tmp_path / "cut")]
    assert len(a) == len(b) == 12
    assert a == b
    for (k, v), (_, w) in zip(full.state_dict().items(), resumed.state_dict().items()):
        assert torch.equal(v, w), k


def test_ema_is_the_closed_form_average_of_the_steps_weights_and_survives_a_resume(tmp_path):
    """With decay d the returned weights are e₁ = w₁, eₖ = d·eₖ₋₁ + (1 − d)·wₖ over the raw weights
    wₖ after each step (read from per-step checkpoints of a run killed and resumed every step)."""
    d = 0.6
    cfg = TrainConfig(steps=3, batch_size=4, warmup_steps=0, lr=3e-3, log_every=1, checkpoint_every=1, ema_decay=d)
    data = SyntheticBatches(fresh_model().cfg)
    raw = []
    for _ in range(2):
        train(fresh_model(), data, cfg, tmp_path / "cut", stop_after=1, progress=False)
        raw.append(load_tensors(tmp_path / "cut" / "checkpoint" / "model.safetensors"))
    resumed = train(fresh_model(), data, cfg, tmp_path / "cut", progress=False)
    raw.append(load_tensors(tmp_path / "cut" / "checkpoint" / "model.safetensors"))  # the raw weights, kept
    full = train(fresh_model(), data, cfg, tmp_path / "full", progress=False)
    plain = train(fresh_model(), data, dataclasses.replace(cfg, ema_decay=0.0), tmp_path / "plain", progress=False)
    moved = 0
    for name, value in resumed.state_dict().items():
        if not value.is_floating_point():
            continue
        expect = raw[0][name].clone()
        for w in raw[1:]:
            expect = d * expect + (1 - d) * w[name]
        assert torch.allclose(value, expect, atol=1e-6), name
        assert torch.equal(value, full.state_dict()[name]), name       # resumed == uninterrupted
        assert torch.equal(plain.state_dict()[name], raw[-1][name])    # without EMA: the last weights
        moved += not torch.equal(value, raw[-1][name])
    assert moved > 0
    (tmp_path / "full" / "checkpoint" / "ema.safetensors").unlink()  # a checkpoint that lost its average
    with pytest.raises(CheckpointError, match="has no ema.safetensors"):
        train(fresh_model(), data, cfg, tmp_path / "full", progress=False)
    with pytest.raises(ValueError, match="ema_decay"):
        TrainConfig(steps=1, ema_decay=1.0)


def test_coupled_anchor_logs_penalty_and_limits_drift(tmp_path):
    data = SyntheticBatches(fresh_model().cfg)
    drifts = {}
    for lam in (0.0, 10.0):
        model = fresh_model()
        anchor = DriftAnchor(model, include=["vision.*"])
        cfg = TrainConfig(steps=20, batch_size=4, warmup_steps=0, lr=3e-3, anchor_lambda=lam, log_every=5)
        train(model, data, cfg, tmp_path / f"lam{lam}", anchor=anchor, progress=False)
        rows = read_metrics(tmp_path / f"lam{lam}")
        drifts[lam] = rows[-1]["vision_drift"]
        assert ("anchor_penalty" in rows[-1]) == (lam > 0)
    assert drifts[10.0] < 0.5 * drifts[0.0]


def test_decoupled_anchor_pulls_back(tmp_path):
    data = SyntheticBatches(fresh_model().cfg)
    drifts = {}
    for lam in (0.0, 50.0):
        model = fresh_model()
        anchor = DriftAnchor(model, include=["vision.*"])
        cfg = TrainConfig(steps=20, batch_size=4, warmup_steps=0, lr=3e-3, anchor_lambda=lam,
                          anchor_mode="decoupled", log_every=20)
        train(model, data, cfg, tmp_path / f"d{lam}", anchor=anchor, progress=False)
        drifts[lam] = anchor.stats()["total"]["drift"]
    assert drifts[50.0] < drifts[0.0]


def test_bad_setups_fail_clearly(tmp_path):
    model = fresh_model()
    data = SyntheticBatches(model.cfg)
    with pytest.raises(ValueError, match="anchor"):
        train(model, data, TrainConfig(steps=1, anchor_lambda=1.0), tmp_path / "a", progress=False)
    for p in model.parameters():
        p.requires_grad_(False)
    with pytest.raises(ValueError, match="no trainable"):
        train(model, data, TrainConfig(steps=1), tmp_path / "b", progress=False)
    with pytest.raises(ValueError):
        TrainConfig(steps=0)


def test_shard_batch_splits_rows_in_order_and_refuses_uneven_shares():
    data = SyntheticBatches(fresh_model().cfg).batch(0, 6, 0)
    shards = [shard_batch(data, r, 3) for r in range(3)]
    assert [s.prompts for s in shards] == [data.prompts[0:2], data.prompts[2:4], data.prompts[4:6]]
    for cam, img in data.obs.images.items():
        assert torch.equal(torch.cat([s.obs.images[cam] for s in shards]), img)
    assert torch.equal(torch.cat([s.actions for s in shards]), data.actions)
    assert shard_batch(data, 0, 1) is data
    with pytest.raises(ValueError, match="equal share"):
        shard_batch(data, 0, 4)
    with pytest.raises(ValueError, match="not one of 2"):
        shard_batch(data, 2, 2)
    # a backend's own batch (LeRobot's is a dict): per-row entries sliced, scalars handed on
    raw = {"action": torch.arange(12.0).view(6, 2), "task": [f"t{i}" for i in range(6)], "done": False,
           "reward": torch.tensor(0.0)}
    second = shard_batch(raw, 1, 2)
    assert torch.equal(second["action"], raw["action"][3:]) and second["task"] == ["t3", "t4", "t5"]
    assert second["done"] is False and second["reward"] is raw["reward"]
    assert shard_batch(raw, 0, 1) is raw


def test_two_processes_train_what_one_process_trains(tmp_path):
    # Each process trains on its half of every batch and DDP averages the gradients, so with a
    # noise-free loss two processes must end at one process's weights and log its losses.
    import ddp_train

    ddp_train.run(str(tmp_path / "one"))
    script = Path(__file__).with_name("ddp_train.py")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(script.parent), os.environ.get("PYTHONPATH", "")])}
    subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
                    str(script), str(tmp_path / "two")], check=True, env=env, timeout=300)
    one, two = (load_tensors(tmp_path / d / "checkpoint" / "model.safetensors") for d in ("one", "two"))
    assert one.keys() == two.keys()
    for name in one:
        assert torch.allclose(one[name], two[name], atol=1e-5), name
    rows_one, rows_two = read_metrics(tmp_path / "one"), read_metrics(tmp_path / "two")
    assert [r["step"] for r in rows_two] == [r["step"] for r in rows_one] == [2, 4, 6]
    assert [r["loss"] for r in rows_two] == pytest.approx([r["loss"] for r in rows_one], rel=1e-5)
    steps, rows = ddp_train.CONFIG.steps, ddp_train.CONFIG.batch_size
    assert (tmp_path / "one" / "rows_seen.0").read_text() == str(steps * rows)
    for rank in (0, 1):  # each its share of every batch, not the whole batch twice over
        assert (tmp_path / "two" / f"rows_seen.{rank}").read_text() == str(steps * rows // 2)
    torch.manual_seed(0)
    start = ddp_train.Regressor().state_dict()
    assert any(not torch.allclose(one[n], start[n], atol=1e-3) for n in one), "training must move the weights"


def test_resume_refuses_a_different_config(tmp_path):
    data = SyntheticBatches(fresh_model().cfg)
    train(fresh_model(), data, TrainConfig(steps=2, batch_size=2, checkpoint_every=1), tmp_path / "r", progress=False)
    from delock.checkpoint import CheckpointError

    with pytest.raises(CheckpointError, match="different training config"):
        train(fresh_model(), data, TrainConfig(steps=4, batch_size=2, checkpoint_every=1), tmp_path / "r", progress=False)
    assert json.loads((tmp_path / "r" / "checkpoint" / "state.json").read_text())["step"] == 2


def test_a_checkpoint_written_before_micro_batches_existed_resumes(tmp_path):
    # state.json of older runs has no micro_batch_size: it resumes at the default (no accumulation)
    cfg = TrainConfig(steps=4, batch_size=2, log_every=1, checkpoint_every=2)
    data = SyntheticBatches(fresh_model().cfg)
    train(fresh_model(), data, cfg, tmp_path / "r", stop_after=2, progress=False)
    state_path = tmp_path / "r" / "checkpoint" / "state.json"
    state = json.loads(state_path.read_text())
    del state["config"]["micro_batch_size"]
    state_path.write_text(json.dumps(state))
    train(fresh_model(), data, cfg, tmp_path / "r", progress=False)
    assert [r["step"] for r in read_metrics(tmp_path / "r")] == [1, 2, 3, 4]


def test_micro_batches_accumulate_to_the_whole_batch(tmp_path):
    # a noise-free loss: 4 micro-batches of 2 rows give the gradient of the batch of 8
    import ddp_train

    cfg = dataclasses.replace(ddp_train.CONFIG, checkpoint_every=6)
    ends = {}
    for micro in (0, 2):
        torch.manual_seed(0)
        model = ddp_train.Regressor()
        train(model, ddp_train.Batches(), dataclasses.replace(cfg, micro_batch_size=micro), tmp_path / str(micro),
              loss_fn=ddp_train.mse, progress=False)
        ends[micro] = (model.state_dict(), [r["loss"] for r in read_metrics(tmp_path / str(micro))])
    for name, value in ends[0][0].items():
        assert torch.allclose(value, ends[2][0][name], atol=1e-6), name
    assert ends[2][1] == pytest.approx(ends[0][1], rel=1e-6)
    with pytest.raises(ValueError, match="micro_batch_size must be 0 or divide batch_size 8"):
        dataclasses.replace(cfg, micro_batch_size=3)
