"""Can CPG's guidance scale be chosen without rollouts? For every CPG job of a `delock reproduce`
run, the lock-in meter (`delock analyze meter`) gives the steerability s at w = 1: how far the
novel prompt moves the chunk toward its goal, over the generalist's shift on the same frames and
noise. If the shift grows linearly in w, ŵ = 1/s restores the generalist's shift. This prints ŵ
next to the w chosen on validation rollouts and the validation success at each, so the rule is
judged by rollouts it never saw.

    python experiments/cpg_calibration.py results/<date> [--reference <generalist model dir>]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from delock.analysis.checkpoints import load_checkpoint
from delock.analysis.meter import correlation, lockin_meter, meter_frames
from delock.checkpoint import atomic_write_bytes, atomic_write_json
from delock.suites import TASKS


def nearest(grid: list[float], w: float) -> float:
    return min(grid, key=lambda g: (abs(g - w), g))


def calibrate(out: Path, reference: Path | None, episodes: int) -> list[dict]:
    ref = load_checkpoint(reference)
    rows = []
    for path in sorted((out / "jobs").glob("*.json")):
        job = json.loads(path.read_text())
        sweep = (job.get("selection") or {}).get("guidance_sweep")
        if not sweep:
            continue
        spec = job["job"]
        ck = load_checkpoint(out / "runs" / f"{spec['task']}-{spec['recipe']}-s{spec['seed']}")
        novel = [c.name for c in TASKS[spec["task"]].conditions() if c.is_novel]
        s = [lockin_meter(ck.model, ref.model, meter_frames(spec["task"], n, ck.suite_config, episodes, 2),
                          ck.action_repr, ck.suite_config.max_step)["steerability"] for n in novel]
        steer = float(np.nanmean(s))
        grid = sorted(float(k) for k in sweep)
        w_hat = float(np.clip(1.0 / steer, 1.0, max(grid))) if steer > 0 else max(grid)
        chosen, w_grid = job["selection"]["guidance_scale"], nearest(grid, w_hat)
        rows.append({"job": path.stem, "action_repr": ck.action_repr, "steerability": steer, "w_hat": w_hat,
                     "w_hat_grid": w_grid, "chosen_w": chosen, "val_plain": sweep["1"],
                     "val_chosen": sweep[f"{chosen:g}"], "val_w_hat": sweep[f"{w_grid:g}"]})
        r = rows[-1]
        print(f"{r['job']}: s = {steer:.2f}, ŵ = {w_hat:.2f} (grid {r['w_hat_grid']:g}), chosen w = {chosen:g}; "
              f"validation {r['val_plain']:.2f} at w=1, {r['val_w_hat']:.2f} at ŵ, {r['val_chosen']:.2f} at chosen",
              flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("out", type=Path, help="a reproduce output directory (jobs/, runs/)")
    ap.add_argument("--reference", type=Path, default=None, help="the generalist (default: the shipped one)")
    ap.add_argument("--episodes", type=int, default=24, help="meter episodes per prompt pair (2 frames each)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    rows = calibrate(args.out, args.reference, args.episodes)
    if not rows:
        raise SystemExit(f"no CPG job with a guidance sweep in {args.out / 'jobs'}")
    corr = correlation([r["w_hat"] for r in rows], [r["chosen_w"] for r in rows])
    lines = ["| job | actions | steerability s (w=1) | ŵ = 1/s | chosen w (validation) | val at w=1 | val at ŵ (grid) | val at chosen w |",
             "|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['job']} | {r['action_repr']} | {r['steerability']:.2f} | {r['w_hat']:.2f} ({r['w_hat_grid']:g}) | "
              f"{r['chosen_w']:g} | {r['val_plain']:.2f} | {r['val_w_hat']:.2f} | {r['val_chosen']:.2f} |" for r in rows]
    mean = {k: float(np.mean([r[k] for r in rows])) for k in ("val_plain", "val_w_hat", "val_chosen")}
    lines.append(f"\nMean validation success over {len(rows)} jobs: w=1 {mean['val_plain']:.3f}, ŵ {mean['val_w_hat']:.3f}, "
                 f"chosen {mean['val_chosen']:.3f}; ŵ vs chosen w: Pearson {corr['pearson']:.2f}, "
                 f"Spearman {corr['spearman']:.2f}")
    text = "\n".join(lines) + "\n"
    atomic_write_json(args.out / "cpg_calibration.json", {"rows": rows, "mean": mean, "correlation": corr})
    atomic_write_bytes(args.out / "cpg_calibration.md", text.encode())
    print(text)


if __name__ == "__main__":
    main()
