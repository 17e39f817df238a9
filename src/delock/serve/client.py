"""A client for `delock serve`: the evaluator's ChunkPolicy over a websocket (`delock eval --remote`).

It speaks the same protocol as OpenPI's WebsocketClientPolicy (msgpack frames, metadata on
connect, a text reply is an error) and sends the tabletop preset's keys, batched: one request per
decision step for all environments. Each request carries the seed the in-process evaluator would
draw its noise from, so a remote evaluation reproduces a local one (same scenes, same noise).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import numpy as np
from websockets.sync.client import connect

from delock.serve import API_KEY_ENV
from delock.serve.codec import packb, unpackb
from delock.serve.presets import tabletop_image_key, tabletop_mask_key


class RemotePolicy:
    """ChunkPolicy: (observation dict, prompts, step) -> (N, horizon, action_dim) from a server."""

    def __init__(self, url: str, api_key: str | None = None, guidance_scale: float | None = None,
                 noise_seed: int = 0, noise_scale: float | None = None, timeout_s: float = 60.0):
        api_key = api_key if api_key is not None else os.environ.get(API_KEY_ENV)
        headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        # entered by hand: websockets >= 17.1 warns when connect() is not used as a context manager
        self._ws = connect(url, compression=None, max_size=None, additional_headers=headers,
                           open_timeout=timeout_s).__enter__()
        self._timeout_s = timeout_s
        self.metadata: dict[str, Any] = unpackb(self._ws.recv(timeout=timeout_s))
        self.guidance_scale = guidance_scale
        self.noise_seed = noise_seed
        self.noise_scale = noise_scale  # None: the server's default (1)

    @property
    def effective_guidance_scale(self) -> float:
        return float(self.metadata["guidance_scale"] if self.guidance_scale is None else self.guidance_scale)

    def infer(self, request: dict) -> dict:
        """One raw request -> its reply (as OpenPI's client: a text reply raises RuntimeError)."""
        self._ws.send(packb(request))
        reply = self._ws.recv(timeout=self._timeout_s)
        if isinstance(reply, str):
            raise RuntimeError(f"Error in inference server:\n{reply}")
        return unpackb(reply)

    def __call__(self, obs: dict, prompts: Sequence[str], step: int) -> np.ndarray:
        request: dict[str, Any] = {"observation/state": np.asarray(obs["state"], dtype=np.float32),
                                   "prompt": list(prompts),
                                   # the evaluator's noise for this step (delock.evaluate.model_policy)
                                   "seed": self.noise_seed * 1_000_003 + step}
        for cam in self.metadata["cameras"]:
            request[tabletop_image_key(cam)] = np.ascontiguousarray(obs["images"][cam])
            if obs.get("image_masks") is not None:
                request[tabletop_mask_key(cam)] = np.asarray(obs["image_masks"][cam], dtype=bool)
        if self.guidance_scale is not None:
            request["guidance_scale"] = float(self.guidance_scale)
        if self.noise_scale is not None:
            request["noise_scale"] = float(self.noise_scale)
        return np.asarray(self.infer(request)["actions"])

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> "RemotePolicy":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def remote_policy(url: str, **kwargs: Any) -> RemotePolicy:
    """Connect to a `delock serve` server (ws://host:port); kwargs as RemotePolicy."""
    return RemotePolicy(url, **kwargs)
