"""`write_analysis`: the analysis figures and tables of a finished `delock reproduce` run.

Reads `jobs/*.json` and `runs/<task>-<recipe>-s<seed>/` of the run and the generalist at
`cfg.base`, every policy in the run's set-up (`setup.json`), and writes into the run directory
(the jobs whose checkpoints are not in the directory, a merged shard's, are named and left out):

    analysis_attention_T3.png       T3 prompt→patch attention, trained vs novel prompt, for the
                                    generalist and the T3 runs of sft / delock (when present)
    analysis_counterfactual_T7.png  a guided T7 "left cup" rollout replayed without CPG
                                    (the T7 delock run if present, else the generalist)
    analysis_meter_vs_success.png   lock-in meter (steerability) against test success, one point
                                    per (recipe, task, novel prompt); Pearson / Spearman
    probes.md                       the appendix probes, one row per checkpoint
    analysis.json                   every number above
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from delock.checkpoint import atomic_write_bytes, atomic_write_json

ATTENTION_TASK, REPLAY_TASK, REPLAY_CONDITION = "T3", "T7", "novel_left"
ATTENTION_RECIPES = ("sft", "delock")   # rows of the attention figure besides the generalist
REPLAY_RECIPES = ("delock", "retain", "delock_no_cpg", "sft")  # first present; CPG recipes first
ATTENTION_SCENES, METER_EPISODES, METER_FRAMES, REPLAY_TRIALS = 50, 24, 2, 6


def _jobs(out_dir: Path) -> list[dict]:
    jobs = [json.loads(p.read_text()) for p in sorted((out_dir / "jobs").glob("*.json"))]
    return [j for j in jobs if j["job"]["recipe"] != "pretrained" and "conditions" in j]


def with_checkpoints(out_dir: Path, jobs: list[dict]) -> tuple[list[dict], list[str]]:
    """The jobs whose post-trained checkpoints are in this run directory, and the names of those
    whose are not (a shard or an earlier invocation on another machine left only its job file)."""
    from delock.analysis.checkpoints import job_run_dir
    from delock.run import has_record

    here, elsewhere = [], []
    for job in jobs:
        run = job_run_dir(out_dir, job)
        if has_record(run):
            here.append(job)
        else:
            elsewhere.append(run.name)
    return here, elsewhere


def run_setup(out_dir: Path):
    """The set-up record the run's demos and evaluations were in (`setup.json`; None: the default)."""
    path = out_dir / "setup.json"
    return json.loads(path.read_text())["record"] if path.exists() else None


def _generalist_job(out_dir: Path) -> dict | None:
    path = out_dir / "jobs" / "generalist.json"
    return json.loads(path.read_text()) if path.exists() else None


def _pick(jobs: list[dict], task: str, recipes) -> list[dict]:
    """Seed-0 jobs (lowest seed otherwise) of `task`, in the order of `recipes`."""
    out = []
    for r in recipes:
        found = sorted((j for j in jobs if j["job"]["task"] == task and j["job"]["recipe"] == r),
                       key=lambda j: j["job"]["seed"])
        out += found[:1]
    return out


def _attention(out_dir: Path, base, jobs: list[dict]) -> dict:
    from delock.analysis.attention import attention_shift, plot_attention
    from delock.analysis.checkpoints import load_job
    from delock.analysis.meter import METER_SEED_OFFSET
    from delock.suites import TASKS

    spec = TASKS[ATTENTION_TASK]
    conds = (spec.conditions()[0], next(c for c in spec.conditions() if c.is_novel))
    seeds = range(METER_SEED_OFFSET, METER_SEED_OFFSET + ATTENTION_SCENES)
    rows, numbers = [], []
    for ck in [base] + [load_job(out_dir, j, base.model) for j in _pick(jobs, ATTENTION_TASK, ATTENTION_RECIPES)]:
        shift = attention_shift(ck.model, ATTENTION_TASK, conds, seeds, ck.suite_config)
        rows.append((ck.label, shift))
        numbers.append({"label": ck.label, **shift.summary()})
    path = out_dir / f"analysis_attention_{ATTENTION_TASK}.png"
    plot_attention(rows, path)
    return {"figure": str(path), "rows": numbers}


def _counterfactual(out_dir: Path, base, jobs: list[dict], scales) -> dict:
    from delock.analysis.checkpoints import load_job
    from delock.analysis.replay import heading, plot_replay, record, replay

    picked = _pick(jobs, REPLAY_TASK, REPLAY_RECIPES)
    ck = load_job(out_dir, picked[0], base.model) if picked else base
    # Show guidance even when validation kept w = 1: then record at the largest scale swept.
    w = ck.guidance_scale if ck.guidance_scale > 1 else max(scales)
    rec = record(ck.model, REPLAY_TASK, REPLAY_CONDITION, w, ck.suite_config, trials=REPLAY_TRIALS)
    chunks = replay(ck.model, rec, sorted({1.0, w, max(scales)}))
    path = out_dir / f"analysis_counterfactual_{REPLAY_TASK}.png"
    plot_replay(rec, chunks, ck.suite_config, path, label=ck.label)
    return {"figure": str(path), "checkpoint": ck.label, "recorded_scale": w, "successes": int(rec.success.sum()),
            "trials": len(rec.seeds), **heading(rec, chunks, ck.suite_config)}


def _success(conditions: list[dict], task: str, condition: str) -> float | None:
    for c in conditions:
        if c["task"] == task and c["condition"] == condition:
            return c["successes"] / c["trials"]
    return None


def meter_points(out_dir: Path, base, jobs: list[dict]) -> list[dict]:
    """One point per (checkpoint, task, novel prompt): steerability and test success (same w)."""
    from delock.analysis.checkpoints import load_job
    from delock.analysis.meter import lockin_meter, measure, meter_frames, steerability
    from delock.suites import TASKS

    frames, refs, points = {}, {}, []

    def pair(task: str, name: str):
        if (task, name) not in frames:
            frames[(task, name)] = f = meter_frames(task, name, base.suite_config, METER_EPISODES, METER_FRAMES)
            refs[(task, name)] = measure(base.model, f, base.action_repr, base.suite_config.max_step)
        return frames[(task, name)], refs[(task, name)]

    general = _generalist_job(out_dir)
    for job in jobs:
        task = job["job"]["task"]
        novel = [c.name for c in TASKS[task].conditions() if c.is_novel]
        if not novel:
            continue
        ck = load_job(out_dir, job, base.model)
        for name in novel:
            f, ref = pair(task, name)
            r = lockin_meter(ck.model, base.model, f, ck.action_repr, ck.suite_config.max_step, ck.guidance_scale,
                             reference_shift=ref)
            points.append({"recipe": job["job"]["recipe"], "seed": job["job"]["seed"], "task": task, "condition": name,
                           "success": _success(job["conditions"], task, name), **r})
    if general is not None:
        for task in sorted({p["task"] for p in points}):
            for name in [c.name for c in TASKS[task].conditions() if c.is_novel]:
                f, ref = pair(task, name)
                # the generalist is the reference: steerability 1 by definition (if it steers at all)
                points.append({"recipe": "pretrained", "seed": 0, "task": task, "condition": name,
                               "success": _success(general["conditions"], task, name),
                               "trained_prompt": f.trained_prompt, "novel_prompt": f.novel_prompt, "phase": f.phase,
                               "guidance_scale": 1.0, "model": ref.to_dict(), "reference": ref.to_dict(),
                               "steerability": steerability(ref.toward, ref.toward)})
    return points


def plot_meter(points: list[dict], corr: dict, path: Path) -> None:
    from delock.analysis.plots import pyplot
    from delock.report import RECIPE_ORDER

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.2, 4.4))
    recipes = [r for r in RECIPE_ORDER if any(p["recipe"] == r for p in points)]
    cmap = plt.get_cmap("tab10")
    for k, r in enumerate(recipes):
        sel = [p for p in points if p["recipe"] == r and p["success"] is not None and np.isfinite(p["steerability"])]
        ax.scatter([p["steerability"] for p in sel], [p["success"] for p in sel], color=cmap(k % 10), label=r, s=22)
        for p in sel:
            ax.annotate(p["task"], (p["steerability"], p["success"]), fontsize=5, xytext=(2, 2),
                        textcoords="offset points")
    ax.axvline(0, color="grey", linewidth=0.6)
    ax.axvline(1, color="grey", linewidth=0.6, linestyle=":")
    ax.set_xlabel("lock-in meter: steerability (shift toward the novel goal / the generalist's)")
    ax.set_ylabel("test success on the novel prompt")
    ax.set_ylim(-0.03, 1.03)
    cap = corr.get("capped", {})
    ax.set_title(f"meter vs rollouts: Pearson {corr['pearson']:.2f}, Spearman {corr['spearman']:.2f} (n = {corr['n']}); "
                 f"capped at 1: {cap.get('pearson', float('nan')):.2f}, {cap.get('spearman', float('nan')):.2f}", fontsize=7)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def _probes(out_dir: Path, base, jobs: list[dict], trials: int) -> dict:
    from delock.analysis.checkpoints import load_job
    from delock.analysis.probes import probe_tasks, probes_table, run_probes

    rows: dict[str, list[dict]] = {}
    tasks = probe_tasks()
    seeds = {j["job"]["seed"] for j in jobs}
    rows["pretrained"] = [r.to_dict(with_trials=False) for t in tasks
                          for r in run_probes(base.model, t, base.suite_config, trials=trials)]
    for job in sorted(jobs, key=lambda j: (j["job"]["recipe"], j["job"]["task"], j["job"]["seed"])):
        if job["job"]["task"] not in tasks:
            continue
        ck = load_job(out_dir, job, base.model)
        label = job["job"]["recipe"] + (f" s{job['job']['seed']}" if len(seeds) > 1 else "")
        label += f" (w = {ck.guidance_scale:g})" if ck.guidance_scale != 1 else ""
        rows.setdefault(label, [])
        rows[label] += [r.to_dict(with_trials=False) for r in run_probes(
            ck.model, job["job"]["task"], ck.suite_config, scale=ck.guidance_scale, trials=trials)]
    return {"rows": rows, "markdown": probes_table(rows)}


def write_analysis(out_dir: Path, cfg) -> dict:
    """Write the analysis figures, the probes table and the meter-vs-success data of a reproduce run.

    cfg: anything with `base` (the generalist's model directory); optional `trials` (probe
    trials, default 20) and `guidance_scales` (the w swept; the largest is used to show guidance
    when a run kept w = 1). Torch threads are the caller's (reproduce uses one).

    Returns {"figures": {"attention": path, "counterfactual": path, "meter": path},
             "probes_markdown": str (a block for tables.md), "probes": {...},
             "meter": {"points": [...], "correlation": {"pearson", "spearman", "n",
                                                        "capped": {...}, "toward": {...}}},
             "attention": {...}, "counterfactual": {...}, "json": path of analysis.json}.
    """
    from delock.analysis.checkpoints import load_checkpoint
    from delock.analysis.meter import correlation

    out_dir = Path(out_dir)
    if not (out_dir / "jobs").is_dir():
        raise FileNotFoundError(f"{out_dir} has no jobs/ folder: run `delock reproduce` first")
    # the generalist is measured where the run's policies were: the run's set-up
    base = load_checkpoint(cfg.base, label="generalist").in_setup(run_setup(out_dir))
    jobs, without = with_checkpoints(out_dir, _jobs(out_dir))
    scales = tuple(getattr(cfg, "guidance_scales", None) or (1.0, 2.0))
    attention = _attention(out_dir, base, jobs)
    counterfactual = _counterfactual(out_dir, base, jobs, scales)
    points = meter_points(out_dir, base, jobs)
    usable = [p for p in points if p["success"] is not None]
    success = [p["success"] for p in usable]
    corr = correlation([p["steerability"] for p in usable], success)
    # Lock-in is steerability lost (< 1); beyond the generalist's (> 1, strong CPG) it is overshoot,
    # a different failure: the capped number asks only how much steerability is left.
    corr["capped"] = correlation([min(p["steerability"], 1.0) for p in usable], success)
    # toward (table units) is defined where the generalist itself does not steer (concept tasks)
    corr["toward"] = correlation([p["model"]["toward"] for p in usable], success)
    meter_path = out_dir / "analysis_meter_vs_success.png"
    plot_meter(usable, corr, meter_path)
    probes = _probes(out_dir, base, jobs, int(getattr(cfg, "trials", None) or 20))
    block = ("## Probes (benchmark appendix): invalid prompt, novel object by name, unseen objects\n\n"
             "Cells: trials doing the expected behaviour / trials, how many did the trained behaviour "
             "instead, and what was acted on. Not part of Tables 2–3."
             + (f" The analysis covers the {len(jobs)} jobs whose checkpoints are in this run directory; "
                f"{len(without)} ran elsewhere and left only their job files (analysis.json "
                "`without_checkpoints`)." if without else "")
             + "\n\n" + probes["markdown"] + "\n")
    atomic_write_bytes(out_dir / "probes.md", block.encode())
    result = {"figures": {"attention": attention["figure"], "counterfactual": counterfactual["figure"],
                          "meter": str(meter_path)},
              "probes_markdown": block, "probes": probes["rows"],
              "meter": {"points": points, "correlation": corr},
              "attention": attention, "counterfactual": counterfactual, "setup": base.setup,
              "without_checkpoints": without, "json": str(out_dir / "analysis.json")}
    atomic_write_json(out_dir / "analysis.json", {k: v for k, v in result.items() if k != "probes_markdown"})
    return result
