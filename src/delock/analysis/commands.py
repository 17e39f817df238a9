"""`delock analyze attention|replay|meter|results` and `delock probe`: configs and thin runners.

Every command takes `--checkpoint`: a post-training run directory or a model directory
(default: the shipped generalist). Results print as a short table and are written as JSON
beside the figure (or to `--out`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch

from delock.analysis.meter import METER_SEED_OFFSET
from delock.checkpoint import atomic_write_json


def _check_task(task: str) -> None:
    from delock.suites import TASKS

    if task and task not in TASKS:
        raise ValueError(f"unknown task {task!r}; known tasks: {sorted(TASKS)}")


def _first_novel(task: str) -> str:
    from delock.suites import TASKS

    names = [c.name for c in TASKS[task].conditions() if c.is_novel]
    if not names:
        raise ValueError(f"task {task} has no novel prompt to compare with")
    return names[0]


# ---- attention --------------------------------------------------------------------------------


@dataclass(frozen=True)
class AttentionConfig:
    """Prompt-token attention on image patches for two prompts of a task, and the mass on the instructed object."""

    checkpoint: Path | None = None        # run or model directory (default: the shipped generalist)
    compare: tuple[Path, ...] = ()        # further checkpoints, one figure row each
    task: str = "T3"
    condition_a: str = "in_distribution"
    condition_b: str = ""                 # default: the task's first novel condition
    scenes: int = 50                      # first frames the masses are averaged over
    show: int = 0                         # which of them the figure shows
    layers: tuple[int, ...] = ()          # prefix layers (default: all)
    camera: str = ""                      # default: third-person if the task gives it, else wrist
    seed: int = METER_SEED_OFFSET         # scene seeds are seed, seed + 1, ...
    # the set-up every row's scenes are in (docs/suite.md "Set-ups"; None: the first post-training
    # run's among the checkpoints, else the default), so the rows compare the same scenes
    setup: str | None = None
    out: Path = Path("analysis_attention.png")
    threads: int = 1

    def __post_init__(self) -> None:
        _check_task(self.task)
        if self.setup is not None:
            from delock.suites.tabletop.suite import TABLETOP

            TABLETOP.setup(self.setup)  # an unknown set-up is named before any model loads
        if self.scenes < 1 or not 0 <= self.show < self.scenes:
            raise ValueError(f"need scenes >= 1 and 0 <= show < scenes, got scenes={self.scenes}, show={self.show}")
        if self.camera not in ("", "third_person", "wrist"):
            raise ValueError(f"camera must be third_person or wrist, got {self.camera!r}")


def attention(cfg: AttentionConfig) -> dict:
    from delock.analysis.attention import attention_shift, plot_attention
    from delock.analysis.checkpoints import load_checkpoint
    from delock.suites import TASKS

    torch.set_num_threads(cfg.threads)
    spec = TASKS[cfg.task]
    conds = (spec.condition(cfg.condition_a), spec.condition(cfg.condition_b or _first_novel(cfg.task)))
    seeds = range(cfg.seed, cfg.seed + cfg.scenes)
    rows, report = [], []
    checkpoints = [load_checkpoint(path) for path in (cfg.checkpoint, *cfg.compare)]
    if cfg.setup is not None:
        from delock.suites.tabletop.suite import TABLETOP

        setup = TABLETOP.setup_record(TABLETOP.setup(cfg.setup))
    else:
        setup = next((ck.setup for ck in checkpoints if ck.task is not None), None)
    for ck in (ck.in_setup(setup) for ck in checkpoints):
        shift = attention_shift(ck.model, cfg.task, conds, seeds, ck.suite_config, cfg.camera or None,
                                cfg.layers or None)
        rows.append((ck.label, shift))
        report.append({"checkpoint": str(ck.path), "label": ck.label, **shift.summary()})
        s = report[-1]
        print(f"{ck.label}: own-object mass {s['own']:.3f} vs {s['other']:.3f} under the other prompt "
              f"(shift {s['shift']:+.3f}, chance {s['chance']:.3f}, {cfg.scenes} scenes)")
    Path(cfg.out).parent.mkdir(parents=True, exist_ok=True)
    plot_attention(rows, cfg.out, scene=cfg.show)
    atomic_write_json(Path(cfg.out).with_suffix(".json"), {"rows": report, "setup": setup})
    print(f"wrote {cfg.out}")
    return {"rows": report, "figure": str(cfg.out), "setup": setup}


# ---- counterfactual replay ------------------------------------------------------------------


@dataclass(frozen=True)
class ReplayConfig:
    """Roll out with CPG, then replay the same observations with other w (and without CPG) and plot the chunks."""

    checkpoint: Path | None = None
    task: str = "T7"
    condition: str = "novel_left"
    scale: float = 2.0                     # the w of the recorded rollout
    scales: tuple[float, ...] = (1.0,)     # other w to replay (1 = no CPG); the recorded w is added
    trials: int = 6
    show: int = 3                          # episodes in the figure
    split: str = "test"
    out: Path = Path("analysis_counterfactual.png")
    threads: int = 1

    def __post_init__(self) -> None:
        _check_task(self.task)
        if self.scale < 0 or any(w < 0 for w in self.scales):
            raise ValueError("guidance scales must be >= 0")
        if self.trials < 1 or self.show < 1:
            raise ValueError("trials and show must be >= 1")


def counterfactual(cfg: ReplayConfig) -> dict:
    from delock.analysis.checkpoints import load_checkpoint
    from delock.analysis.replay import heading, plot_replay, record, replay

    torch.set_num_threads(cfg.threads)
    ck = load_checkpoint(cfg.checkpoint)
    suite = ck.suite_config
    rec = record(ck.model, cfg.task, cfg.condition, cfg.scale, suite, trials=cfg.trials, split=cfg.split)
    chunks = replay(ck.model, rec, sorted({*cfg.scales, cfg.scale}))
    stats = heading(rec, chunks, suite)
    print(f"{ck.label} {cfg.task} {cfg.condition}: rollout at w = {cfg.scale:g} succeeded {int(rec.success.sum())}/"
          f"{len(rec.seeds)}; chunk nearer the prompt's goal at the first {stats['phase']} decision:")
    for w, s in stats["scales"].items():
        if s["episodes"]:
            print(f"  w = {w:<5} {s['nearer_prompt_goal']:.2f} of {s['episodes']} episodes")
    Path(cfg.out).parent.mkdir(parents=True, exist_ok=True)
    plot_replay(rec, chunks, suite, cfg.out, episodes=cfg.show, label=ck.label)
    out = {"checkpoint": str(ck.path), "task": cfg.task, "condition": cfg.condition, "recorded_scale": cfg.scale,
           "successes": int(rec.success.sum()), "trials": len(rec.seeds), **stats, "figure": str(cfg.out)}
    atomic_write_json(Path(cfg.out).with_suffix(".json"), out)
    print(f"wrote {cfg.out}")
    return out


# ---- lock-in meter ----------------------------------------------------------------------------


@dataclass(frozen=True)
class MeterConfig:
    """Lock-in meter: how far chunks move toward the novel goal when only the prompt changes, vs the generalist.
    On a LeRobot run: how far they move at all, on frames of its own dataset, vs its base checkpoint."""

    checkpoint: Path | None = None
    reference: Path | None = None          # default: the shipped generalist (a LeRobot run: its base checkpoint)
    task: str = ""                         # default: the run's task (every task with novel prompts for a generalist)
    novel: tuple[str, ...] = ()            # novel conditions (default: all of the task's)
    scale: float = 1.0                     # CPG w for the novel prompt (1 = plain)
    episodes: int = 24
    frames_per_episode: int = 2
    seed: int = METER_SEED_OFFSET
    dataset: Path | None = None            # frames from a demo dataset of the task instead of fresh scenes
    out: Path | None = None                # JSON report
    threads: int = 1
    prompt: tuple[str, ...] = ()           # LeRobot run: the new instructions to test (τ⁺)
    trained: str | None = None             # LeRobot run: τ⁻ (default: the run's one trained prompt)
    frames: int = 32                       # LeRobot run: frames drawn from its dataset

    def __post_init__(self) -> None:
        _check_task(self.task)
        if self.scale < 0:
            raise ValueError("scale must be >= 0")
        if self.episodes < 1 or self.frames_per_episode < 1 or self.frames < 1:
            raise ValueError("episodes, frames_per_episode and frames must be >= 1")


def _run_backend(checkpoint: Path | None):
    """The run's record and backend when the backend meters on the run's own data (a LeRobot run)."""
    from delock.backends.registry import get_backend
    from delock.run import has_record, read_record

    if checkpoint is None or not has_record(checkpoint):
        return None
    record = read_record(checkpoint)
    backend = get_backend(record.backend)
    return (record, backend) if hasattr(backend, "load_reference") else None


def sensitivity_meter(cfg: MeterConfig, record, backend) -> list[dict]:
    """`delock analyze meter` on a run of a backend without a simulator here (`analysis/sensitivity.py`)."""
    from delock.analysis.sensitivity import prompt_sensitivity
    from delock.run import load_run

    trained = cfg.trained or record.trained_prompt
    if trained is None:
        raise ValueError(f"the run has several trained prompts {list(record.negative_prompts)}: pass --trained")
    if not cfg.prompt:
        raise ValueError("pass --prompt '<new instruction>' (one or more): the instructions to test against "
                         f"the trained {trained!r}")
    if trained in cfg.prompt:
        raise ValueError(f"the new prompt {trained!r} is the trained one: nothing to measure")
    backend.check_available()
    run, _ = load_run(cfg.checkpoint)
    reference = load_run(cfg.reference)[0] if cfg.reference is not None else backend.load_reference(record)
    frames, _ = backend.dataset_frames(record, run, cfg.frames, seed=cfg.seed)
    rows = [r.to_dict() for r in prompt_sensitivity(run, reference, frames, trained, cfg.prompt, cfg.scale)]
    print(f"{cfg.checkpoint} vs its base (w = {cfg.scale:g}, {rows[0]['frames']} frames of its dataset, τ⁻ = {trained!r})"
          "\n| new prompt | shift | base shift | sensitivity |\n|---|---|---|---|")
    for r in rows:
        ratio = "n/a" if math.isnan(r["ratio"]) else f"{r['ratio']:.2f}"
        print(f"| {r['prompt']} | {r['shift']:.4f} | {r['reference_shift']:.4f} | {ratio} |")
    if cfg.out:
        atomic_write_json(Path(cfg.out), {"checkpoint": str(cfg.checkpoint), "trained": trained, "scale": cfg.scale,
                                          "rows": rows})
    return rows


def meter(cfg: MeterConfig) -> list[dict]:
    found = _run_backend(cfg.checkpoint)
    if found is not None:
        torch.set_num_threads(cfg.threads)
        return sensitivity_meter(cfg, *found)
    from delock.analysis.checkpoints import load_checkpoint
    from delock.analysis.meter import dataset_frames, lockin_meter, meter_frames
    from delock.suites import TASKS

    torch.set_num_threads(cfg.threads)
    ck = load_checkpoint(cfg.checkpoint)
    ref = load_checkpoint(cfg.reference)
    data = None
    if cfg.dataset is not None:
        from delock.data import DemoDataset

        data = DemoDataset.load(cfg.dataset)
    tasks = [cfg.task] if cfg.task else [ck.task] if ck.task else [t for t in TASKS if TASKS[t].novel_prompts]
    if data is not None and len(tasks) != 1:
        raise ValueError("with --dataset, name the dataset's task (--task) or pass a post-trained run")
    rows = []
    print(f"{ck.label} vs {ref.label} (w = {cfg.scale:g})\n| task | novel prompt | phase | toward (u) | alignment | "
          f"generalist toward | steerability |\n|---|---|---|---|---|---|---|")
    for task in tasks:
        novel = cfg.novel or tuple(c.name for c in TASKS[task].conditions() if c.is_novel)
        for name in novel:
            if data is None:
                frames = meter_frames(task, name, ck.suite_config, cfg.episodes, cfg.frames_per_episode,
                                      seed_offset=cfg.seed)
            else:
                frames = dataset_frames(data, task, name, ck.suite_config, cfg.frames_per_episode,
                                        max_episodes=cfg.episodes)
            r = {"condition": name, **lockin_meter(ck.model, ref.model, frames, ck.action_repr,
                                                   ck.suite_config.max_step, cfg.scale)}
            rows.append(r)
            s = r["steerability"]
            print(f"| {task} | {r['novel_prompt']} | {r['phase']} | {r['model']['toward']:+.3f} | "
                  f"{r['model']['alignment']:+.2f} | {r['reference']['toward']:+.3f} | "
                  f"{'n/a' if math.isnan(s) else f'{s:.2f}'} |")
    if cfg.out:
        atomic_write_json(Path(cfg.out), {"checkpoint": str(ck.path), "reference": str(ref.path), "rows": rows})
    return rows


# ---- probes -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class ProbeConfig:
    """The benchmark appendix's probes (invalid prompt, novel object by name, unseen objects) as rollouts."""

    checkpoint: Path | None = None
    tasks: tuple[str, ...] = ()            # default: the run's task if it has probes, else every probe task
    probes: tuple[str, ...] = ()           # probe names (default: all of each task's)
    scale: float = 1.0                     # CPG w against the trained prompt
    trials: int = 20
    split: str = "test"
    out: Path | None = None
    threads: int = 1

    def __post_init__(self) -> None:
        for t in self.tasks:
            _check_task(t)
        if self.trials < 1 or self.scale < 0:
            raise ValueError("trials must be >= 1 and scale >= 0")


def probe(cfg: ProbeConfig) -> list[dict]:
    from delock.analysis.checkpoints import load_checkpoint
    from delock.analysis.probes import probe_tasks, probes_table, run_probes
    from delock.suites import TASKS

    torch.set_num_threads(cfg.threads)
    ck = load_checkpoint(cfg.checkpoint)
    tasks = list(cfg.tasks) or ([ck.task] if ck.task in probe_tasks() else probe_tasks())
    results = []
    for task in tasks:
        names = [n for n in cfg.probes if n in {p.name for p in TASKS[task].probes()}] if cfg.probes else []
        if cfg.probes and not names:
            continue
        results += [r.to_dict(with_trials=False) for r in run_probes(
            ck.model, task, ck.suite_config, names, cfg.scale, cfg.trials, cfg.split)]
    if not results:
        raise ValueError(f"no probe among {cfg.probes} belongs to the tasks {tasks}")
    print(probes_table({f"{ck.label} (w = {cfg.scale:g})": results}))
    if cfg.out:
        atomic_write_json(Path(cfg.out), {"checkpoint": str(ck.path), "scale": cfg.scale, "results": results})
    return results


# ---- a reproduce run --------------------------------------------------------------------------


@dataclass(frozen=True)
class ResultsConfig:
    """The analysis figures, probes table and meter-vs-success data of a finished `delock reproduce` run."""

    out: Path                              # the reproduce output directory (jobs/, runs/)
    base: Path | None = None               # default: the shipped generalist
    trials: int = 20                       # probe trials per probe
    guidance_scales: tuple[float, ...] = (1.0, 1.25, 1.5, 2.0, 3.0)
    threads: int = 1

    def __post_init__(self) -> None:
        if self.trials < 1:
            raise ValueError("trials must be >= 1")


def results(cfg: ResultsConfig) -> dict:
    from dataclasses import replace

    from delock.analysis.checkpoints import default_base
    from delock.analysis.results import write_analysis

    torch.set_num_threads(cfg.threads)
    out = write_analysis(Path(cfg.out), replace(cfg, base=cfg.base or default_base()))
    for name, path in out["figures"].items():
        print(f"{name}: {path}")
    m = out["meter"]["correlation"]
    c = m["capped"]
    print(f"meter vs success: Pearson {m['pearson']:.2f}, Spearman {m['spearman']:.2f} over {m['n']} points "
          f"(steerability capped at 1: {c['pearson']:.2f}, {c['spearman']:.2f})")
    print(out["probes_markdown"])
    return out
