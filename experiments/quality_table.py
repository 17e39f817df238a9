"""Side-by-side successes of several `delock quality --out` reports (same trials and seeds), as the
markdown table the model card shows, with the count of conditions at the bar and the sum over the
conditions the shipped generalist misses.

    python experiments/quality_table.py docs/generalist_quality.json runs/a/quality.json [--names v4 a]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def load(path: Path) -> dict[tuple[str, str, str], dict]:
    report = json.loads(path.read_text())
    return {(c["task"], c["condition"], c["prompt"]): c for c in report["conditions"]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("reports", type=Path, nargs="+")
    ap.add_argument("--names", nargs="+", help="column names (default: the reports' parent folders)")
    ap.add_argument("--bar", type=float, default=0.85)
    args = ap.parse_args()
    names = args.names or [p.parent.name for p in args.reports]
    if len(names) != len(args.reports):
        raise SystemExit(f"{len(names)} names for {len(args.reports)} reports")
    reports = [load(p) for p in args.reports]
    keys = list(reports[0])
    for name, report in zip(names, reports):
        if list(report) != keys:
            raise SystemExit(f"{name} has other conditions than {names[0]}: not the same evaluation")
    trials = {k: reports[0][k]["trials"] for k in keys}
    short = [k for k in keys if reports[0][k]["rate"] < args.bar]  # the first report's misses
    print("| task | condition | prompt | " + " | ".join(names) + " |")
    print("|---|---|---|" + "---|" * len(names))
    for k in keys:
        cells = [f"**{r[k]['successes']}**" if r[k]["rate"] >= args.bar else str(r[k]["successes"]) for r in reports]
        print(f"| {k[0]} | {k[1]} | {k[2]} | " + " | ".join(cells) + " |")
    at_bar = [sum(r[k]["rate"] >= args.bar for k in keys) for r in reports]
    print(f"| conditions ≥ {args.bar:.0%} | | | " + " | ".join(f"{n} / {len(keys)}" for n in at_bar) + " |")
    print(f"| all successes (of {sum(trials.values())}) | | | "
          + " | ".join(str(sum(r[k]["successes"] for k in keys)) for r in reports) + " |")
    total = sum(trials[k] for k in short)
    sums = [sum(r[k]["successes"] for k in short) for r in reports]
    print(f"| sum over {names[0]}'s {len(short)} misses (of {total}) | | | " + " | ".join(map(str, sums)) + " |")


if __name__ == "__main__":
    main()
