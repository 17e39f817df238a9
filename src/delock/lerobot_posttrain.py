"""`delock lerobot posttrain`: a delock recipe on a LeRobot policy and a LeRobotDataset.

The policy loads as `lerobot-train --policy.path` loads it: the action feature from the dataset,
the checkpoint's cameras with `--rename-map` (dataset key → policy key) applied by the
preprocessor, the normaliser given the dataset's statistics *and* the features and norm map
(`features.py` matches the two sides first and names the keys that do not match). delock's
trainer (`delock.train`) runs the steps with LeRobot's own `policy.forward(batch)` loss, under
accelerate (one process or `accelerate launch` / `torchrun`), in the checkpoint's fp32 or in
bf16 (`--dtype`; adapters, trained projections, the anchor and its penalty stay fp32), with
gradient checkpointing and micro-batches when asked. A run directory holds:

    adapters.safetensors   LoRA recipes: the adapters + the fully trained parameters (base = metadata["policy_path"])
    model/                 merged export: config.json + model.safetensors + processor JSON, loadable by
                           the stock `PI05Policy.from_pretrained` (or PI0Policy / SmolVLAPolicy); with
                           --tokenizer, that tokenizer in model/tokenizer/ (the run then evaluates offline)
    metadata.json          backend, recipe, LoRA groups, trained prompts (the dataset's tasks = CPG's τ⁻),
                           cameras and rename map, drift, configs;
                           suite / task / action_repr when the dataset came from `delock data export-lerobot`
    param_groups.txt       parts of the policy: trainable / frozen / anchored / LoRA counts
    metrics.jsonl, checkpoint/   from the trainer (loss, anchor penalty, vision drift per logged step)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import torch
from accelerate import PartialState

from delock.checkpoint import save_tensors
from delock.posttrain import train_recipe
from delock.recipes import RECIPES, get_recipe
from delock.run import SCHEMA_VERSION, RunRecord, write_record
from delock.train import TrainConfig


@dataclass(frozen=True)
class LerobotPosttrainConfig:
    """Post-train a LeRobot pi0.5 / pi0 / SmolVLA checkpoint with a delock recipe."""

    policy_path: str                   # local checkpoint dir or hub repo id (as `lerobot-train --policy.path`)
    dataset: str                       # LeRobotDataset root dir or hub repo id
    out: Path
    backend: str = "lerobot-pi05"      # lerobot-pi05 | lerobot-pi0 | lerobot-smolvla
    recipe: str = "delock"
    # dataset key → policy key, e.g. observation.images.front observation.images.base_0_rgb
    rename_map: dict[str, str] = field(default_factory=dict)
    device: Literal["cuda", "cpu"] = "cuda"  # cuda: this process's GPU (an error if CUDA is not usable)
    # auto: bfloat16 on pi0 / pi0.5 (vision path, adapters, trained projections and anchor stay fp32), float32 on SmolVLA
    dtype: Literal["auto", "float32", "bfloat16"] = "auto"
    gradient_checkpointing: Literal["auto", "on", "off"] = "auto"  # auto: on for pi0 / pi0.5 (SmolVLA has no such option)
    steps: int = 1000
    lr: float = 2.5e-5                 # LeRobot's pi0.5 peak LR
    batch_size: int = 32               # the global batch (all processes together), the paper's
    micro_batch_size: int = 0          # rows per forward/backward per process (0: the process's whole share)
    warmup_steps: int = 0
    lam: float = 1e-3                  # vision-anchor λ (anchored recipes only)
    anchor_mode: str = "coupled"
    anchor_projector: bool = False     # count the vision → VLM projector as part of θ_v
    weight_decay: float = 0.01
    train_prompt: str | None = None    # the prompt of frames that have no task string (the dataset's own otherwise)
    tokenizer: str | None = None       # a local tokenizer dir (default: the checkpoint's, from the hub cache)
    num_workers: int = 4               # DataLoader workers decoding frames ahead of the step
    seed: int = 0
    log_every: int = 25
    checkpoint_every: int = 500
    threads: int = 0                   # torch CPU threads (0: torch's default)
    memory_check: bool = True          # refuse a run whose estimated peak exceeds the visible GPU's memory

    def __post_init__(self) -> None:
        get_recipe(self.recipe)  # unknown names fail before any model loads
        from delock.backends.lerobot.families import FAMILIES

        if self.backend not in FAMILIES:
            raise ValueError(f"unknown LeRobot backend {self.backend!r}; choose from {sorted(FAMILIES)}")
        family = FAMILIES[self.backend]
        if not family.memory_options and (self.dtype == "bfloat16" or self.gradient_checkpointing == "on"):
            raise ValueError(f"{self.backend}'s LeRobot config has no dtype / gradient_checkpointing option; "
                             "leave --dtype and --gradient-checkpointing unset")
        if self.lam < 0:
            raise ValueError(f"lam must be >= 0, got {self.lam}")
        if self.num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {self.num_workers}")
        self.train_config()  # batch / micro-batch / step checks, before any model loads

    def train_config(self, anchored: bool = True) -> TrainConfig:
        return TrainConfig(steps=self.steps, batch_size=self.batch_size, lr=self.lr, warmup_steps=self.warmup_steps,
                           weight_decay=self.weight_decay, seed=self.seed, log_every=self.log_every,
                           checkpoint_every=self.checkpoint_every, anchor_mode=self.anchor_mode,
                           anchor_lambda=self.lam if anchored else 0.0, micro_batch_size=self.micro_batch_size)


# What the LeRobot path cannot run, and why (every other recipe runs on every family).
UNAVAILABLE = {
    "retain": "RETAIN picks its α on validation rollouts: a LeRobot run has no simulator of its robot here",
    "generalist_reference": "the broad-data reference needs demos of every prompt of a suite's scene",
    "spatial_forcing": "Spatial Forcing needs a frozen spatial teacher for the policy's image tokens",
}


def check_recipe(recipe):
    """The recipe, or a clear error naming why the LeRobot backends do not run it."""
    if recipe.name in UNAVAILABLE:
        runnable = ", ".join(n for n in RECIPES if n not in UNAVAILABLE)
        raise ValueError(f"recipe {recipe.name!r} is not available on the LeRobot backends: "
                         f"{UNAVAILABLE[recipe.name]} (use {runnable})")
    return recipe


def _negatives(tasks: list[str], fill: str | None) -> list[str]:
    """The run's trained prompts (CPG's τ⁻): the dataset's task strings; `--train-prompt` only
    names the frames that have none."""
    named = [t for t in tasks if t.strip()]
    if fill is not None and len(named) == len(tasks):
        raise ValueError(f"every frame of the dataset has a task string ({named[:4]}…): --train-prompt only names "
                         "frames that have none (training relabels nothing; CPG's τ⁻ are the dataset's tasks)")
    if fill is None and len(named) < len(tasks):
        raise ValueError("some frames of the dataset have an empty task string: pass --train-prompt to name them")
    return sorted(set(named + ([fill] if fill is not None else [])))


def run(cfg: LerobotPosttrainConfig) -> Path:
    from delock.backends.lerobot.checkpoints import (load_config, load_processors, resolve_checkpointing,
                                                     resolve_device, resolve_dtype)
    from delock.backends.registry import get_backend
    from delock.backends.lerobot.data import LeRobotBatches, dataset_tasks, open_dataset, open_metadata, suite_meta
    from delock.backends.lerobot.loss import lerobot_loss, trained_state_dict
    from delock.backends.lerobot.features import describe, match_features
    from delock.backends.lerobot.families import get_family
    from delock.backends.lerobot.memory import check_fits, estimate_for
    from delock.params import param_table

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    recipe = check_recipe(get_recipe(cfg.recipe))
    family = get_family(cfg.backend)
    device = resolve_device(cfg.device)
    main = PartialState().is_main_process
    say = print if main else (lambda *_: None)  # one log, not one per process
    # Everything that can be checked without weights is checked first: features, prompts, memory.
    meta = open_metadata(cfg.dataset)
    config = load_config(cfg.backend, cfg.policy_path)
    match = match_features(config, meta.features, cfg.rename_map)
    config.input_features, config.output_features = match.input_features, match.output_features
    if family.memory_options:
        config.dtype = resolve_dtype(family, cfg.dtype)
        config.gradient_checkpointing = resolve_checkpointing(family, cfg.gradient_checkpointing)
    negatives = _negatives(dataset_tasks(meta), cfg.train_prompt)
    say(f"features of {cfg.dataset} → {cfg.policy_path}:\n{describe(match)}")
    train_cfg = cfg.train_config(anchored=recipe.vision == "anchored")
    estimate = estimate_for(cfg, config, recipe)
    say(estimate.table())
    if cfg.memory_check:
        check_fits(estimate, device)

    policy = get_backend(cfg.backend).load_base(cfg.policy_path, device, config=config)
    dataset = open_dataset(cfg.dataset, policy.config.chunk_size, meta.fps)  # the metadata read above
    pre, post = load_processors(policy, cfg.policy_path, meta.stats, cfg.tokenizer, match.rename_map)
    data = LeRobotBatches(dataset, pre, num_workers=cfg.num_workers, fill_task=cfg.train_prompt,
                          pin_memory=device.type == "cuda")
    run_dir = Path(cfg.out)
    bf16 = policy.config.dtype == "bfloat16" if family.memory_options else False
    policy, anchor = train_recipe(recipe, policy, family.groups, data, train_cfg, run_dir,
                                  anchor_projector=cfg.anchor_projector, loss_fn=lerobot_loss, progress=False,
                                  cpu=device.type == "cpu", find_unused_parameters=True,
                                  autocast_dtype=torch.bfloat16 if bf16 else None,
                                  on_prepared=lambda model, anchor: say(param_table(model, family.groups, anchor)[0]))
    if not main:
        return run_dir
    policy.eval()
    if recipe.adapter == "lora":
        save_tensors(run_dir / "adapters.safetensors", trained_state_dict(policy))
    meta_out = {"schema": SCHEMA_VERSION, "backend": cfg.backend, "kind": "posttrain", "suite": None,
                "policy_path": str(cfg.policy_path), "dataset": str(cfg.dataset),
                "recipe": recipe.name, "trained_prompts": negatives, "negative_prompts": negatives,
                "cpg": recipe.cpg, "cameras": match.cameras, "rename_map": match.rename_map,
                "padded_cameras": list(match.padded_cameras),
                "lora_groups": {"vlm": [family.vlm_lora, 16, 16.0], "action_expert": [family.expert_lora, 32, 32.0]},
                "vision": list(family.vision) + (list(family.projector) if cfg.anchor_projector else []),
                "memory_estimate": estimate.as_dict(),
                "train": dataclasses.asdict(train_cfg), "config": {k: str(v) for k, v in dataclasses.asdict(cfg).items()}}
    if len(negatives) == 1:
        meta_out["trained_prompt"] = negatives[0]
    suite = suite_meta(dataset.root)  # the embedded suite's task and action space, for `delock eval`
    if suite.get("task"):
        meta_out.update(suite=suite["suite"], task=suite["task"], action_repr=suite["action_repr"])
    if anchor is not None:
        meta_out["vision_drift"] = anchor.stats()["total"]
    record = RunRecord.from_json(meta_out)
    get_backend(cfg.backend).export(policy, run_dir / "model", record, preprocessor=pre, postprocessor=post,
                                    tokenizer=cfg.tokenizer)
    write_record(run_dir, record)  # last: a run with a record is complete
    print(f"saved {run_dir / 'model'}")
    return run_dir
