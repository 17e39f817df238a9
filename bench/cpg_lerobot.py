"""Guided (CPG, one negative) vs stock sampling latency of a LeRobot pi0.5 chunk.

    .venv-lerobot/bin/python bench/cpg_lerobot.py                 # tiny pi0.5 on CPU (1 thread)
    .venv-lerobot/bin/python bench/cpg_lerobot.py --full          # full-size pi0.5, random weights, GPU

Stock and guided calls are interleaved (same noise, same batch), so load drifts hit both alike;
the ratio is of the medians. Targets: ≤ 1.4× on the tiny CPU model, ≤ 1.15× on the real model on
a GPU. --full builds PI05Policy with LeRobot's real sizes (gemma_2b VLM + gemma_300m expert,
SigLIP-So400m, 224² images, 50-step chunks, 200-token prompts) in bf16 and reports ms per chunk
and peak GPU memory.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402

from delock.backends.lerobot.cpg import MASK, TOKENS, predict_action_chunk  # noqa: E402
from delock.guidance import GuidanceConfig  # noqa: E402


def tiny():
    from delock.backends.lerobot.testing import raw_batch, tiny_policy, tiny_processors

    policy = tiny_policy("pi05", seed=0)
    pre = tiny_processors(policy)[0]
    raw = raw_batch(1, 0)
    batch = pre(dict(raw))
    neg = pre({**raw, "task": ["push the blue cup to the left of the green plate"]})
    return policy, batch, [(neg[TOKENS], neg[MASK])]


def full(device: str, dtype: str):
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    cams = ("base_0_rgb", "left_wrist_0_rgb")
    inputs = {f"observation.images.{c}": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 224, 224)) for c in cams}
    inputs["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(8,))
    cfg = PI05Config(dtype=dtype, device=device, input_features=inputs,
                     output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(7,))})
    policy = PI05Policy(cfg).eval()  # random weights: latency and memory do not depend on their values
    g = torch.Generator().manual_seed(0)
    batch = {f"observation.images.{c}": torch.rand(1, 3, 224, 224, generator=g).to(device) for c in cams}
    batch["observation.state"] = torch.zeros(1, 8, device=device)

    def tokens(n):  # a prompt of n real tokens padded to 200, as the PaliGemma tokenizer step gives
        ids = torch.randint(2, 250_000, (1, cfg.tokenizer_max_length), generator=g)
        mask = torch.arange(cfg.tokenizer_max_length)[None] < n
        return (ids * mask).to(device), mask.to(device)

    batch[TOKENS], batch[MASK] = tokens(40)
    return policy, batch, [tokens(48)]


def measure(policy, batch, negatives, runs: int, device: str) -> dict:
    guidance = GuidanceConfig(scale=2.0, negative_prompts=("τ⁻",))
    cfg = policy.config
    noise = torch.randn(1, cfg.chunk_size, cfg.max_action_dim, generator=torch.Generator().manual_seed(1)).to(device)
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)

    def timed(fn):
        sync()
        t0 = time.perf_counter()
        fn()
        sync()
        return (time.perf_counter() - t0) * 1e3

    stock = lambda: policy.predict_action_chunk(batch, noise=noise)  # noqa: E731
    guided = lambda: predict_action_chunk(policy, batch, guidance, negatives, noise=noise)  # noqa: E731
    for _ in range(2):  # warm-up
        stock(), guided()
    peak = {}
    if device.startswith("cuda"):
        for name, fn in (("stock", stock), ("guided", guided)):
            torch.cuda.reset_peak_memory_stats()
            fn()
            peak[name] = torch.cuda.max_memory_allocated() / 2**30
    s, gd = [], []
    for _ in range(runs):
        s.append(timed(stock))
        gd.append(timed(guided))
    out = {"stock_ms": statistics.median(s), "guided_ms": statistics.median(gd),
           "ratio": statistics.median(gd) / statistics.median(s), "runs": runs,
           "params_M": sum(p.numel() for p in policy.parameters()) / 1e6}
    if peak:
        out.update({f"peak_gib_{k}": v for k, v in peak.items()})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="full-size pi0.5 with random weights (GPU)")
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--dtype", default="bfloat16", help="--full only: bfloat16 or float32")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.full:
        device = "cuda" if torch.cuda.is_available() else "cpu"
        policy, batch, negs = full(device, args.dtype)
    else:
        device = "cpu"
        policy, batch, negs = tiny()
    with torch.inference_mode():
        result = measure(policy, batch, negs, args.runs, device)
    result.update(model="pi05-full" if args.full else "pi05-tiny", device=device,
                  gpu=torch.cuda.get_device_name() if device == "cuda" else None, threads=args.threads)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
