"""A simulator process: holds LiberoSims for some of the environment's episodes and steps them.

Requests are (command, payload) over a pipe; every reply is ("ok", result) or ("error", text), so
a failure inside the simulator surfaces in the parent with its traceback.
"""

from __future__ import annotations

import traceback

import numpy as np


class _Episode:
    def __init__(self, sim, scene, trained_goal, expert, labels):
        self.sim, self.scene, self.trained_goal, self.expert, self.labels = sim, scene, trained_goal, expert, labels
        self.rest_z: dict[str, float] = {}
        self.grasped: str | None = None

    def info(self, success: bool) -> dict:
        """Predicates and what was acted on (privileged)."""
        sim, sc = self.sim, self.scene
        locked = bool(self.trained_goal) and sim.holds(self.trained_goal)
        for obj, z in self.rest_z.items():  # the last object lifted 5 cm off its rest height
            if sim.body_pos(obj)[2] > z + 0.05:
                self.grasped = obj
        acted = None
        if sc.acted_role == "object":
            acted = self.labels.get(self.grasped) if self.grasped else None
        elif sc.acted_role == "target":
            plates = self.labels.get("_plates", {})
            on = [p for p in plates if sim.holds([("on", sc.obj, p)])]
            acted = plates[on[0]] if on else None
        else:  # doors: the most open one, if opened at all
            angles = {m: sim.joint_qpos(f"{m}_microjoint") for m in ("microwave_1", "microwave_2")}
            m = min(angles, key=angles.get)
            acted = self.labels.get(m) if angles[m] < -0.3 else None
        return {"success": bool(success), "trained_goal": bool(locked), "acted_on": acted}


def run_worker(conn, image_size: int, render_all: bool, fast_render: bool) -> None:
    from delock.suites.libero import scenes
    from delock.suites.libero.expert import make_expert
    from delock.suites.libero.sim import LiberoSim

    sims: dict[tuple, LiberoSim] = {}
    episodes: dict[int, _Episode] = {}
    while True:
        cmd, payload = conn.recv()
        try:
            if cmd == "close":
                for s in sims.values():
                    s.close()
                conn.send(("ok", None))
                return
            if cmd == "reset":
                out = []
                for i, scene, trained_goal, seed, expert_seed, task in payload:
                    cams = ("third_person", "wrist") if render_all else scene.cameras
                    key = (i, scene.bddl, cams)
                    if key not in sims:  # one sim per (episode slot, scene): built once, soft-reset after
                        for k in [k for k in sims if k[0] == i]:
                            sims.pop(k).close()
                        sims[key] = LiberoSim(scenes.BDDL_DIR / scene.bddl, image_size, cams, scene.init_qpos,
                                              fast_render, scene.shuffle)
                    sim = sims[key]
                    obs = sim.reset(seed)
                    labels = dict(scenes.LABELS, _plates=scenes.PLATE_LABELS.get(task, {}))
                    ep = _Episode(sim, scene, trained_goal, None, labels)
                    ep.expert = make_expert(sim, scene, np.random.default_rng(expert_seed))
                    ep.rest_z = {o: float(sim.body_pos(o)[2]) for o in sim.inner.objects_dict}
                    episodes[i] = ep
                    out.append((i, obs, ep.info(False)))
                conn.send(("ok", out))
            elif cmd == "step":
                out = []
                for i, action in payload:
                    ep = episodes[i]
                    obs, success = ep.sim.step(action)
                    out.append((i, obs, ep.info(success)))
                conn.send(("ok", out))
            elif cmd == "expert":
                conn.send(("ok", [(i, episodes[i].expert.act()) for i in payload]))
            else:
                raise ValueError(f"unknown worker command {cmd!r}")
        except Exception:
            conn.send(("error", traceback.format_exc()))
