"""`delock publish --run results/<run> --to docs/results/<name>`: a reproduce run's evidence, to commit.

A `delock reproduce` directory holds its tables and JSON beside the post-trained checkpoints.
The docs may cite only what is committed, so this copies the evidence, and nothing else, into a
folder of the repository: `tables.md`, `results.json`, `config.json`, λ's sweep, every per-job
JSON, the figures and the analysis files; never `trainings/` or `runs/` (the checkpoints) or any
weights. JSON files are copied compact (the same value, without the indentation that makes up half
of a three-seed run's per-trial records). It adds
`provenance.json` and a `README.md` that say which run, commits (the run's, from its
`invocations.json`, and the one it was published at), machine and date; absolute paths into the
checkout are rewritten as relative ones. Refused before
anything is written: a folder that is not a finished reproduce run (no report, or one that lacks
jobs), a destination that exists
(unless `--force`), evidence over `--max-mb` (the issue's cap for a run: 5 MB; counted as copied). The copy is
written beside the destination and moved into place whole.

`--in-progress` publishes an unfinished run instead (no report needed, only its `config.json`): its
finished jobs, λ sweep and state, under a README that says at its top how many jobs are missing and
that nothing in it is a result. It carries a run too long for one machine's session to the next:
copy the folder back into a run directory and rerun the run's command; finished jobs are skipped.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

from delock.checkpoint import atomic_write_json, read_json, replace_dir
from delock.report import load_jobs, missing_jobs
from delock.run import INVOCATIONS, git, git_state, machine_line

# What a reproduce run writes that is not evidence: its trainings and runs (checkpoints, optimiser
# states, adapters), and weights anywhere.
SKIPPED_DIRS: frozenset[str] = frozenset({"runs", "trainings"})
SKIPPED_SUFFIXES: frozenset[str] = frozenset({".safetensors", ".pt", ".pth", ".bin", ".ckpt", ".npz", ".npy"})
REQUIRED: tuple[str, ...] = ("results.json", "tables.md", "config.json")
# What publish itself writes: a run resumed from an in-progress copy holds them; each publish writes its own.
PUBLISHED: frozenset[str] = frozenset({"README.md", "provenance.json"})
# What an unfinished run's report would say is no result yet: an in-progress publish leaves it out.
REPORT_JSON: frozenset[str] = frozenset({"results.json", "analysis.json"})
TEXT_SUFFIXES: frozenset[str] = frozenset({".json", ".md", ".txt", ".csv"})


@dataclass(frozen=True)
class PublishConfig:
    """Copy a reproduce run's tables, JSON and figures (no checkpoints) into the repository."""

    run: Path
    """a `delock reproduce` output directory"""
    to: Path
    """where its evidence goes, e.g. docs/results/<name>"""
    max_mb: float = 5.0
    """refuse evidence larger than this"""
    force: bool = False
    """replace an existing destination"""
    in_progress: bool = False
    """publish an unfinished run's finished jobs and state (to resume elsewhere), marked as no result"""

    def __post_init__(self) -> None:
        if not self.max_mb > 0:
            raise ValueError(f"max_mb must be > 0, got {self.max_mb}")


def evidence_files(run: Path) -> list[Path]:
    """The run's files that are evidence, relative to it, sorted."""
    out = []
    for path in sorted(run.rglob("*")):
        rel = path.relative_to(run)
        if not path.is_file() or SKIPPED_DIRS & set(rel.parts[:-1]) or path.suffix in SKIPPED_SUFFIXES:
            continue
        if any(part.startswith(".") for part in rel.parts):  # half-written temporaries of atomic writes
            continue
        if rel.name in PUBLISHED and len(rel.parts) == 1:
            continue
        out.append(rel)
    return out


def state_files(files: list[Path]) -> list[Path]:
    """Of an unfinished run's files, the state a resume needs: the jobs and the run's own JSON
    (configuration, budget, set-up, λ sweep, invocations); no report, tables or figures."""
    return [f for f in files if f.parts[0] == "jobs" or (len(f.parts) == 1 and f.suffix == ".json"
                                                          and f.name not in REPORT_JSON)]


def published_bytes(path: Path) -> bytes | None:
    """A JSON file's content as it is copied: the same value, compact; None for any other file
    (copied byte for byte). A corrupt file is named here."""
    if path.suffix != ".json":
        return None
    return (json.dumps(read_json(path), sort_keys=True, separators=(",", ":")) + "\n").encode()


def repo_root() -> Path:
    """The checkout the evidence is copied into (git's top level, else the working directory)."""
    try:
        return Path(git("rev-parse", "--show-toplevel")).resolve()
    except (OSError, subprocess.CalledProcessError):
        return Path.cwd().resolve()


def without_root(path: Path, roots: tuple[Path, ...]) -> None:
    """Rewrite a copied text file's absolute paths under `roots` (the checkout, the package's) as
    relative ones: the evidence names the project's files, not the machine it ran on."""
    if path.suffix not in TEXT_SUFFIXES:
        return
    text = new = path.read_text()
    for root in roots:
        new = new.replace(f"{root}{os.sep}", "").replace(str(root), ".")
    if new != text:
        path.write_text(new)


def _run_date(tables: str) -> str | None:
    """The date the run's report names in its header ("date YYYY-MM-DD")."""
    for word, nxt in zip(tables.split(), tables.split()[1:]):
        if word == "date" and len(nxt.rstrip(",")) == 10:
            return nxt.rstrip(",")
    return None


def unfinished_jobs(run: Path) -> list[str]:
    """The (recipe, task, seed) jobs the run's configuration names that have no result yet."""
    cfg = read_json(run / "config.json")
    names = ("seeds", "tasks", "recipes")
    if not all(k in cfg for k in names):
        raise ValueError(f"{run}/config.json names no {', '.join(names)}: not a `delock reproduce` run")
    return missing_jobs(load_jobs(run), SimpleNamespace(**{k: cfg[k] for k in names}))


def check_unfinished(run: Path) -> list[str]:
    """An in-progress publish: a reproduce run's directory with jobs still missing (returned)."""
    if not run.is_dir():
        raise FileNotFoundError(f"no run directory {run}")
    if not (run / "config.json").is_file():
        raise ValueError(f"{run} has no config.json: not a `delock reproduce` run")
    if not (missing := unfinished_jobs(run)):
        raise ValueError(f"{run} has every job: publish it without --in-progress "
                         "(after `delock reproduce --report-only` writes its report)")
    return missing


def check_run(run: Path) -> None:
    if not run.is_dir():
        raise FileNotFoundError(f"no run directory {run}")
    missing = [name for name in REQUIRED if not (run / name).is_file()]
    if missing:
        raise ValueError(f"{run} is not a finished `delock reproduce` run: no {', '.join(missing)} "
                         "(a run still in progress, or another folder)")
    report = read_json(run / "results.json")  # a corrupt report is named here, not copied
    if missing := report.get("missing_jobs"):  # reports from before the key are of finished runs
        raise ValueError(f"{run} is not a finished `delock reproduce` run: its report lacks {len(missing)} job(s) "
                         f"({', '.join(missing[:3])}{', ...' if len(missing) > 3 else ''}); finish or merge it, then "
                         "`delock reproduce --report-only`")


def publish(cfg: PublishConfig) -> Path:
    run, to = Path(cfg.run), Path(cfg.to)
    unfinished = check_unfinished(run) if cfg.in_progress else None
    if unfinished is None:
        check_run(run)
    if to.exists() and not cfg.force:
        raise FileExistsError(f"{to} exists; pass --force to replace it")
    if to.resolve().is_relative_to(run.resolve()):
        raise ValueError(f"the destination {to} lies inside the run {run}")
    files = evidence_files(run) if unfinished is None else state_files(evidence_files(run))
    compact = {f: published_bytes(run / f) for f in files}  # read once: sized here, written below
    sizes = {f: (run / f).stat().st_size if c is None else len(c) for f, c in compact.items()}
    size = sum(sizes.values())
    if size > cfg.max_mb * 2**20:
        largest = sorted(files, key=lambda f: -sizes[f])[:5]
        raise ValueError(f"{run}'s evidence is {size / 2**20:.1f} MB, over --max-mb {cfg.max_mb:g}; largest: "
                         + ", ".join(f"{f} ({sizes[f] / 2**20:.1f} MB)" for f in largest))
    tmp = to.parent / f".{to.name}.publishing"
    shutil.rmtree(tmp, ignore_errors=True)
    source = Path(__file__).resolve().parents[2]  # the checkout delock runs from, when it is one
    roots = tuple(dict.fromkeys((repo_root(), *([source] if (source / "pyproject.toml").is_file() else []))))
    for rel in files:
        (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
        if compact[rel] is None:
            shutil.copy2(run / rel, tmp / rel)
        else:
            (tmp / rel).write_bytes(compact[rel])
        without_root(tmp / rel, roots)
    commit, dirty = git_state()
    tables = (run / "tables.md").read_text() if (run / "tables.md").is_file() else ""
    invocations = read_json(tmp / INVOCATIONS)["invocations"] if (tmp / INVOCATIONS).exists() else []
    run_commits = list(dict.fromkeys(i["commit"] for i in invocations if i.get("commit")))
    record = {"run": str(run), "run_date": _run_date(tables), "run_commits": run_commits,
              "published": time.strftime("%Y-%m-%d"), "commit": commit, "uncommitted_changes": dirty,
              "machine": machine_line(), "config": read_json(tmp / "config.json"),
              "files": [str(f) for f in files], "bytes": size}
    if unfinished is not None:
        record["in_progress"] = {"missing_jobs": unfinished}
    atomic_write_json(tmp / "provenance.json", record)
    ran = (f"run at commit {', '.join(run_commits)} ({len(invocations)} invocation(s): `{INVOCATIONS}`)"
           if run_commits else "its commit not recorded (a run from before `invocations.json`)")
    readme = (f"# {to.name}: a `delock reproduce` run's evidence\n\n" if unfinished is None else
              f"# {to.name}: an unfinished `delock reproduce` run\n\n**IN PROGRESS: {len(unfinished)} job(s) "
              f"missing** (`provenance.json` names them). Nothing here is a result: cite nothing from it. It "
              f"carries the finished jobs to the next machine: copy this folder into a run directory and rerun "
              f"the run's command (`config.json`, `invocations.json`); finished jobs are skipped.\n\n")
    started = [i["started"][:10] for i in invocations if i.get("started")]
    run_date = record["run_date"] or (started[0] if started else None)
    contents = ("its tables `tables.md`; every job's JSON under `jobs/`" if unfinished is None
                else "its finished jobs' JSON under `jobs/`, no tables")
    readme += (f"Copied by `delock publish --run {run} --to {to}{' --in-progress' if unfinished is not None else ''}` "
               f"from the run directory `{run}` (not committed: its checkpoints stay with it). Run date "
               f"{run_date or 'unknown'}, {ran}; published {record['published']} at commit {commit or 'unknown'}"
               f"{' with uncommitted changes' if dirty else ''}; machine: {record['machine']}. The run's resolved "
               f"configuration is `config.json`; {contents}; {len(files)} files, {size / 2**20:.2f} MB "
               "(`provenance.json`).\n")
    (tmp / "README.md").write_text(readme)
    replace_dir(tmp, to)
    print(f"published {len(files)} files ({size / 2**20:.2f} MB) of {run} to {to}")
    return to


def run(cfg: PublishConfig) -> Path:
    return publish(cfg)
