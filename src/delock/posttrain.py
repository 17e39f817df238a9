"""Post-train the generalist on one task with one recipe: `delock posttrain`.

A run directory holds:
    model/            the post-trained policy as a plain tiny-VLA checkpoint (LoRA merged in)
    adapters.safetensors   LoRA recipes: the adapters alone (base = metadata["base"])
    metadata.json     recipe, task, trained prompt (= CPG's τ⁻), action representation, configs
    metrics.jsonl, checkpoint/, param_groups.txt, loss.png   (from the trainer)
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import torch

from delock.backends.tiny import TinyVLA
from delock.backends.tiny.backend import TINY
from delock.backends.tiny.generalist import GENERALIST, shipped_generalist
from delock.batches import DatasetBatches
from delock.checkpoint import CheckpointError, save_tensors
from delock.lora import lora_state_dict, merged_state_dict
from delock.params import ParamGroups
from delock.recipes import Recipe, get_recipe, prepare
from delock.run import SCHEMA_VERSION, RunRecord, checkpoint_record, write_record
from delock.suites.registry import DEFAULT_SUITE, get_suite, suite_of
from delock.train import TrainConfig, plot_loss_curve, train

# Post-training defaults: the benchmark's heavy post-training (lr near the pre-training one,
# many epochs over 100 demos). From experiments/calibrate_posttrain.py: lock-in is complete from 250 steps;
# SFT reaches >= 90% on the trained prompt only on T6 (T2 80-85%, T7 55-70%; docs/history.md, v1's "Calibrating the step count").
POSTTRAIN_STEPS = 1000
POSTTRAIN_LR = 1e-3


@dataclass(frozen=True)
class PosttrainBudget:
    """The post-training budget every recipe gets in one set-up (steps and learning rate), chosen
    once on validation seeds with plain SFT before any recipe is compared (`where`: the study)."""

    steps: int
    lr: float
    where: str

    def __post_init__(self) -> None:
        if not (isinstance(self.steps, int) and self.steps > 0 and self.lr > 0):
            raise ValueError(f"a budget needs steps > 0 and lr > 0, got {self.steps!r}, {self.lr!r}")


# set-up name -> budget; a set-up not listed gets the default set-up's
POSTTRAIN_BUDGETS: dict[str, PosttrainBudget] = {
    "default": PosttrainBudget(POSTTRAIN_STEPS, POSTTRAIN_LR, "docs/history.md, \"Calibrating the step count\""),
    # chosen with plain SFT on v7 (docs/results/budget-v7-val/), met on v8 in the milder deployment
    "deployment": PosttrainBudget(2000, 3e-4, "docs/model_card.md, \"Benchmark v2's calibration on v8\""),
}


def check_budget_overrides(steps: int | None, lr: float | None) -> None:
    """Given steps and lr (None: the set-up's budget) must be a budget: 0 is not "the default"."""
    if steps is not None and not (isinstance(steps, int) and steps > 0):
        raise ValueError(f"steps must be a positive int (or None: the set-up's budget), got {steps!r}")
    if lr is not None and not lr > 0:
        raise ValueError(f"lr must be > 0 (or None: the set-up's budget), got {lr!r}")


def posttrain_budget(setup: str | Mapping | None) -> PosttrainBudget:
    """The budget of a set-up by name, or of a stored or candidate set-up (a mapping) by its
    "name" (None: the suite's default); an unlisted one gets the default's."""
    name = setup.get("name") if isinstance(setup, Mapping) else setup
    return POSTTRAIN_BUDGETS.get(name or "default", POSTTRAIN_BUDGETS["default"])


# The vision anchor's λ that the benchmark chose on validation seeds for the shipped generalist at
# the suite's sampler (`delock reproduce`'s λ sweep, delock_no_cpg on T2/T6/T7: 0.78 for 0.01 vs
# 0.77 for 1, docs/results.md "Generalist v6 with the suite's sampler"); `delock reproduce --quick`
# skips the sweep and uses it too.
DEFAULT_LAMBDA = 1e-2


@dataclass(frozen=True)
class PosttrainConfig:
    """Post-train a generalist on one lock-in task."""

    task: str = "T6"
    recipe: str = "delock"
    suite: str = DEFAULT_SUITE     # tabletop or libero (LIBERO needs --base: no LIBERO generalist is shipped)
    base: Path = GENERALIST
    out: Path | None = None        # default: runs/<task>-<recipe>-s<seed>
    demos: int = 100
    data_seed: int = 0
    steps: int | None = None       # None: the set-up's budget (`posttrain_budget`; default set-up 1,000)
    lr: float | None = None        # None: the set-up's budget (default set-up 1e-3, near pre-training's)
    batch_size: int = 32
    lam: float = DEFAULT_LAMBDA    # vision-anchor λ (anchored recipes only): reproduce's validation pick (docs/results.md)
    anchor_mode: str = "coupled"
    seed: int = 0
    threads: int = 1
    resume: bool = True
    sim_workers: int = 2           # simulator processes (LIBERO only)
    setup: str | None = None       # the suite's set-up the demos come from (None: its default; docs/suite.md "Set-ups")

    def __post_init__(self) -> None:
        check_budget_overrides(self.steps, self.lr)

    def run_dir(self) -> Path:
        return self.out or Path("runs") / f"{self.task}-{self.recipe}-s{self.seed}"


def load_policy(path: str | Path) -> TinyVLA:
    """A tiny-VLA checkpoint (a run's model/, or a model directory) through the tiny backend."""
    return TINY.load_base(path)


def task_datasets(recipe: Recipe, task: str, demos: int, seed: int, suite_config) -> list:
    """The post-training data: the trained prompt only, or (reference) every condition of the scene.
    The suite config's type picks the suite's generator (tabletop or LIBERO)."""
    from delock.suites.spec import TASKS

    suite = suite_of(suite_config)
    if not recipe.broad_data:
        return [suite.generate_demos(task, demos, seed, suite_config)]
    return [suite.generate_demos(task, demos, seed + 1000 * i, suite_config, condition=c)
            for i, c in enumerate(TASKS[task].conditions())]


def check_base(suite: str, base_path: Path | None) -> None:
    """Only the tabletop suite has a shipped generalist; other suites need one passed as --base."""
    get_suite(suite)
    shipped = shipped_generalist(suite)
    if (base_path is None or Path(base_path) == GENERALIST) and shipped != GENERALIST:
        raise ValueError(f"no {suite} generalist is shipped (the bundled one is the tabletop suite's): "
                         f"pre-train one with `delock pretrain --suite {suite}` and pass its model/ as --base")


def suite_config_for(suite: str, base: TinyVLA, base_record: RunRecord, base_path: Path, sim_workers: int = 2,
                     setup: str | None = None):
    """The suite config a post-training run of `base` uses (in the named set-up; None: the
    suite's default); a clear error if the base is not of that suite."""
    if base_record.suite != suite:
        raise ValueError(f"the base {base_path} was pre-trained on the {base_record.suite} suite, not {suite}")
    owner = get_suite(suite)
    return owner.config(image_size=base.cfg.image_size, action_repr=base_record.action_repr,
                        sim_workers=sim_workers, setup=owner.setup(setup))


def train_recipe(recipe: Recipe, model, groups: ParamGroups, data, train_cfg: TrainConfig, run_dir: Path,
                 anchor_projector: bool = False, loss_for=None, on_prepared=None, **train_kwargs):
    """The post-training of every backend: set `model` up as the recipe says (`recipes.prepare` on
    the backend's `ParamGroups`) and train it (`train.train`); returns (model, anchor).

    LoRA adapters and heads (e.g. Spatial Forcing's projector) draw their init from torch's global
    RNG: it is seeded from the run, so a job's result does not depend on which worker ran it or
    what ran there before. `loss_for(model)` -> (loss_fn, extra parameters) builds a recipe's own
    loss on the prepared model; `on_prepared(model, anchor)` sees the set-up before training.
    """
    torch.manual_seed(train_cfg.seed)
    model, anchor = prepare(recipe, model, groups, anchor_projector)
    if on_prepared is not None:
        on_prepared(model, anchor)
    if loss_for is not None:
        loss_fn, extra = loss_for(model)
        train_kwargs |= {"loss_fn": loss_fn, "extra_parameters": list(extra) or None}
    model = train(model, data, train_cfg, run_dir, anchor=anchor, param_groups=groups, **train_kwargs)
    return model, anchor


def _spatial_forcing(model):
    from delock.spatial_forcing import SpatialForcingLoss

    sf = SpatialForcingLoss.for_model(model)
    return sf, sf.projector.parameters()


def post_train(recipe: Recipe, base: TinyVLA, datasets: list, train_cfg: TrainConfig, run_dir: Path,
               metadata: dict, action_repr: str, progress: bool = True) -> TinyVLA:
    """Train a copy of `base` as `recipe` says and save the run; returns the merged policy."""
    run_dir = Path(run_dir)
    data = DatasetBatches(datasets, action_repr=action_repr, horizon=base.horizon)
    model, anchor = train_recipe(recipe, copy.deepcopy(base), TINY.param_groups(base), data, train_cfg, run_dir,
                                 progress=progress, loss_for=_spatial_forcing if recipe.spatial_forcing else None)
    policy = TinyVLA(base.cfg)
    if recipe.adapter == "lora":
        save_tensors(run_dir / "adapters.safetensors", lora_state_dict(model))
        policy.load_state_dict(merged_state_dict(model))
    else:
        policy.load_state_dict(model.state_dict())
    meta = {**metadata, "recipe": recipe.name, "train": dataclasses.asdict(train_cfg), "action_repr": action_repr}
    if anchor is not None:
        meta["vision_drift"] = anchor.stats()["total"]
    record = RunRecord.from_json({**meta, "schema": SCHEMA_VERSION, "backend": TINY.name, "kind": "posttrain"})
    TINY.export(policy, run_dir / "model", record)
    write_record(run_dir, record)
    plot_loss_curve(run_dir)
    return policy


def run(cfg: PosttrainConfig) -> Path:
    from delock.suites.spec import TASKS

    torch.set_num_threads(cfg.threads)
    tasks = get_suite(cfg.suite).tasks()
    if cfg.task not in tasks:
        raise ValueError(f"unknown task {cfg.task!r} for the {cfg.suite} suite; choose from {sorted(tasks)}")
    recipe = get_recipe(cfg.recipe)
    check_base(cfg.suite, cfg.base)
    if not (Path(cfg.base) / "config.json").exists():
        raise CheckpointError(f"no generalist checkpoint at {cfg.base}")
    base = load_policy(cfg.base)
    base_record = checkpoint_record(cfg.base)
    action_repr = base_record.action_repr
    suite_config = suite_config_for(cfg.suite, base, base_record, cfg.base, cfg.sim_workers, cfg.setup)
    spec = TASKS[cfg.task]
    budget = posttrain_budget(cfg.setup)
    steps, lr = budget.steps if cfg.steps is None else cfg.steps, budget.lr if cfg.lr is None else cfg.lr
    train_cfg = TrainConfig(steps=steps, batch_size=cfg.batch_size, lr=lr, seed=cfg.seed,
                            anchor_lambda=cfg.lam if recipe.vision == "anchored" else 0.0,
                            anchor_mode=cfg.anchor_mode, warmup_steps=min(100, steps // 10))
    datasets = task_datasets(recipe, cfg.task, cfg.demos, cfg.data_seed, suite_config)
    metadata = {"task": cfg.task, "trained_prompt": spec.train_prompt, "negative_prompts": [spec.train_prompt],
                "base": "generalist" if Path(cfg.base) == GENERALIST else str(cfg.base), "demos": cfg.demos, "data_seed": cfg.data_seed, "suite": cfg.suite,
                "setup": get_suite(cfg.suite).setup_record(get_suite(cfg.suite).setup(cfg.setup))}
    run_dir = cfg.run_dir()
    if not cfg.resume and run_dir.exists():
        raise FileExistsError(f"{run_dir} exists; pass --resume or choose --out")
    post_train(recipe, base, datasets, train_cfg, run_dir, metadata, action_repr)
    print(f"saved {run_dir / 'model'}")
    return run_dir
