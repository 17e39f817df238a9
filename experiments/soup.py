"""Average the weights of stage-2 generalists that share one stage 1 (a "model soup").

Two stage 2s from the same stage-1 checkpoint, one mix apart, trade the crowd against the held-out
compositions (v7zr: crowd 11/39, held-out 2,130 of 2,200; v7zw: 24/39 and 1,822). Fine-tunes of
one pre-trained model tend to lie in one basin, where a weighted mean of their weights keeps much
of each (Wortsman et al. 2022, "Model soups"); this writes that mean as a checkpoint that every
`delock` command loads, so that `screen_cells.py` and `delock generalize` can read it.

    python experiments/soup.py --checkpoints runs/a/model runs/b/model --weights 0.5 0.5 --out runs/soup/model

The checkpoints must have the same config (words, sizes, heads) and the same tensors; the weights
must be >= 0 and sum to 1. metadata.json is the first checkpoint's, with the soup recorded.
Used by docs/model_card.md, "A deeper prefix, weight averages and a word gate" (docs/results/soup-v7zr-v7zw/).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
from pathlib import Path

from delock.backends.tiny.config import TinyVLAConfig
from delock.checkpoint import CheckpointError, atomic_write_json, load_tensors, read_json, replace_dir, save_tensors


def soup(tensors: list[dict], weights: list[float]) -> dict:
    """The weighted mean of state dicts with identical keys and shapes (integer buffers from the first)."""
    if len(tensors) != len(weights) or not tensors:
        raise ValueError("one weight per checkpoint, at least one")
    if any(w < 0 for w in weights) or abs(sum(weights) - 1.0) > 1e-6:
        raise ValueError(f"weights must be >= 0 and sum to 1, got {weights}")
    keys = set(tensors[0])
    for k, t in enumerate(tensors[1:], start=1):
        if set(t) != keys:
            diff = sorted(keys ^ set(t))
            raise CheckpointError(f"checkpoint {k} has other tensors than checkpoint 0: {diff[:5]}")
        bad = [n for n in keys if t[n].shape != tensors[0][n].shape]
        if bad:
            raise CheckpointError(f"checkpoint {k} differs in shape from checkpoint 0 at {bad[:5]}")
    out = {}
    for n in tensors[0]:
        if not tensors[0][n].is_floating_point():
            out[n] = tensors[0][n].clone()
            continue
        out[n] = sum(w * t[n].double() for w, t in zip(weights, tensors)).to(tensors[0][n].dtype)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoints", type=Path, nargs="+", required=True)
    ap.add_argument("--weights", type=float, nargs="+", default=None, help="default: equal")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    weights = args.weights or [1.0 / len(args.checkpoints)] * len(args.checkpoints)
    if len(weights) != len(args.checkpoints):
        raise SystemExit("--weights needs one value per checkpoint")
    # Parsed, so that a field a newer writer adds at its default is no difference.
    configs = [TinyVLAConfig.from_json((c / "config.json").read_text()) for c in args.checkpoints]
    for c, cfg in zip(args.checkpoints[1:], configs[1:]):
        if cfg != configs[0]:
            diff = [f.name for f in dataclasses.fields(cfg) if getattr(cfg, f.name) != getattr(configs[0], f.name)]
            raise SystemExit(f"{c} has another config than {args.checkpoints[0]}: {diff}")
    try:
        mean = soup([load_tensors(c / "model.safetensors") for c in args.checkpoints], weights)
    except (ValueError, CheckpointError) as err:
        raise SystemExit(str(err)) from err
    meta = read_json(args.checkpoints[0] / "metadata.json")
    meta["soup"] = {"checkpoints": [str(c) for c in args.checkpoints], "weights": weights}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=args.out.parent, prefix=f".{args.out.name}."))
    save_tensors(tmp / "model.safetensors", mean)
    atomic_write_json(tmp / "config.json", read_json(args.checkpoints[0] / "config.json"))
    atomic_write_json(tmp / "metadata.json", meta)
    replace_dir(tmp, args.out)
    print(json.dumps(meta["soup"]))


if __name__ == "__main__":
    main()
