"""Interop: PyPI's openpi-client (its own venv: it pins numpy < 2) drives `delock serve`.

The venv is made by `make setup-openpi-client` (CI runs it). Without it the test skips, except
under CI, where a missing venv is a failure rather than a silent skip.
"""

import json
import subprocess

import numpy as np
import torch

from delock.serve.presets import resize_with_pad
from test_serve import TRAINED, model, reference, run_dir, start_server  # noqa: F401 (fixtures)

torch.set_num_threads(1)

# Run by the openpi-client venv's python: everything here is the stock client's code path.
DRIVER = r'''
import json, sys
import numpy as np
from openpi_client import action_chunk_broker, image_tools, websocket_client_policy

port, key, size, state_dim = int(sys.argv[1]), sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
out = {}
try:
    websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port)
except Exception as err:
    out["no_key"] = type(err).__name__ + ": " + str(err)
policy = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port, api_key=key)
meta = policy.get_server_metadata()
out["meta"] = {k: meta[k] for k in ("guidance_scale", "negative_prompts", "action_horizon", "action_dim", "task")}
rng = np.random.default_rng(0)
camera = rng.integers(0, 256, (180, 320, 3), dtype=np.uint8)   # a 16:9 frame, resized as the DROID example does
img = image_tools.convert_to_uint8(image_tools.resize_with_pad(camera, 224, 224))
out["openpi_resized"] = image_tools.resize_with_pad(camera, size, size).tolist()
droid = {"observation/exterior_image_1_left": img, "observation/wrist_image_left": img,
         "observation/joint_position": rng.normal(size=7), "observation/gripper_position": np.array([0.5]),
         "prompt": "put mug on right plate"}
libero = {"observation/image": img[::-1, ::-1], "observation/wrist_image": img[::-1, ::-1],
          "observation/state": rng.normal(size=8).astype(np.float32), "prompt": "put mug on right plate"}
shapes = []
for obs in (droid, libero, droid, libero):
    reply = policy.infer(obs)
    shapes.append([list(reply["actions"].shape), str(reply["actions"].dtype), sorted(reply), sorted(reply["server_timing"])])
out["shapes"] = shapes
bad = dict(droid)
bad["observation/joint_position"] = np.zeros(6)
try:
    policy.infer(bad)
except RuntimeError as err:
    out["bad"] = str(err)
out["after_bad"] = list(policy.infer(droid)["actions"].shape)
trained = {f"observation/images/{c}": rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for c in ("third_person", "wrist")}
trained.update({"observation/state": rng.normal(size=state_dim).astype(np.float32), "prompt": sys.argv[5], "seed": 5})
out["trained_request"] = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in trained.items()}
out["trained_actions"] = policy.infer(trained)["actions"].tolist()
broker = action_chunk_broker.ActionChunkBroker(policy, action_horizon=5)
out["broker"] = [list(broker.infer(droid)["actions"].shape) for _ in range(7)]
print(json.dumps(out))
'''


def test_stock_openpi_client_drives_delock_serve(client_python, run_dir, model, tmp_path):  # noqa: F811
    srv = start_server(run_dir, tmp_path, "--guidance-scale", "2", "--api-key", "k3y")
    try:
        out = subprocess.run([str(client_python), "-c", DRIVER, str(srv.port), "k3y", str(model.cfg.image_size),
                              str(model.cfg.state_dim), TRAINED], capture_output=True, text=True, timeout=120)
    finally:
        srv.stop()
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout)
    assert "401" in res["no_key"]
    assert res["meta"] == {"guidance_scale": 2.0, "negative_prompts": [TRAINED], "action_horizon": model.horizon,
                           "action_dim": model.action_dim, "task": "T6"}
    chunk = [model.horizon, model.action_dim]
    assert res["shapes"] == [[chunk, "float32", ["actions", "policy_timing", "server_timing"], timing]
                             for timing in (["infer_ms"], ["infer_ms", "prev_total_ms"], ["infer_ms", "prev_total_ms"],
                                            ["infer_ms", "prev_total_ms"])]
    assert "'observation/joint_position': expected float vector (7,)" in res["bad"] and res["after_bad"] == chunk
    assert res["broker"] == [[model.action_dim]] * 7
    # the trained prompt under w = 2 is unguided sampling, through the stock client too
    req = {k: (np.asarray(v, dtype=np.uint8 if "images" in k else np.float32) if isinstance(v, list) else v)
           for k, v in res["trained_request"].items()}
    np.testing.assert_allclose(np.asarray(res["trained_actions"]), reference(model, req), rtol=0, atol=1e-6)
    # our resize is OpenPI's, pixel for pixel
    camera = np.random.default_rng(0).integers(0, 256, (1, 180, 320, 3), dtype=np.uint8)
    assert np.array_equal(resize_with_pad(camera, model.cfg.image_size)[0], np.asarray(res["openpi_resized"]))
