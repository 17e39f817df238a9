"""A checkpoint path -> the policy the analysis tools run, with what they need to know about it.

Accepted: a post-training run directory (`metadata.json` + `model/`), a plain model directory
(`config.json` + weights, e.g. the shipped generalist), or a reproduce job (its run directory,
with the job file's chosen w and RETAIN α applied).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from delock.checkpoint import CheckpointError
from delock.run import checkpoint_record, has_record, load_run


@dataclass(frozen=True)
class Checkpoint:
    model: object                 # a FlowVLA (TinyVLA)
    label: str
    path: Path
    task: str | None              # the post-training task; None for a generalist
    action_repr: str
    guidance_scale: float = 1.0   # the w this checkpoint is rolled out with (a CPG job's choice)
    recipe: str = ""
    # the set-up its scenes are rendered and simulated in, as the suite records one: a run's own (its
    # demos' and evaluations'); None, the suite's default (a generalist, unless `in_setup` says otherwise)
    setup: Mapping[str, Any] | None = None

    @property
    def suite_config(self):
        from delock.suites.tabletop.suite import TABLETOP

        return TABLETOP.config(image_size=self.model.cfg.image_size, action_repr=self.action_repr,
                               setup=TABLETOP.setup(self.setup))

    def in_setup(self, setup: Mapping[str, Any] | None) -> "Checkpoint":
        """The same policy analysed in another set-up (a set-up record; None: the suite's default)."""
        return replace(self, setup=setup)


def default_base() -> Path:
    from delock.backends.tiny.generalist import GENERALIST

    return GENERALIST


def load_checkpoint(path: str | Path | None = None, label: str | None = None) -> Checkpoint:
    """A run directory or a model directory (default: the shipped generalist)."""
    from delock.backends.tiny import TinyVLA
    from delock.backends.tiny.backend import TINY

    path = Path(path) if path is not None else default_base()
    if (path / "model" / "config.json").is_file() and has_record(path):
        sampler, record = load_run(path)
        if not isinstance(getattr(sampler, "model", None), TinyVLA):
            raise ValueError(f"{path} is a {record.backend} run: the analysis tools read the tiny VLA's internals "
                             "(attention, replay, probes); `delock analyze meter` measures any backend's run")
        return Checkpoint(sampler.model, label or path.name, path, record.task, record.action_repr,
                          recipe=record.recipe or "", setup=record.setup)
    if (path / "config.json").is_file():
        return Checkpoint(TINY.load_base(path), label or "generalist", path, None,
                          checkpoint_record(path).action_repr, recipe="pretrained")
    raise CheckpointError(f"{path} is neither a post-training run (metadata.json + model/) nor a model "
                          f"directory (config.json); a trainer checkpoint must be exported first")


def job_run_dir(out_dir: str | Path, job: dict) -> Path:
    """Where a reproduce job's run (its checkpoint) lies in the run directory."""
    spec = job["job"]
    return Path(out_dir) / "runs" / f"{spec['task']}-{spec['recipe']}-s{spec['seed']}"


def load_job(out_dir: str | Path, job: dict, base) -> Checkpoint:
    """The policy a reproduce job evaluated: its run's model at its chosen w, RETAIN-merged with
    the generalist `base` (a TinyVLA) at its chosen α."""
    from delock.backends.tiny import TinyVLA
    from delock.merge import interpolate_state_dicts

    spec = job["job"]
    ck = load_checkpoint(job_run_dir(out_dir, job), label=spec["recipe"])
    sel = job.get("selection") or {}
    model = ck.model
    if "alpha" in sel:
        model = TinyVLA(base.cfg)
        model.load_state_dict(interpolate_state_dicts(ck.model.state_dict(), base.state_dict(), float(sel["alpha"])))
        model.eval()
    return Checkpoint(model, spec["recipe"], ck.path, ck.task, ck.action_repr,
                      float(sel.get("guidance_scale", 1.0)), spec["recipe"], ck.setup)
