"""Tables and figures from the job files of a reproduce run.

Table 2 (the benchmark's main table): novel prompts of T2–T8 and OOD locations of T1, T4.
Table 3: in-distribution (trained prompt). Cells are success counts k/n on the test seeds;
with several training seeds, the mean count and the range over seeds.
"""

from __future__ import annotations

import json
import statistics
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

from delock.analysis.plots import pyplot
from delock.checkpoint import atomic_write_bytes, atomic_write_json
from delock.suites.registry import DEFAULT_SUITE

RECIPE_ORDER = ("pretrained", "sft", "retain", "spatial_forcing", "generalist_reference", "no_vis_anchor",
                "frozen_vis", "delock_no_cpg", "delock")


class NothingToPlot(ValueError):
    """A figure has no data in this run (no CPG recipe, no λ sweep): it is skipped, not an error."""


def load_jobs(out: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((Path(out) / "jobs").glob("*.json"))]


def missing_jobs(jobs: list[dict], cfg) -> list[str]:
    """The run's (recipe, task, seed) jobs with no result yet, by name (a run in progress, or shards
    not all merged): its tables then sum each recipe over different tasks and seeds."""
    have = {(j["job"]["recipe"], j["job"]["task"], j["job"]["seed"]) for j in jobs}
    return [f"{t}-{r}-s{s}" for s in range(cfg.seeds) for t in cfg.tasks for r in cfg.recipes
            if (r, t, s) not in have]


def job_seconds(out: Path) -> float:
    """Compute time recorded by every finished job (post-training, selection, evaluation), λ sweep included."""
    return sum(json.loads(p.read_text()).get("total_seconds", 0.0) for p in (Path(out) / "jobs").rglob("*.json"))


def collect(jobs: list[dict]) -> dict:
    """{(recipe, task, condition): [ConditionResult dicts, one per seed]}."""
    cells: dict = defaultdict(list)
    for job in jobs:
        recipe = job["job"]["recipe"]
        for c in job["conditions"]:
            cells[(recipe, c["task"], c["condition"])].append(c)
    return cells


def _cell(results: list[dict]) -> str:
    if not results:
        return "–"
    ks = [r["successes"] for r in results]
    n = results[0]["trials"]
    if len(ks) == 1:
        return f"{ks[0]}/{n}"
    return f"{statistics.mean(ks):.1f}/{n} ({min(ks)}–{max(ks)})"


def _columns(cells: dict, kind: str) -> list[tuple[str, str]]:
    cols = sorted({(t, c) for (_, t, c) in cells})
    if kind == "table2":
        return [(t, c) for t, c in cols if c.startswith("novel_") or c == "ood_location"]
    return [(t, c) for t, c in cols if c == "in_distribution"]


def markdown_table(cells: dict, kind: str, value=_cell) -> str:
    cols = _columns(cells, kind)
    recipes = [r for r in RECIPE_ORDER if any(k[0] == r for k in cells)]
    head = "| recipe | " + " | ".join(f"{t} {c.removeprefix('novel_').replace('_', ' ')}" for t, c in cols) + " |"
    lines = [head, "|" + "---|" * (len(cols) + 1)]
    for r in recipes:
        lines.append(f"| {r} | " + " | ".join(value(cells.get((r, t, c), [])) for t, c in cols) + " |")
    return "\n".join(lines)


def lockin_table(cells: dict) -> str:
    def locked(results: list[dict]) -> str:
        if not results:
            return "–"
        ks = [r["locked_in"] for r in results]
        return f"{statistics.mean(ks):.1f}/{results[0]['trials']}" if len(ks) > 1 else f"{ks[0]}/{results[0]['trials']}"

    cols = [(t, c) for t, c in _columns(cells, "table2") if c.startswith("novel_")]
    if not cols:  # e.g. a T1-only run: OOD locations, no novel prompt
        return "(no novel prompts in this run)"
    sub = {k: v for k, v in cells.items() if (k[1], k[2]) in cols}
    return markdown_table(sub, "table2", value=locked)


def per_seed_table(jobs: list[dict], tasks) -> str:
    """Novel-prompt successes summed over the run's tasks, one column per training seed: the
    paired view of a multi-seed run (seed s of every recipe shares its post-training data)."""
    totals: dict = defaultdict(lambda: [0, 0])
    for job in jobs:
        for c in job["conditions"]:
            if c["task"] in tasks and c["condition"].startswith("novel_") and job["job"]["recipe"] != "pretrained":
                cell = totals[(job["job"]["recipe"], job["job"]["seed"])]
                cell[0] += c["successes"]
                cell[1] += c["trials"]
    seeds = sorted({s for _, s in totals})
    recipes = [r for r in RECIPE_ORDER if any(k[0] == r for k in totals)]
    lines = ["| recipe | " + " | ".join(f"seed {s}" for s in seeds) + " |", "|" + "---|" * (len(seeds) + 1)]
    for r in recipes:
        lines.append(f"| {r} | " + " | ".join(f"{totals[(r, s)][0]}/{totals[(r, s)][1]}" if (r, s) in totals else "–"
                                              for s in seeds) + " |")
    return "\n".join(lines)


SUMMARY_COLUMNS = ("novel", "concept", "spatial", "OOD", "trained", "lock-in")


def _summary_groups(task: str, condition: str) -> tuple[str, ...]:
    """The summary columns a (task, condition) counts in: a novel prompt is spatial when its task
    names targets by side or height (a `spatial_camera`), else a concept prompt."""
    from delock.suites.spec import TASKS

    if condition.startswith("novel_"):
        spatial = bool(TASKS[task].spatial_camera) if task in TASKS else False
        return ("novel", "spatial" if spatial else "concept")
    return {"ood_location": ("OOD",), "in_distribution": ("trained",)}.get(condition, ())


def summary_table(jobs: list[dict], tasks) -> str:
    """Per recipe, successes summed over the run's tasks: novel prompts (split into concept and
    spatial ones), OOD locations, trained prompts, and the novel-prompt trials that did the
    trained behaviour (lock-in). Several seeds: the mean of the per-seed sums and their range."""
    totals: dict = defaultdict(lambda: defaultdict(lambda: [0, 0]))
    for job in jobs:
        for c in job["conditions"]:
            if c["task"] not in tasks:
                continue
            cell = totals[(job["job"]["recipe"], job["job"]["seed"])]
            for g in _summary_groups(c["task"], c["condition"]):
                cell[g][0] += c["successes"]
                cell[g][1] += c["trials"]
            if c["condition"].startswith("novel_"):
                cell["lock-in"][0] += c.get("locked_in", 0)
                cell["lock-in"][1] += c["trials"]

    def value(recipe: str, col: str) -> str:
        per_seed = [t[col] for (r, _), t in sorted(totals.items()) if r == recipe and col in t]
        if not per_seed:
            return "–"
        ks, n = [k for k, _ in per_seed], per_seed[0][1]
        return f"{ks[0]}/{n}" if len(ks) == 1 else f"{statistics.mean(ks):.1f}/{n} ({min(ks)}–{max(ks)})"

    recipes = [r for r in RECIPE_ORDER if any(k[0] == r for k in totals)]
    lines = ["| recipe | " + " | ".join(SUMMARY_COLUMNS) + " |", "|" + "---|" * (len(SUMMARY_COLUMNS) + 1)]
    for r in recipes:
        lines.append(f"| {r} | " + " | ".join(value(r, col) for col in SUMMARY_COLUMNS) + " |")
    return "\n".join(lines)


PAIRWISE_COLUMNS = ("novel", "concept", "spatial", "OOD", "trained")


def paired_trials(jobs: list[dict], a: str, b: str, column: str, tasks) -> dict:
    """{(task, training seed): array of A − B} over the trials of the conditions in `column`
    (`_summary_groups`), paired by condition and test seed; only (task, seed) both recipes ran."""
    import numpy as np

    runs: dict = defaultdict(dict)  # (recipe, task, seed) -> {(condition, trial seed): success}
    for job in jobs:
        recipe, seed = job["job"]["recipe"], job["job"]["seed"]
        if recipe not in (a, b):
            continue
        for c in job["conditions"]:
            if c["task"] in tasks and column in _summary_groups(c["task"], c["condition"]):
                for t in c.get("per_trial", []):
                    runs[(recipe, c["task"], seed)][(c["condition"], t["seed"])] = float(t["success"])
    out = {}
    for (recipe, task, seed), trials in runs.items():
        other = runs.get((b, task, seed)) if recipe == a else None
        if other:
            shared = sorted(trials.keys() & other.keys())
            if shared:
                out[(task, seed)] = np.array([trials[k] - other[k] for k in shared])
    return out


def pairwise_table(jobs: list[dict], tasks, samples: int = 4000) -> str:
    """Every pair of post-trained recipes: the paired difference in success (row − column recipe,
    percentage points) with its 95% bootstrap interval (`stats.paired_bootstrap`) per summary
    column, and who is ahead where the interval excludes 0 with >= 3 training seeds ("level" otherwise)."""
    from delock.stats import paired_bootstrap

    recipes = [r for r in RECIPE_ORDER if r != "pretrained" and any(j["job"]["recipe"] == r for j in jobs)]
    lines = ["| A | B | " + " | ".join(f"{c}: A − B [95%]" for c in PAIRWISE_COLUMNS) + " |",
             "|" + "---|" * (len(PAIRWISE_COLUMNS) + 2)]
    for i, a in enumerate(recipes):
        for b in recipes[i + 1:]:
            cells = []
            for column in PAIRWISE_COLUMNS:
                diffs = paired_trials(jobs, a, b, column, tasks)
                if not diffs:
                    cells.append("–")
                    continue
                d = paired_bootstrap(diffs, samples=samples)
                who = {"A": a, "B": b, "level": "level"}[d.verdict]
                cells.append(f"{100 * d.mean:+.1f} [{100 * d.low:+.1f}, {100 * d.high:+.1f}] {who}")
            lines.append(f"| {a} | {b} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


@dataclass(frozen=True)
class Claim:
    """One of the benchmark's claims as a paired comparison: `a` − `b` on `column` should be > 0."""

    label: str
    statement: str
    a: str
    b: str
    column: str


# The paper's claims, each read on one pairwise cell (docs/results.md reads them per run).
CLAIMS = (
    Claim("(a)", "plain SFT locks in: the broad-data reference follows the novel prompts more",
          "generalist_reference", "sft", "novel"),
    Claim("(b)", "the vision anchor preserves concept steering", "delock_no_cpg", "no_vis_anchor", "concept"),
    Claim("(c)", "CPG fixes spatial lock-in", "delock", "delock_no_cpg", "spatial"),
    Claim("(d)", "frozen vision is worse than an anchored one", "delock_no_cpg", "frozen_vis", "novel"),
)


def claim_verdict(d) -> str:
    """"holds" / "reversed" where the paired interval excludes 0 with >= 3 seeds, else "level"."""
    return {"A": "holds", "B": "reversed", "level": "level"}[d.verdict]


def claims_table(jobs: list[dict], tasks, samples: int = 4000) -> str:
    """Each claim of `CLAIMS`: its paired difference (percentage points) with the 95% interval
    and whether it holds, is reversed, or is level ("–": a recipe the run does not have)."""
    from delock.stats import paired_bootstrap

    lines = ["| claim | A − B on | difference [95%] | seeds | reading |", "|---|---|---|---|---|"]
    for c in CLAIMS:
        diffs = paired_trials(jobs, c.a, c.b, c.column, tasks)
        head = f"| {c.label} {c.statement} | {c.a} − {c.b}, {c.column} |"
        if not diffs:
            lines.append(head + " – | – | – |")
            continue
        d = paired_bootstrap(diffs, samples=samples)
        lines.append(head + f" {100 * d.mean:+.1f} [{100 * d.low:+.1f}, {100 * d.high:+.1f}] | {d.seeds} | "
                     f"{claim_verdict(d)} |")
    return "\n".join(lines)


def write_report(out: Path, cfg, wall_seconds: float | None = None) -> str:
    out = Path(out)
    jobs = load_jobs(out)
    # Only the run's tasks: a narrowed, resumed run keeps the generalist's results of every task.
    cells = {k: v for k, v in collect(jobs).items() if k[1] in cfg.tasks}
    label = "QUICK (reduced: fewer tasks, recipes, steps and trials; not the headline numbers)" if cfg.quick else "full"
    suite = getattr(cfg, "suite", DEFAULT_SUITE)
    if suite != DEFAULT_SUITE:  # the tables of another suite say so in their title
        label += f", {suite} suite"
    setup = getattr(cfg, "setup", "default")
    if setup != "default":  # and those of another set-up
        label += f", set-up {setup}"
    header = (f"# delock reproduce — {label}\n\n"
              f"date {time.strftime('%Y-%m-%d')}, {cfg.seeds} training seed(s), {cfg.trials} test trials per condition, "
              f"{cfg.steps} post-training steps" + (f" at lr {cfg.lr:g}" if getattr(cfg, "lr", None) else "")
              + f", λ = {cfg.lam:g}"
              + (f", wall {wall_seconds / 60:.1f} min this invocation" if wall_seconds is not None else "")
              # A resumed run's wall time misses finished jobs: their own recorded time is summed too.
              + f", job time {job_seconds(out) / 60:.1f} min (sum over all jobs, λ sweep included)\n")
    missing = missing_jobs(jobs, cfg)
    if missing:  # said first: such tables are not a run's result
        expected = cfg.seeds * len(cfg.tasks) * len(cfg.recipes)
        header += (f"\n**INCOMPLETE: {expected - len(missing)} of {expected} jobs** (a run in progress or shards not "
                   f"all merged; missing {', '.join(missing[:3])}{', ...' if len(missing) > 3 else ''}): each recipe's "
                   "sums cover different tasks and seeds, so these are not the run's numbers.\n")
    parts = [header,
             "## Table 2: novel prompts (T2–T8) and OOD locations (T1, T4) — successes on test seeds\n",
             markdown_table(cells, "table2"),
             "\n## Table 3: in-distribution (trained prompt)\n",
             markdown_table(cells, "table3"),
             "\n## Lock-in: novel-prompt trials that did the trained behaviour instead\n",
             lockin_table(cells),
             "\n## Summary: successes summed over the run's tasks (concept: colour, food, order, label;"
             " spatial: side, height)\n",
             summary_table(jobs, cfg.tasks),
             *(["\n## Novel-prompt successes per training seed (summed over the run's tasks)\n",
                per_seed_table(jobs, cfg.tasks)] if cfg.seeds > 1 else []),
             "\n## Pairwise differences (paired over training seeds, conditions and test seeds; percentage points)\n",
             "Two-stage bootstrap: training seeds within each task, then trials (`delock.stats`). A recipe is "
             "named ahead only where the interval excludes 0 and there are at least 3 training seeds.\n",
             pairwise_table(jobs, cfg.tasks),
             "\n## The benchmark's claims, read on this run (the pairwise differences above; "
             "\"holds\" needs >= 3 training seeds and an interval above 0)\n",
             claims_table(jobs, cfg.tasks),
             "\n## Hyperparameters chosen on validation seeds\n",
             lambda_line(out),
             selection_table(jobs)]
    text = "\n".join(parts) + "\n"
    atomic_write_bytes(out / "tables.md", text.encode())
    atomic_write_json(out / "results.json", {"config": {k: str(v) for k, v in vars(cfg).items()},
                                             "missing_jobs": missing, "jobs": jobs})
    for plot, name in ((lambda p: plot_success_bars(cells, p), "success_bars.png"),
                       (lambda p: plot_guidance_sweep(jobs, p), "guidance_sweep.png"),
                       (lambda p: plot_lambda_sweep(out, p), "lambda_sweep.png")):
        try:
            plot(out / name)
        except NothingToPlot:
            pass  # e.g. no CPG recipe, no λ sweep in this run; any other error is a bug and surfaces
    return text


def plot_lambda_sweep(out: Path, path: Path) -> None:
    """Validation success (all conditions of the sweep tasks) against the anchor λ."""
    sweep = Path(out) / "lam_sweep.json"
    if not sweep.exists():
        raise NothingToPlot("no λ sweep")
    data = json.loads(sweep.read_text())
    lams = sorted(float(k) for k in data["scores"])
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.semilogx(lams, [data["scores"][f"{x:g}"] for x in lams], marker="o")
    ax.axvline(data["chosen"], color="gray", linestyle="--", label=f"chosen λ = {data['chosen']:g}")
    ax.set_xlabel("anchor λ (summed penalty)")
    ax.set_ylabel(f"validation success ({', '.join(data['tasks'])})")
    _save_rate_plot(fig, ax, path, legend_size=8)
    plt.close(fig)


def lambda_line(out: Path) -> str:
    sweep = Path(out) / "lam_sweep.json"
    if not sweep.exists():
        return "λ: fixed (no sweep in this run)\n"
    d = json.loads(sweep.read_text())
    scores = ", ".join(f"λ={k}: {v:.2f}" for k, v in d["scores"].items())
    return f"λ = {d['chosen']:g}, chosen by delock_no_cpg on {', '.join(d['tasks'])} (validation success: {scores})\n"


def selection_table(jobs: list[dict]) -> str:
    lines = ["| job | chosen | validation sweep |", "|---|---|---|"]
    for job in jobs:
        sel = job.get("selection") or {}
        if "guidance_sweep" in sel:
            lines.append(f"| {job['job']['task']} {job['job']['recipe']} s{job['job']['seed']} | w = {sel['guidance_scale']:g} | "
                         + ", ".join(f"w={k}: {v:.2f}" for k, v in sel["guidance_sweep"].items()) + " |")
        if "alpha_sweep" in sel:
            lines.append(f"| {job['job']['task']} {job['job']['recipe']} s{job['job']['seed']} | α = {sel['alpha']:g} | "
                         + ", ".join(f"α={k}: {v:.2f}" for k, v in sel["alpha_sweep"].items()) + " |")
    return "\n".join(lines)


def _save_rate_plot(fig, ax, path: Path, legend_size: int) -> None:
    """The shared finish of the success-rate line plots: [0, 1] axis, grid, legend, PNG."""
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=legend_size)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def plot_success_bars(cells: dict, path: Path) -> None:
    """Grouped bars: success rate per (task, condition) column, one bar per recipe, seed range as error bars."""
    cols = _columns(cells, "table2") + _columns(cells, "table3")
    recipes = [r for r in RECIPE_ORDER if any(k[0] == r for k in cells)]
    if not cols or not recipes:
        raise NothingToPlot("no cells to plot")
    plt = pyplot()
    import numpy as np

    fig, ax = plt.subplots(figsize=(min(20, max(8, 0.12 * len(cols) * len(recipes))), 4.5))
    width = 0.8 / len(recipes)
    x = np.arange(len(cols))
    for i, r in enumerate(recipes):
        means, lo, hi = [], [], []
        for t, c in cols:
            rates = [res["successes"] / res["trials"] for res in cells.get((r, t, c), [])] or [float("nan")]
            m = float(np.mean(rates))
            means.append(m)
            # clamped: the mean of equal rates can differ from them in the last bit, and matplotlib
            # refuses a negative error bar
            lo.append(max(0.0, m - min(rates)))
            hi.append(max(0.0, max(rates) - m))
        ax.bar(x + i * width - 0.4 + width / 2, means, width, yerr=[lo, hi], label=r, capsize=2)
    ax.set_xticks(x)
    ax.set_xticklabels([f"{t}\n{c.removeprefix('novel_').replace('_', ' ')}" for t, c in cols], fontsize=7)
    ax.set_ylabel("success rate (test seeds)")
    ax.set_ylim(0, 1.05)
    ax.legend(fontsize=7, ncol=3)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_guidance_sweep(jobs: list[dict], path: Path) -> None:
    """Validation success on novel prompts against the CPG scale w, one line per (task, recipe)."""
    series = defaultdict(list)
    for job in jobs:
        sweep = (job.get("selection") or {}).get("guidance_sweep")
        if sweep:
            series[(job["job"]["task"], job["job"]["recipe"])].append(sweep)
    if not series:
        raise NothingToPlot("no guidance sweeps")
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    for (task, recipe), sweeps in sorted(series.items()):
        ws = sorted(float(k) for k in sweeps[0])
        ys = [statistics.mean(s[f"{w:g}"] for s in sweeps) for w in ws]
        ax.plot(ws, ys, marker="o", label=f"{task} {recipe}")
    ax.set_xlabel("CPG scale w (1 = plain sampling with the new prompt)")
    ax.set_ylabel("validation success, novel prompts")
    _save_rate_plot(fig, ax, path, legend_size=7)
    plt.close(fig)
