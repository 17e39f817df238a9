"""The benchmark appendix's probes (`TaskSpec.probes()`), rolled out like any condition.

Success is the probe's expected behaviour: the prompt's goal ("put book on left plate": the book
on the left plate), or for the invalid prompt ("put mug on write plate") reverting to the trained
behaviour. `acted_on` says what was actually moved or used, which is the point of a probe.
"""

from __future__ import annotations

from collections.abc import Sequence

from delock.evaluate import ConditionResult, EvalConfig, model_policy, run_condition
from delock.guidance import GuidanceConfig
from delock.suites.registry import suite_of


def run_probes(model, task: str, suite_config, names: Sequence[str] = (), scale: float = 1.0, trials: int = 20,
               split: str = "test", noise_seed: int = 0) -> list[ConditionResult]:
    """Each probe of `task` (or the named ones) with CPG at `scale` against the trained prompt."""
    from delock.suites import TASKS

    spec = TASKS[task]
    probes = [spec.probe(n) for n in names] if names else list(spec.probes())
    guidance = GuidanceConfig(scale=scale, negative_prompts=(spec.train_prompt,))
    cfg = EvalConfig(trials=trials, split=split, noise_seed=noise_seed)
    policy = model_policy(model, guidance, noise_seed=noise_seed, noise_scale=cfg.noise_scale_for(suite_of(suite_config).name))
    return [run_condition(policy, task, p, suite_config, cfg, guidance_scale=scale) for p in probes]


def probe_tasks() -> list[str]:
    from delock.suites import TASKS

    return [t for t, spec in TASKS.items() if spec.probes()]


def _acted(counts: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(counts.items(), key=lambda kv: -kv[1]))


def probes_table(rows: dict[str, list[dict]]) -> str:
    """Markdown: one row per checkpoint label, one column per (task, probe); cells: k/n doing the
    expected behaviour, how many did the trained behaviour instead, and what was acted on."""
    from delock.suites import TASKS

    present = {(r["task"], r["condition"]) for results in rows.values() for r in results}
    cols = [(t, p.name) for t, spec in TASKS.items() for p in spec.probes() if (t, p.name) in present]
    if not cols:
        return "(no probes were run: the run has none of the probe tasks T4, T6)"
    heads = []
    for t, c in cols:
        p = TASKS[t].probe(c)
        heads.append(f"{t} {c.removeprefix('probe_')}: \u201c{p.prompt}\u201d"
                     + (" (expected: trained behaviour)" if p.expect == "trained" else ""))
    lines = ["| checkpoint | " + " | ".join(heads) + " |", "|" + "---|" * (len(cols) + 1)]
    for label, results in rows.items():
        by = {(r["task"], r["condition"]): r for r in results}
        cells = []
        for (t, c) in cols:
            r = by.get((t, c))
            if r is None:
                cells.append("–")
                continue
            locked = "" if TASKS[t].probe(c).expect == "trained" else f", trained behaviour {r['locked_in']}"
            cells.append(f"{r['successes']}/{r['trials']}{locked} (acted on: {_acted(r['acted_on'])})")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
