"""Two `delock generalize` reports of one split, cell by cell: the difference in successes, in all
and per attribute, with a 95% bootstrap interval over the paired cells.

The two checkpoints met the same scenes (a cell's seeds come from its name and the split), so the
cells pair up. The interval resamples cells: it speaks of these scenes' evaluation noise, not of
what another training run of either recipe would do (one run each is never a ranking).

    python experiments/compare_generalize.py docs/results/generalize-v7o-test/generalize.json \
        docs/results/generalize-v7mr-test/generalize.json

With `--seed-pair A B` (repeatable) further pairs of reports, each pair one training seed of the two
recipes, add a table over the seeds: each seed's difference and the project's paired bootstrap
(`stats.paired_bootstrap`) over training seeds, then cells, which speaks of training's noise too,
as a ranking needs (≥ 3 seeds):

    python experiments/compare_generalize.py <A seed 0> <B seed 0> --seed-pair <A seed 1> <B seed 1> \
        --seed-pair <A seed 2> <B seed 2>

Used by docs/model_card.md, "A contrast focus, and a pointing loss" and "Half-speed landings".
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from delock.stats import paired_bootstrap


def paired_cells(a: dict, b: dict) -> tuple[list[dict], np.ndarray]:
    """A's cells and, per cell, A's successes − B's; an error unless both reports have the same
    cells, split and trials."""
    for key in ("split", "trials"):
        if a.get(key) != b.get(key):
            raise ValueError(f"the reports differ in {key}: {a.get(key)!r} and {b.get(key)!r}")
    theirs = {c["cell"]: c["successes"] for c in b["cells"]}
    if set(theirs) != {c["cell"] for c in a["cells"]}:
        raise ValueError("the reports do not hold the same cells")
    return a["cells"], np.array([c["successes"] - theirs[c["cell"]] for c in a["cells"]], dtype=float)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    ap.add_argument("--seed-pair", nargs=2, type=Path, action="append", default=[], metavar=("A", "B"),
                    help="another training seed's two reports (A, B)")
    args = ap.parse_args()
    a, b = json.loads(args.a.read_text()), json.loads(args.b.read_text())
    cells, diff = paired_cells(a, b)
    # one "task" whose "seeds" are the cells, one value each: the bootstrap resamples cells
    result = paired_bootstrap({("cells", i): np.array([d]) for i, d in enumerate(diff)})
    n = len(cells)
    print(f"A = {a.get('checkpoint')}, B = {b.get('checkpoint')}; {a['split']} seeds, {a['trials']} trials per cell\n")
    print("| | cells ≥ bar, A / B | successes, A − B | 95% interval (cells resampled) |\n|---|---|---|---|")
    bar = a["bar"]
    print(f"| all {n} cells | {sum(c['rate'] >= bar for c in a['cells'])} / {sum(c['rate'] >= bar for c in b['cells'])} | "
          f"{diff.sum():+.0f} | {result.low * n:+.0f} to {result.high * n:+.0f} |")
    rate_b = {c["cell"]: c["rate"] for c in b["cells"]}
    for attribute in dict.fromkeys(c["attribute"] for c in cells):
        keep = np.array([c["attribute"] == attribute for c in cells])
        mine = [c for c, k in zip(cells, keep) if k]
        print(f"| {attribute} | {sum(c['rate'] >= bar for c in mine)} / {sum(rate_b[c['cell']] >= bar for c in mine)} | "
              f"{diff[keep].sum():+.0f} | |")
    if args.seed_pair:
        seeds_table([(args.a, args.b), *map(tuple, args.seed_pair)])


def seeds_table(pairs: list[tuple[Path, Path]]) -> None:
    """Per training seed A − B over all cells, and the bootstrap over (seed, cell)."""
    diffs = {}
    print("\n| training seed | A | B | successes, A − B |\n|---|---|---|---|")
    for i, (pa, pb) in enumerate(pairs):
        a, b = json.loads(pa.read_text()), json.loads(pb.read_text())
        _, diff = paired_cells(a, b)
        diffs[("all", i)] = diff
        print(f"| {i} | {a.get('checkpoint')} | {b.get('checkpoint')} | {diff.sum():+.0f} |")
    n = len(diffs[("all", 0)])
    result = paired_bootstrap(diffs)
    print(f"\nA − B, mean over {len(pairs)} seeds: {result.mean * n:+.1f} successes per seed; "
          f"95% interval (training seeds, then cells, resampled): {result.low * n:+.1f} to {result.high * n:+.1f}"
          f"{' (level: it covers 0)' if result.low <= 0 <= result.high else ''}.")


if __name__ == "__main__":
    main()
