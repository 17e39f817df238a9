"""Post-training steps of `--recipe delock` on the real pi0.5 architecture with random weights (no
download): peak GPU memory and step time against `delock lerobot memory`'s estimate, and the
anchor's share of the step.

    .venv-lerobot/bin/python bench/lerobot_posttrain.py            # real size on a GPU (the defaults: bf16,
                                                                   # gradient checkpointing, batch 32)
    .venv-lerobot/bin/python bench/lerobot_posttrain.py --tiny     # tiny pi0.5 on the CPU (checks the script)

Runs `delock.train.train` with LeRobot's loss, the recipe's LoRA and anchor, on synthetic
preprocessed batches (three 224² cameras, a 200-token prompt, 32-d state and action): once with
the anchor (λ = 1e-3), once without (same trainables), `--steps` steps each, the first one a
warm-up. Prints one JSON object: the estimate, the measured peak (torch.cuda.max_memory_allocated)
and their ratio, median step times and anchored / plain (target ≤ 1.02).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402

from delock.backends.lerobot.cpg import MASK, TOKENS  # noqa: E402
from delock.backends.lerobot.data import GLOBAL_ROWS, NOISE_SEED, ROW  # noqa: E402


class SyntheticBatches:
    """Preprocessed batches as the pi0.5 preprocessor gives them, on the device."""

    def __init__(self, config, device: str, prompt_tokens: int = 40):
        self.config, self.device, self.prompt_tokens = config, device, prompt_tokens

    def batch(self, step: int, batch_size: int, seed: int) -> dict:
        cfg, g = self.config, torch.Generator().manual_seed(seed * 7919 + step)
        out = {k: torch.rand(batch_size, *f.shape, generator=g) for k, f in cfg.image_features.items()}
        out["observation.state"] = torch.rand(batch_size, cfg.input_features["observation.state"].shape[0],
                                              generator=g) * 2 - 1
        out["action"] = torch.rand(batch_size, cfg.chunk_size, cfg.output_features["action"].shape[0], generator=g)
        out[TOKENS] = torch.randint(2, 250, (batch_size, cfg.tokenizer_max_length), generator=g)
        out[MASK] = torch.arange(cfg.tokenizer_max_length)[None].expand(batch_size, -1) < self.prompt_tokens
        out = {k: v.to(self.device) for k, v in out.items()}
        out.update({ROW: torch.arange(batch_size), NOISE_SEED: seed * 1000 + step, GLOBAL_ROWS: batch_size})
        return out


def build(tiny: bool, device: str, dtype: str, checkpointing: bool):
    from delock.backends.lerobot.families import get_family
    from delock.backends.lerobot.memory import base_config

    family = get_family("lerobot-pi05")
    if tiny:  # inside tiny_lerobot()
        from delock.backends.lerobot.testing import tiny_config

        config = tiny_config("pi05", base=True, dtype=dtype)
        config.gradient_checkpointing = checkpointing
        return family, config, family.policy_class()(config).to(device)
    config = base_config("lerobot-pi05")
    config.dtype, config.gradient_checkpointing, config.device = dtype, checkpointing, device
    return family, config, family.policy_class()(config)


def timed_steps(policy, data, anchor, lam: float, steps: int, batch: int, micro: int, device: str) -> tuple[list, float]:
    from delock.backends.lerobot.loss import lerobot_loss
    from delock.train import TrainConfig, read_metrics, train

    cfg = TrainConfig(steps=steps, batch_size=batch, micro_batch_size=micro, lr=2.5e-5, warmup_steps=0,
                      weight_decay=0.01, anchor_lambda=lam, log_every=1)
    if device.startswith("cuda"):
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    with tempfile.TemporaryDirectory() as run_dir:
        train(policy, data, cfg, run_dir, anchor=anchor if lam > 0 else None, loss_fn=lerobot_loss, progress=False,
              cpu=not device.startswith("cuda"), find_unused_parameters=True,
              autocast_dtype=torch.bfloat16 if policy.config.dtype == "bfloat16" else None, save_checkpoints=False)
        elapsed = [r["elapsed_s"] for r in read_metrics(run_dir)]
    peak = torch.cuda.max_memory_allocated() if device.startswith("cuda") else 0
    return [b - a for a, b in zip(elapsed, elapsed[1:])], peak  # step 1 (warm-up) left out


def main() -> None:
    from delock.backends.lerobot.memory import GIB, estimate
    from delock.recipes import get_recipe, prepare

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiny", action="store_true", help="tiny pi0.5 on the CPU")
    ap.add_argument("--steps", type=int, default=3, help="per run, the first a warm-up")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--micro-batch-size", type=int, default=0)
    ap.add_argument("--dtype", default="bfloat16")
    ap.add_argument("--no-checkpointing", action="store_true")
    args = ap.parse_args()
    device = "cpu" if args.tiny else "cuda"
    if not args.tiny and not torch.cuda.is_available():
        raise SystemExit("no usable CUDA device: run with --tiny on a CPU")
    t0 = time.perf_counter()
    recipe = get_recipe("delock")
    micro = args.micro_batch_size or args.batch_size
    if args.tiny:  # the tiny builders must be in place for the meta build of the estimate too
        from delock.backends.lerobot.testing import tiny_lerobot

        with tiny_lerobot():
            family, config, policy = build(args.tiny, device, args.dtype, not args.no_checkpointing)
            est = estimate(family, config, recipe, micro)
    else:
        family, config, policy = build(args.tiny, device, args.dtype, not args.no_checkpointing)
        est = estimate(family, config, recipe, micro)
    torch.manual_seed(0)
    policy, anchor = prepare(recipe, policy, family.groups)
    built_s = time.perf_counter() - t0
    data = SyntheticBatches(policy.config, device)
    anchored, peak_anchored = timed_steps(policy, data, anchor, 1e-3, args.steps, args.batch_size, micro, device)
    plain, peak_plain = timed_steps(policy, data, anchor, 0.0, args.steps, args.batch_size, micro, device)
    step_a, step_p = statistics.median(anchored), statistics.median(plain)
    out = {"model": "pi05-tiny" if args.tiny else "pi05 (real size, random weights)", "device": device,
           "gpu": torch.cuda.get_device_name() if device == "cuda" else None, "date": time.strftime("%Y-%m-%d"),
           "dtype": args.dtype, "gradient_checkpointing": not args.no_checkpointing,
           "batch_size": args.batch_size, "micro_batch_size": micro, "steps_timed": len(anchored),
           "build_s": round(built_s, 1), "estimate_gib": round(est.total / GIB, 2),
           "peak_gib": round(peak_anchored / GIB, 2) if peak_anchored else None,
           "peak_over_estimate": round(peak_anchored / est.total, 3) if peak_anchored else None,
           "peak_plain_gib": round(peak_plain / GIB, 2) if peak_plain else None,
           "step_s_anchored": round(step_a, 3), "step_s_plain": round(step_p, 3),
           "anchored_over_plain": round(step_a / step_p, 3), "target_anchored_over_plain": 1.02}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
