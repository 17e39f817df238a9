"""`delock lerobot posttrain`: a delock recipe on a LeRobot policy and a LeRobotDataset.

The policy loads exactly as `lerobot-train --policy.path` loads it (`<Policy>.from_pretrained`,
processors from the checkpoint with the dataset's statistics); delock's trainer (`delock.train`)
runs the steps with LeRobot's own `policy.forward(batch)` loss. A run directory holds:

    adapters.safetensors   LoRA recipes: the adapters + the fully trained parameters (base = metadata["policy_path"])
    model/                 merged export: config.json + model.safetensors + processor JSON, loadable by
                           the stock `PI05Policy.from_pretrained` (or PI0Policy / SmolVLAPolicy); with
                           --tokenizer, that tokenizer in model/tokenizer/ (the run then evaluates offline)
    metadata.json          backend, recipe, LoRA groups, trained prompt (= CPG's τ⁻), drift, configs;
                           suite / task / action_repr when the dataset came from `delock data export-lerobot`
    param_groups.txt       parts of the policy: trainable / frozen / anchored / LoRA counts
    metrics.jsonl, checkpoint/   from the trainer (loss, anchor penalty, vision drift per logged step)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import torch

from delock.checkpoint import atomic_write_json, save_tensors
from delock.lora import lora_state_dict, merged_state_dict
from delock.recipes import get_recipe
from delock.train import TrainConfig, train


@dataclass(frozen=True)
class LerobotPosttrainConfig:
    """Post-train a LeRobot pi0.5 / pi0 / SmolVLA checkpoint with a delock recipe."""

    policy_path: str                   # local checkpoint dir or hub repo id (as `lerobot-train --policy.path`)
    dataset: str                       # LeRobotDataset root dir or hub repo id
    out: Path
    backend: str = "lerobot-pi05"      # lerobot-pi05 | lerobot-pi0 | lerobot-smolvla
    recipe: str = "delock"
    steps: int = 1000
    lr: float = 2.5e-5                 # LeRobot's pi0.5 peak LR
    batch_size: int = 8
    warmup_steps: int = 0
    lam: float = 1e-3                  # vision-anchor λ (anchored recipes only)
    anchor_mode: str = "coupled"
    anchor_projector: bool = False     # count the vision → VLM projector as part of θ_v
    weight_decay: float = 0.01
    train_prompt: str | None = None    # default: the dataset's task (must be one)
    tokenizer: str | None = None       # a local tokenizer dir (default: the checkpoint's, from the hub cache)
    device: str | None = None          # default: cuda when available
    seed: int = 0
    log_every: int = 25
    checkpoint_every: int = 500
    threads: int = 0                   # torch CPU threads (0: torch's default)

    def __post_init__(self) -> None:
        get_recipe(self.recipe)  # unknown names fail before any model loads
        from delock.backends.lerobot.families import FAMILIES

        if self.backend not in FAMILIES:
            raise ValueError(f"unknown LeRobot backend {self.backend!r}; choose from {sorted(FAMILIES)}")
        if self.lam < 0:
            raise ValueError(f"lam must be >= 0, got {self.lam}")


def load_policy(backend: str, policy_path: str, device: str | None = None):
    from delock.backends.lerobot import require_lerobot
    from delock.backends.lerobot.families import get_family

    require_lerobot()
    family = get_family(backend)
    cls = family.policy_class()
    config = cls.config_class.from_pretrained(policy_path)
    config.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    return cls.from_pretrained(policy_path, config=config), family


def load_processors(policy, policy_path: str, dataset_stats: dict | None = None, tokenizer: str | None = None):
    """The checkpoint's pre/post-processors (as lerobot-train loads them), with the dataset's stats
    and, when given, a local tokenizer in place of the hub one."""
    from lerobot.policies.factory import make_pre_post_processors

    pre_over: dict = {"device_processor": {"device": policy.config.device}}
    if dataset_stats is not None:
        pre_over["normalizer_processor"] = {"stats": dataset_stats}
    if tokenizer is not None:
        from transformers import AutoTokenizer

        pre_over["tokenizer_processor"] = {"tokenizer": AutoTokenizer.from_pretrained(tokenizer)}
    post_over = {"unnormalizer_processor": {"stats": dataset_stats}} if dataset_stats is not None else {}
    return make_pre_post_processors(policy.config, pretrained_path=policy_path, preprocessor_overrides=pre_over,
                                    postprocessor_overrides=post_over)


def lerobot_loss(model, batch: dict, generator: torch.Generator):
    """LeRobot's own flow loss (`policy.forward(batch)`); its noise and flow times come from torch's
    global RNG, seeded per step here so a step's loss depends on (seed, step) only."""
    torch.manual_seed(generator.initial_seed())
    loss, info = model(batch)
    return loss, {"lerobot_loss": float(info["loss"])} if "loss" in info else {}


def trained_state_dict(policy) -> dict:
    """What a LoRA run changed: the adapters plus the fully trained parameters (vision tower when
    trainable, projections), under the LoRA model's names; the base checkpoint holds the rest."""
    names = {n for n, p in policy.named_parameters() if p.requires_grad}
    return {**lora_state_dict(policy),
            **{k: v.detach().clone() for k, v in policy.state_dict().items() if k in names}}


def export_merged(policy, out: Path, preprocessor, postprocessor, tokenizer: str | None = None) -> Path:
    """The policy with its LoRA folded in, written as LeRobot writes a checkpoint (plus the local
    tokenizer the run used: the saved preprocessor names no tokenizer when one was passed in)."""
    from safetensors.torch import save_file

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    policy.config.save_pretrained(out)
    state = {k: v.contiguous() for k, v in merged_state_dict(policy).items()}
    save_file(state, str(out / "model.safetensors"))
    preprocessor.save_pretrained(out)
    postprocessor.save_pretrained(out)
    if tokenizer is not None:
        from transformers import AutoTokenizer

        AutoTokenizer.from_pretrained(tokenizer).save_pretrained(out / "tokenizer")
    return out


def run(cfg: LerobotPosttrainConfig) -> Path:
    from delock.backends.lerobot.data import LeRobotBatches, dataset_tasks, open_dataset, suite_meta
    from delock.backends.lerobot.recipes import param_table, prepare

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    recipe = get_recipe(cfg.recipe)
    policy, family = load_policy(cfg.backend, cfg.policy_path, cfg.device)
    dataset = open_dataset(cfg.dataset, policy.config.chunk_size)
    tasks = dataset_tasks(dataset)
    if cfg.train_prompt is None and len(tasks) != 1:
        raise ValueError(f"the dataset has {len(tasks)} tasks; pass --train-prompt (CPG's negative prompt)")
    trained_prompt = cfg.train_prompt or tasks[0]
    pre, post = load_processors(policy, cfg.policy_path, dataset.meta.stats, cfg.tokenizer)
    torch.manual_seed(cfg.seed)  # LoRA init draws from torch's global RNG
    policy, anchor = prepare(recipe, policy, family, cfg.anchor_projector)
    table, _ = param_table(policy, family, anchor)
    print(table)
    train_cfg = TrainConfig(steps=cfg.steps, batch_size=cfg.batch_size, lr=cfg.lr, warmup_steps=cfg.warmup_steps,
                            weight_decay=cfg.weight_decay, seed=cfg.seed, log_every=cfg.log_every,
                            checkpoint_every=cfg.checkpoint_every, anchor_mode=cfg.anchor_mode,
                            anchor_lambda=cfg.lam if recipe.vision == "anchored" else 0.0)
    data = LeRobotBatches(dataset, pre, task_override=cfg.train_prompt)
    run_dir = Path(cfg.out)
    policy = train(policy, data, train_cfg, run_dir, anchor=anchor, loss_fn=lerobot_loss, progress=False)
    (run_dir / "param_groups.txt").write_text(table + "\n")
    policy.eval()
    if recipe.adapter == "lora":
        save_tensors(run_dir / "adapters.safetensors", trained_state_dict(policy))
    export_merged(policy, run_dir / "model", pre, post, cfg.tokenizer)
    meta = {"backend": cfg.backend, "policy_path": str(cfg.policy_path), "dataset": str(cfg.dataset),
            "recipe": recipe.name, "trained_prompt": trained_prompt, "negative_prompts": [trained_prompt],
            "cpg": recipe.cpg, "lora_groups": {"vlm": [family.vlm_lora, 16, 16.0],
                                              "action_expert": [family.expert_lora, 32, 32.0]},
            "vision": list(family.vision) + (list(family.projector) if cfg.anchor_projector else []),
            "train": dataclasses.asdict(train_cfg), "config": {k: str(v) for k, v in dataclasses.asdict(cfg).items()}}
    suite = suite_meta(dataset.root)  # the embedded suite's task and action space, for `delock eval`
    if suite.get("task"):
        meta.update(suite=suite["suite"], task=suite["task"], action_repr=suite["action_repr"])
    if anchor is not None:
        meta["vision_drift"] = anchor.stats()["total"]
    atomic_write_json(run_dir / "metadata.json", meta)
    print(f"saved {run_dir / 'model'}")
    return run_dir
