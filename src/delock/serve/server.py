"""`delock serve`: a websocket policy server speaking OpenPI's protocol
(openpi/serving/websocket_policy_server.py), so the stock OpenPI client and its DROID and
LIBERO example clients work unchanged.

    connect        -> one binary frame: msgpack(metadata)
    binary frame   msgpack(observation dict) -> msgpack({"actions", "policy_timing", "server_timing"})
    GET /healthz   -> 200 "OK\\n"

Errors, two kinds. A bad request (not msgpack, not a map, a missing or mis-shaped key, a bad
override) is answered by a text frame "bad request: …" naming the key and what was expected;
the connection stays open. The stock client raises RuntimeError on a text reply and can send
the next request on the same connection. An unexpected exception while serving a request is
OpenPI's case: the traceback as a text frame, then close with 1011. A frame larger than
`max_frame_mib` is refused by the websocket layer (close 1009, "message too big").

Requests are checked on the event loop and sampled on one inference thread, so a slow
inference never delays other clients' error replies and the model is never used concurrently.
Binds 127.0.0.1 unless told otherwise; with an API key every websocket handshake must carry
`Authorization: Api-Key <key>` (the header OpenPI's client sends) or is refused with 401.
"""

from __future__ import annotations

import asyncio
import hmac
import http
import logging
import os
import signal
import time
import traceback
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import torch

try:
    import websockets
    from websockets.asyncio.server import Request, Response, ServerConnection, serve
    from websockets.frames import CloseCode
except ImportError as err:  # pragma: no cover - the message is the point
    raise ImportError("delock serve needs the serve extra: pip install 'delock[serve]'") from err

from delock.backends.tiny.generalist import GENERALIST
from delock.serve import API_KEY_ENV
from delock.serve.codec import CodecError, packb, unpackb
from delock.serve.engine import PRESETS, ServedPolicy
from delock.serve.presets import BadRequest

log = logging.getLogger("delock.serve")


@dataclass(frozen=True)
class ServeConfig:
    """Serve a checkpoint to OpenPI clients over a websocket."""

    checkpoint: Path = GENERALIST          # a post-training run or a checkpoint (default: the shipped generalist)
    guidance_scale: float | None = None    # w; default: the checkpoint's metadata, else 1 (plain sampling)
    negative_prompt: tuple[str, ...] = ()  # τ⁻; default: the checkpoint's post-training prompts
    guidance_interval: tuple[float, float] = (0.0, 1.0)  # CPG acts for flow times lo <= t <= hi
    guidance_rescale: float = 0.0          # φ of guidance rescale (0 = plain CPG)
    preset: str = "auto"                   # observation keys: droid, libero, tabletop, or auto (per request)
    host: str = "127.0.0.1"
    port: int = 8000                       # 0: any free port (printed)
    api_key: str | None = None             # default: $DELOCK_SERVE_API_KEY; none: no check
    flow_steps: int = 10
    seed: int = 0                          # the noise generator for requests without a seed
    max_frame_mib: float = 16.0
    max_batch: int = 64
    threads: int = 1                       # torch threads of the inference thread
    compile: bool = False                  # the Euler loop under torch.compile, compiled before listening

    def __post_init__(self) -> None:
        if self.preset not in PRESETS:
            raise ValueError(f"unknown preset {self.preset!r}; choose from {PRESETS}")
        if not 0 <= self.port <= 65535:
            raise ValueError(f"port must be in [0, 65535], got {self.port}")
        if not self.max_frame_mib > 0 or self.threads < 1:
            raise ValueError("max_frame_mib must be > 0 and threads >= 1")
        if self.api_key is not None and not self.api_key:
            raise ValueError("api_key must not be empty")


class PolicyServer:
    """The websocket loop around a ServedPolicy (one inference thread shared by all clients)."""

    def __init__(self, policy: ServedPolicy, api_key: str | None = None, max_frame_bytes: int = 16 << 20,
                 threads: int = 1):
        self.policy = policy
        self.api_key = api_key
        self.max_frame_bytes = max_frame_bytes
        self._metadata_frame = packb(policy.metadata())
        # torch's thread count is set where the model runs (OpenMP settings are per thread)
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="delock-infer",
                                            initializer=torch.set_num_threads, initargs=(threads,))

    def warm_up(self) -> float:
        """`ServedPolicy.warm_up` on the inference thread, where requests will run."""
        return self._executor.submit(self.policy.warm_up).result()

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self.api_key is not None:
            given = request.headers.get("Authorization", "")
            if not hmac.compare_digest(given.encode(), f"Api-Key {self.api_key}".encode()):
                return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing or wrong API key\n")
        return None

    async def _handler(self, ws: ServerConnection) -> None:
        loop = asyncio.get_running_loop()
        prev_total_ms: float | None = None
        try:
            await ws.send(self._metadata_frame)
            async for message in ws:
                start = time.monotonic()
                try:
                    if isinstance(message, str):
                        raise BadRequest("expected a binary msgpack frame, got a text frame")
                    request = self.policy.parse(unpackb(message))
                except (BadRequest, CodecError) as err:
                    await ws.send(f"bad request: {err}")
                    continue
                except Exception:
                    return await self._internal_error(ws)
                try:
                    actions, policy_ms = await loop.run_in_executor(self._executor, self.policy.infer, request)
                except Exception:
                    return await self._internal_error(ws)
                server_timing = {"infer_ms": (time.monotonic() - start) * 1000}
                if prev_total_ms is not None:
                    server_timing["prev_total_ms"] = prev_total_ms
                await ws.send(packb({"actions": actions, "policy_timing": {"infer_ms": policy_ms},
                                     "server_timing": server_timing}))
                prev_total_ms = (time.monotonic() - start) * 1000
        except websockets.ConnectionClosed:
            pass

    @staticmethod
    async def _internal_error(ws: ServerConnection) -> None:
        """OpenPI's behaviour: the traceback as a text frame, then close with 1011."""
        log.exception("error while serving a request; closing the connection")
        await ws.send(traceback.format_exc())
        await ws.close(CloseCode.INTERNAL_ERROR, "Internal server error. Traceback included in previous frame.")

    async def serve(self, host: str, port: int, on_ready: Callable[[int], None] | None = None,
                    stop: asyncio.Future | None = None) -> None:
        # max_queue: a client that pipelines frames is held back by TCP after a few, so memory per
        # connection stays a few frames (the protocol has one request in flight)
        async with serve(self._handler, host, port, compression=None, max_size=self.max_frame_bytes,
                         max_queue=4, process_request=self._process_request) as server:
            if on_ready is not None:
                on_ready(server.sockets[0].getsockname()[1])
            await (stop if stop is not None else asyncio.get_running_loop().create_future())
        self._executor.shutdown(wait=True)


def _loopback(host: str) -> bool:
    return host in ("127.0.0.1", "localhost", "::1")


def run(cfg: ServeConfig) -> None:
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    torch.set_num_threads(cfg.threads)
    if not Path(cfg.checkpoint).exists():
        raise SystemExit(f"delock serve: no checkpoint at {cfg.checkpoint}; pass --checkpoint <run>")
    policy = ServedPolicy.load(cfg.checkpoint, guidance_scale=cfg.guidance_scale,
                               negative_prompts=cfg.negative_prompt, interval=cfg.guidance_interval,
                               rescale=cfg.guidance_rescale, preset=cfg.preset, flow_steps=cfg.flow_steps,
                               seed=cfg.seed, max_batch=cfg.max_batch, compiled=cfg.compile)
    api_key = cfg.api_key if cfg.api_key is not None else (os.environ.get(API_KEY_ENV) or None)
    server = PolicyServer(policy, api_key, max_frame_bytes=int(cfg.max_frame_mib * (1 << 20)), threads=cfg.threads)
    g = policy.guidance
    if cfg.compile:
        print("delock serve: compiling the sampler (batch 1, w = 1 and the server's w) ...", flush=True)
        seconds = server.warm_up()
        print(f"delock serve: compiled in {seconds:.0f} s", flush=True)
    if not _loopback(cfg.host) and api_key is None:
        print(f"delock serve: warning: listening on {cfg.host} without an API key", flush=True)

    def ready(port: int) -> None:
        print(f"delock serve: {cfg.checkpoint}  w = {g.scale:g}  negative prompts {list(g.negative_prompts)}  "
              f"preset {cfg.preset}", flush=True)
        print(f"delock serve: listening on ws://{cfg.host}:{port}", flush=True)

    async def main() -> None:
        loop = asyncio.get_running_loop()
        stop = loop.create_future()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, lambda: stop.done() or stop.set_result(None))
        await server.serve(cfg.host, cfg.port, ready, stop)

    asyncio.run(main())
