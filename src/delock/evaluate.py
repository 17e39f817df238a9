"""Rollouts → success counts per (task, condition), with intervals and lock-in rates.

Every method sees the same scenes and the same flow noise: trial i of a split uses env seed
`split_offset + i`, and the noise of each chunk is drawn from (seed, step), so comparisons
between methods are paired. Validation and test seeds are disjoint from each other and from
the demo seeds, so hyperparameters (w, λ, α) picked on validation are reported on test.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from delock.backends.base import ChunkPolicy, as_sampler, chunk_policy
from delock.checkpoint import atomic_write_json
from delock.guidance import GuidanceConfig
from delock.policy import FlowVLA
from delock.run import LoadedRun, RunRecord, as_record, read_record
from delock.run import load_run as load_any_run
from delock.suites.registry import DEFAULT_SUITE, get_suite, suite_of

SPLIT_OFFSETS = {"validation": 500_000, "test": 900_000}
DEFAULT_SCALES = (1.0, 1.25, 1.5, 2.0, 3.0)

# (env, live rows) -> None: called once after reset and after every env step, to read the
# simulator's true state during a rollout (e.g. delock.suites.tabletop.failures.GraspWatch)
RolloutObserver = Callable[[Any, np.ndarray], None]


@dataclass(frozen=True)
class EvalConfig:
    trials: int = 20
    split: Literal["validation", "test"] = "test"
    execute_steps: int = 5        # actions of each 10-step chunk executed before replanning
    flow_steps: int = 10
    noise_seed: int = 0
    # The sampler's starting noise is noise_scale · N(0, I): 1 is pi0's sampling; 0 starts every
    # chunk's flow at the noise distribution's mean (deterministic given the observation).
    # None: the suite's own (`Suite.noise_scale`: 0 on the tabletop suite, pi0's 1 on LIBERO).
    noise_scale: float | None = None

    def __post_init__(self) -> None:
        if self.trials < 1:
            raise ValueError(f"trials must be >= 1, got {self.trials}")
        if self.split not in SPLIT_OFFSETS:
            raise ValueError(f"split must be one of {sorted(SPLIT_OFFSETS)}, got {self.split!r}")
        if self.execute_steps < 1 or self.flow_steps < 1:
            raise ValueError("execute_steps and flow_steps must be >= 1")
        if self.noise_scale is not None and (not math.isfinite(self.noise_scale) or self.noise_scale < 0):
            raise ValueError(f"noise_scale must be a finite number >= 0, got {self.noise_scale}")

    def noise_scale_for(self, suite: str) -> float:
        """The starting-noise scale this evaluation samples at on `suite`."""
        return self.noise_scale if self.noise_scale is not None else get_suite(suite).noise_scale

    def seeds(self) -> list[int]:
        return [SPLIT_OFFSETS[self.split] + i for i in range(self.trials)]


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval for a success rate k/n."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


@dataclass
class ConditionResult:
    task: str
    condition: str
    prompt: str
    successes: int
    trials: int
    locked_in: int
    acted_on: dict[str, int]
    guidance_scale: float
    per_trial: list[dict[str, Any]] = field(default_factory=list)

    @property
    def rate(self) -> float:
        return self.successes / self.trials

    @property
    def interval(self) -> tuple[float, float]:
        return wilson_interval(self.successes, self.trials)

    def summary(self) -> str:
        lo, hi = self.interval
        return f"{self.successes}/{self.trials} [{lo:.2f}, {hi:.2f}]"

    def to_dict(self, with_trials: bool = True) -> dict[str, Any]:
        d = asdict(self)
        d["rate"], d["interval"] = self.rate, list(self.interval)
        if not with_trials:
            d.pop("per_trial")
        return d


def model_policy(model: FlowVLA, guidance: GuidanceConfig, flow_steps: int = 10, noise_seed: int = 0,
                 noise_scale: float = 1.0) -> ChunkPolicy:
    """A chunk policy from a tiny-VLA model (`backends.base.chunk_policy` over its `TinySampler`)."""
    return chunk_policy(as_sampler(model), guidance, flow_steps, noise_seed, noise_scale)


@dataclass(frozen=True)
class Rollout:
    """What each episode of a batched rollout ended with."""

    success: np.ndarray                 # (n,) bool
    locked_in: np.ndarray               # (n,) bool
    acted_on: list[str | None]          # the env's label of what was grasped (or placed on), per episode
    steps: np.ndarray                   # (n,) int
    trajectories: list[list[list[float]]]


def roll_out(policy: ChunkPolicy, env, obs: dict, cfg: EvalConfig, keep_trajectories: bool = False,
             observer: RolloutObserver | None = None) -> Rollout:
    """Run every episode of a reset env to its end, replanning every `cfg.execute_steps` actions;
    `observer` sees the env after reset and after every step (rows still running marked live)."""
    prompts = list(env.prompts)
    n = len(prompts)
    done = np.zeros(n, dtype=bool)
    if observer is not None:
        observer(env, ~done)
    success = np.zeros(n, dtype=bool)
    locked = np.zeros(n, dtype=bool)
    acted_on: list[str | None] = [None] * n
    steps_taken = np.zeros(n, dtype=int)
    trajectories: list[list[list[float]]] = [[] for _ in range(n)]
    step = 0
    while not done.all():
        chunk = policy(obs, prompts, step)
        for k in range(min(cfg.execute_steps, chunk.shape[1])):
            obs, _, terminated, truncated, info = env.step(chunk[:, k])
            live = ~done
            if observer is not None:
                observer(env, live)
            if keep_trajectories:
                for i in np.flatnonzero(live):
                    trajectories[i].append([float(v) for v in chunk[i, k]])
            steps_taken[live] += 1
            ended = live & (np.asarray(terminated) | np.asarray(truncated))
            for i in np.flatnonzero(ended):
                success[i] = bool(info["is_success"][i])
                locked[i] = bool(info["locked_in"][i])
                acted_on[i] = info["acted_on"][i]
            done |= ended
            step += 1
            if done.all():
                break
    return Rollout(success, locked, acted_on, steps_taken, trajectories)


def run_condition(policy: ChunkPolicy, task: str, condition, suite_config, cfg: EvalConfig,
                  guidance_scale: float = 1.0, keep_trajectories: bool = False,
                  observer: RolloutObserver | None = None) -> ConditionResult:
    """Roll out `cfg.trials` episodes of one (task, condition) in one vectorized env; `observer`
    sees the env after reset and after every step (rows still running marked live)."""
    seeds = cfg.seeds()
    env = suite_of(suite_config).make_env(task, len(seeds), suite_config)  # the suite the config belongs to
    obs = env.reset(seeds, condition=condition)
    out = roll_out(policy, env, obs, cfg, keep_trajectories, observer)
    if hasattr(env, "close"):  # LIBERO: stop the simulator processes
        env.close()
    counts = Counter(a or "nothing" for a in out.acted_on)
    per_trial = [
        {"seed": s, "success": bool(out.success[i]), "locked_in": bool(out.locked_in[i]), "acted_on": out.acted_on[i],
         "steps": int(out.steps[i]), **({"actions": out.trajectories[i]} if keep_trajectories else {})}
        for i, s in enumerate(seeds)
    ]
    return ConditionResult(task=task, condition=condition.name, prompt=condition.prompt,
                           successes=int(out.success.sum()), trials=len(seeds), locked_in=int(out.locked_in.sum()),
                           acted_on=dict(counts), guidance_scale=guidance_scale, per_trial=per_trial)


# ---- a post-trained run ---------------------------------------------------------------------


def load_run(run_dir: str | Path) -> LoadedRun:
    """A run for evaluation: its sampler and record (`run.load_run`); a clear error when the run
    records no task of a suite (a LeRobot run trained on a dataset `delock data export-lerobot`
    did not write)."""
    record = read_record(run_dir)
    if record.task is None:  # checked before any weights load
        raise ValueError(f"{run_dir}: the run records no embedded-suite task: `delock eval` rolls out runs trained "
                         "on one task of a suite (a LeRobot run: on a `delock data export-lerobot` dataset of one task)")
    return load_any_run(run_dir, record=record)


def evaluate_policy(policy, record: RunRecord | Mapping[str, Any], cfg: EvalConfig, guidance_scale: float = 1.0,
                    conditions: Sequence[str] | None = None, interval: tuple[float, float] = (0.0, 1.0),
                    rescale: float = 0.0, keep_trajectories: bool = False) -> list[ConditionResult]:
    """Every condition of the run's task (or the named ones) at one guidance scale. `policy` is a
    backend's sampler (or a tiny-VLA model); `record` the run's record (or its metadata JSON)."""
    from delock.suites.spec import TASKS

    record = as_record(record)
    spec = TASKS[record.task]
    sampler = as_sampler(policy)
    guidance = GuidanceConfig(scale=guidance_scale, negative_prompts=record.negative_prompts, interval=interval,
                              rescale=rescale)
    act = chunk_policy(sampler, guidance, cfg.flow_steps, cfg.noise_seed, cfg.noise_scale_for(record.suite))
    owner = get_suite(record.suite)
    suite = owner.config(image_size=sampler.image_size, action_repr=record.action_repr, setup=owner.setup(record.setup))
    chosen = spec.conditions() if conditions is None else [spec.condition(c) for c in conditions]
    return [run_condition(act, spec.id, c, suite, cfg, guidance_scale, keep_trajectories) for c in chosen]


def novel_conditions(task: str) -> list[str]:
    from delock.suites.spec import TASKS

    return [c.name for c in TASKS[task].conditions() if c.is_novel]


@dataclass(frozen=True)
class EvalRunConfig:
    """Evaluate a post-trained run on the test seeds (in process, or against a `delock serve` server)."""

    run: Path | None = None               # the run directory (required unless --remote)
    trials: int = 20
    guidance_scale: float | None = None   # default: the run's recipe (1 for plain recipes; chosen on validation for CPG)
    split: str = "test"
    threads: int = 1
    remote: str | None = None             # ws://host:port of `delock serve`: the policy runs there, the suite here
    task: str | None = None               # with --remote: the task (default: the server checkpoint's)
    suite: str | None = None              # tabletop or libero (default: the run's recorded suite; --remote: tabletop)
    noise_scale: float | None = None      # the sampler's starting noise scale (None: the suite's; docs/model_card.md "Sampling from the noise's mean")
    setup: str | None = None              # evaluate in this set-up of the suite (None: the run's own; docs/suite.md "Set-ups")


def run(cfg: EvalRunConfig) -> dict:
    torch.set_num_threads(cfg.threads)
    if cfg.remote is not None:
        return run_remote(cfg)
    if cfg.run is None:
        raise ValueError("pass --run <run directory> (or --remote ws://host:port)")
    model, record = load_run(cfg.run)
    if cfg.suite is not None:
        record = record.replace(suite=cfg.suite)
    if cfg.setup is not None:
        suite = get_suite(record.suite)
        record = record.replace(setup=suite.setup_record(suite.setup(cfg.setup)))
    w = cfg.guidance_scale
    if w is None:
        w = float(record.get("guidance_scale", 1.0))
    results = evaluate_policy(model, record, EvalConfig(trials=cfg.trials, split=cfg.split, noise_scale=cfg.noise_scale), w)
    report = {"run": str(cfg.run), "guidance_scale": w, "split": cfg.split, "setup": record.setup,
              "conditions": [r.to_dict() for r in results]}
    where = "" if cfg.setup is None else f"_{cfg.setup}"
    atomic_write_json(Path(cfg.run) / f"eval_{cfg.split}_w{w:g}{where}.json", report)
    _print_results(record.task, results)
    return report


def run_remote(cfg: EvalRunConfig) -> dict:
    """The same evaluation with the policy behind a server (as OpenPI's LIBERO example runs).

    The server's w and τ⁻ apply (--guidance-scale overrides w per request); each request carries
    the seed and noise scale `model_policy` would use, so the result equals an in-process run of the
    same checkpoint.
    """
    from delock.serve.client import remote_policy
    from delock.suites.spec import TASKS

    suite = get_suite(cfg.suite or DEFAULT_SUITE)  # the suite runs here, whatever the server serves
    suite.check_available()
    noise_scale = EvalConfig(noise_scale=cfg.noise_scale).noise_scale_for(suite.name)  # sent with every request
    with remote_policy(cfg.remote, guidance_scale=cfg.guidance_scale, noise_scale=noise_scale) as policy:
        meta = policy.metadata
        task = cfg.task or meta.get("task")
        if task not in suite.tasks():
            raise ValueError(f"the server's checkpoint records no task of the {suite.name} suite ({task!r}); "
                             f"pass --task, one of {list(suite.tasks())}")
        w = policy.effective_guidance_scale
        suite_config = suite.config(image_size=meta["image_size"], action_repr=meta["action_repr"],
                                    setup=suite.setup(cfg.setup))
        eval_cfg = EvalConfig(trials=cfg.trials, split=cfg.split, noise_scale=noise_scale)
        results = [run_condition(policy, task, c, suite_config, eval_cfg, w) for c in TASKS[task].conditions()]
    report = {"remote": cfg.remote, "checkpoint": meta.get("checkpoint"), "suite": suite.name, "task": task,
              "guidance_scale": w,
              "negative_prompts": meta.get("negative_prompts"), "split": cfg.split, "setup": cfg.setup or "default",
              "conditions": [r.to_dict() for r in results]}
    atomic_write_json(Path(cfg.run or "runs/remote") / f"eval_remote_{task}_{cfg.split}_w{w:g}.json", report)
    _print_results(task, results)
    return report


def _print_results(task: str, results: Sequence[ConditionResult]) -> None:
    for r in results:
        locked = f"  locked in {r.locked_in}/{r.trials}" if r.condition.startswith("novel") else ""
        print(f"{task} {r.condition:<16} {r.summary():<22} acted on {r.acted_on}{locked}")


def evaluate_all_tasks(model, action_repr: str, cfg: EvalConfig, tasks: Sequence[str] | None = None,
                       suite: str = DEFAULT_SUITE, setup: str | None = None) -> list[ConditionResult]:
    """A model with no post-training (e.g. the generalist) on every condition of every task of a
    suite, in one of its set-ups (None: the default)."""
    from delock.suites.spec import TASKS

    owner = get_suite(suite)
    setup_record = owner.setup_record(owner.setup(setup))
    out: list[ConditionResult] = []
    for task in tasks or list(owner.tasks()):
        record = RunRecord(kind="generalist", task=task, negative_prompts=(TASKS[task].train_prompt,),
                           action_repr=action_repr, suite=suite, setup=setup_record)
        out += evaluate_policy(model, record, cfg)
    return out


@dataclass(frozen=True)
class QualityConfig:
    """The generalist's quality bar: success on every prompt of every task (no post-training)."""

    checkpoint: Path | None = None   # default: the shipped generalist
    trials: int = 50
    split: str = "test"
    bar: float = 0.85
    out: Path | None = None          # JSON report (default: print only)
    threads: int = 1
    noise_scale: float | None = None  # the sampler's starting noise scale (None: the suite's; docs/model_card.md "Sampling from the noise's mean")
    execute_steps: int = 5           # actions of each chunk executed before replanning (`EvalConfig`)
    setup: str | None = None         # a set-up of the suite (None: its default; docs/suite.md "Set-ups")


def quality(cfg: QualityConfig) -> list[ConditionResult]:
    from delock.backends.tiny.backend import TINY
    from delock.backends.tiny.generalist import GENERALIST
    from delock.run import checkpoint_record

    torch.set_num_threads(cfg.threads)
    path = Path(cfg.checkpoint or GENERALIST)
    model = TINY.load_base(path)
    eval_cfg = EvalConfig(trials=cfg.trials, split=cfg.split, noise_scale=cfg.noise_scale, execute_steps=cfg.execute_steps)
    record = checkpoint_record(path)
    suite = record.suite
    results = evaluate_all_tasks(model, record.action_repr, eval_cfg, suite=suite, setup=cfg.setup)
    print(f"| task | condition | prompt | success | 95% interval | meets {cfg.bar:.0%} |\n|---|---|---|---|---|---|")
    for r in results:
        lo, hi = r.interval
        print(f"| {r.task} | {r.condition} | {r.prompt} | {r.successes}/{r.trials} | [{lo:.2f}, {hi:.2f}] | "
              f"{'yes' if r.rate >= cfg.bar else 'no'} |")
    met = sum(r.rate >= cfg.bar for r in results)
    print(f"\n{met}/{len(results)} conditions at or above {cfg.bar:.0%}")
    if cfg.out:
        label = str(cfg.checkpoint) if cfg.checkpoint else "delock/assets/generalist (shipped)"
        atomic_write_json(Path(cfg.out), {"checkpoint": label, "trials": cfg.trials, "split": cfg.split,
                                          "noise_scale": eval_cfg.noise_scale_for(suite),
                                          "execute_steps": cfg.execute_steps, "setup": cfg.setup or "default",
                                          "conditions": [r.to_dict(with_trials=False) for r in results]})
    return results
