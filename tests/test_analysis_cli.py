"""Every analysis command from the CLI on a generalist and on a post-trained run (debug models),
and `write_analysis` on a constructed reproduce directory."""

import json
from types import SimpleNamespace

import pytest
import torch

from delock.analysis import write_analysis
from delock.analysis.checkpoints import load_checkpoint, load_job
from delock.backends.tiny import TinyVLA, TinyVLAConfig
from delock.checkpoint import CheckpointError, atomic_write_json
from delock.cli import main
from delock.pretrain import vocabulary
from delock.suites import TASKS


def debug_model(seed: int) -> TinyVLA:
    torch.manual_seed(seed)
    return TinyVLA(TinyVLAConfig.preset("debug", words=vocabulary([]))).eval()


def make_run(root, task: str, recipe: str, seed: int):
    run = root / "runs" / f"{task}-{recipe}-s0"
    meta = {"task": task, "recipe": recipe, "action_repr": "absolute", "negative_prompts": [TASKS[task].train_prompt]}
    debug_model(seed).save_pretrained(run / "model", metadata=meta)
    atomic_write_json(run / "metadata.json", meta)
    return run


def conditions(tasks, k: int):
    return [{"task": t, "condition": c.name, "successes": k, "trials": 10} for t in tasks for c in TASKS[t].conditions()]


@pytest.fixture(scope="module")
def reproduce_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("reproduce")
    debug_model(0).save_pretrained(root / "generalist", metadata={"kind": "generalist", "action_repr": "absolute"})
    for i, (task, recipe, selection) in enumerate([("T3", "sft", {"guidance_scale": 1.0}),
                                                   ("T7", "delock", {"guidance_scale": 2.0}),
                                                   ("T6", "retain", {"guidance_scale": 1.0, "alpha": 0.5})]):
        make_run(root, task, recipe, i + 1)
        atomic_write_json(root / "jobs" / f"{task}-{recipe}-s0.json",
                          {"job": {"recipe": recipe, "task": task, "seed": 0}, "selection": selection,
                           "conditions": conditions([task], 3 + i)})
    atomic_write_json(root / "jobs" / "generalist.json", {"job": {"recipe": "pretrained", "task": "all", "seed": 0},
                                                          "conditions": conditions(list(TASKS), 8)})
    return root


def test_checkpoints_load_runs_models_and_jobs(reproduce_dir):
    gen = load_checkpoint(reproduce_dir / "generalist")
    assert gen.task is None and gen.label == "generalist" and gen.action_repr == "absolute"
    run = load_checkpoint(reproduce_dir / "runs" / "T7-delock-s0")
    assert run.task == "T7" and run.recipe == "delock"
    job = json.loads((reproduce_dir / "jobs" / "T6-retain-s0.json").read_text())
    merged = load_job(reproduce_dir, job, gen.model)
    raw = load_checkpoint(reproduce_dir / "runs" / "T6-retain-s0").model
    w = "prefix.blocks.0.attn.q_proj.weight"
    assert torch.allclose(merged.model.state_dict()[w], (raw.state_dict()[w] + gen.model.state_dict()[w]) / 2)
    with pytest.raises(CheckpointError, match="neither"):
        load_checkpoint(reproduce_dir / "jobs")


def test_every_command_runs_on_a_generalist_and_a_run(reproduce_dir, tmp_path):
    gen, run = str(reproduce_dir / "generalist"), str(reproduce_dir / "runs" / "T7-delock-s0")
    main(["analyze", "attention", "--checkpoint", gen, "--compare", str(reproduce_dir / "runs" / "T3-sft-s0"),
          "--scenes", "3", "--out", str(tmp_path / "att.png")])
    att = json.loads((tmp_path / "att.json").read_text())
    assert [r["label"] for r in att["rows"]] == ["generalist", "T3-sft-s0"] and (tmp_path / "att.png").exists()
    main(["analyze", "replay", "--checkpoint", run, "--trials", "2", "--show", "1", "--out", str(tmp_path / "r.png")])
    rep = json.loads((tmp_path / "r.json").read_text())
    assert set(rep["scales"]) == {"1", "2"} and rep["trials"] == 2
    main(["analyze", "meter", "--checkpoint", run, "--reference", gen, "--episodes", "3", "--out", str(tmp_path / "m.json")])
    rows = json.loads((tmp_path / "m.json").read_text())["rows"]
    assert [r["novel_prompt"] for r in rows] == ["put left cup to box"]
    main(["analyze", "meter", "--checkpoint", gen, "--reference", gen, "--task", "T2", "--episodes", "2"])
    main(["probe", "--checkpoint", gen, "--tasks", "T6", "--probes", "probe_invalid", "--trials", "2",
          "--out", str(tmp_path / "p.json")])
    assert [r["condition"] for r in json.loads((tmp_path / "p.json").read_text())["results"]] == ["probe_invalid"]
    with pytest.raises(SystemExit):
        main(["analyze", "attention", "--scenes", "0"])


def test_write_analysis_on_a_reproduce_dir(reproduce_dir):
    out = write_analysis(reproduce_dir, SimpleNamespace(base=reproduce_dir / "generalist", trials=2,
                                                        guidance_scales=(1.0, 2.0)))
    assert set(out["figures"]) == {"attention", "counterfactual", "meter"}
    assert all((reproduce_dir / p).exists() for p in out["figures"].values())
    assert [r["label"] for r in out["attention"]["rows"]] == ["generalist", "sft"]
    assert out["counterfactual"]["checkpoint"] == "delock" and out["counterfactual"]["recorded_scale"] == 2.0
    points = out["meter"]["points"]
    assert {(p["recipe"], p["task"]) for p in points} == {("sft", "T3"), ("delock", "T7"), ("retain", "T6"),
                                                         ("pretrained", "T3"), ("pretrained", "T6"), ("pretrained", "T7")}
    assert all(p["success"] is not None for p in points) and out["meter"]["correlation"]["n"] <= len(points)
    assert "## Probes" in out["probes_markdown"] and (reproduce_dir / "probes.md").read_text() == out["probes_markdown"]
    assert list(out["probes"]) == ["pretrained", "retain"]
    assert json.loads((reproduce_dir / "analysis.json").read_text())["meter"]["points"]


def test_write_analysis_measures_in_the_runs_set_up_and_names_jobs_without_checkpoints(tmp_path):
    """A benchmark v2 run's policies were post-trained and evaluated in the deployment set-up: the
    analysis renders and simulates there too, the generalist included (before: the default set-up,
    whatever the run's). A job whose checkpoint stayed on another machine is named, not a crash."""
    from delock.suites.tabletop.setup import get_setup
    from delock.suites.tabletop.suite import TABLETOP

    deployment = TABLETOP.setup_record(get_setup("deployment"))
    root = tmp_path / "v2"
    debug_model(0).save_pretrained(root / "generalist", metadata={"kind": "generalist", "action_repr": "absolute"})
    run = make_run(root, "T7", "delock", 1)
    meta = {**json.loads((run / "metadata.json").read_text()), "setup": deployment}
    atomic_write_json(run / "metadata.json", meta)
    atomic_write_json(root / "setup.json", {"setup": "deployment", "record": deployment})
    for task, recipe in (("T7", "delock"), ("T6", "sft")):  # T6-sft-s0: its job file only
        atomic_write_json(root / "jobs" / f"{task}-{recipe}-s0.json",
                          {"job": {"recipe": recipe, "task": task, "seed": 0}, "selection": {"guidance_scale": 2.0},
                           "conditions": conditions([task], 4)})
    job = json.loads((root / "jobs" / "T7-delock-s0.json").read_text())
    assert load_job(root, job, debug_model(0)).suite_config.setup == get_setup("deployment")
    assert load_checkpoint(root / "generalist").suite_config.setup == get_setup("default")
    out = write_analysis(root, SimpleNamespace(base=root / "generalist", trials=2, guidance_scales=(1.0, 2.0)))
    assert TABLETOP.setup(out["setup"]) == get_setup("deployment") and out["without_checkpoints"] == ["T6-sft-s0"]
    assert {p["task"] for p in out["meter"]["points"]} == {"T7"} and out["counterfactual"]["checkpoint"] == "delock"
    assert "1 ran elsewhere and left only their job files" in out["probes_markdown"]
    # the attention command compares rows in one set-up: the run's, unless --setup names one
    gen = str(root / "generalist")
    main(["analyze", "attention", "--checkpoint", gen, "--compare", str(run), "--scenes", "2", "--out", str(tmp_path / "a.png")])
    assert TABLETOP.setup(json.loads((tmp_path / "a.json").read_text())["setup"]) == get_setup("deployment")
    main(["analyze", "attention", "--checkpoint", gen, "--compare", str(run), "--scenes", "2", "--setup", "default",
          "--out", str(tmp_path / "b.png")])
    assert json.loads((tmp_path / "b.json").read_text())["setup"] is None
    with pytest.raises(KeyError, match="unknown set-up 'nowhere'"):
        main(["analyze", "attention", "--checkpoint", gen, "--setup", "nowhere"])
