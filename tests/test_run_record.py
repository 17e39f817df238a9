"""RunRecord: one typed, schema-versioned record per run; runs written before it load unchanged.

tests/data/legacy_runs/ holds metadata.json files as the code before the record wrote them
(schema 0): a tiny post-training run, a reproduce RETAIN job's run (its chosen w and α), a LeRobot
pi0.5 run on a `delock data export-lerobot` dataset and one on a dataset of its own (no suite).
"""

import json
from pathlib import Path

import pytest

from delock.backends.tiny.generalist import GENERALIST
from delock.checkpoint import CheckpointError
from delock.run import SCHEMA_VERSION, RunRecord, checkpoint_record, read_record, write_record

LEGACY = Path(__file__).parent / "data" / "legacy_runs"


def test_legacy_runs_load_with_their_fields():
    tiny = read_record(LEGACY / "tiny-posttrain")
    assert (tiny.schema, tiny.backend, tiny.suite, tiny.kind) == (0, "tiny", "tabletop", "posttrain")
    assert (tiny.task, tiny.recipe, tiny.action_repr) == ("T6", "delock", "absolute")
    assert tiny.negative_prompts == (tiny.trained_prompt,) == ("put mug on left plate",)
    assert tiny.guidance_scale is None and tiny.get("guidance_scale", 1.0) == 1.0
    assert tiny.get("train")["steps"] == 2 and tiny.get("vision_drift") is not None
    retain = read_record(LEGACY / "tiny-reproduce-retain")
    assert (retain.recipe, retain.guidance_scale, retain.get("retain_alpha")) == ("retain", 1.0, 0.5)
    lr = read_record(LEGACY / "lerobot-pi05")
    assert (lr.backend, lr.suite, lr.task, lr.negative_prompts) == ("lerobot-pi05", "tabletop", "T6",
                                                                   ("put mug on left plate",))
    assert lr.get("rename_map") == {} and lr.get("cameras")
    own = read_record(LEGACY / "lerobot-pi05-own-data")
    assert (own.backend, own.suite, own.task) == ("lerobot-pi05", None, None)  # no suite: nothing to roll out here
    generalist = checkpoint_record(GENERALIST)  # the shipped generalist's record is schema 0 too
    assert (generalist.kind, generalist.suite, generalist.action_repr) == ("generalist", "tabletop", "absolute")


def test_a_record_round_trips_and_keeps_old_files_byte_compatible(tmp_path):
    old = json.loads((LEGACY / "tiny-posttrain" / "metadata.json").read_text())
    record = RunRecord.from_json(old)
    written = record.replace(schema=SCHEMA_VERSION).to_json()
    # every key an old reader looked up is still there, with the same value
    assert {k: written[k] for k in old} == old
    assert written["schema"] == SCHEMA_VERSION and written["backend"] == "tiny"
    write_record(tmp_path, record.replace(schema=SCHEMA_VERSION, guidance_scale=2.0, retain_alpha=0.25))
    back = read_record(tmp_path)
    assert back.guidance_scale == 2.0 and back.get("retain_alpha") == 0.25 and back.schema == SCHEMA_VERSION
    assert back.replace(retain_alpha=None).get("retain_alpha") is None


@pytest.mark.parametrize("bad, message", [
    ({"backend": "tensorflow"}, "unknown backend"),
    ({"suite": "mujoco"}, "unknown suite"),
    ({"action_repr": "joint"}, "action_repr"),
    ({"kind": "demo"}, "kind"),
    ({"negative_prompts": "put mug on left plate"}, "sequence of str"),
    ({"guidance_scale": -1}, ">= 0"),
    ({"schema": SCHEMA_VERSION + 1}, "a newer delock wrote it"),
])
def test_a_bad_record_is_a_clear_error(bad, message):
    with pytest.raises(CheckpointError, match=message):
        RunRecord.from_json({"task": "T6", "recipe": "sft", **bad})


def test_missing_and_corrupt_records_are_clear_errors(tmp_path):
    with pytest.raises(CheckpointError, match="has no metadata.json"):
        read_record(tmp_path)
    (tmp_path / "metadata.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="corrupt JSON"):
        read_record(tmp_path)
    (tmp_path / "metadata.json").write_text("[1, 2]")
    with pytest.raises(CheckpointError, match="expected a JSON object"):
        read_record(tmp_path)
