"""End to end on the debug model: every recipe post-trains, evaluates, and the report is complete."""

import dataclasses
import json

import pytest
import torch

from delock.backends.tiny import TinyVLA, TinyVLAConfig
from delock.pretrain import vocabulary
from delock.publish import PublishConfig, publish
from delock.reproduce import ALL_RECIPES, ReproduceConfig
from delock.reproduce import run as reproduce
from delock.selection import LAMBDA_EXTENSION, past_the_edge


@pytest.fixture(scope="module")
def generalist(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("gen") / "generalist"
    model = TinyVLA(TinyVLAConfig.preset("debug", words=vocabulary([])))
    model.save_pretrained(path, metadata={"kind": "generalist", "action_repr": "absolute"})
    return path


@pytest.mark.slow
def test_reproduce_writes_complete_tables(generalist, tmp_path):
    cfg = ReproduceConfig(tasks=("T4", "T6"), recipes=ALL_RECIPES, trials=2, val_trials=2, steps=3, demos=3,
                          guidance_scales=(1.0, 2.0), lam_sweep=(1e-4, 1.0), lam_tasks=("T6",), workers=1,
                          out=tmp_path / "res", base=generalist)
    out = reproduce(cfg)
    tables = (out / "tables.md").read_text()
    for recipe in ALL_RECIPES + ("pretrained",):
        assert f"| {recipe} |" in tables
    for column in ("T4 apple", "T4 carrot", "T4 ood location", "T6 right"):
        assert column in tables
    results = json.loads((out / "results.json").read_text())
    jobs = {(j["job"]["recipe"], j["job"]["task"]) for j in results["jobs"]}
    assert {(r, t) for r in ALL_RECIPES for t in ("T4", "T6")} <= jobs
    for j in results["jobs"]:
        for c in j["conditions"]:
            assert c["trials"] == 2 and 0 <= c["successes"] <= 2
    delock = json.loads((out / "jobs" / "T6-delock-s0.json").read_text())
    assert {"1", "2"} <= set(delock["selection"]["guidance_sweep"])
    assert "alpha" in json.loads((out / "jobs" / "T6-retain-s0.json").read_text())["selection"]
    assert (out / "success_bars.png").stat().st_size > 0 and (out / "guidance_sweep.png").stat().st_size > 0
    sweep = json.loads((out / "lam_sweep.json").read_text())
    # the grid (1e-4, 1) chooses an edge, so it is extended past it until the choice lies inside
    grid = sorted(float(k) for k in sweep["scores"])
    assert {"0.0001", "1"} <= set(sweep["scores"]) and sweep["chosen"] in grid
    assert past_the_edge(grid, sweep["chosen"], LAMBDA_EXTENSION, len(grid) - 2) is None
    assert f"λ = {sweep['chosen']:g}" in tables and (out / "lambda_sweep.png").exists()
    assert json.loads((out / "jobs" / "T6-delock-s0.json").read_text())["lam"] == sweep["chosen"]
    assert tables.count("## Probes") == 1 and "Lock-in meter vs test success" in tables
    # recipes that differ only at inference evaluate one training: 6 per task, and delock's seed-0
    # training on the λ-sweep task is the sweep's run at the chosen λ
    assert len(list((out / "trainings").iterdir())) == 2 * 6 + len(grid) - 1
    jobs = {name: json.loads((out / "jobs" / f"{name}.json").read_text())
            for name in ("T6-delock-s0", "T6-delock_no_cpg-s0", "T6-sft-s0", "T6-retain-s0", "T4-delock_no_cpg-s0",
                         "T4-delock-s0")}
    assert jobs["T6-delock-s0"]["training"] == jobs["T6-delock_no_cpg-s0"]["training"]
    assert jobs["T6-delock_no_cpg-s0"]["shared_training"] and jobs["T4-delock-s0"]["shared_training"]
    assert not jobs["T4-delock_no_cpg-s0"]["shared_training"]
    assert jobs["T6-sft-s0"]["training"] == jobs["T6-retain-s0"]["training"] != jobs["T6-delock-s0"]["training"]
    a, b = (TinyVLA.from_pretrained(out / "runs" / n / "model").state_dict() for n in ("T6-delock-s0", "T6-delock_no_cpg-s0"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    sft = TinyVLA.from_pretrained(out / "runs" / "T6-sft-s0" / "model").state_dict()
    ft = TinyVLA.from_pretrained(out / "runs" / "T6-retain-s0" / "model_finetuned").state_dict()
    assert all(torch.equal(sft[k], ft[k]) for k in sft)
    run_meta = json.loads((out / "runs" / "T6-delock_no_cpg-s0" / "metadata.json").read_text())
    assert run_meta["recipe"] == "delock_no_cpg" and run_meta["base"] == str(generalist)  # not the shipped one
    for fig in ("analysis_attention_T3.png", "analysis_counterfactual_T7.png", "analysis_meter_vs_success.png"):
        assert (out / fig).stat().st_size > 0
    # resuming skips finished jobs and rewrites the same table
    before = (out / "jobs" / "T6-sft-s0.json").stat().st_mtime_ns
    job_files = list((out / "jobs").rglob("*.json"))
    assert len(job_files) == len(results["jobs"]) + len(grid)  # + the λ-sweep jobs (one task per λ)
    job_minutes = sum(json.loads(f.read_text()).get("total_seconds", 0.0) for f in job_files) / 60
    assert job_minutes > 0 and f"job time {job_minutes:.1f} min (sum over all jobs" in tables
    reproduce(cfg)
    assert (out / "jobs" / "T6-sft-s0.json").stat().st_mtime_ns == before
    # the resumed run reports the finished jobs' own time, not only its own (near-zero) wall time
    assert f"job time {job_minutes:.1f} min" in (out / "tables.md").read_text()
    assert "| delock |" in tables.split("## Summary")[1]  # the per-recipe sums
    # a report-only invocation rewrites the tables without a wall time of its own
    reproduce(dataclasses.replace(cfg, report_only=True))
    rewritten = (out / "tables.md").read_text()
    assert "this invocation" not in rewritten and f"job time {job_minutes:.1f} min" in rewritten
    # every invocation is recorded with its commit (three here: the run, the resume, the report)
    invocations = json.loads((out / "invocations.json").read_text())["invocations"]
    assert [i["report_only"] for i in invocations] == [False, False, True]
    assert all("commit" in i and i["machine"] and i["started"].endswith("Z") for i in invocations)
    assert "INCOMPLETE" not in rewritten and json.loads((out / "results.json").read_text())["missing_jobs"] == []
    # a report of an unfinished run says so first and is not published (before, its header said nothing of it)
    (out / "jobs" / "T6-sft-s0.json").rename(out / "T6-sft-s0.json.aside")
    reproduce(dataclasses.replace(cfg, report_only=True))
    partial = (out / "tables.md").read_text()
    assert "**INCOMPLETE: 15 of 16 jobs**" in partial.split("## Table 2")[0] and "missing T6-sft-s0" in partial
    assert json.loads((out / "results.json").read_text())["missing_jobs"] == ["T6-sft-s0"]
    with pytest.raises(ValueError, match=r"lacks 1 job\(s\) \(T6-sft-s0\)"):
        publish(PublishConfig(run=out, to=tmp_path / "published"))
    (out / "T6-sft-s0.json.aside").rename(out / "jobs" / "T6-sft-s0.json")
    reproduce(dataclasses.replace(cfg, report_only=True))
    assert publish(PublishConfig(run=out, to=tmp_path / "published")).is_dir()


def test_generalist_row_covers_a_widened_run(generalist, tmp_path):
    from delock.reproduce import base_results

    cfg = ReproduceConfig(tasks=("T6",), recipes=("sft",), trials=1, out=tmp_path / "res", base=generalist).resolved()
    first = base_results(cfg)
    assert {c["task"] for c in first["conditions"]} == {"T6"}
    wider = base_results(dataclasses.replace(cfg, tasks=("T6", "T5")))
    assert {c["task"] for c in wider["conditions"]} == {"T5", "T6"}
    # the finished task is kept as it was, not evaluated again
    assert [c for c in wider["conditions"] if c["task"] == "T6"] == first["conditions"]


def test_pretrain_on_tabletop_trains_the_grounding_head(tmp_path):
    """`delock pretrain` end to end on the debug size: grounding head built, its loss logged; weight 0 drops it."""
    from delock.cli import main

    main(["pretrain", "--episodes", "4", "--steps", "4", "--batch-size", "4", "--warmup-steps", "1",
          "--size", "debug", "--grip-frame-share", "0.25", "--out", str(tmp_path / "g")])
    model = TinyVLA.from_pretrained(tmp_path / "g" / "model")
    assert model.cfg.grounding_dim == 4 and hasattr(model.prefix, "grounding_head")
    rows = [json.loads(line) for line in (tmp_path / "g" / "metrics.jsonl").read_text().splitlines()]
    assert rows and all(r["grounding_loss"] >= 0 and r["flow_loss"] > 0 for r in rows)
    recipe = json.loads((tmp_path / "g" / "model" / "metadata.json").read_text())["pretrain"]
    assert recipe["grounding_weight"] == 5.0 and recipe["grip_frame_share"] == 0.25
    main(["pretrain", "--episodes", "4", "--steps", "2", "--batch-size", "4", "--warmup-steps", "1",
          "--size", "debug", "--grounding-weight", "0", "--out", str(tmp_path / "plain")])
    assert TinyVLA.from_pretrained(tmp_path / "plain" / "model").cfg.grounding_dim == 0
    from delock.pretrain import PretrainConfig

    with pytest.raises(ValueError, match="grounding_weight"):
        PretrainConfig(grounding_weight=-1.0)
    with pytest.raises(ValueError, match="first_frame_share"):
        PretrainConfig(first_frame_share=1.5)
    with pytest.raises(ValueError, match="grip_frame_share"):
        PretrainConfig(first_frame_share=0.5, grip_frame_share=0.6)
    with pytest.raises(ValueError, match="instructions_per_scene"):
        PretrainConfig(instructions_per_scene=5)
    with pytest.raises(ValueError, match="tabletop suite only"):
        PretrainConfig(suite="libero", instructions_per_scene=2)
    assert PretrainConfig(suite="libero").instructions_per_scene == 1  # LIBERO's default stays valid
    assert PretrainConfig().instructions_per_scene == 2
    with pytest.raises(ValueError, match="recovery_share"):
        PretrainConfig(recovery_share=-0.1)
    with pytest.raises(ValueError, match="tabletop suite only"):
        PretrainConfig(suite="libero", recovery_share=0.5)
    with pytest.raises(ValueError, match="tabletop suite only"):
        PretrainConfig(suite="libero", grip_timing="settle")
    with pytest.raises(ValueError, match="stem_channels must be positive"):
        PretrainConfig(stem_channels=(16, 0))
    with pytest.raises(ValueError, match="expert_width must be >= 1"):
        PretrainConfig(expert_width=0)
    with pytest.raises(ValueError, match="processes must be >= 1"):
        PretrainConfig(processes=0)
    with pytest.raises(ValueError, match="does not split over 3 processes"):
        PretrainConfig(processes=3)


def test_pretrain_on_two_processes_writes_one_model_and_one_log(tmp_path):
    """`--processes 2` launches two data-parallel processes on one mapped copy of the demos (removed
    afterwards): the demos one process would train on; the main one alone writes."""
    from delock.cli import main

    args = ["pretrain", "--episodes", "4", "--steps", "4", "--batch-size", "4", "--warmup-steps", "1", "--size", "debug"]
    main([*args, "--processes", "2", "--out", str(tmp_path / "g")])
    meta = json.loads((tmp_path / "g" / "model" / "metadata.json").read_text())
    assert meta["processes"] == 2 and meta["pretrain"]["processes"] == 2
    assert not (tmp_path / "g" / ".frames").exists()
    rows = [json.loads(line) for line in (tmp_path / "g" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [4]  # log_every 50: the last step only, written once
    two = TinyVLA.from_pretrained(tmp_path / "g" / "model")
    assert two.cfg.grounding_dim == 4
    main([*args, "--out", str(tmp_path / "one")])
    one = TinyVLA.from_pretrained(tmp_path / "one" / "model")
    assert json.loads((tmp_path / "one" / "model" / "metadata.json").read_text())["frames"] == meta["frames"]
    assert one.cfg == two.cfg  # the same demos (their words size the vocabulary); the flow noise differs by rank


def test_pretrain_continues_from_a_checkpoint_and_refuses_another_config(tmp_path):
    """`--init` starts from the given weights (at lr 1e-9 they come out as they went in, unlike a
    scratch model's); a checkpoint of another size cannot be continued; `--stem-channels` sets the stem,
    `--expert-width` the action expert's width."""
    from delock.cli import main

    args = ["pretrain", "--episodes", "4", "--steps", "3", "--batch-size", "4", "--warmup-steps", "1"]
    main([*args, "--size", "debug", "--out", str(tmp_path / "a")])
    start = TinyVLA.from_pretrained(tmp_path / "a" / "model")
    main([*args, "--size", "debug", "--recovery-share", "1.0", "--grip-timing", "settle", "--init", str(tmp_path / "a" / "model"),
          "--lr", "1e-9", "--out", str(tmp_path / "b")])
    cont = TinyVLA.from_pretrained(tmp_path / "b" / "model")
    for (name, p), q in zip(start.state_dict().items(), cont.state_dict().values()):
        torch.testing.assert_close(p, q, atol=1e-5, rtol=0, msg=name)  # lr 1e-9: the weights carried over
    scratch = TinyVLA(start.cfg).state_dict()
    assert any(not torch.allclose(scratch[k], v) for k, v in cont.state_dict().items())
    meta = json.loads((tmp_path / "b" / "model" / "metadata.json").read_text())["pretrain"]
    assert meta["recovery_share"] == 1.0 and meta["grip_timing"] == "settle" and meta["init"].endswith("model")
    with pytest.raises(ValueError, match=r"model config differs.*width: 16 there, 64 here"):  # named fields
        main([*args, "--init", str(tmp_path / "a" / "model"), "--out", str(tmp_path / "c")])  # base size
    # the stem is an option: one stride-2 conv more than debug's one halves the token grid's side
    main([*args, "--size", "debug", "--stem-channels", "8", "8", "--out", str(tmp_path / "d")])
    coarse = TinyVLA.from_pretrained(tmp_path / "d" / "model")
    assert coarse.cfg.stem_channels == (8, 8) and coarse.cfg.grid == start.cfg.grid // 2 == coarse.cfg.image_size // 8
    main([*args, "--size", "debug", "--expert-width", "32", "--out", str(tmp_path / "e")])
    wide = TinyVLA.from_pretrained(tmp_path / "e" / "model")
    assert wide.cfg.expert_width == 32 != start.cfg.expert_width and wide.cfg.width == start.cfg.width
    assert sum(p.numel() for p in wide.expert.parameters()) > sum(p.numel() for p in start.expert.parameters())
    with pytest.raises(ValueError, match=r"expert_width: 16 there, 32 here"):  # a wider expert is another model
        main([*args, "--size", "debug", "--expert-width", "32", "--init", str(tmp_path / "a" / "model"),
              "--out", str(tmp_path / "f")])
