"""`delock generalize`: a checkpoint's grounding on scenes of the grammar that no benchmark task
builds (`delock.suites.tabletop.generalize`): for every attribute (colour, kind, left/right,
upper/lower, block order, door label, distractor count), every ordered pair of values, `trials`
episodes on seeds of their own (`--split validation` to choose, `test` to report).

    out/generalize.json     per cell: successes, trials, 95% interval, what was acted on; per
                            attribute: the confusion matrix (instructed value × acted-on value)
    out/generalize.md       per attribute: cells at the bar, the lowest cells; every cell below the bar
    out/<attribute>.png     success per (instructed, look-alike) pair and the confusion matrix
    out/parts/<attr>.json   one attribute's cells (a finished attribute is not rerun: resume)

The policy is the tiny backend's plain sampler at the suite's noise scale (no guidance).
"""

from __future__ import annotations

from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from delock.checkpoint import atomic_write_bytes, atomic_write_json, read_json
from delock.evaluate import EvalConfig, model_policy, roll_out, wilson_interval
from delock.guidance import GuidanceConfig
from delock.suites.tabletop.generalize import ATTRIBUTES, SPLIT_SALTS, Cell, cell_scene, cells, scene_rng
from delock.suites.tabletop.suite import TABLETOP

NOTHING = "nothing"


@dataclass(frozen=True)
class GeneralizeConfig:
    """Evaluate a checkpoint on the grammar's contrast scenes, every attribute and value pair."""

    checkpoint: Path | None = None     # default: the shipped generalist
    trials: int = 30                   # per cell
    split: Literal["validation", "test"] = "test"  # choose on validation, report on test
    attributes: tuple[str, ...] = ATTRIBUTES
    out: Path = Path("results/generalize")
    bar: float = 0.85
    batch: int = 256                   # episodes per vectorized env
    threads: int = 1
    noise_scale: float | None = None   # None: the suite's (`EvalConfig`)
    execute_steps: int = 5
    flow_steps: int = 10               # Euler steps per chunk (`EvalConfig`)

    def __post_init__(self) -> None:
        if self.trials < 1 or self.batch < 1:
            raise ValueError("trials and batch must be >= 1")
        if not 0 < self.bar <= 1:
            raise ValueError(f"bar must lie in (0, 1], got {self.bar}")
        cells(tuple(self.attributes))  # unknown attribute names fail before any model loads
        if self.split not in SPLIT_SALTS:
            raise ValueError(f"split must be one of {sorted(SPLIT_SALTS)}, got {self.split!r}")


@dataclass
class CellResult:
    cell: Cell
    successes: int
    trials: int
    acted_on: dict[str, int]
    per_trial: tuple[bool, ...] = ()  # each trial's success, in trial order (not kept in the JSON)

    @property
    def rate(self) -> float:
        return self.successes / self.trials

    def to_dict(self) -> dict:
        lo, hi = wilson_interval(self.successes, self.trials)
        c = self.cell
        return {"cell": c.name, "attribute": c.attribute, "group": c.group, "instructed": c.instructed,
                "other": c.other, "held_out": c.held_out, "successes": self.successes, "trials": self.trials,
                "rate": self.rate, "interval": [lo, hi], "acted_on": self.acted_on}


def evaluate_cells(policy, cell_list: list[Cell], trials: int, suite_config, cfg: EvalConfig,
                   batch: int = 256, split: str = "test", observer=None) -> list[CellResult]:
    """`trials` episodes of every cell, rolled out `batch` at a time in one vectorized env;
    `observer` (an `evaluate.RolloutObserver`) sees each batch's rollout."""
    from delock.suites.tabletop.env import TabletopEnv

    jobs = [(c, t) for c in cell_list for t in range(trials)]
    success: dict[str, list[bool]] = defaultdict(list)
    acted: dict[str, Counter] = defaultdict(Counter)
    for start in range(0, len(jobs), batch):
        part = jobs[start:start + batch]
        env = TabletopEnv("pretrain", len(part), suite_config)
        obs = env.reset_to([cell_scene(c, scene_rng(c, t, split)) for c, t in part], seeds=list(range(start, start + len(part))))
        out = roll_out(policy, env, obs, cfg, observer=observer)
        for (c, _), ok, what in zip(part, out.success, out.acted_on):
            success[c.name].append(bool(ok))
            acted[c.name][what or NOTHING] += 1
    return [CellResult(c, sum(success[c.name]), trials, dict(acted[c.name]), tuple(success[c.name])) for c in cell_list]


def confusion(results: list[CellResult]) -> dict:
    """One attribute's confusion matrix over its cells: rows the instructed values, columns what
    was acted on (a value, or "nothing"), counts summed over groups and look-alikes."""
    rows: dict[str, Counter] = defaultdict(Counter)
    for r in results:
        rows[r.cell.instructed].update(r.acted_on)
    values = sorted({r.cell.instructed for r in results} | {r.cell.other for r in results
                                                            if r.cell.attribute != "distractors"})
    cols = values + sorted({k for c in rows.values() for k in c} - set(values) - {NOTHING}) + [NOTHING]
    return {"rows": sorted(rows), "cols": cols,
            "counts": [[int(rows[v][col]) for col in cols] for v in sorted(rows)]}


def under_the_bar(report: dict, attributes: tuple[str, ...] | None = None) -> tuple[list[str], list[str]]:
    """A `delock generalize` report's cells under its bar and as many cells that succeeded in
    every trial (controls for them), in the report's order; only `attributes`' cells if given."""
    rows = [r for r in report["cells"] if attributes is None or r["attribute"] in attributes]
    under = [r["cell"] for r in rows if r["rate"] < report["bar"]]
    controls = [r["cell"] for r in rows if r["successes"] == r["trials"]][:len(under)]
    return under, controls


def _attribute_summary(results: list[CellResult], bar: float) -> dict:
    rates = [r.rate for r in results]
    low = min(results, key=lambda r: r.rate)
    return {"cells": len(results), "at_bar": sum(x >= bar for x in rates), "mean_rate": float(np.mean(rates)),
            "lowest": low.cell.name, "lowest_rate": low.rate,
            "held_out_cells": sum(r.cell.held_out for r in results)}


def plot_attribute(attribute: str, results: list[CellResult], matrix: dict, out: Path) -> Path:
    """Success per (instructed, look-alike) pair (summed over groups) beside the confusion matrix."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    inst = sorted({r.cell.instructed for r in results})
    other = sorted({r.cell.other for r in results}, key=lambda v: (len(v), v) if attribute == "distractors" else v)
    k = np.zeros((len(inst), len(other)))
    n = np.zeros_like(k)
    for r in results:
        i, j = inst.index(r.cell.instructed), other.index(r.cell.other)
        k[i, j] += r.successes
        n[i, j] += r.trials
    fig, axes = plt.subplots(1, 2, figsize=(4 + 0.7 * (len(other) + len(matrix["cols"])), 1.6 + 0.5 * len(inst)))
    rate = np.where(n > 0, k / np.maximum(n, 1), np.nan)
    axes[0].imshow(rate, vmin=0, vmax=1, cmap="RdYlGn")
    for i in range(len(inst)):
        for j in range(len(other)):
            if n[i, j]:
                axes[0].text(j, i, f"{int(k[i, j])}/{int(n[i, j])}", ha="center", va="center", fontsize=7)
    axes[0].set(xticks=range(len(other)), xticklabels=other, yticks=range(len(inst)), yticklabels=inst,
                xlabel="look-alike" if attribute != "distractors" else "distractors", ylabel="instructed",
                title=f"{attribute}: success")
    counts = np.array(matrix["counts"], dtype=float)
    frac = counts / np.maximum(counts.sum(1, keepdims=True), 1)
    axes[1].imshow(frac, vmin=0, vmax=1, cmap="Blues")
    for i in range(counts.shape[0]):
        for j in range(counts.shape[1]):
            if counts[i, j]:
                axes[1].text(j, i, f"{int(counts[i, j])}", ha="center", va="center", fontsize=7)
    axes[1].set(xticks=range(len(matrix["cols"])), xticklabels=matrix["cols"], yticks=range(len(matrix["rows"])),
                yticklabels=matrix["rows"], xlabel="acted on", title=f"{attribute}: confusion")
    for ax in axes:
        ax.tick_params(axis="x", labelrotation=45)
    fig.tight_layout()
    path = out / f"{attribute}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _markdown(summary: dict, parts: dict[str, list[CellResult]], bar: float, label: str, trials: int,
              split: str) -> str:
    lines = [f"# `delock generalize`: {label}", "", f"{trials} trials per cell on the {split} seeds; bar {bar:.0%}.", "",
             "| attribute | cells | at the bar | mean success | lowest cell | its success | held-out cells |",
             "|---|---|---|---|---|---|---|"]
    for attr, s in summary.items():
        lines.append(f"| {attr} | {s['cells']} | {s['at_bar']} | {s['mean_rate']:.2f} | `{s['lowest']}` | "
                     f"{s['lowest_rate']:.2f} | {s['held_out_cells']} |")
    below = [r for rs in parts.values() for r in rs if r.rate < bar]
    lines += ["", f"## Cells below the bar ({len(below)})", "",
              "| cell | success | 95% interval | acted on | held out |", "|---|---|---|---|---|"]
    for r in sorted(below, key=lambda r: r.rate):
        lo, hi = wilson_interval(r.successes, r.trials)
        acted = ", ".join(f"{k} {v}" for k, v in sorted(r.acted_on.items(), key=lambda kv: -kv[1]))
        lines.append(f"| `{r.cell.name}` | {r.successes}/{r.trials} | [{lo:.2f}, {hi:.2f}] | {acted} | "
                     f"{'yes' if r.cell.held_out else ''} |")
    return "\n".join(lines) + "\n"


def _load_part(path: Path, identity: dict) -> list[CellResult] | None:
    if not path.exists():
        return None
    data = read_json(path)
    if data.get("identity") != identity:
        return None
    by_name = {c.name: c for c in cells(tuple(ATTRIBUTES))}
    return [CellResult(by_name[d["cell"]], d["successes"], d["trials"], d["acted_on"]) for d in data["cells"]]


def checkpoint_policy(checkpoint: Path | None, eval_cfg: EvalConfig):
    """A tiny-backend checkpoint (default: the shipped generalist) as a plain chunk policy, and the
    suite config it was trained for (its image size and action representation)."""
    from delock.backends.tiny.backend import TINY
    from delock.backends.tiny.generalist import GENERALIST
    from delock.run import checkpoint_record

    path = Path(checkpoint or GENERALIST)
    model = TINY.load_base(path)
    suite = TABLETOP.config(image_size=model.cfg.image_size, action_repr=checkpoint_record(path).action_repr)
    policy = model_policy(model, GuidanceConfig(), flow_steps=eval_cfg.flow_steps, noise_seed=eval_cfg.noise_seed,
                          noise_scale=eval_cfg.noise_scale_for(TABLETOP.name))
    return policy, suite


def run(cfg: GeneralizeConfig) -> dict:
    torch.set_num_threads(cfg.threads)
    eval_cfg = EvalConfig(trials=1, noise_scale=cfg.noise_scale, execute_steps=cfg.execute_steps, flow_steps=cfg.flow_steps)
    policy, suite = checkpoint_policy(cfg.checkpoint, eval_cfg)
    out = Path(cfg.out)
    (out / "parts").mkdir(parents=True, exist_ok=True)
    label = str(cfg.checkpoint) if cfg.checkpoint else "delock/assets/generalist (shipped)"
    identity = {"checkpoint": label, "trials": cfg.trials, "split": cfg.split, "noise_scale": eval_cfg.noise_scale_for(TABLETOP.name),
                "execute_steps": cfg.execute_steps, "flow_steps": cfg.flow_steps}
    parts: dict[str, list[CellResult]] = {}
    for attr in cfg.attributes:
        part_path = out / "parts" / f"{attr}.json"
        results = _load_part(part_path, identity)
        if results is None:
            results = evaluate_cells(policy, cells((attr,)), cfg.trials, suite, eval_cfg, cfg.batch, cfg.split)
            atomic_write_json(part_path, {"identity": identity, "cells": [r.to_dict() for r in results]})
        parts[attr] = results
        s = _attribute_summary(results, cfg.bar)
        print(f"{attr:12s} {s['at_bar']}/{s['cells']} cells at {cfg.bar:.0%}, mean {s['mean_rate']:.2f}, "
              f"lowest {s['lowest']} {s['lowest_rate']:.2f}", flush=True)
    summary = {a: _attribute_summary(rs, cfg.bar) for a, rs in parts.items()}
    matrices = {a: confusion(rs) for a, rs in parts.items()}
    for attr, rs in parts.items():
        plot_attribute(attr, rs, matrices[attr], out)
    report = {**identity, "bar": cfg.bar, "summary": summary, "confusion": matrices,
              "cells": [r.to_dict() for rs in parts.values() for r in rs]}
    atomic_write_json(out / "generalize.json", report)
    atomic_write_bytes(out / "generalize.md", _markdown(summary, parts, cfg.bar, label, cfg.trials, cfg.split).encode())
    met = sum(s["at_bar"] for s in summary.values())
    total = sum(s["cells"] for s in summary.values())
    print(f"{met}/{total} cells at or above {cfg.bar:.0%}; {out / 'generalize.md'}")
    return report
