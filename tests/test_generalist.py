"""The shipped generalist loads in a fresh checkout and still does what its quality table says."""

import json
from pathlib import Path

import pytest
import torch

from delock.backends.tiny import TinyVLA
from delock.evaluate import EvalConfig, evaluate_all_tasks
from delock.backends.tiny.generalist import GENERALIST
from delock.run import checkpoint_record

QUALITY = Path(__file__).parent.parent / "docs" / "generalist_quality.json"


def test_checkpoint_loads_with_its_provenance():
    model = TinyVLA.from_pretrained(GENERALIST)
    meta = checkpoint_record(GENERALIST)
    assert meta.kind == "generalist" and meta.action_repr in ("delta", "absolute") and meta.suite == "tabletop"
    assert meta.get("parameters") == sum(p.numel() for p in model.parameters())
    for key in ("steps", "episodes", "data_seed", "lr", "batch_size"):
        assert key in meta.get("pretrain")
    assert (GENERALIST / "model.safetensors").stat().st_size < 20 * 2**20


@pytest.mark.slow
def test_reduced_quality_check_matches_the_recorded_table():
    """10 test-seed trials per condition (the table used 50): the conditions recorded at or above
    85% must still reach 7/10, and the evaluator must run on every condition of every task."""
    torch.set_num_threads(1)
    recorded = {(c["task"], c["condition"]): c["rate"] for c in json.loads(QUALITY.read_text())["conditions"]}
    results = evaluate_all_tasks(TinyVLA.from_pretrained(GENERALIST), checkpoint_record(GENERALIST).action_repr,
                                 EvalConfig(trials=10, split="test"))
    assert {(r.task, r.condition) for r in results} == set(recorded)
    strong = [r for r in results if recorded[(r.task, r.condition)] >= 0.85]
    assert strong, "the table records no condition at the bar"
    for r in strong:
        assert r.successes >= 7, f"{r.task} {r.condition}: {r.successes}/10 (recorded {recorded[(r.task, r.condition)]:.2f})"
