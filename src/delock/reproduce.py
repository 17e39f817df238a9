"""`delock reproduce`: post-train every recipe on every task, evaluate, write the tables.

The run is a list of independent (recipe, task, seed) jobs. Each job post-trains, picks its
inference hyperparameters on validation seeds (w for CPG recipes, α for RETAIN), evaluates
on test seeds and writes jobs/<task>-<recipe>-s<seed>.json atomically; a job whose file
exists is skipped, so an interrupted run resumes and shards (`--shard i/n`) on several
machines merge by copying their jobs/ folders together and running `--report-only`.

Recipes that differ only at inference train the same model (delock / delock_no_cpg: CPG on or
off; sft / retain: merged afterwards or not), and a λ-sweep run at the chosen λ is the
delock training of seed 0. Each such training runs once, into trainings/<name>/; every job
copies it to runs/<job>/ with its own metadata, so each job is still one self-contained run.
Sharding and the worker pool split the run by training, so no two workers train the same one.

Before the main jobs, λ is chosen on validation seeds (delock_no_cpg on `lam_tasks` for each λ of
`lam_sweep`, extended past an edge the choice lands on; every shard computes the same sweep,
deterministically).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

from delock.checkpoint import atomic_write_bytes, atomic_write_json, read_json
from delock.run import RunRecord, checkpoint_record, has_record, read_record, record_invocation, write_record
from delock.suites.registry import DEFAULT_SUITE, get_suite

ALL_TASKS = ("T1", "T2", "T3", "T4", "T5", "T6", "T7", "T8")
ALL_RECIPES = ("sft", "no_vis_anchor", "frozen_vis", "delock_no_cpg", "delock", "retain",
               "generalist_reference", "spatial_forcing")
QUICK_TASKS = ("T2", "T6")
QUICK_RECIPES = ("sft", "delock_no_cpg", "delock")


@dataclass(frozen=True)
class ReproduceConfig:
    """Post-train every recipe on every task of the embedded suite, evaluate, write tables and figures."""

    quick: bool = False            # a reduced run (2 tasks, 3 recipes, fewer steps and trials), labelled as such
    tasks: tuple[str, ...] = ()    # default: all eight (quick: T2, T6)
    recipes: tuple[str, ...] = ()  # default: all (quick: sft, delock_no_cpg, delock)
    seeds: int = 1
    trials: int | None = None      # test trials per condition (default 20; quick 10)
    val_trials: int | None = None  # validation trials per condition for w / α (default 20; quick 6)
    steps: int | None = None       # post-training steps (default: the set-up's budget, `posttrain.posttrain_budget`; quick 300)
    lr: float | None = None        # post-training learning rate, every recipe (default: the set-up's budget)
    demos: int = 100
    lam: float | None = None       # vision-anchor λ (default: posttrain.DEFAULT_LAMBDA)
    guidance_scales: tuple[float, ...] = (1.0, 1.25, 1.5, 2.0, 3.0)
    # λ is chosen on validation seeds before the main jobs: delock_no_cpg on these tasks per λ
    lam_sweep: tuple[float, ...] = (1e-6, 1e-4, 1e-2, 1.0)
    lam_tasks: tuple[str, ...] = ("T2", "T6", "T7")
    workers: int = 2               # parallel job processes (one torch thread each)
    shard: str = "0/1"             # i/n: run every n-th job from the i-th (split a run across machines)
    out: Path | None = None        # default: results/<date>[-quick]
    base: Path | None = None       # default: the shipped generalist
    report_only: bool = False
    analysis: bool = True          # attention (T3), counterfactual (T7), lock-in meter, probes (tabletop only)
    suite: str = DEFAULT_SUITE     # tabletop or libero (LIBERO: T1, T2, T5, T6; needs --base)
    sim_workers: int = 1           # simulator processes per job (LIBERO only; jobs already run in parallel)
    # the suite's set-up every demo and evaluation is in (None: the suite's benchmark set-up, for the tabletop
    # suite "deployment", benchmark v2; "default": the set-up the generalist was pre-trained in, benchmark v1)
    setup: str | None = None

    def resolved(self) -> "ReproduceConfig":
        from delock.posttrain import DEFAULT_LAMBDA, GENERALIST, check_base, check_budget_overrides, posttrain_budget

        q = self.quick
        check_budget_overrides(self.steps, self.lr)
        if self.setup is None:  # resolved first: another suite's path below resolves through the tabletop's
            return dataclasses.replace(self, setup=get_suite(self.suite).benchmark_setup or "default").resolved()
        if self.suite != DEFAULT_SUITE:
            return self._resolved_other_suite(check_base)
        return dataclasses.replace(
            self,
            tasks=self.tasks or (QUICK_TASKS if q else ALL_TASKS),
            recipes=self.recipes or (QUICK_RECIPES if q else ALL_RECIPES),
            trials=self.trials or (10 if q else 20),
            val_trials=self.val_trials or (6 if q else 20),
            steps=(300 if q else posttrain_budget(self.setup).steps) if self.steps is None else self.steps,
            lr=posttrain_budget(self.setup).lr if self.lr is None else self.lr,
            lam=DEFAULT_LAMBDA if self.lam is None else self.lam,
            lam_sweep=() if q or self.lam is not None else self.lam_sweep,
            guidance_scales=(1.0, 2.0) if q and self.guidance_scales == ReproduceConfig.guidance_scales else self.guidance_scales,
            out=self.out or Path("results") / (time.strftime("%Y-%m-%d") + self._setup_suffix() + ("-quick" if q else "")),
            base=self.base or GENERALIST,
        )

    def _setup_suffix(self) -> str:
        """The default run directory names a set-up other than the suite's benchmark set-up."""
        return "" if self.setup == (get_suite(self.suite).benchmark_setup or "default") else f"-{self.setup}"

    def _resolved_other_suite(self, check_base) -> "ReproduceConfig":
        """The same defaults on another suite's tasks; its generalist must be given (--base), and the
        analysis (tabletop tasks T3/T7 and probes) is skipped."""
        have = get_suite(self.suite).tasks()  # first: an unknown suite name is the clearer error
        check_base(self.suite, self.base)
        named_lam = self.lam_tasks if self.lam_tasks != ReproduceConfig.lam_tasks else ()
        for t in (*self.tasks, *named_lam):
            if t not in have:
                raise ValueError(f"task {t!r} is not in the {self.suite} suite ({list(have)})")
        lam_tasks = tuple(t for t in self.lam_tasks if t in have)
        # QUICK_TASKS (T2, T6) exist in every suite; the full run is every task of the suite.
        resolved = dataclasses.replace(self, suite=DEFAULT_SUITE, tasks=self.tasks or (() if self.quick else have),
                                       lam_tasks=lam_tasks, base=self.base).resolved()
        return dataclasses.replace(resolved, suite=self.suite, analysis=False,
                                   out=self.out or Path("results") / (time.strftime("%Y-%m-%d") + f"-{self.suite}"
                                                                     + ("-quick" if self.quick else "")))

    def shard_index(self) -> tuple[int, int]:
        try:
            i, n = (int(x) for x in self.shard.split("/"))
        except ValueError:
            raise ValueError(f"shard must look like i/n, got {self.shard!r}") from None
        if not (n >= 1 and 0 <= i < n):
            raise ValueError(f"shard {self.shard!r}: need 0 <= i < n")
        return i, n


@dataclass(frozen=True)
class Job:
    recipe: str
    task: str
    seed: int
    lam: float | None = None   # set for λ-sweep jobs (validation only); None = the run's chosen λ

    @property
    def name(self) -> str:
        lam = "" if self.lam is None else f"-lam{self.lam:g}"
        return f"{self.task}-{self.recipe}{lam}-s{self.seed}"

    @property
    def path(self) -> str:
        return f"lam_sweep/{self.name}.json" if self.lam is not None else f"{self.name}.json"


def training_name(job: Job, cfg: ReproduceConfig) -> str:
    """The training a job evaluates; jobs with the same name share one trained model."""
    from delock.recipes import get_recipe

    recipe = get_recipe(job.recipe)
    lam = "" if recipe.vision != "anchored" else f"-lam{(cfg.lam if job.lam is None else job.lam):g}"
    return f"{job.task}-{recipe.training}{lam}-s{job.seed}"


def training_groups(jobs: list[Job], cfg: ReproduceConfig) -> list[list[Job]]:
    """The jobs grouped by shared training, in first-appearance order."""
    groups: dict[str, list[Job]] = {}
    for job in jobs:
        groups.setdefault(training_name(job, cfg), []).append(job)
    return list(groups.values())


def jobs_for(cfg: ReproduceConfig) -> list[Job]:
    """This shard's jobs (needs the run's λ: the sharing of trainings depends on it). Shards split
    the trainings, so a shared training is never repeated on two machines."""
    jobs = [Job(r, t, s) for s in range(cfg.seeds) for t in cfg.tasks for r in cfg.recipes]
    i, n = cfg.shard_index()
    return [job for group in training_groups(jobs, cfg)[i::n] for job in group]


def run_job(job: Job, cfg: ReproduceConfig) -> dict:
    """One benchmark job, in a worker process: data → train → select → evaluate → record."""
    import torch

    from delock.evaluate import EvalConfig, evaluate_policy
    from delock.posttrain import load_policy
    from delock.recipes import get_recipe
    from delock.selection import select, success_rate

    torch.set_num_threads(1)
    t0 = time.time()
    recipe = get_recipe(job.recipe)
    base = load_policy(cfg.base)
    train_dir, shared, lam = train_job(job, cfg, recipe, base)
    run_dir = Path(cfg.out) / "runs" / job.name
    policy, record = copy_run(train_dir, run_dir, job)
    t_train = time.time() - t0
    common = {"job": dataclasses.asdict(job), "training": train_dir.name, "shared_training": shared,
              "vision_drift": record.get("vision_drift")}
    if job.lam is not None:  # a λ-sweep job: validation seeds only, every condition
        res = evaluate_policy(policy, record, EvalConfig(trials=cfg.val_trials, split="validation"))
        return write_job(cfg, job, {**common, "validation": success_rate(res), "total_seconds": round(time.time() - t0, 1),
                                    "conditions": [r.to_dict(with_trials=False) for r in res]})
    selection = select(recipe, policy, base, record, cfg.guidance_scales, cfg.val_trials)
    policy = apply_selection(run_dir, policy, base, record, selection)
    results = evaluate_policy(policy, record, EvalConfig(trials=cfg.trials, split="test"), selection.guidance_scale)
    return write_job(cfg, job, {**common, "selection": selection.to_json(), "train_seconds": round(t_train, 1),
                                "total_seconds": round(time.time() - t0, 1), "steps": cfg.steps, "lam": lam,
                                "final_loss": _final_loss(run_dir), "conditions": [r.to_dict() for r in results]})


def train_job(job: Job, cfg: ReproduceConfig, recipe, base) -> tuple[Path, bool, float]:
    """The job's training in trainings/<name>/: trained here, or reused when another job of the same
    training finished it (or resumed from its checkpoint when one was interrupted). Returns the
    directory, whether it was shared, and the anchor λ it trained with."""
    from delock.backends.tiny.generalist import GENERALIST
    from delock.posttrain import post_train, suite_config_for, task_datasets
    from delock.suites.spec import TASKS
    from delock.train import TrainConfig

    train_dir = Path(cfg.out) / "trainings" / training_name(job, cfg)
    lam = (cfg.lam if job.lam is None else job.lam) if recipe.vision == "anchored" else 0.0
    train_cfg = TrainConfig(steps=cfg.steps, batch_size=32, lr=cfg.lr, seed=job.seed,
                            warmup_steps=min(100, cfg.steps // 10), anchor_lambda=lam)
    shared = has_record(train_dir)  # post_train writes the record last: the training is complete
    if not shared:
        base_record = checkpoint_record(cfg.base)
        # the suite's config from the base (checks the base was pre-trained on this suite)
        suite = suite_config_for(cfg.suite, base, base_record, cfg.base, cfg.sim_workers, cfg.setup)
        spec = TASKS[job.task]
        # Demo data depends on the training seed too, so seeds differ in data and in optimization.
        datasets = task_datasets(recipe, job.task, cfg.demos, 1000 * job.seed, suite)
        meta = {"task": job.task, "trained_prompt": spec.train_prompt, "negative_prompts": [spec.train_prompt],
                "base": "generalist" if Path(cfg.base) == GENERALIST else str(cfg.base), "demos": cfg.demos,
                "data_seed": 1000 * job.seed, "suite": cfg.suite, "setup": setup_record(cfg)}
        post_train(recipe, base, datasets, train_cfg, train_dir, meta, base_record.action_repr, progress=False)
    return train_dir, shared, lam


def copy_run(train_dir: Path, run_dir: Path, job: Job):
    """runs/<job>/: the shared training's logs and adapters, and its model under this job's record."""
    from delock.posttrain import load_policy

    policy = load_policy(train_dir / "model")
    record = read_record(train_dir).replace(recipe=job.recipe)
    shutil.copytree(train_dir, run_dir, ignore=shutil.ignore_patterns("checkpoint", "model", "metadata.json"),
                    dirs_exist_ok=True)
    policy.save_pretrained(run_dir / "model", metadata=record.to_json())
    write_record(run_dir, record)
    return policy, record


def apply_selection(run_dir: Path, policy, base, record: RunRecord, selection):
    """Write the choices into the run (so `delock eval` / `delock serve` use them by default): the
    chosen w in its record; for RETAIN the fine-tune kept as model_finetuned/ and model/ replaced by
    the merge at the chosen α. Returns the policy the test seeds evaluate."""
    from delock.selection import merged

    if selection.alpha is not None:
        policy.save_pretrained(run_dir / "model_finetuned", metadata=record.to_json())
        policy = merged(policy, base, selection.alpha)
        policy.save_pretrained(run_dir / "model", metadata=record.replace(retain_alpha=selection.alpha).to_json())
    write_record(run_dir, record.replace(guidance_scale=selection.guidance_scale, retain_alpha=selection.alpha))
    return policy


def write_job(cfg: ReproduceConfig, job: Job, report: dict) -> dict:
    """jobs/<name>.json, atomically (a finished job is skipped on resume)."""
    atomic_write_json(Path(cfg.out) / "jobs" / job.path, report)
    return report


def _run_group(jobs: list[Job], cfg: ReproduceConfig) -> list[dict]:
    """The jobs of one shared training, in order (the first trains, the others reuse it)."""
    return [run_job(job, cfg) for job in jobs]


def _final_loss(run_dir: Path) -> float | None:
    from delock.train import read_metrics

    rows = read_metrics(run_dir)
    return rows[-1]["loss"] if rows else None


def base_results(cfg: ReproduceConfig) -> dict:
    """The generalist itself (no post-training) on every task: the reference row."""
    import torch

    from delock.evaluate import EvalConfig, evaluate_all_tasks
    from delock.posttrain import load_policy

    path = Path(cfg.out) / "jobs" / "generalist.json"
    done = read_json(path)["conditions"] if path.exists() else []
    # A run widened to more tasks evaluates only the tasks its earlier invocations did not.
    missing = [t for t in cfg.tasks if t not in {c["task"] for c in done}]
    if not missing:
        return read_json(path)
    torch.set_num_threads(1)
    action_repr = checkpoint_record(cfg.base).action_repr
    results = evaluate_all_tasks(load_policy(cfg.base), action_repr, EvalConfig(trials=cfg.trials, split="test"),
                                 tasks=missing, suite=cfg.suite, setup=cfg.setup)
    out = {"job": {"recipe": "pretrained", "task": "all", "seed": 0},
           "conditions": done + [r.to_dict() for r in results]}
    atomic_write_json(path, out)
    return out


def choose_lambda(out: Path, cfg: ReproduceConfig, grid: tuple[float, ...] | None = None) -> float:
    """λ with the best mean validation success over the sweep tasks (ties: the smaller λ), over
    `grid` (default: the configured sweep; the run passes it extended past an edge)."""
    from delock.selection import choose

    grid = tuple(cfg.lam_sweep) if grid is None else grid
    scores = {}
    for lam in grid:
        rows = [read_json(Path(out) / "jobs" / Job("delock_no_cpg", t, 0, lam).path) for t in cfg.lam_tasks]
        scores[lam] = sum(r["validation"] for r in rows) / len(rows)
    chosen = choose(scores, prefer=min(grid))
    atomic_write_json(Path(out) / "lam_sweep.json", {"scores": {f"{k:g}": v for k, v in scores.items()},
                                                      "tasks": list(cfg.lam_tasks), "chosen": chosen})
    return chosen


def sweep_lambda(out: Path, cfg: ReproduceConfig) -> float:
    """The λ sweep, extended past whichever edge its choice lands on (`selection.LAMBDA_EXTENSION`)
    until the choice lies inside; deterministic, so every shard extends it alike."""
    from delock.selection import LAMBDA_EXTENSION, past_the_edge

    grid, added = tuple(cfg.lam_sweep), 0
    while True:
        _run_jobs([Job("delock_no_cpg", t, 0, lam) for t in cfg.lam_tasks for lam in grid], cfg, out, "λ sweep")
        chosen = choose_lambda(out, cfg, grid)
        nxt = past_the_edge(grid, chosen, LAMBDA_EXTENSION, added)
        if nxt is None:
            return chosen
        print(f"λ = {chosen:g} is at the edge of {', '.join(f'{x:g}' for x in grid)}: trying {nxt:g}")
        grid, added = grid + (nxt,), added + 1


def _run_jobs(jobs: list[Job], cfg: ReproduceConfig, out: Path, desc: str) -> None:
    from tqdm.auto import tqdm

    todo = [j for j in jobs if not (out / "jobs" / j.path).exists()]
    groups = training_groups(todo, cfg)
    print(f"{desc}: {len(todo)} jobs to run ({len(jobs) - len(todo)} already done), {len(groups)} trainings, "
          f"with {cfg.workers} workers")
    bar = tqdm(total=len(todo), desc=desc, unit="job", dynamic_ncols=True)
    if cfg.workers <= 1:
        for group in groups:
            _run_group(group, cfg)
            bar.update(len(group))
    else:
        # one torch thread per worker: on a small machine more threads only contend
        with ProcessPoolExecutor(max_workers=cfg.workers) as pool:
            futures = {pool.submit(_run_group, group, cfg): group for group in groups}
            for fut in as_completed(futures):
                fut.result()
                bar.set_postfix(last=futures[fut][-1].name)
                bar.update(len(futures[fut]))
    bar.close()


def setup_record(cfg: ReproduceConfig):
    """What the run's records store of its set-up (None: the suite's default)."""
    suite = get_suite(cfg.suite)
    return suite.setup_record(suite.setup(cfg.setup))


def check_setup(out: Path, cfg: ReproduceConfig) -> None:
    """A run directory holds one set-up: resuming it in another is refused before any work."""
    path = out / "setup.json"
    mine = {"setup": cfg.setup, "record": setup_record(cfg)}
    if path.exists() and read_json(path) != json.loads(json.dumps(mine)):
        raise ValueError(f"{out} was run in set-up {read_json(path)['setup']!r}, not {cfg.setup!r}: "
                         "choose another --out")
    atomic_write_json(path, mine)


def check_budget(out: Path, cfg: ReproduceConfig) -> None:
    """A run directory holds one post-training budget: a resumed or sharded invocation with other
    steps, learning rate or demo count would mix trainings, so it is refused before any work."""
    path = out / "budget.json"
    mine = {"steps": cfg.steps, "lr": cfg.lr, "demos": cfg.demos}
    if path.exists() and (theirs := read_json(path)) != mine:
        raise ValueError(f"{out} post-trains with {theirs}, not {mine}: choose another --out")
    atomic_write_json(path, mine)


def run(cfg: ReproduceConfig) -> Path:
    from delock.recipes import get_recipe
    from delock.report import write_report

    cfg = cfg.resolved()
    out = Path(cfg.out)
    setup_record(cfg)  # an unknown set-up is named before anything is written
    (out / "jobs" / "lam_sweep").mkdir(parents=True, exist_ok=True)
    check_setup(out, cfg)
    check_budget(out, cfg)
    atomic_write_json(out / "config.json", {k: str(v) if isinstance(v, Path) else v
                                            for k, v in dataclasses.asdict(cfg).items()})
    record_invocation(out, shard=cfg.shard, report_only=cfg.report_only)  # the commit each invocation ran at
    t0 = time.time()
    if not cfg.report_only:
        if cfg.shard_index()[0] == 0:
            base_results(cfg)
        if cfg.lam_sweep and any(get_recipe(r).vision == "anchored" for r in cfg.recipes):
            sweep_lambda(out, cfg)
    if (out / "lam_sweep.json").exists():
        cfg = dataclasses.replace(cfg, lam=read_json(out / "lam_sweep.json")["chosen"])
        print(f"λ chosen on validation seeds: {cfg.lam:g}")
    if not cfg.report_only:
        _run_jobs(jobs_for(cfg), cfg, out, "reproduce")
    # a report-only invocation ran no jobs: its wall time is not the run's, so the header leaves it out
    tables = write_report(out, cfg, wall_seconds=None if cfg.report_only else time.time() - t0)
    if cfg.analysis:
        from delock.analysis.results import write_analysis

        analysis = write_analysis(out, cfg)
        corr = analysis["meter"]["correlation"]
        tables += ("\n" + analysis["probes_markdown"]
                   + f"\n\nLock-in meter vs test success over {corr['n']} (recipe, task, novel prompt) points: "
                   f"Pearson {corr['pearson']:.2f}, Spearman {corr['spearman']:.2f} (analysis_meter_vs_success.png)\n")
        atomic_write_bytes(out / "tables.md", tables.encode())
    print(tables)
    return out
