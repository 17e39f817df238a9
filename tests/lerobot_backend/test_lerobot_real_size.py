"""The LeRobot path as a user with a published base checkpoint meets it: tiny checkpoints that carry
pi05_base's feature names, sizes and processor quirks, against the embedded suite's exported
dataset (other camera names, 3-d state and action). Each test failed before the fix it guards."""

import dataclasses
import json

import pytest

pytest.importorskip("lerobot", reason="LeRobot is not installed in this venv (make setup-lerobot; make test-lerobot)")

import torch  # noqa: E402

from delock import cli  # noqa: E402
from delock.backends.lerobot.testing import save_tiny_checkpoint, tiny_lerobot  # noqa: E402

BASE_CAMS = ("observation.images.base_0_rgb", "observation.images.left_wrist_0_rgb",
             "observation.images.right_wrist_0_rgb")
RENAME = ["--rename-map", "observation.images.third_person", BASE_CAMS[0],
          "observation.images.wrist", BASE_CAMS[1]]


def _posttrain(ckpt, ds, out, *extra):
    with tiny_lerobot():
        cli.main(["lerobot", "posttrain", "--policy-path", str(ckpt), "--dataset", str(ds), "--out", str(out),
                  "--steps", "2", "--batch-size", "2", "--log-every", "1", "--lr", "1e-3",
                  "--tokenizer", str(ckpt / "tokenizer"), "--threads", "1", "--device", "cpu",
                  "--num-workers", "0", "--dtype", "float32", *extra])


@pytest.fixture(scope="module")
def base_ckpt(tmp_path_factory):
    """A tiny pi0.5 with pi05_base's features: three OpenPI cameras, 32-d state and action, a
    preprocessor whose normaliser lists no features."""
    return save_tiny_checkpoint(tmp_path_factory.mktemp("base") / "ckpt", "pi05", seed=3, base=True)


def test_the_tiny_base_checkpoint_carries_the_published_quirks(base_ckpt):
    config = json.loads((base_ckpt / "config.json").read_text())
    assert tuple(k for k, f in config["input_features"].items() if f["type"] == "VISUAL") == BASE_CAMS
    assert config["input_features"]["observation.state"]["shape"] == [32]
    assert config["output_features"]["action"]["shape"] == [32] and config["dtype"] == "float32"
    steps = json.loads((base_ckpt / "policy_preprocessor.json").read_text())["steps"]
    assert next(s for s in steps if s["registry_name"] == "normalizer_processor")["config"]["features"] == {}


def test_other_camera_names_are_a_clear_error_before_any_compute(posttrained, base_ckpt, tmp_path):
    from delock.backends.lerobot.features import FeatureMismatch

    root, _ = posttrained
    # before: the checkpoint's features were kept and step 1 failed inside the model
    # ("All image features are missing from the batch")
    with pytest.raises(FeatureMismatch, match=r"none of the dataset's cameras .*third_person.* --rename-map"):
        _posttrain(base_ckpt, root / "ds", tmp_path / "run")
    assert not (tmp_path / "run").exists()  # nothing ran, nothing written
    with pytest.raises(FeatureMismatch, match="the dataset does not have"):
        _posttrain(base_ckpt, root / "ds", tmp_path / "run", "--rename-map", "observation.images.top", BASE_CAMS[0])
    with pytest.raises(FeatureMismatch, match=r"cameras \['observation.images.wrist'\] are not cameras of the policy"):
        _posttrain(base_ckpt, root / "ds", tmp_path / "run", "--rename-map", "observation.images.third_person",
                   BASE_CAMS[0])
    with pytest.raises(FeatureMismatch, match="maps two dataset features onto"):
        _posttrain(base_ckpt, root / "ds", tmp_path / "run", "--rename-map", "observation.images.third_person",
                   BASE_CAMS[0], "observation.images.wrist", BASE_CAMS[0])


def test_sizes_beyond_the_padded_dims_are_a_clear_error():
    from delock.backends.lerobot.features import FeatureMismatch, match_features
    from delock.backends.lerobot.testing import tiny_config

    config = tiny_config("pi05", base=True)
    features = {"observation.images.base_0_rgb": {"dtype": "image", "shape": (64, 64, 3),
                                                  "names": ["height", "width", "channels"]},
                "observation.state": {"dtype": "float32", "shape": (40,), "names": None},
                "action": {"dtype": "float32", "shape": (7,), "names": None}}
    with pytest.raises(FeatureMismatch, match="observation.state has 40 dimensions, more than the policy's max_state_dim = 32"):
        match_features(config, features)
    features["observation.state"]["shape"] = (8,)
    match = match_features(config, features)
    assert match.output_features["action"].shape == (7,) and match.input_features["observation.state"].shape == (8,)
    assert match.padded_cameras == BASE_CAMS[1:]


@pytest.fixture(scope="module")
def renamed_run(posttrained, base_ckpt, tmp_path_factory):
    root, demos = posttrained
    out = tmp_path_factory.mktemp("renamed") / "run"
    _posttrain(base_ckpt, root / "ds", out, *RENAME)
    return out, demos


def test_a_rename_map_trains_the_datasets_action_size_and_samples_it(renamed_run):
    from delock.backends.lerobot.evaluate import load_lerobot_run, raw_observation

    out, demos = renamed_run
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["cameras"] == {"observation.images.third_person": BASE_CAMS[0],
                               "observation.images.wrist": BASE_CAMS[1]}
    assert meta["padded_cameras"] == [BASE_CAMS[2]]
    config = json.loads((out / "model" / "config.json").read_text())
    assert config["output_features"]["action"]["shape"] == [3]  # the dataset's, not the checkpoint's 32
    with tiny_lerobot():
        run = load_lerobot_run(out, meta, device="cpu")
    assert run.cameras == ("third_person", "wrist")  # the env's names; the preprocessor renames them
    obs = {"images": {c: demos.images[c][:2] for c in demos.images}, "state": demos.state[:2]}
    batch = run.preprocessor(raw_observation(obs, [demos.prompts[0]] * 2, run.cameras))
    actions = run.postprocessor(run.policy.predict_action_chunk(batch))  # before: the unnormaliser crashed on 32-d
    assert actions.shape == (2, run.policy.config.chunk_size, 3) and torch.isfinite(actions).all()


def test_state_is_normalised_when_the_published_preprocessor_lists_no_features(posttrained, base_ckpt):
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    from delock.backends.lerobot.data import open_metadata
    from delock.backends.lerobot.features import match_features
    from delock.backends.lerobot.checkpoints import load_config, load_processors

    root, demos = posttrained
    meta = open_metadata(root / "ds")
    config = load_config("lerobot-pi05", str(base_ckpt))
    rename = dict(zip(RENAME[1::2], RENAME[2::2]))
    match = match_features(config, meta.features, rename)
    config.input_features, config.output_features = match.input_features, match.output_features
    with tiny_lerobot():
        policy = PI05Policy.from_pretrained(base_ckpt, config=config)
    pre, _ = load_processors(policy, str(base_ckpt), meta.stats, str(base_ckpt / "tokenizer"), rename)
    raw = {f"observation.images.{c}": torch.from_numpy(demos.images[c][:2]).permute(0, 3, 1, 2).float() / 255
           for c in demos.images}
    raw["observation.state"] = torch.from_numpy(demos.state[:2])
    raw["task"] = [demos.prompts[0]] * 2
    state = pre(dict(raw))["observation.state"]
    lo, hi = (torch.as_tensor(meta.stats["observation.state"][q]).float() for q in ("q01", "q99"))
    expected = 2 * (raw["observation.state"] - lo) / (hi - lo).clamp_min(1e-8) - 1  # pi0.5's QUANTILES mode
    # before: stats without the feature list normalised nothing, the raw state went into the prompt
    torch.testing.assert_close(state, expected, atol=1e-4, rtol=1e-4)
    assert not torch.allclose(state, raw["observation.state"])


def test_bf16_keeps_adapters_projections_and_anchor_fp32_and_small_updates_land(tmp_path):
    from delock.backends.lerobot.families import get_family
    from delock.backends.lerobot.loss import lerobot_loss
    from delock.recipes import prepare
    from delock.backends.lerobot.testing import raw_batch, tiny_policy, tiny_processors
    from delock.backends.lerobot.data import GLOBAL_ROWS, NOISE_SEED, ROW
    from delock.params import is_lora_name
    from delock.recipes import get_recipe
    from delock.train import TrainConfig, train

    family = get_family("lerobot-pi05")
    policy = tiny_policy("pi05", seed=2, dtype="bfloat16")
    pre = tiny_processors(policy)[0]
    assert policy.model.paligemma_with_expert.paligemma.model.language_model.layers[0].self_attn.q_proj.weight.dtype \
        == torch.bfloat16
    policy, anchor = prepare(get_recipe("delock"), policy, family.groups)
    trainable = {n: p for n, p in policy.named_parameters() if p.requires_grad}
    # before: peft created bf16 adapters on the bf16 layers
    assert all(p.dtype == torch.float32 for p in trainable.values()), \
        sorted({(n, p.dtype) for n, p in trainable.items() if p.dtype != torch.float32})[:4]
    assert all(s.dtype == torch.float32 for s in anchor.snapshots)
    start = {n: p.detach().clone() for n, p in trainable.items()}

    class Batches:
        def batch(self, step, batch_size, seed):
            raw = raw_batch(batch_size, step, cameras=("front", "wrist"))
            raw["action"] = torch.rand(batch_size, 10, 3)
            out = pre(raw)
            out.update({ROW: torch.arange(batch_size), NOISE_SEED: step, GLOBAL_ROWS: batch_size})
            return out

    cfg = TrainConfig(steps=1, batch_size=2, lr=2.5e-5, warmup_steps=0, anchor_lambda=1e-3, log_every=1)
    train(policy, Batches(), cfg, tmp_path / "run", anchor=anchor, loss_fn=lerobot_loss, progress=False,
          cpu=True, find_unused_parameters=True, autocast_dtype=torch.bfloat16)
    moved = {n for n, p in trainable.items() if not torch.equal(p.detach(), start[n])}
    lora_b = [n for n in trainable if is_lora_name(n) and ".lora_B." in n and ".gemma_expert." in n]
    assert lora_b and set(lora_b) <= moved  # Adam's first step moves each by ~lr, which bf16 would round away
    assert any(n.startswith("model.paligemma_with_expert.paligemma.model.vision_tower.") for n in moved)
    assert all(p.dtype == torch.float32 for p in trainable.values())


@pytest.mark.parametrize("kind, layer, unused", [
    ("pi05", "language_model.layers.", {"self_attn.o_proj", "mlp.gate_proj", "mlp.up_proj", "mlp.down_proj"}),
    ("pi0", "language_model.layers.", {"self_attn.o_proj", "mlp.gate_proj", "mlp.up_proj", "mlp.down_proj"}),
    ("smolvla", "text_model.layers.", {"self_attn.q_proj", "self_attn.o_proj", "mlp.gate_proj", "mlp.up_proj",
                                       "mlp.down_proj"}),
])
def test_the_unused_adapters_are_the_last_vlm_layers_output_path(kind, layer, unused):
    """DDP needs find_unused_parameters: the last VLM layer's attention output and FFN (SmolVLA: and
    its queries) feed nothing the loss sees (the expert reads the prefix's keys and values only)."""
    from delock.backends.lerobot.families import get_family
    from delock.recipes import prepare
    from delock.backends.lerobot.testing import TINY_DEPTH, raw_batch, tiny_policy, tiny_processors
    from delock.recipes import get_recipe

    policy = tiny_policy(kind, seed=1)
    pre = tiny_processors(policy)[0]
    policy, _ = prepare(get_recipe("delock"), policy, get_family(f"lerobot-{kind}").groups)
    batch = pre(raw_batch(2, 0))
    batch["action"] = torch.rand(2, 10, 3)
    policy.train()
    policy(batch)[0].backward()
    idle = sorted(n for n, p in policy.named_parameters() if p.requires_grad and p.grad is None)
    last = f"{layer}{TINY_DEPTH - 1}."
    assert len(idle) == 2 * len(unused) and all(last in n for n in idle)  # lora_A and lora_B of each
    assert {n.split(last)[1].split(".lora_")[0] for n in idle} == unused


def test_cuda_asked_for_without_cuda_is_an_error():
    from delock.backends.lerobot.checkpoints import resolve_device

    if torch.cuda.is_available():
        pytest.skip("CUDA is usable here")
    with pytest.raises(RuntimeError, match="--device cuda: CUDA is not usable here.*--device cpu"):
        resolve_device("cuda")
    assert resolve_device("cpu").type == "cpu"


def test_cpg_leaves_a_compiled_sampler_in_place(tiny_models):
    from delock.backends.lerobot.cpg import MASK, TOKENS, predict_action_chunk
    from delock.backends.lerobot.testing import raw_batch
    from delock.guidance import GuidanceConfig

    policy, pre = tiny_models["pi05"]
    model = policy.model
    compiled = lambda *a, **k: type(model).sample_actions(model, *a, **k)  # noqa: E731 (what compile_model stores)
    model.sample_actions = compiled
    try:
        raw = raw_batch(1, 0)
        neg = pre({**raw, "task": ["put mug on left plate"]})
        predict_action_chunk(policy, pre(dict(raw)), GuidanceConfig(2.0, ("put mug on left plate",)),
                             [(neg[TOKENS], neg[MASK])])
        assert model.__dict__.get("sample_actions") is compiled  # before: deleted, the stock method came back
    finally:
        del model.sample_actions


def test_multi_task_datasets_keep_their_tasks_as_the_negatives(tmp_path):
    from delock.backends.lerobot.testing import save_tiny_checkpoint
    from delock.suites.tabletop.demos import generate_demos

    demos = generate_demos("T6", 2, 0)
    demos.episodes[1]["prompt"] = "put mug on right plate"
    cli.main(["data", "export-lerobot", "--dataset", str(demos.save(tmp_path / "demos")), "--out", str(tmp_path / "ds")])
    ckpt = save_tiny_checkpoint(tmp_path / "ckpt", "pi05", seed=3, cameras=tuple(demos.images))
    with pytest.raises(ValueError, match="--train-prompt only names frames that have none"):
        _posttrain(ckpt, tmp_path / "ds", tmp_path / "bad", "--train-prompt", "put mug on left plate")
    _posttrain(ckpt, tmp_path / "ds", tmp_path / "run")
    meta = json.loads((tmp_path / "run" / "metadata.json").read_text())
    assert meta["negative_prompts"] == meta["trained_prompts"] == ["put mug on left plate", "put mug on right plate"]
    assert "trained_prompt" not in meta  # several: CPG averages their velocities into v(o, τ⁻, t)


def test_the_memory_estimate_matches_the_tensors_of_a_tiny_step():
    """The static terms equal the bytes of the tensors a real step holds; the activation term
    equals what autograd saves on real tensors (measured the same way, on the CPU)."""
    from delock.backends.lerobot.families import get_family
    from delock.backends.lerobot.memory import estimate, saved_activation_bytes
    from delock.recipes import prepare
    from delock.backends.lerobot.testing import raw_batch, tiny_config, tiny_policy, tiny_processors
    from delock.anchor import optimizer_param_groups
    from delock.recipes import get_recipe
    from delock.train import adamw

    family, recipe = get_family("lerobot-pi05"), get_recipe("delock")
    policy = tiny_policy("pi05", seed=0)
    from torch.nn.attention import SDPBackend, sdpa_kernel

    saved_activation_bytes(policy, family, 2, device="cpu")  # a first forward builds lazy caches
    # SigLIP's attention goes through SDPA, whose CPU kernel depends on the machine: the math
    # kernel saves ~3% less per row than the flash kernel (what a GPU runs, and what the meta
    # estimate matches). Measured under each, the estimate is held to the costlier.
    real_saved = {r: 0 for r in (2, 4, 8)}
    for backend in (SDPBackend.MATH, SDPBackend.FLASH_ATTENTION):
        with sdpa_kernel(backend):
            for r in real_saved:
                real_saved[r] = max(real_saved[r], saved_activation_bytes(policy, family, r, device="cpu"))
    with tiny_lerobot():
        est = estimate(family, tiny_config("pi05"), recipe, micro_batch=2)
    # The estimate is the flash kernel's count: at most 2% under what a real step saves, and at most
    # 3.5% over it, which is what the math kernel saves (a run of the whole LeRobot suite once
    # measured the math kernel's 955,496 B per row under `sdpa_kernel(FLASH_ATTENTION)` too, against
    # the usual 983,656: which kernel SigLIP's attention reaches can depend on what ran before).
    # A few small tensors (caches, masks) are shared or not depending on what ran before, too.
    def close(estimated: float, real: float) -> bool:
        return 0.98 * real <= estimated <= 1.035 * real

    assert close(est.activations_per_sample, (real_saved[4] - real_saved[2]) / 2)
    assert close(est.activations, real_saved[2])  # fixed + 2 rows, on real tensors
    assert close(dataclasses.replace(est, micro_batch=8).activations, real_saved[8])
    policy, anchor = prepare(recipe, policy, family.groups)
    weights = sum(t.numel() * t.element_size() for t in [*policy.parameters(), *policy.buffers()])
    assert est.weights == weights
    assert est.anchor == 2 * sum(s.numel() * s.element_size() for s in anchor.snapshots)
    opt = adamw(optimizer_param_groups(policy, anchor=anchor), lr=1e-3)
    batch = tiny_processors(policy)[0](raw_batch(2, 0))
    batch["action"] = torch.rand(2, 10, 3)
    (policy(batch)[0] + anchor.penalty()).backward()
    opt.step()
    grads = sum(p.numel() * p.element_size() for p in policy.parameters() if p.requires_grad)
    moments = sum(v.numel() * v.element_size() for s in opt.state.values() for k, v in s.items() if k != "step")
    unused = sum(2 * p.numel() * p.element_size() for p in policy.parameters() if p.requires_grad and p.grad is None)
    assert est.gradients == grads and est.optimizer == moments + unused  # unused adapters hold no moments


def test_the_base_architecture_fits_one_80gb_card_at_the_defaults(capsys):
    """The real pi0.5 (4.1 B parameters) on the meta device: nothing is allocated or downloaded."""
    from delock.backends.lerobot.memory import GIB

    cli.main(["lerobot", "memory"])
    out = capsys.readouterr().out
    assert "batch 32" in out and "bfloat16, gradient checkpointing on" in out
    total = float(out.strip().splitlines()[-1].split()[1])
    assert 15 < total < 80, out  # GiB
    from delock.backends.lerobot.memory import MemoryConfig, run

    fp32 = run(MemoryConfig(batch_size=8, dtype="float32", gradient_checkpointing="off"))
    assert fp32.total > 80 * GIB  # the old default: fp32, no checkpointing, batch 8
    from delock.backends.lerobot.memory import check_fits

    with pytest.raises(MemoryError, match=r"exceeds cuda:0's 79.2 GiB: use --dtype bfloat16, --gradient-checkpointing"):
        check_fits(fp32, torch.device("cuda:0"), capacity=int(79.2 * GIB))  # an H100's usable memory
    check_fits(dataclasses.replace(fp32, micro_batch=1), torch.device("cuda:0"), capacity=int(79.2 * GIB))


def test_two_processes_train_what_one_process_trains(posttrained, tmp_path):
    """Each process loads and trains on its half of every batch (DataLoader workers on one side,
    none on the other), DDP averages the gradients with find_unused_parameters for the idle
    adapters, and a row's flow noise is the same whoever trains it: the loss curves agree."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root, demos = posttrained
    ckpt = save_tiny_checkpoint(tmp_path / "ckpt", "pi05", seed=3, cameras=tuple(demos.images))
    script = Path(__file__).with_name("ddp_posttrain.py")
    flags = ["--policy-path", str(ckpt), "--dataset", str(root / "ds"), "--steps", "3", "--batch-size", "4",
             "--log-every", "1", "--lr", "1e-3", "--tokenizer", str(ckpt / "tokenizer"), "--device", "cpu",
             "--dtype", "float32"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    subprocess.run([sys.executable, str(script), *flags, "--out", str(tmp_path / "one"), "--num-workers", "0"],
                   check=True, env=env, timeout=600)
    subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
                    str(script), *flags, "--out", str(tmp_path / "two"), "--num-workers", "1",
                    "--micro-batch-size", "1"], check=True, env=env, timeout=600)
    one, two = ([json.loads(x) for x in (tmp_path / d / "metrics.jsonl").read_text().splitlines()]
                for d in ("one", "two"))
    assert [r["step"] for r in one] == [r["step"] for r in two] == [1, 2, 3]
    assert [r["loss"] for r in two] == pytest.approx([r["loss"] for r in one], rel=1e-5)
    assert [r["anchor_penalty"] for r in two] == pytest.approx([r["anchor_penalty"] for r in one], rel=1e-4, abs=1e-12)
    assert one[1]["loss"] != one[2]["loss"]  # the steps differ: the comparison is not vacuous
    assert (tmp_path / "two" / "model" / "model.safetensors").exists()


def test_each_process_loads_only_its_share_and_workers_load_the_same_rows(posttrained):
    from delock.backends.lerobot.data import LeRobotBatches, open_dataset

    root, _ = posttrained
    dataset = open_dataset(root / "ds", chunk_size=4)

    class Counting(torch.utils.data.Dataset):
        def __init__(self):
            self.seen = []

        def __len__(self):
            return len(dataset)

        def __getitem__(self, i):
            self.seen.append(i)
            return dataset[i]

    counted = Counting()
    source = LeRobotBatches(counted, lambda raw: dict(raw))
    rows = source.indices(3, 8, 0)
    second = source.shard(3, 8, 0, 1, 2)
    assert counted.seen == rows[4:].tolist()  # before: every process loaded all 8 rows
    assert torch.equal(second["index"], torch.as_tensor(rows[4:]))
    ahead = LeRobotBatches(dataset, lambda raw: dict(raw), num_workers=1)
    for step in (3, 4, 3):  # in order (prefetched), then a jump back (a new stream)
        assert torch.equal(ahead.shard(step, 8, 0, 1, 2)["index"], source.shard(step, 8, 0, 1, 2)["index"])
