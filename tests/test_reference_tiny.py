"""The tiny path's behaviour against a committed reference: same chunks for the same seeds.

The reference (tests/data/reference_tiny.json) was written by this file's `write_reference`
(`DELOCK_WRITE_REFERENCE=1 python -m pytest tests/test_reference_tiny.py`) before the code was
restructured; a restructuring that changes what the tiny path computes fails here. It covers
the shipped generalist's CPG chunk on a reset scene, and two short post-trainings (DeLock: LoRA +
anchor; Spatial Forcing: its own loss) run through `delock posttrain`'s and `delock eval`'s
functions, with the actions their guided rollouts executed. Single-threaded, so reductions run
in one order; the tolerance absorbs other CPUs' kernels, not a changed computation.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from delock.batches import observation_from_numpy
from delock.guidance import GuidanceConfig
from delock.policy import sample_chunk

REFERENCE = Path(__file__).parent / "data" / "reference_tiny.json"
ATOL = 1e-4
RECIPES = ("delock", "spatial_forcing")
STEPS_KEPT = 20  # executed actions kept per trial


def _generalist_chunk() -> list:
    from delock.backends.tiny import TinyVLA
    from delock.backends.tiny.generalist import GENERALIST
    from delock.suites.spec import TASKS
    from delock.suites.tabletop import SuiteConfig, TabletopEnv

    model = TinyVLA.from_pretrained(GENERALIST).eval()
    spec = TASKS["T6"]
    env = TabletopEnv("T6", num_envs=2, config=SuiteConfig(image_size=model.cfg.image_size))
    obs = env.reset([0, 1], condition=spec.condition("novel_right"))
    guidance = GuidanceConfig(scale=2.0, negative_prompts=(spec.train_prompt,))
    noise = torch.zeros(2, model.horizon, model.action_dim)
    with torch.no_grad():
        chunk = sample_chunk(model, observation_from_numpy(obs), list(env.prompts), guidance, noise=noise)
    return chunk.tolist()


def _run(recipe: str, out: Path) -> dict:
    from delock.evaluate import EvalConfig, evaluate_policy, load_run
    from delock.posttrain import PosttrainConfig
    from delock.posttrain import run as posttrain

    run_dir = posttrain(PosttrainConfig(task="T6", recipe=recipe, demos=2, steps=4, batch_size=8, lam=1e-3,
                                         out=out / recipe))  # λ pinned: the reference tests computation, not defaults
    model, meta = load_run(run_dir)
    results = evaluate_policy(model, meta, EvalConfig(trials=2, split="validation"), guidance_scale=2.0,
                              conditions=["novel_right"], keep_trajectories=True)
    trials = results[0].per_trial
    return {"actions": [t["actions"][:STEPS_KEPT] for t in trials], "steps": [t["steps"] for t in trials],
            "success": [t["success"] for t in trials]}


def _compute(out: Path) -> dict:
    torch.set_num_threads(1)
    return {"generalist_chunk": _generalist_chunk(), "runs": {r: _run(r, out) for r in RECIPES}}


@pytest.fixture(scope="module")
def computed(tmp_path_factory):
    threads = torch.get_num_threads()
    try:
        return _compute(tmp_path_factory.mktemp("reference"))
    finally:
        torch.set_num_threads(threads)


def test_the_tiny_path_computes_the_committed_reference(computed):
    if os.environ.get("DELOCK_WRITE_REFERENCE"):
        REFERENCE.parent.mkdir(exist_ok=True)
        REFERENCE.write_text(json.dumps(computed, indent=None, separators=(",", ":")) + "\n")
    ref = json.loads(REFERENCE.read_text())
    np.testing.assert_allclose(computed["generalist_chunk"], ref["generalist_chunk"], atol=ATOL, rtol=0)
    assert set(computed["runs"]) == set(ref["runs"])
    for recipe, got in computed["runs"].items():
        want = ref["runs"][recipe]
        for a, b in zip(got["actions"], want["actions"], strict=True):
            np.testing.assert_allclose(a, b, atol=ATOL, rtol=0, err_msg=recipe)
