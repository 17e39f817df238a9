"""`delock publish`: a reproduce run's evidence copied without its checkpoints, with provenance;
bad input refused before anything is written."""

import json
import shutil

import pytest

from delock.cli import main
from delock.publish import PublishConfig, evidence_files, publish, repo_root, unfinished_jobs
from delock.run import record_invocation


def _run(tmp_path, extra_mb: float = 0.0):
    run = tmp_path / "results" / "2026-12-24"
    (run / "jobs" / "lam_sweep").mkdir(parents=True)
    (run / "runs" / "T2-sft-s0" / "model").mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"seeds": 1, "quick": True}))
    (run / "results.json").write_text(json.dumps({"jobs": [{"task": "T2", "recipe": "sft"}]}))
    (run / "tables.md").write_text("# Lock-in benchmark\nrun: date 2026-12-24, 1 training seed(s)\n## Table 2\n")
    (run / "jobs" / "T2-sft-s0.json").write_text("{}")
    (run / "jobs" / "lam_sweep" / "T2-delock_no_cpg-s0-lam0.01.json").write_text("{}")
    (run / "table2.png").write_bytes(b"\x89PNG" + b"\0" * int(extra_mb * 2**20))
    (run / "runs" / "T2-sft-s0" / "model" / "model.safetensors").write_bytes(b"\0" * 1024)
    (run / "runs" / "T2-sft-s0" / "metadata.json").write_text("{}")
    (run / "trainings" / "T2-vision_train-full-s0" / "checkpoint").mkdir(parents=True)
    (run / "trainings" / "T2-vision_train-full-s0" / "metrics.jsonl").write_text("{}\n")
    (run / "trainings" / "T2-vision_train-full-s0" / "checkpoint" / "optimizer.pt").write_bytes(b"\0")
    (run / "stray.safetensors").write_bytes(b"\0" * 16)
    (run / "jobs" / ".T2-sft-s0.json.tmp").write_text("{")
    return run


def test_publish_copies_the_evidence_and_no_checkpoint(tmp_path):
    run = _run(tmp_path)
    to = tmp_path / "docs" / "results" / "v7-quick"
    publish(PublishConfig(run=run, to=to))
    copied = sorted(str(p.relative_to(to)) for p in to.rglob("*") if p.is_file())
    assert copied == ["README.md", "config.json", "jobs/T2-sft-s0.json", "jobs/lam_sweep/T2-delock_no_cpg-s0-lam0.01.json",
                      "provenance.json", "results.json", "table2.png", "tables.md"]
    record = json.loads((to / "provenance.json").read_text())
    assert record["run_date"] == "2026-12-24" and record["config"] == {"seeds": 1, "quick": True}
    assert record["machine"] and not any(f.startswith(("runs/", "trainings/")) for f in record["files"])
    assert "not committed" in (to / "README.md").read_text()
    assert not list(to.parent.glob(".*publishing*"))  # moved into place whole
    assert [str(f) for f in evidence_files(run)] == sorted(record["files"])


def test_publish_refuses_before_writing(tmp_path):
    run = _run(tmp_path, extra_mb=1.5)
    to = tmp_path / "out"
    with pytest.raises(ValueError, match="over --max-mb 1"):
        publish(PublishConfig(run=run, to=to, max_mb=1))
    assert not to.exists() and not list(tmp_path.glob(".out*"))
    (run / "tables.md").unlink()  # a run still in progress
    with pytest.raises(ValueError, match="not a finished `delock reproduce` run: no tables.md"):
        publish(PublishConfig(run=run, to=to))
    with pytest.raises(FileNotFoundError, match="no run directory"):
        publish(PublishConfig(run=tmp_path / "nowhere", to=to))
    with pytest.raises(ValueError, match="max_mb"):
        PublishConfig(run=run, to=to, max_mb=0)


def test_publish_keeps_an_existing_destination_unless_forced(tmp_path):
    run = _run(tmp_path)
    to = tmp_path / "dest"
    to.mkdir()
    (to / "keep.md").write_text("earlier")
    with pytest.raises(FileExistsError, match="--force"):
        publish(PublishConfig(run=run, to=to))
    assert (to / "keep.md").exists()
    main(["publish", "--run", str(run), "--to", str(to), "--force"])  # through the command line
    assert not (to / "keep.md").exists() and (to / "tables.md").exists()
    (run / "results.json").write_text("{")  # a corrupt report is named, not copied
    with pytest.raises(Exception, match="corrupt JSON"):
        publish(PublishConfig(run=run, to=tmp_path / "other"))


def test_publish_names_the_runs_commits_and_drops_machine_paths(tmp_path):
    """A run's config holds the generalist's absolute path (the checkout's, on the machine it ran on):
    the copy names it relative to the checkout; the commits the run's invocations ran at are named."""
    run = _run(tmp_path)
    absolute = repo_root() / "src" / "delock" / "assets" / "generalist"
    (run / "config.json").write_text(json.dumps({"seeds": 1, "base": str(absolute)}))
    first = record_invocation(run, shard="0/2", report_only=False)
    record_invocation(run, shard="1/2", report_only=False)
    to = tmp_path / "published"
    publish(PublishConfig(run=run, to=to))
    assert json.loads((to / "config.json").read_text())["base"] == "src/delock/assets/generalist"
    record = json.loads((to / "provenance.json").read_text())
    assert record["config"]["base"] == "src/delock/assets/generalist"
    assert str(repo_root()) not in (to / "provenance.json").read_text()
    assert len(json.loads((to / "invocations.json").read_text())["invocations"]) == 2
    if first["commit"]:  # inside a git checkout (CI's clone is one)
        assert record["run_commits"] == [first["commit"]] and f"run at commit {first['commit']}" in (to / "README.md").read_text()
    # a run from before invocations.json says so
    (run / "invocations.json").unlink()
    publish(PublishConfig(run=run, to=to, force=True))
    assert "commit not recorded" in (to / "README.md").read_text()


def test_publish_copies_json_compact_and_counts_it_as_copied(tmp_path):
    """A three-seed run's per-trial records are half indentation: the copy keeps every value,
    without it, and the size cap counts what is copied (refused before this change: 1.3 MB indented)."""
    run = _run(tmp_path)
    trials = [{"seed": 900000 + i, "success": bool(i % 3), "acted_on": "left plate"} for i in range(12_000)]
    report = {"jobs": [{"task": "T6", "recipe": "sft", "per_trial": trials}]}
    (run / "results.json").write_text(json.dumps(report, indent=2, sort_keys=True))
    assert (run / "results.json").stat().st_size > 1.2 * 2**20
    to = tmp_path / "compact"
    publish(PublishConfig(run=run, to=to, max_mb=1))
    copied = (to / "results.json").read_text()
    assert json.loads(copied) == report and "\n " not in copied and len(copied) < 0.8 * 2**20
    record = json.loads((to / "provenance.json").read_text())
    assert record["bytes"] == sum((to / f).stat().st_size for f in record["files"])


def test_an_unfinished_run_is_published_only_as_in_progress_and_resumes_from_the_copy(tmp_path):
    """A run too long for one machine's session: its finished jobs and state are committed under a
    README that says it is no result, and a run directory made from the copy skips those jobs."""
    from delock.reproduce import Job

    run = _run(tmp_path)
    cfg = {"seeds": 2, "tasks": ["T2"], "recipes": ["sft"], "quick": True}
    (run / "config.json").write_text(json.dumps(cfg))
    (run / "jobs" / "T2-sft-s0.json").write_text(json.dumps({"job": {"recipe": "sft", "task": "T2", "seed": 0},
                                                              "conditions": []}, indent=2))
    (run / "results.json").write_text(json.dumps({"missing_jobs": ["T2-sft-s1"]}))  # a stale partial report
    to = tmp_path / "docs" / "results" / "v2-in-progress"
    with pytest.raises(ValueError, match="lacks 1 job"):  # without the flag: refused, as before
        publish(PublishConfig(run=run, to=to))
    main(["publish", "--run", str(run), "--to", str(to), "--in-progress"])
    copied = sorted(str(p.relative_to(to)) for p in to.rglob("*") if p.is_file())
    assert copied == ["README.md", "config.json", "jobs/T2-sft-s0.json", "jobs/lam_sweep/T2-delock_no_cpg-s0-lam0.01.json",
                      "provenance.json"]
    readme = (to / "README.md").read_text()
    assert "**IN PROGRESS: 1 job(s) missing**" in readme and "cite nothing" in readme and "--in-progress" in readme
    assert json.loads((to / "provenance.json").read_text())["in_progress"] == {"missing_jobs": ["T2-sft-s1"]}
    # back into a run directory: the published job counts as done, the copy's own README/provenance are not evidence
    resumed = tmp_path / "results" / "resumed"
    shutil.copytree(to, resumed)
    # reproduce skips a job whose file exists at its path; the compact copy reads back as the same job
    assert (resumed / "jobs" / Job("sft", "T2", 0).path).exists() and not (resumed / "jobs" / Job("sft", "T2", 1).path).exists()
    assert unfinished_jobs(resumed) == ["T2-sft-s1"]
    assert "README.md" not in [str(f) for f in evidence_files(resumed)]
    # a finished run is not published as in progress; a folder that is no reproduce run is named
    (run / "jobs" / "T2-sft-s1.json").write_text(json.dumps({"job": {"recipe": "sft", "task": "T2", "seed": 1},
                                                              "conditions": []}))
    with pytest.raises(ValueError, match="has every job: publish it without --in-progress"):
        publish(PublishConfig(run=run, to=tmp_path / "again", in_progress=True))
    (run / "config.json").write_text(json.dumps({"quick": True}))
    with pytest.raises(ValueError, match="not a `delock reproduce` run"):
        publish(PublishConfig(run=run, to=tmp_path / "again", in_progress=True))
    assert not (tmp_path / "again").exists()
