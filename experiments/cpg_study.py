"""Where does CPG help? Sweep the guidance scale w (fine steps), the flow-time interval it acts
on, and guidance rescale, on post-trained runs (e.g. the locked-in SFT and DeLock runs of a
reproduce). Configurations are compared on validation seeds; the best one per run is then
re-measured on the test seeds, so picking the best of many is not reported as a gain.

    python experiments/cpg_study.py results/<date>/runs/T6-sft-s0 results/<date>/runs/T6-delock-s0 \
        --trials 20 --out results/<date>/cpg_study
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from delock.checkpoint import atomic_write_bytes, atomic_write_json
from delock.evaluate import EvalConfig, evaluate_policy, load_run, novel_conditions

SCALES = (1.0, 1.1, 1.2, 1.3, 1.5, 1.75, 2.0, 3.0)
INTERVALS = {"all t": (0.0, 1.0), "early (t >= 0.5)": (0.5, 1.0), "late (t <= 0.5)": (0.0, 0.5)}
RESCALES = (0.0, 0.7)


def score(results) -> float:
    return sum(r.successes for r in results) / sum(r.trials for r in results)


def locked_in(results) -> float:
    return sum(r.locked_in for r in results) / sum(r.trials for r in results)


def study(run_dir: Path, trials: int, test_trials: int | None = None) -> dict:
    model, meta = load_run(run_dir)
    names = novel_conditions(meta["task"])
    if not names:
        return {"run": str(run_dir), "skipped": "no novel prompt (CPG is plain sampling when τ⁺ = τ⁻)"}
    val = EvalConfig(trials=trials, split="validation")
    rows = []
    for label, interval in INTERVALS.items():
        for phi in RESCALES:
            for w in SCALES:
                if w == 1.0 and (label != "all t" or phi != 0.0):
                    continue  # w = 1 is plain sampling whatever the interval and rescale
                res = evaluate_policy(model, meta, val, w, conditions=names, interval=interval, rescale=phi)
                rows.append({"interval": label, "rescale": phi, "w": w, "validation": score(res),
                             "locked_in": locked_in(res)})
    plain = next(r for r in rows if r["w"] == 1.0)
    best = max(rows, key=lambda r: (r["validation"], -abs(r["w"] - 1.0)))
    test = EvalConfig(trials=test_trials or trials, split="test")
    plain_res = evaluate_policy(model, meta, test, 1.0, conditions=names)
    best_res = evaluate_policy(model, meta, test, best["w"], conditions=names,
                               interval=INTERVALS[best["interval"]], rescale=best["rescale"])
    return {"run": str(run_dir), "task": meta["task"], "recipe": meta.get("recipe"), "conditions": names,
            "action_repr": meta.get("action_repr", "absolute"), "sweep": rows,
            "plain_validation": plain["validation"], "best": best, "test_trials": test.trials,
            "test_plain": score(plain_res), "test_best": score(best_res),
            "test_plain_locked_in": locked_in(plain_res), "test_best_locked_in": locked_in(best_res)}


def plot(studies: list[dict], path: Path) -> None:
    from delock.analysis.plots import pyplot

    plt = pyplot()

    done = [s for s in studies if "sweep" in s]
    if not done:
        return
    fig, axes = plt.subplots(1, len(done), figsize=(4 * len(done), 3.4), squeeze=False)
    for ax, s in zip(axes[0], done):
        for label in INTERVALS:
            for phi in RESCALES:
                pts = sorted((r["w"], r["validation"]) for r in s["sweep"]
                             if (r["interval"] == label and r["rescale"] == phi) or r["w"] == 1.0)
                ax.plot([p[0] for p in pts], [p[1] for p in pts], marker=".",
                        label=f"{label}{', rescale' if phi else ''}", linestyle="-" if phi == 0 else "--")
        ax.set_title(f"{s['task']} {s['recipe']}", fontsize=9)
        ax.set_xlabel("w")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("validation success (novel prompts)")
    axes[0][-1].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--trials", type=int, default=20, help="validation trials per configuration")
    ap.add_argument("--test-trials", type=int, default=None, help="test trials (default: --trials)")
    ap.add_argument("--out", type=Path, default=Path("runs/cpg_study"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    studies = []
    for run in args.runs:
        s = study(run, args.trials, args.test_trials)
        studies.append(s)
        if "best" in s:
            b = s["best"]
            print(f"{s['task']} {s['recipe']}: plain {s['plain_validation']:.2f} (val) / {s['test_plain']:.2f} (test); "
                  f"best w={b['w']:g} {b['interval']} rescale={b['rescale']:g}: {b['validation']:.2f} (val) / "
                  f"{s['test_best']:.2f} (test)", flush=True)
    atomic_write_json(args.out / "cpg_study.json", studies)
    lines = ["| run | actions | plain val | plain test (locked in) | best config (val) | best val | best test (locked in) |",
             "|---|---|---|---|---|---|---|"]
    for s in studies:
        if "best" in s:
            b = s["best"]
            lines.append(f"| {s['task']} {s['recipe']} | {s['action_repr']} | {s['plain_validation']:.2f} | "
                         f"{s['test_plain']:.2f} ({s['test_plain_locked_in']:.2f}) | "
                         f"w={b['w']:g}, {b['interval']}, rescale {b['rescale']:g} | {b['validation']:.2f} | "
                         f"{s['test_best']:.2f} ({s['test_best_locked_in']:.2f}) |")
    atomic_write_bytes(args.out / "cpg_study.md", ("\n".join(lines) + "\n").encode())
    plot(studies, args.out / "cpg_study.png")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
