"""`delock serve` as a process on loopback: OpenPI's protocol, errors, the API key, CPG over the
wire, `delock eval --remote`, and robustness (>= 1,000 bad frames beside 8 concurrent clients)."""

import asyncio
import json
import os
import queue
import random
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import msgpack
import numpy as np
import pytest
import torch
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from delock.backends.tiny import TinyVLA, TinyVLAConfig
from delock.evaluate import EvalConfig, EvalRunConfig, evaluate_policy, load_run
from delock.evaluate import run as eval_run
from delock.guidance import GuidanceConfig
from delock.policy import Observation, sample_chunk
from delock.pretrain import vocabulary
from delock.serve.client import RemotePolicy
from delock.serve.codec import packb, unpackb
from delock.serve.engine import ServedPolicy
from delock.serve.server import PolicyServer, ServeConfig
from delock.serve.server import run as serve_run

torch.set_num_threads(1)
TRAINED, NOVEL = "put mug on left plate", "put mug on right plate"
MAX_FRAME_MIB = 1.0


class Server:
    def __init__(self, proc: subprocess.Popen, port: int, stderr: Path):
        self.proc, self.port, self.stderr = proc, port, stderr
        self.url = f"ws://127.0.0.1:{port}"

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()


def start_server(checkpoint: Path, log_dir: Path, *flags: str) -> Server:
    stderr = log_dir / f"serve-{time.monotonic_ns()}.err"
    proc = subprocess.Popen([sys.executable, "-m", "delock.cli", "serve", "--checkpoint", str(checkpoint),
                             "--port", "0", *flags], stdout=subprocess.PIPE, stderr=stderr.open("w"), text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line) for line in proc.stdout], daemon=True).start()
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            found = re.search(r"listening on ws://127\.0\.0\.1:(\d+)", lines.get(timeout=0.5))
        except queue.Empty:
            continue
        if found:
            return Server(proc, int(found.group(1)), stderr)
    proc.kill()
    raise RuntimeError(f"delock serve did not start: {stderr.read_text()[-2000:]}")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    torch.manual_seed(0)
    run = tmp_path_factory.mktemp("serve") / "T6-delock-s0"
    model = TinyVLA(TinyVLAConfig.preset("debug", words=vocabulary([])))
    meta = {"task": "T6", "trained_prompt": TRAINED, "negative_prompts": [TRAINED], "action_repr": "absolute",
            "recipe": "delock"}
    model.save_pretrained(run / "model", metadata=meta)
    (run / "metadata.json").write_text(json.dumps(meta))
    return run


@pytest.fixture(scope="module")
def model(run_dir):
    return TinyVLA.from_pretrained(run_dir / "model")


@pytest.fixture(scope="module")
def server(run_dir, tmp_path_factory):
    srv = start_server(run_dir, tmp_path_factory.mktemp("logs"), "--guidance-scale", "2",
                       "--max-frame-mib", str(MAX_FRAME_MIB))
    yield srv
    srv.stop()


def tabletop_request(model, prompt=NOVEL, seed=0, **over):
    rng = np.random.default_rng(seed)
    size = model.cfg.image_size
    req = {f"observation/images/{c}": rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for c in model.cfg.cameras}
    req |= {"observation/state": rng.normal(size=model.cfg.state_dim).astype(np.float32), "prompt": prompt, "seed": seed}
    return {**req, **over}


def droid_request(seed=0):
    rng = np.random.default_rng(seed)
    return {"observation/exterior_image_1_left": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
            "observation/wrist_image_left": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
            "observation/joint_position": rng.normal(size=7), "observation/gripper_position": rng.random(1),
            "prompt": NOVEL, "seed": seed}


def reference(model, req, guidance=None):
    """The in-process chunk for a tabletop request (built without the server's code)."""
    cams = model.cfg.cameras
    obs = Observation(images={c: torch.from_numpy(req[f"observation/images/{c}"][None].copy()) for c in cams},
                      state=torch.from_numpy(req["observation/state"][None].copy()))
    noise = torch.randn(1, model.horizon, model.action_dim, generator=torch.Generator().manual_seed(req["seed"]))
    return sample_chunk(model, obs, [req["prompt"]], guidance, noise=noise).numpy()[0]


def ask(ws, payload):
    ws.send(payload if isinstance(payload, (bytes, str)) else packb(payload))
    reply = ws.recv(timeout=30)
    return reply if isinstance(reply, str) else unpackb(reply)


# ---- the protocol ----------------------------------------------------------------------------


def test_binds_loopback_and_answers_healthz(server):
    with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=10) as r:
        assert r.status == 200 and r.read() == b"OK\n"


def test_metadata_frame_then_openpi_replies(server, model):
    with connect(server.url, compression=None, max_size=None) as ws:
        first = ws.recv(timeout=30)
        assert isinstance(first, bytes)
        meta = unpackb(first)
        assert meta["guidance_scale"] == 2.0 and meta["negative_prompts"] == [TRAINED] and meta["task"] == "T6"
        assert (meta["action_horizon"], meta["action_dim"], meta["action_repr"]) == (model.horizon, model.action_dim, "absolute")
        replies = [ask(ws, tabletop_request(model, seed=s)) for s in range(2)] + [ask(ws, droid_request())]
    for i, reply in enumerate(replies):
        assert set(reply) == {"actions", "policy_timing", "server_timing"}
        assert reply["actions"].shape == (model.horizon, model.action_dim) and reply["actions"].dtype == np.float32
        assert reply["policy_timing"]["infer_ms"] > 0 and reply["server_timing"]["infer_ms"] > 0
        assert ("prev_total_ms" in reply["server_timing"]) == (i > 0)  # as OpenPI: from the second reply on


def test_cpg_over_the_wire_matches_in_process_sampling(server, model):
    cpg = GuidanceConfig(scale=2.0, negative_prompts=(TRAINED,))
    with connect(server.url, compression=None, max_size=None) as ws:
        ws.recv(timeout=30)
        trained = tabletop_request(model, prompt=TRAINED, seed=3)
        # the trained prompt under the server's w = 2 is exactly unguided sampling (same seed)
        np.testing.assert_allclose(ask(ws, trained)["actions"], reference(model, trained), rtol=0, atol=1e-6)
        np.testing.assert_allclose(ask(ws, {**trained, "guidance_scale": 1.0})["actions"], reference(model, trained),
                                   rtol=0, atol=1e-6)
        novel = tabletop_request(model, seed=3)
        np.testing.assert_allclose(ask(ws, novel)["actions"], reference(model, novel, cpg), rtol=0, atol=1e-6)
        np.testing.assert_allclose(ask(ws, {**novel, "guidance_scale": 1})["actions"], reference(model, novel),
                                   rtol=0, atol=1e-6)


def test_noise_scale_over_the_wire_scales_the_seeded_noise(server, model):
    """`noise_scale` (a delock key) starts the flow from that multiple of the seed's noise; 0 is the
    noise's mean, so the seed no longer matters."""
    cams = model.cfg.cameras
    with connect(server.url, compression=None, max_size=None) as ws:
        ws.recv(timeout=30)
        req = tabletop_request(model, prompt=TRAINED, seed=5)  # τ⁺ = τ⁻: plain sampling
        obs = Observation(images={c: torch.from_numpy(req[f"observation/images/{c}"][None].copy()) for c in cams},
                          state=torch.from_numpy(req["observation/state"][None].copy()))
        noise = torch.randn(1, model.horizon, model.action_dim, generator=torch.Generator().manual_seed(5))
        half = sample_chunk(model, obs, [TRAINED], noise=0.5 * noise).numpy()[0]
        np.testing.assert_allclose(ask(ws, {**req, "noise_scale": 0.5})["actions"], half, rtol=0, atol=1e-6)
        zero = [ask(ws, {**req, "seed": s, "noise_scale": 0})["actions"] for s in (5, 6)]
        np.testing.assert_allclose(zero[0], zero[1], rtol=0, atol=1e-6)
        assert not np.allclose(zero[0], half, atol=1e-4)
        assert ask(ws, {**req, "noise_scale": -1.0}).startswith("bad request: 'noise_scale': expected a finite number >= 0")


def test_bad_requests_get_a_text_reply_and_the_connection_stays_usable(server, model):
    with connect(server.url, compression=None, max_size=None) as ws:
        ws.recv(timeout=30)
        missing = tabletop_request(model)
        del missing["observation/state"]
        assert ask(ws, missing) == "bad request: missing key 'observation/state': expected float vector (3,)"
        shaped = tabletop_request(model, **{"observation/images/wrist": np.zeros((8, 8, 3), np.uint8)})
        assert ask(ws, shaped).startswith("bad request: 'observation/images/wrist': expected uint8 image (16, 16, 3)")
        assert ask(ws, b"\x92\x01").startswith("bad request: not a msgpack frame")
        assert ask(ws, "hello").startswith("bad request: expected a binary msgpack frame")
        assert ask(ws, tabletop_request(model))["actions"].shape == (model.horizon, model.action_dim)


def test_an_oversized_frame_is_refused_and_the_server_carries_on(server, model):
    with connect(server.url, compression=None, max_size=None) as ws:
        ws.recv(timeout=30)
        ws.send(b"\0" * int(MAX_FRAME_MIB * 2**20 + 1))
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=30)
    assert closed.value.rcvd.code == 1009
    with RemotePolicy(server.url) as client:
        assert client.infer(tabletop_request(model))["actions"].shape == (model.horizon, model.action_dim)


def test_api_key_is_checked_when_configured(run_dir, model, tmp_path):
    srv = start_server(run_dir, tmp_path, "--api-key", "s3cret")
    try:
        for headers in (None, {"Authorization": "Api-Key wrong"}, {"Authorization": "s3cret"}):
            with pytest.raises(InvalidStatus) as refused, connect(srv.url, additional_headers=headers, open_timeout=30):
                pass
            assert refused.value.response.status_code == 401
        with RemotePolicy(srv.url, api_key="s3cret") as client:
            assert client.metadata["task"] == "T6"
            assert client.infer(tabletop_request(model))["actions"].shape == (model.horizon, model.action_dim)
        with urllib.request.urlopen(f"http://127.0.0.1:{srv.port}/healthz", timeout=10) as r:
            assert r.status == 200
    finally:
        srv.stop()


def test_missing_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(SystemExit, match="no checkpoint at"):
        serve_run(ServeConfig(checkpoint=tmp_path / "none"))
    assert ServeConfig().host == "127.0.0.1"
    with pytest.raises(ValueError, match="unknown preset"):
        ServeConfig(preset="aloha")


def test_an_internal_error_sends_the_traceback_then_closes_1011(model):
    class Broken(ServedPolicy):
        def infer(self, request):
            raise RuntimeError("boom")

    server = PolicyServer(Broken(model, {}))
    port: queue.Queue = queue.Queue()

    async def main():
        stop = asyncio.get_running_loop().create_future()
        port.put((asyncio.get_running_loop(), stop))
        await server.serve("127.0.0.1", 0, lambda p: port.put(p), stop)

    thread = threading.Thread(target=asyncio.run, args=(main(),), daemon=True)
    thread.start()
    loop, stop = port.get(timeout=30)
    with connect(f"ws://127.0.0.1:{port.get(timeout=30)}") as ws:
        ws.recv(timeout=30)
        reply = ask(ws, tabletop_request(model))
        assert isinstance(reply, str) and "RuntimeError: boom" in reply and reply.startswith("Traceback")
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=30)
        assert closed.value.rcvd.code == 1011
    loop.call_soon_threadsafe(stop.set_result, None)
    thread.join(timeout=30)


# ---- delock eval --remote ----------------------------------------------------------------------


def test_remote_eval_equals_in_process_eval(server, run_dir, tmp_path):
    model, meta = load_run(run_dir)
    local = evaluate_policy(model, meta, EvalConfig(trials=2), guidance_scale=2.0)
    report = eval_run(EvalRunConfig(run=tmp_path, remote=server.url, trials=2))
    assert report["guidance_scale"] == 2.0 and report["task"] == "T6"
    assert [c["per_trial"] for c in report["conditions"]] == [r.per_trial for r in local]
    assert (tmp_path / "eval_remote_T6_test_w2.json").is_file()
    assert report["suite"] == "tabletop"
    # --suite is honoured: the suite runs here, and an unknown one is named before any connection
    with pytest.raises(ValueError, match="unknown suite 'mujoco'"):
        eval_run(EvalRunConfig(run=tmp_path, remote="ws://127.0.0.1:1", suite="mujoco"))
    # a task the chosen suite does not have is refused (LIBERO has no T3; skipped without its extra)
    with pytest.raises((ValueError, ImportError), match="no task of the libero suite|libero extra"):
        eval_run(EvalRunConfig(run=tmp_path, remote=server.url, suite="libero", task="T3"))


# ---- robustness --------------------------------------------------------------------------------


def ndarray_tag(arr, **over):
    tag = {b"__ndarray__": True, b"data": arr.tobytes(), b"dtype": arr.dtype.str, b"shape": list(arr.shape)}
    return {**tag, **{k.encode(): v for k, v in over.items()}}


def bad_frames(good: dict, droid: dict, rng: random.Random) -> list:
    """Malformed, truncated and wrong-typed frames: each one must get a "bad request" reply."""
    frames: list = []
    packed = packb(good)
    frames += [rng.randbytes(rng.randrange(0, 300)) for _ in range(250)]
    frames += [packed[: rng.randrange(0, len(packed))] for _ in range(250)]
    frames += [msgpack.packb(v) for v in (None, 1, -1, 2.5, True, "prompt", b"bytes", [], [good["prompt"]], [1, 2],
                                          2**63, {}, {"prompt": None}, [[[[]]]])]
    frames += [b"\x91" * n for n in (100, 2000, 50_000)]                # nesting beyond msgpack's stack limit
    frames += [rng.choice(["", "{}", "prompt", "\x00", "☃" * 100]) for _ in range(40)]  # text frames
    wrong_values = [None, True, 3, -2.5, "text", b"raw", [1, 2], [[1, 2], [3]], {"a": 1}, np.zeros(0),
                    np.zeros((2, 2, 2, 2, 2)), np.zeros(3, bool), np.full(3, np.nan, np.float32), np.array(["a", "b"]),
                    np.zeros((16, 16, 3), np.float64) + 7, np.zeros((9999, 1, 3), np.uint8)]
    for base in (good, droid):
        for key in base:
            if key == "seed":
                continue
            frames.append(packb({k: v for k, v in base.items() if k != key}))   # the key missing
            frames += [packb({**base, key: v}) for v in wrong_values            # the key wrong-typed
                       if not (key == "prompt" and isinstance(v, str))]  # (any text is a prompt)
            if isinstance(base[key], np.ndarray):
                arr = base[key]
                for over in (dict(data=arr.tobytes()[:-1]), dict(data=arr.tobytes() + b"\0"), dict(data="str"),
                             dict(shape=[-1]), dict(shape=[2**40, 2**40]), dict(shape="x"), dict(shape=[1] * 64),
                             dict(dtype="O"), dict(dtype="|V8"), dict(dtype="<c16"), dict(dtype="nope"), dict(dtype=None),
                             dict(dtype="S0", data=b"", shape=[10**12])):
                    frames.append(msgpack.packb({**{k: v for k, v in base.items() if k != key},
                                                 key: ndarray_tag(arr, **over)}, default=numpy_tags))
                frames.append(msgpack.packb({**base, key: {b"__npgeneric__": True, b"data": [1], b"dtype": "<f4"}},
                                            default=numpy_tags))
    options = [("guidance_scale", v) for v in ("2", -1.0, float("nan"), float("inf"), None, [2.0], True)]
    options += [("negative_prompt", v) for v in ("", 3, [], [""], ["a"] * 9, None, "x" * 5000)]
    options += [("seed", v) for v in (-1, 2**63, "7", 1.5, None, [1])]
    options += [("noise_scale", v) for v in (-0.5, float("nan"), float("inf"), "1", None, True, [1.0])]
    options += [("prompt", v) for v in ("", " ", 7, None, ["a", 3], [], ["a"] * 65, "w" * 1001, "qqqqqqqqqqqqqqq " * 4)]
    frames += [packb({**good, k: v}) for k, v in options]
    frames += [msgpack.packb({1: 2}), msgpack.packb({b"bytes-key": 1}), msgpack.packb({"prompt": "x", "observation/state": 3})]
    while len(frames) < 1000:
        frames.append(packed[: rng.randrange(0, len(packed))])
    return frames


def numpy_tags(obj):
    """msgpack `default`: the other (well-formed) arrays of a frame whose one tag is broken."""
    if isinstance(obj, np.ndarray):
        return ndarray_tag(obj)
    raise TypeError(type(obj))


def raw_socket_faults(port: int) -> None:
    """Connection-level faults the server must shrug off (no reply is possible)."""
    handshake = (f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                 "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n").encode()
    for payload in (b"\x00\xff garbage, not HTTP\r\n\r\n", b"GET / HTTP/1.1\r\n\r\n", handshake[:40],
                    handshake + b"\x82\xfe\x03\xe8" + b"\0" * 4 + b"only ten b",   # frame cut short, then gone
                    handshake + b"\x82\xff" + b"\x7f" * 8,                        # absurd 64-bit length
                    handshake + b"\x02\x80" + b"\0" * 4 + b"\x88\x80" + b"\0" * 4):   # bad continuation + close
        with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
            s.sendall(payload)
            try:
                s.recv(65536)
            except (TimeoutError, ConnectionError):
                pass


def test_robustness_bad_frames_beside_eight_concurrent_clients(server, model):
    good = tabletop_request(model, seed=0)
    frames = bad_frames(good, droid_request(), random.Random(0))
    assert len(frames) >= 1000
    expected = {s: reference(model, tabletop_request(model, seed=s), GuidanceConfig(2.0, (TRAINED,))) for s in range(4)}
    failures: list[str] = []

    def good_client(i: int) -> None:
        try:
            with RemotePolicy(server.url) as client:
                for j in range(12):
                    s = (i + j) % 4
                    if j % 3 == 2:
                        actions = client.infer(droid_request(s))["actions"]
                        assert actions.shape == (model.horizon, model.action_dim) and np.isfinite(actions).all()
                    else:
                        np.testing.assert_allclose(client.infer(tabletop_request(model, seed=s))["actions"],
                                                   expected[s], rtol=0, atol=1e-6)
        except Exception as err:  # reported below: every good request must succeed
            failures.append(f"client {i}: {type(err).__name__}: {err}")

    threads = [threading.Thread(target=good_client, args=(i,)) for i in range(8)]
    start = time.monotonic()
    for t in threads:
        t.start()
    answered = 0
    with connect(server.url, compression=None, max_size=None) as ws:
        ws.recv(timeout=30)
        for k, frame in enumerate(frames):
            reply = ask(ws, frame)
            assert isinstance(reply, str) and reply.startswith("bad request: "), (k, frame[:80], reply)
            answered += 1
            if k % 100 == 99:  # the same connection still serves good requests
                np.testing.assert_allclose(ask(ws, good)["actions"], expected[0], rtol=0, atol=1e-6)
    for _ in range(3):  # oversized frames: refused by the websocket layer, on fresh connections
        with connect(server.url, compression=None, max_size=None) as ws:
            ws.recv(timeout=30)
            ws.send(b"\x81" + b"\0" * int(MAX_FRAME_MIB * 2**20))
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=30)
            assert closed.value.rcvd.code == 1009
        answered += 1
    raw_socket_faults(server.port)
    for t in threads:
        t.join(timeout=120)
    elapsed = time.monotonic() - start
    assert not failures, failures
    assert answered >= 1000 and elapsed < 120
    assert server.proc.poll() is None  # zero crashes
    with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=10) as r:
        assert r.status == 200
    log = server.stderr.read_text()
    assert "Traceback" not in log and "ERROR" not in log, log[-3000:]
