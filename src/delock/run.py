"""RunRecord: what a run directory (or a checkpoint directory) records about itself.

Every run's `metadata.json` is written and read here, nowhere else. The file is flat JSON: the
record's typed fields plus `extra`, everything else a run records (its trainer config, the
LeRobot path's dataset and features, a generalist's pre-training config), kept verbatim. Runs
written before the record existed carry no `schema` key and load as schema 0, with each typed
field's default where they lack it (tests/data/legacy_runs/ holds examples).
"""

from __future__ import annotations

import dataclasses
import os
import platform
import subprocess
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from delock.backends.registry import BACKENDS, DEFAULT_BACKEND
from delock.checkpoint import CheckpointError, atomic_write_json, read_json
from delock.suites.registry import DEFAULT_SUITE, SUITES

SCHEMA_VERSION = 1
METADATA = "metadata.json"
KINDS = ("posttrain", "generalist")
ACTION_REPRS = ("delta", "absolute")


@dataclass(frozen=True)
class RunRecord:
    """backend: the registry name of the model's backend (`backends.registry.BACKENDS`).
    suite: the suite its data came from (`suites.registry.SUITES`); None for a LeRobot run trained
        on a dataset no delock suite wrote (it has no simulator here: `delock eval` cannot roll it out).
    kind: "posttrain" (a post-trained run) or "generalist" (a pre-trained checkpoint).
    task, recipe: the post-training task and recipe (None for a generalist).
    trained_prompt: the prompt post-training used (one; a multi-prompt LeRobot run: None).
    negative_prompts: CPG's τ⁻ (the trained prompt(s)).
    action_repr: the action representation the model was trained on.
    guidance_scale: the w chosen for the run on validation seeds (None: not chosen; w = 1).
    base: what the run was post-trained from ("generalist" = the shipped one, else a path).
    setup: the set-up its demos came from and its evaluations run in, as its suite stores one
        (`Suite.setup_record`; None: the suite's default, as every run before set-ups existed).
    extra: everything else the run records, verbatim.
    """

    backend: str = DEFAULT_BACKEND
    suite: str | None = DEFAULT_SUITE
    kind: str = "posttrain"
    task: str | None = None
    recipe: str | None = None
    trained_prompt: str | None = None
    negative_prompts: tuple[str, ...] = ()
    action_repr: str = "absolute"
    guidance_scale: float | None = None
    base: str | None = None
    setup: Mapping[str, Any] | None = None
    extra: Mapping[str, Any] = field(default_factory=dict)
    schema: int = SCHEMA_VERSION

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"unknown backend {self.backend!r}; expected one of {list(BACKENDS)}")
        if self.suite is not None and self.suite not in SUITES:
            raise ValueError(f"unknown suite {self.suite!r}; expected one of {list(SUITES)}")
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {self.kind!r}")
        if self.action_repr not in ACTION_REPRS:
            raise ValueError(f"action_repr must be one of {ACTION_REPRS}, got {self.action_repr!r}")
        if isinstance(self.negative_prompts, str) or not all(isinstance(p, str) for p in self.negative_prompts):
            raise ValueError(f"negative_prompts must be a sequence of str, got {self.negative_prompts!r}")
        object.__setattr__(self, "negative_prompts", tuple(self.negative_prompts))
        if self.setup is not None and not isinstance(self.setup, Mapping):
            raise ValueError(f"setup must be a mapping (a suite's set-up record) or None, got {self.setup!r}")
        if self.guidance_scale is not None and not self.guidance_scale >= 0:
            raise ValueError(f"guidance_scale must be >= 0, got {self.guidance_scale}")
        if not 0 <= self.schema <= SCHEMA_VERSION:
            raise ValueError(f"run record schema {self.schema}: this delock reads schemas 0 to {SCHEMA_VERSION} "
                             "(a newer delock wrote it)")
        clash = set(self.extra) & _FIELDS
        if clash:
            raise ValueError(f"extra repeats record fields {sorted(clash)}")

    # ---- JSON -------------------------------------------------------------------------------
    def to_json(self) -> dict[str, Any]:
        """The flat metadata.json object (typed fields first, then extra)."""
        typed = {f: getattr(self, f) for f in _ORDER if getattr(self, f) is not None or f == "suite"}
        typed["negative_prompts"] = list(self.negative_prompts)
        return {**typed, **self.extra}

    @classmethod
    def from_json(cls, data: Mapping[str, Any], source: str = "metadata") -> "RunRecord":
        """A record from a metadata.json object; a run written before the record is schema 0."""
        if not isinstance(data, Mapping):
            raise CheckpointError(f"{source}: expected a JSON object, got {type(data).__name__}")
        data = dict(data)
        known = {k: data.pop(k) for k in list(data) if k in _FIELDS}
        known.setdefault("schema", 0)
        if "negative_prompts" not in known and known.get("trained_prompt"):
            known["negative_prompts"] = [known["trained_prompt"]]
        if "suite" not in known and known.get("backend", DEFAULT_BACKEND) != DEFAULT_BACKEND:
            known["suite"] = None  # a LeRobot run of schema 0 recorded its suite only when its data had one
        if "kind" not in known:
            known["kind"] = "posttrain" if "recipe" in known else "generalist"
        try:
            return cls(**known, extra=data)
        except (TypeError, ValueError) as err:
            raise CheckpointError(f"{source}: {err}") from None

    # ---- access ----------------------------------------------------------------------------
    def get(self, key: str, default: Any = None) -> Any:
        """A typed field or an extra key (None values count as absent)."""
        value = getattr(self, key) if key in _FIELDS else self.extra.get(key)
        return default if value is None else value

    def replace(self, **changes: Any) -> "RunRecord":
        """A copy with typed fields and extra keys changed (an extra key set to None is dropped)."""
        typed = {k: v for k, v in changes.items() if k in _FIELDS}
        extra = {**self.extra, **{k: v for k, v in changes.items() if k not in _FIELDS}}
        extra = {k: v for k, v in extra.items() if v is not None}
        return dataclasses.replace(self, **typed, extra=extra)


def as_record(record: RunRecord | Mapping[str, Any]) -> RunRecord:
    """A record as it is; a metadata.json object read as one (schema 0 when it names none)."""
    return record if isinstance(record, RunRecord) else RunRecord.from_json(record)


_ORDER = ("schema", "backend", "suite", "kind", "task", "recipe", "trained_prompt", "negative_prompts", "action_repr",
          "guidance_scale", "base", "setup")
_FIELDS = frozenset(_ORDER)


def record_path(path: str | Path) -> Path:
    """The metadata.json of a run directory, or of a checkpoint directory (model/ of a run)."""
    path = Path(path)
    return path / METADATA


def has_record(path: str | Path) -> bool:
    return record_path(path).is_file()


def read_record(path: str | Path) -> RunRecord:
    """The record of a run (or checkpoint) directory; a clear error when it has none or it is corrupt."""
    meta = record_path(path)
    if not meta.is_file():
        raise CheckpointError(f"{path} has no {METADATA}: not a delock run or checkpoint")
    return RunRecord.from_json(read_json(meta), source=str(meta))


def write_record(path: str | Path, record: RunRecord) -> Path:
    """Write the record atomically as `path`/metadata.json."""
    out = record_path(path)
    atomic_write_json(out, record.to_json())
    return out


class LoadedRun(NamedTuple):
    """A run's chunk sampler (its backend's) and its record: `policy, record = load_run(path)`."""

    policy: Any
    record: RunRecord


def load_run(path: str | Path, device: str | None = None, record: RunRecord | None = None) -> LoadedRun:
    """Any run (or checkpoint directory with a record) through its backend: the one loader of
    `delock eval`, `delock serve` and the analysis tools. A directory without a record is a bare
    tiny checkpoint (config.json), read with the record's defaults. `record`: the run's, when the
    caller has read it already."""
    from delock.backends.registry import get_backend

    path = Path(path)
    if record is None:
        found = next((p for p in (path, path / "model") if has_record(p)), None)
        record = read_record(found) if found is not None else RunRecord(kind="generalist")
    backend = get_backend(record.backend)
    backend.check_available()
    return LoadedRun(backend.load_run(path, record, device), record)


def checkpoint_record(path: str | Path) -> RunRecord:
    """The record of a checkpoint (a generalist's model directory); a bare checkpoint without one
    reads as a tabletop generalist with the record's defaults."""
    return read_record(path) if has_record(path) else RunRecord(kind="generalist")


def cpu_name() -> str:
    """The CPU's model name (/proc/cpuinfo's, else the platform's): what a run's timing was taken on."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return cpu


def machine_line() -> str:
    """The CPU, its logical CPU count and the OS: the machine a run's numbers were taken on."""
    return f"{cpu_name()}, {os.cpu_count()} logical CPUs, {platform.system()} {platform.release()}"


def git(*args: str, where: Path | None = None) -> str:
    """A git command's output in `where` (default: the working directory); raises outside a checkout."""
    return subprocess.run(["git", *args], capture_output=True, text=True, check=True, cwd=where).stdout.strip()


def git_state(where: Path | None = None) -> tuple[str | None, bool | None]:
    """The repository's commit at `where` (default: the working directory) and whether its tracked
    files differ from it; (None, None) outside a git checkout."""
    try:
        return git("rev-parse", "HEAD", where=where), git("status", "--porcelain", "--untracked-files=no", where=where) != ""
    except (OSError, subprocess.CalledProcessError):
        return None, None


INVOCATIONS = "invocations.json"


def record_invocation(out: Path, **fields) -> dict:
    """Append this invocation (UTC start, commit, uncommitted changes, machine, `fields`) to
    `out`/invocations.json: a run made by several invocations (shards, resumes) keeps each one's."""
    commit, dirty = git_state()
    entry = {"started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "commit": commit,
             "uncommitted_changes": dirty, "machine": machine_line(), **fields}
    path = Path(out) / INVOCATIONS
    earlier = read_json(path)["invocations"] if path.exists() else []
    atomic_write_json(path, {"invocations": [*earlier, entry]})
    return entry
