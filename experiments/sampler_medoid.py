"""Is the blend of two objects' places a sampler artefact? K flow samples per chunk, the medoid executed.

The suite's sampler starts each chunk's flow at the noise's mean (noise scale 0). Where the
policy's conditional over chunks has two modes (the goal and its look-alike), a path from the
mean may land between them; drawing K chunks from noise_scale · N(0, I) and executing the one
nearest all others (the medoid, Euclidean over the whole chunk) picks one mode and its centre.
The prefix is built once per observation and repeated for the K draws; everything else is the
`delock generalize` evaluation (its scenes, seeds and chunking), so K = 1 at noise scale 0
reproduces its successes.

    python experiments/sampler_medoid.py --checkpoint runs/x/model --below docs/results/<run>/generalize.json \\
        --under 0.92 --split validation --trials 100 --samples 1 8 --noise-scale 0 0.5 1

Prints one markdown row per (samples, noise scale): successes over the chosen cells, closes on
nothing (trials whose acted-on object is none), and each cell's successes.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from delock.backends.tiny.backend import TINY
from delock.batches import observation_from_numpy
from delock.evaluate import EvalConfig
from delock.generalize import NOTHING, evaluate_cells
from delock.guidance import GuidanceConfig
from delock.policy import integrate_chunk
from delock.run import checkpoint_record
from delock.suites.tabletop.generalize import ATTRIBUTES, cells
from delock.suites.tabletop.suite import TABLETOP


def medoid(chunks: torch.Tensor) -> torch.Tensor:
    """(K, B, H, A) -> (B, H, A): per row, the draw with the least summed distance to the others."""
    k, b = chunks.shape[:2]
    flat = chunks.reshape(k, b, -1).transpose(0, 1)            # (B, K, H·A)
    pick = torch.cdist(flat, flat).sum(-1).argmin(-1)          # (B,)
    return flat[torch.arange(b), pick].reshape(chunks.shape[1:])


def medoid_policy(model, samples: int, noise_scale: float, flow_steps: int = 10, noise_seed: int = 0):
    """A chunk policy (as `backends.base.chunk_policy`, plain sampling) that draws `samples` chunks per row."""

    @torch.inference_mode()
    def act(obs, prompts, step):
        o = observation_from_numpy(obs)
        rows = o.batch_size
        g = torch.Generator().manual_seed(noise_seed * 1_000_003 + step)  # K = 1: the evaluator's own noise
        noise = torch.randn(samples * rows, model.horizon, model.action_dim, generator=g) * noise_scale
        features = model.stack_features(model.encode_images(o), samples)
        prefix = model.build_prefix(features, list(prompts) * samples, o.state.repeat(samples, 1))
        x = integrate_chunk(model, prefix, noise, GuidanceConfig(), 1, flow_steps)
        return medoid(x.reshape(samples, rows, model.horizon, model.action_dim)).numpy()

    return act


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--below", required=True, help="a generalize.json whose cells under --under are rolled out")
    ap.add_argument("--under", type=float, default=0.92)
    ap.add_argument("--split", default="validation")
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--samples", type=int, nargs="+", default=[1, 8])
    ap.add_argument("--noise-scale", type=float, nargs="+", default=[0.0, 0.5, 1.0])
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    if min(args.samples) < 1 or min(args.noise_scale) < 0:
        raise SystemExit("--samples must be >= 1 and --noise-scale >= 0")
    torch.set_num_threads(args.threads)
    report = json.loads(Path(args.below).read_text())
    by_name = {c.name: c for c in cells(ATTRIBUTES)}
    chosen = [by_name[c["cell"]] for c in report["cells"] if c["rate"] < args.under]
    if not chosen:
        raise SystemExit(f"no cell of {args.below} lies under {args.under}")
    model = TINY.load_base(args.checkpoint).eval()
    suite = TABLETOP.config(image_size=model.cfg.image_size, action_repr=checkpoint_record(args.checkpoint).action_repr)
    names = [c.name for c in chosen]
    print(f"{len(chosen)} cells of {args.below} under {args.under:.0%}, {args.trials} trials each ({args.split})\n")
    print("| samples | noise scale | successes | closed on nothing | minutes | " + " | ".join(names) + " |")
    print("|---|---|---|---|---|" + "---|" * len(names))
    for k in args.samples:
        for scale in args.noise_scale:
            if k > 1 and scale == 0:
                continue  # K identical draws
            t0 = time.time()
            res = evaluate_cells(medoid_policy(model, k, scale), chosen, args.trials, suite, EvalConfig(trials=1),
                                 split=args.split)
            nothing = sum(r.acted_on.get(NOTHING, 0) for r in res)
            print(f"| {k} | {scale:g} | {sum(r.successes for r in res)} / {len(res) * args.trials} | {nothing} | "
                  f"{(time.time() - t0) / 60:.1f} | " + " | ".join(str(r.successes) for r in res) + " |", flush=True)


if __name__ == "__main__":
    main()
