"""Pre-training speed with one process against data parallel over two (`delock pretrain
--processes 2`), v5's model (`--stem-channels 16 48 --token-merge 2`), batch 32 in both (16 rows
per process with two), one torch thread per process. Times the training loop only
(metrics.jsonl's elapsed_s between the first and the last logged step), not the demo generation
each process does first.

    python bench/data_parallel.py [--steps 400] [--episodes 600] [--out runs/bench-data-parallel]
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

from delock.train import read_metrics

V5 = ["--stem-channels", "16", "48", "--token-merge", "2"]


def seconds_per_step(out: Path) -> float:
    rows = read_metrics(out)
    first, last = rows[0], rows[-1]
    return (last["elapsed_s"] - first["elapsed_s"]) / (last["step"] - first["step"])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--episodes", type=int, default=600)
    ap.add_argument("--out", type=Path, default=Path("runs/bench-data-parallel"))
    args = ap.parse_args()
    args_common = ["-m", "delock.cli", "pretrain", *V5, "--steps", str(args.steps), "--episodes", str(args.episodes),
                   "--warmup-steps", "10"]
    times = {}
    for n in (1, 2):
        out = args.out / f"processes-{n}"
        shutil.rmtree(out, ignore_errors=True)
        subprocess.run([sys.executable, *args_common, "--processes", str(n), "--out", str(out)], check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        times[n] = seconds_per_step(out)
        print(f"{n} process(es): {times[n] * 1e3:.1f} ms per step of 32 rows")
    print(f"two processes / one: {times[2] / times[1]:.2f} of the time per step")


if __name__ == "__main__":
    main()
