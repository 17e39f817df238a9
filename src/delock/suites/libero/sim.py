"""One LIBERO episode at a time: a BDDL scene in robosuite/MuJoCo, rendered fast, with privileged state.

    sim = LiberoSim(bddl_path, image_size=128, cameras=("wrist",))
    obs = sim.reset(seed)                       # same seed -> same scene (placement draws from np.random)
    obs, success = sim.step(action)             # action: OSC_POSE delta (7,), gripper > 0 closes

Observations use the suite's camera names ("third_person" = LIBERO's agentview, "wrist" =
robot0_eye_in_hand), flipped vertically (MuJoCo renders bottom-up) so that the y < 0 side of the
table is on the left of both images. A camera not in `cameras` is not rendered (zeros).
State (8,): end-effector position (3), orientation as axis-angle (3), the two finger joints (2),
as OpenPI's and LeRobot's LIBERO clients build it.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen on a machine without a display (osmesa also works)

import mujoco  # noqa: E402
from libero.libero.envs import OffScreenRenderEnv  # noqa: E402
from robosuite.utils import transform_utils as T  # noqa: E402

import delock.suites.libero.objects  # noqa: E402,F401  (registers the custom mugs and microwave)

LIBERO_CAMERAS = {"third_person": "agentview", "wrist": "robot0_eye_in_hand"}
STATE_DIM = 8
ACTION_DIM = 7
POS_SCALE = 0.05   # m per unit of action: robosuite OSC_POSE output_max for position
ROT_SCALE = 0.5    # rad per unit of action (orientation)


class LiberoSim:
    """A LIBERO environment built from one BDDL file (soft resets: the model is built once)."""

    def __init__(self, bddl: str | Path, image_size: int = 128, cameras: Sequence[str] = ("third_person", "wrist"),
                 init_qpos: Sequence[float] | None = None, fast_render: bool = True, shuffle: Sequence[str] = ()):
        bddl = Path(bddl)
        if not bddl.is_file():
            raise FileNotFoundError(f"no BDDL file at {bddl}")
        unknown = [c for c in cameras if c not in LIBERO_CAMERAS]
        if unknown or not cameras:
            raise ValueError(f"cameras must be a non-empty subset of {list(LIBERO_CAMERAS)}, got {list(cameras)}")
        self.bddl, self.image_size, self.cameras = bddl, int(image_size), tuple(cameras)
        self.shuffle = tuple(shuffle)
        self.env = OffScreenRenderEnv(
            bddl_file_name=str(bddl), camera_names=[LIBERO_CAMERAS[c] for c in self.cameras],
            camera_heights=self.image_size, camera_widths=self.image_size,
            hard_reset=False,  # a hard reset rebuilds the model and GL context every episode (5-15 s)
        )
        self.inner = self.env.env
        if init_qpos is not None:
            self.inner.robots[0].init_qpos = np.asarray(init_qpos, dtype=np.float64)
        if fast_render:
            self._fast_render()
        missing = [o for o in self.shuffle if o not in self.inner.objects_dict]
        if missing:
            raise ValueError(f"shuffle names objects {missing} that {bddl.name} does not have")
        self.goal = [tuple(g) for g in self.inner.parsed_problem["goal_state"]]
        self.prompt = " ".join(self.inner.parsed_problem["language_instruction"])
        self._obs: dict = {}

    def _fast_render(self) -> None:
        """Reflections and MSAA off: ~3x faster on llvmpipe, images nearly unchanged (mean |diff| ~1/255)."""
        ctx = self.env.sim._render_context_offscreen
        ctx.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self.env.sim.model.vis.quality.offsamples = 0
        ctx.gl_ctx.make_current()
        ctx.con.free()
        del ctx.con
        ctx._set_mujoco_context_and_buffers()

    # -- episode ---------------------------------------------------------------------------------
    def reset(self, seed: int, settle_steps: int = 5) -> dict:
        """A new episode; objects are dropped onto the table, so a few still steps let them come to rest."""
        self.env.seed(int(seed) % 2**32)  # LIBERO's placement samplers draw from np.random
        for robot in self.inner.robots:  # the Panda gripper's rate-limited command outlives a soft reset
            robot.gripper.current_action = np.zeros_like(robot.gripper.current_action)
        self._obs = self.env.reset()
        if self.shuffle:
            self._shuffle(seed)
        hold = np.zeros(ACTION_DIM)
        hold[-1] = -1.0
        for _ in range(settle_steps):
            self._obs, _, _, _ = self.env.step(hold)
        return self.observe()

    def _shuffle(self, seed: int) -> None:
        """Permute the `shuffle` objects' start positions (each has its own region): which object starts
        where is drawn from the seed alone, so every condition of a task sees the same first frame."""
        sim = self.env.sim
        joints = [self.inner.objects_dict[o].joints[0] for o in self.shuffle]
        qpos = [np.array(sim.data.get_joint_qpos(j)) for j in joints]
        perm = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5F])).permutation(len(joints))
        for j, k in zip(joints, perm):
            sim.data.set_joint_qpos(j, qpos[k])
        sim.forward()
        self._obs = self.inner._get_observations(force_update=True)

    def step(self, action: np.ndarray) -> tuple[dict, bool]:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (ACTION_DIM,):
            raise ValueError(f"a LIBERO action has shape ({ACTION_DIM},), got {a.shape}")
        self._obs, _, _, _ = self.env.step(np.clip(a, -1.0, 1.0))
        return self.observe(), self.holds(self.goal)

    def holds(self, goal: Sequence[Sequence[str]]) -> bool:
        """Whether every predicate of a BDDL goal (e.g. [("on", "mug_1", "plate_1")]) holds now."""
        return all(self.inner._eval_predicate(list(g)) for g in goal)

    def observe(self) -> dict:
        o, s = self._obs, self.image_size
        images = {}
        for cam, name in LIBERO_CAMERAS.items():
            key = f"{name}_image"
            images[cam] = np.ascontiguousarray(o[key][::-1]) if key in o else np.zeros((s, s, 3), np.uint8)
        state = np.concatenate([o["robot0_eef_pos"], T.quat2axisangle(o["robot0_eef_quat"]),
                                o["robot0_gripper_qpos"]]).astype(np.float32)
        return {"images": images, "state": state}

    # -- privileged state (experts, predicates, tests) ----------------------------------------------
    @property
    def eef_pos(self) -> np.ndarray:
        return np.array(self._obs["robot0_eef_pos"], dtype=np.float64)

    @property
    def eef_mat(self) -> np.ndarray:
        return T.quat2mat(self._obs["robot0_eef_quat"])

    def body_pos(self, obj: str) -> np.ndarray:
        """World position of an object's (or fixture's) root body."""
        return np.array(self.env.sim.data.body_xpos[self.inner.obj_body_id[obj]], dtype=np.float64)

    def body_mat(self, obj: str) -> np.ndarray:
        return np.array(self.env.sim.data.body_xmat[self.inner.obj_body_id[obj]], dtype=np.float64).reshape(3, 3)

    def site_pos(self, site: str) -> np.ndarray:
        return np.array(self.env.sim.data.site_xpos[self.env.sim.model.site_name2id(site)], dtype=np.float64)

    def joint_qpos(self, joint: str) -> float:
        return float(self.env.sim.data.get_joint_qpos(joint))

    def body_xpos(self, body: str) -> np.ndarray:
        return np.array(self.env.sim.data.body_xpos[self.env.sim.model.body_name2id(body)], dtype=np.float64)

    def camera_pixel(self, camera: str, point: np.ndarray) -> tuple[float, float]:
        """(row, col) of a world point in a camera's (flipped, upright) image; pinhole model of MuJoCo's camera."""
        sim, s = self.env.sim, self.image_size
        cid = sim.model.camera_name2id(LIBERO_CAMERAS[camera])
        R = np.array(sim.data.cam_xmat[cid]).reshape(3, 3)
        p = R.T @ (np.asarray(point, dtype=np.float64) - np.array(sim.data.cam_xpos[cid]))
        f = 0.5 * s / np.tan(np.deg2rad(sim.model.cam_fovy[cid]) / 2)  # MuJoCo cameras look along -z, y up
        return float(s / 2 - f * p[1] / -p[2]), float(s / 2 + f * p[0] / -p[2])

    def geoms(self, obj: str) -> list[tuple[np.ndarray, np.ndarray]]:
        """(world position, size) of an object's collision geoms (group 0)."""
        m, d = self.env.sim.model, self.env.sim.data
        root = self.inner.obj_body_id[obj]
        out = []
        for g in range(m.ngeom):
            b = m.geom_bodyid[g]
            while b not in (0, root):
                b = m.body_parentid[b]
            if b == root and m.geom_group[g] == 0:
                out.append((np.array(d.geom_xpos[g]), np.array(m.geom_size[g])))
        return out

    def in_contact(self, obj: str, other: str) -> bool:
        st = self.inner.object_states_dict
        return bool(st[other].check_contact(st[obj]))

    def close(self) -> None:
        try:
            self.env.close()
        except Exception:  # EGL teardown at exit may fail harmlessly (context already gone)
            pass
