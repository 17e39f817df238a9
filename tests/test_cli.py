"""The `delock` command line, run as a user runs it (subprocess), and the `sample` smoke run."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from delock import __version__
from delock.smoke import SmokeConfig, run

torch.set_num_threads(1)


def delock(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "delock.cli", *args], capture_output=True, text=True, timeout=120)


def test_version():
    out = delock("--version")
    assert out.returncode == 0 and out.stdout.strip() == f"delock {__version__}"


def test_help_lists_commands():
    out = delock("--help")
    assert out.returncode == 0
    assert "usage: delock <command>" in out.stdout and "sample" in out.stdout


def test_a_command_group_lists_its_subcommands():
    out = delock("analyze", "--help")
    assert out.returncode == 0
    for sub in ("analyze attention", "analyze meter", "analyze replay", "analyze results"):
        assert sub in out.stdout
    bare = delock("lerobot")  # no sub-command: the list, on stderr, and exit 2
    assert bare.returncode == 2 and "lerobot posttrain" in bare.stderr and "lerobot memory" in bare.stderr


def test_an_unknown_suite_is_named_before_any_work():
    out = delock("suite", "show", "--suite", "mujoco", "T1")
    assert out.returncode == 2 and "unknown suite 'mujoco'" in out.stderr


def test_unknown_command_exits_2():
    out = delock("frobnicate")
    assert out.returncode == 2
    assert "unknown command 'frobnicate'" in out.stderr


def test_sample_runs_through_the_installed_script():
    script = Path(sys.executable).with_name("delock")
    cmd = [str(script)] if script.exists() else [shutil.which("delock") or pytest.skip("no delock script installed")]
    out = subprocess.run([*cmd, "sample", "--scales", "0", "1", "2", "--steps", "5"], capture_output=True, text=True,
                         timeout=120, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert out.returncode == 0, out.stderr
    rows = [line.split() for line in out.stdout.splitlines() if line.strip()[:1].isdigit()]
    assert [float(r[0]) for r in rows] == [0.0, 1.0, 2.0]
    for r in rows:  # measured distances equal the closed form, printed to 4 decimals
        assert r[1] == r[3] and r[2] == r[4]


def test_smoke_run_lands_on_the_cpg_target():
    rows = run(SmokeConfig(scales=(0.0, 1.0, 2.5), steps=4))
    for row in rows:
        assert row["dist_pos"] == pytest.approx(row["expected_pos"], abs=1e-4)
        assert row["dist_neg"] == pytest.approx(row["expected_neg"], abs=1e-4)
    assert rows[1]["dist_pos"] < 1e-4 and rows[0]["dist_neg"] < 1e-4


def test_smoke_config_validation():
    with pytest.raises(ValueError, match="scales"):
        SmokeConfig(scales=(-1.0,))
    with pytest.raises(ValueError, match="steps"):
        SmokeConfig(steps=0)
