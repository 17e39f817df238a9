"""`delock serve` on loopback against in-process inference, for the tiny VLA (batch 1, one torch
thread on each side): round-trip latency and its ratio to the in-process call, then throughput
with 8 concurrent clients against 1.

    python bench/serve_latency.py [--checkpoint src/delock/assets/generalist] [--repeats 100] [--seconds 5]

In-process = `ServedPolicy.infer` on the parsed request (the server's own inference path:
shape adapter + sample_chunk), so the ratio isolates what serving adds: msgpack encoding, the
websocket round trip, request checks and the hop to the inference thread. Requests alternate
between the two paths so machine load hits both alike. The server is a separate process
(`delock serve --port 0`), as it is in deployment.
"""

from __future__ import annotations

import argparse
import re
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import torch

from delock.backends.tiny import TinyVLA, TinyVLAConfig
from delock.backends.tiny.generalist import GENERALIST
from delock.serve.client import RemotePolicy
from delock.serve.engine import ServedPolicy

TRAINED, NOVEL = "put mug on left plate", "put mug on right plate"


def start_server(checkpoint: Path, threads: int) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen([sys.executable, "-m", "delock.cli", "serve", "--checkpoint", str(checkpoint), "--port", "0",
                             "--threads", str(threads)], stdout=subprocess.PIPE, text=True)
    for line in proc.stdout:
        found = re.search(r"listening on (ws://\S+)", line)
        if found:
            return proc, found.group(1)
    raise RuntimeError("delock serve did not start")


def requests(cfg) -> dict[str, dict]:
    rng = np.random.default_rng(0)
    size = cfg.image_size
    tabletop = {f"observation/images/{c}": rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for c in cfg.cameras}
    tabletop |= {"observation/state": rng.normal(size=cfg.state_dim).astype(np.float32), "prompt": NOVEL}
    droid = {"observation/exterior_image_1_left": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
             "observation/wrist_image_left": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
             "observation/joint_position": rng.normal(size=7), "observation/gripper_position": np.array([0.5]),
             "prompt": NOVEL}
    return {"tabletop plain": {**tabletop, "guidance_scale": 1.0}, "tabletop CPG": tabletop,
            "DROID 224 px CPG": droid}


def throughput(url: str, request: dict, clients: int, seconds: float) -> float:
    counts = [0] * clients
    stop = time.monotonic() + seconds

    def loop(i: int) -> None:
        with RemotePolicy(url) as client:
            while time.monotonic() < stop:
                client.infer(request)
                counts[i] += 1

    threads = [threading.Thread(target=loop, args=(i,)) for i in range(clients)]
    start = time.monotonic()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return sum(counts) / (time.monotonic() - start)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", type=Path, default=GENERALIST)
    ap.add_argument("--repeats", type=int, default=100)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if (args.checkpoint / "config.json").exists():
        model = TinyVLA.from_pretrained(args.checkpoint)
    else:  # same architecture, untrained: latency does not depend on the weights
        model = TinyVLA(TinyVLAConfig.preset("base", words=tuple(f"{TRAINED} {NOVEL}".split()))).eval()
    meta = {"task": "T6", "trained_prompt": TRAINED, "negative_prompts": [TRAINED], "action_repr": "absolute",
            "guidance_scale": 1.5}
    with tempfile.TemporaryDirectory() as tmp:
        model.save_pretrained(Path(tmp) / "ckpt", metadata=meta)
        local = ServedPolicy.load(Path(tmp) / "ckpt")
        proc, url = start_server(Path(tmp) / "ckpt", args.threads)
        try:
            print(f"parameters {sum(p.numel() for p in model.parameters()):,}, image {model.cfg.image_size} px, "
                  f"threads {args.threads} per side, server {url}")
            print("| request | in-process ms (median) | round trip ms (median) | ratio (paired median) |")
            print("|---|---|---|---|")
            with RemotePolicy(url) as client:
                for name, req in requests(model.cfg).items():
                    for _ in range(10):  # warm-up
                        client.infer(req), local.infer(local.parse(req))
                    inproc, remote = [], []
                    for _ in range(args.repeats):
                        t0 = time.perf_counter()
                        local.infer(local.parse(req))
                        t1 = time.perf_counter()
                        client.infer(req)
                        t2 = time.perf_counter()
                        inproc.append(t1 - t0)
                        remote.append(t2 - t1)
                    ratio = statistics.median(r / i for i, r in zip(inproc, remote))
                    print(f"| {name} | {statistics.median(inproc) * 1e3:.2f} | {statistics.median(remote) * 1e3:.2f} "
                          f"| {ratio:.3f} |")
            req = requests(model.cfg)["tabletop CPG"]
            one = throughput(url, req, 1, args.seconds)
            eight = throughput(url, req, 8, args.seconds)
            print(f"\nthroughput (tabletop CPG, {args.seconds:g} s each): 1 client {one:.1f} chunks/s, "
                  f"8 clients {eight:.1f} chunks/s ({eight / one:.2f}x)")
        finally:
            proc.terminate()
            proc.wait(timeout=30)


if __name__ == "__main__":
    main()
