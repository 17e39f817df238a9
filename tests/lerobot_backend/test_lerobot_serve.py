"""`delock serve` on a LeRobot run: a post-trained tiny pi0.5 served with CPG over the OpenPI protocol.

τ⁻ are the run's trained prompts (its dataset's task strings), w the server's; the stock
openpi-client (its own venv, `make setup-openpi-client`; a failure under CI when missing, else a
skip) drives the server, and its chunks equal the in-process sampler's for the same seed.
"""

import asyncio
import json
import queue
import subprocess
import threading

import numpy as np
import pytest

pytest.importorskip("lerobot", reason="LeRobot is not installed in this venv (make setup-lerobot; make test-lerobot)")

import torch  # noqa: E402

from delock.guidance import GuidanceConfig  # noqa: E402
from delock.serve.presets import BadRequest, to_observation  # noqa: E402

TRAINED, NOVEL = "put mug on left plate", "put mug on right plate"

# Run by the openpi-client venv's python: the stock client's code path only.
DRIVER = r'''
import json, sys
import numpy as np
from openpi_client import websocket_client_policy

port, size, state_dim = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
policy = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port)
meta = policy.get_server_metadata()
rng = np.random.default_rng(0)
obs = {f"observation/images/{c}": rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for c in ("third_person", "wrist")}
obs.update({"observation/state": rng.normal(size=state_dim).astype(np.float32), "prompt": sys.argv[4], "seed": 5})
reply = policy.infer(obs)
print(json.dumps({"meta": {k: meta[k] for k in ("backend", "guidance_scale", "negative_prompts", "action_horizon",
                                                "action_dim", "cameras", "task")},
                  "request": {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in obs.items()},
                  "actions": reply["actions"].tolist(), "dtype": str(reply["actions"].dtype)}))
'''


@pytest.fixture(scope="module")
def served(posttrained):
    from delock.backends.lerobot.testing import tiny_lerobot
    from delock.serve.engine import ServedPolicy

    root, _ = posttrained
    with tiny_lerobot():
        return ServedPolicy.load(root / "run", guidance_scale=2.0)


def _request(served, prompt, seed=5):
    s = served.sampler
    rng = np.random.default_rng(1)
    obs = {f"observation/images/{c}": rng.integers(0, 256, (s.image_size, s.image_size, 3), dtype=np.uint8)
           for c in s.cameras}
    return obs | {"observation/state": rng.normal(size=s.state_dim).astype(np.float32), "prompt": prompt, "seed": seed}


def _local(served, request, scale):
    """The sampler called directly: the request's noise (torch seed), CPG at `scale` against τ⁻."""
    s = served.sampler
    parsed = served.parse(request)
    obs = to_observation(parsed.arrays, s.cameras, s.image_size, s.state_dim)
    noise = torch.randn(1, *s.noise_shape, generator=torch.Generator().manual_seed(request["seed"]))
    guidance = GuidanceConfig(scale=scale, negative_prompts=(TRAINED,)) if scale != 1.0 else None
    return s.sample(obs, [request["prompt"]], guidance, noise)[0]


def test_a_lerobot_run_serves_with_its_trained_prompts_as_negatives(served):
    m = served.metadata()
    assert (m["backend"], m["task"], m["recipe"]) == ("lerobot-pi05", "T6", "delock")
    assert (m["guidance_scale"], m["negative_prompts"]) == (2.0, [TRAINED])
    assert m["cameras"] == ["third_person", "wrist"] and m["action_dim"] == 3
    assert m["action_horizon"] == served.sampler.horizon and "tabletop" in m["presets"]
    guided, ms = served.infer(served.parse(_request(served, NOVEL)))
    assert guided.shape == (served.sampler.horizon, 3) and guided.dtype == np.float32 and ms > 0
    np.testing.assert_array_equal(guided, _local(served, _request(served, NOVEL), 2.0))
    plain = _local(served, _request(served, NOVEL), 1.0)
    assert not np.allclose(guided, plain, atol=1e-4)  # w = 2 is not plain sampling …
    trained, _ = served.infer(served.parse(_request(served, TRAINED)))
    np.testing.assert_array_equal(trained, _local(served, _request(served, TRAINED), 1.0))  # … except at τ⁺ = τ⁻


def test_bad_requests_to_a_lerobot_run_are_refused_with_the_reason(served):
    with pytest.raises(BadRequest, match="tokens; the policy's tokenizer keeps"):
        served.parse(_request(served, "put mug on left plate " * 40))  # < 1000 characters
    bad = _request(served, NOVEL)
    bad["observation/images/wrist"] = bad["observation/images/wrist"][:10]
    with pytest.raises(BadRequest, match="observation/images/wrist"):
        served.parse(bad)


def test_the_stock_openpi_client_drives_a_served_lerobot_run(served, client_python):
    from delock.serve.server import PolicyServer

    server = PolicyServer(served)
    ready: queue.Queue = queue.Queue()

    async def main():
        stop = asyncio.get_running_loop().create_future()
        ready.put((asyncio.get_running_loop(), stop))
        await server.serve("127.0.0.1", 0, ready.put, stop)

    thread = threading.Thread(target=asyncio.run, args=(main(),), daemon=True)
    thread.start()
    loop, stop = ready.get(timeout=30)
    port = ready.get(timeout=30)
    try:
        s = served.sampler
        out = subprocess.run([str(client_python), "-c", DRIVER, str(port), str(s.image_size), str(s.state_dim), NOVEL],
                             capture_output=True, text=True, timeout=300)
    finally:
        loop.call_soon_threadsafe(stop.set_result, None)
        thread.join(timeout=30)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout)
    assert res["meta"] == {"backend": "lerobot-pi05", "guidance_scale": 2.0, "negative_prompts": [TRAINED],
                           "action_horizon": s.horizon, "action_dim": 3, "cameras": ["third_person", "wrist"],
                           "task": "T6"}
    request = {k: (np.asarray(v, dtype=np.uint8 if "images" in k else np.float32) if isinstance(v, list) else v)
               for k, v in res["request"].items()}
    assert res["dtype"] == "float32"
    np.testing.assert_allclose(np.asarray(res["actions"]), _local(served, request, 2.0), rtol=0, atol=1e-6)
