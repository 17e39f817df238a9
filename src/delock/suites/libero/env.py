"""LiberoEnv: a batch of LIBERO episodes with the embedded suite's interface, simulated in worker processes.

    env = LiberoEnv("T2", num_envs=4, config=LiberoConfig())
    obs = env.reset(seeds=range(4), condition="novel_red")
    obs, reward, terminated, truncated, info = env.step(actions)     # actions (4, 7)
    env.close()

obs = {"images": {"third_person", "wrist": uint8 (N, S, S, 3)}, "image_masks": {cam: bool (N,)},
"state": float32 (N, 8)}; info has `is_success`, `locked_in` (the trained prompt's goal held at some
step under a novel prompt), `acted_on`, `elapsed_steps`. As in the embedded suite, there is no
auto-reset: a finished episode stays frozen until the next reset(). Sources: "T1", "T2", "T5",
"T6", and "pretrain" (a mix of every condition of the four tasks plus extra scenes).
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Sequence

import numpy as np

from delock.suites import spec
from delock.suites.libero import scenes
from delock.suites.libero.config import LiberoConfig

ACTION_DIM, STATE_DIM = 7, 8
POS_SCALE = 0.05
SOURCES: tuple[str, ...] = (*scenes.TASK_IDS, "pretrain")


def _seed_rng(seed: int, salt: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), salt]))


def pretrain_scene(seed: int) -> tuple[str, scenes.Scene]:
    """The pre-training mix: any condition of the four tasks (1/2), or an extra scene (1/2)."""
    rng = _seed_rng(seed, 0x9E)
    if rng.random() < 0.5:
        keys = list(scenes.SCENES)
        task, _ = keys[int(rng.integers(len(keys)))]
        return task, scenes.SCENES[keys[int(rng.integers(len(keys)))]]
    return "pretrain", scenes.PRETRAIN_EXTRA[int(rng.integers(len(scenes.PRETRAIN_EXTRA)))]


class LiberoEnv:
    """`num_envs` episodes of one source, spread over `config.workers` simulator processes."""

    def __init__(self, source: str, num_envs: int, config: LiberoConfig | None = None):
        if source not in SOURCES:
            raise KeyError(f"unknown LIBERO source {source!r}; expected one of {list(SOURCES)}")
        if not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        self.source, self.num_envs = source, int(num_envs)
        self.config = config or LiberoConfig()
        self.task: spec.TaskSpec | None = spec.TASKS.get(source)
        self.condition: spec.Condition | None = None
        self.scenes: list[scenes.Scene] = []
        self._workers: list[tuple] = []
        self._state = np.zeros((self.num_envs, STATE_DIM), np.float32)

    # -- processes ------------------------------------------------------------------------------------
    def _start(self) -> None:
        if self._workers:
            return
        from delock.suites.libero.worker import run_worker

        ctx = mp.get_context("spawn")  # a GL context does not survive fork
        for _ in range(min(self.config.workers, self.num_envs)):
            parent, child = ctx.Pipe()
            p = ctx.Process(target=run_worker, daemon=True,
                            args=(child, self.config.image_size, self.config.render_all_cameras, self.config.fast_render))
            p.start()
            child.close()
            self._workers.append((p, parent))

    def _call(self, cmd: str, per_env: dict[int, object]) -> dict[int, object]:
        """Send each worker its episodes' payloads (all at once, so they run in parallel)."""
        w = len(self._workers)
        sent = []
        for k, (_, conn) in enumerate(self._workers):
            part = [per_env[i] for i in sorted(per_env) if i % w == k]
            if part:
                conn.send((cmd, part))
                sent.append(conn)
        out: dict[int, object] = {}
        for conn in sent:
            try:
                status, result = conn.recv()
            except (EOFError, OSError) as e:
                raise RuntimeError(f"a LIBERO worker process died during {cmd!r} ({e!r})") from None
            if status != "ok":
                raise RuntimeError(f"a LIBERO worker failed on {cmd!r}:\n{result}")
            for row in result:
                out[row[0]] = row[1:]
        return out

    def close(self) -> None:
        for p, conn in self._workers:
            try:
                conn.send(("close", None))
                conn.recv()
            except (EOFError, OSError, BrokenPipeError):
                pass
            p.join(timeout=10)
            if p.is_alive():
                p.terminate()
        self._workers = []

    def __enter__(self) -> "LiberoEnv":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass

    # -- public views ---------------------------------------------------------------------------------
    @property
    def prompts(self) -> list[str]:
        return [sc.prompt for sc in self.scenes]

    @property
    def done(self) -> np.ndarray:
        return self._done.copy()

    @property
    def elapsed_steps(self) -> np.ndarray:
        return self._steps.copy()

    def max_steps(self, i: int) -> int:
        return self.config.max_steps or self.scenes[i].max_steps

    # -- episodes -------------------------------------------------------------------------------------
    def resolve_condition(self, condition: spec.Condition | str | None) -> spec.Condition | None:
        if self.task is None:
            if condition is not None:
                raise ValueError("the pretrain source has no conditions; pass condition=None")
            return None
        return scenes.scene_for(self.task.id, condition)[0]

    def reset(self, seeds: Sequence[int], condition: spec.Condition | str | None = None) -> dict:
        seeds = [int(s) for s in seeds]
        if len(seeds) != self.num_envs:
            raise ValueError(f"reset needs {self.num_envs} seeds, got {len(seeds)}")
        self.condition = self.resolve_condition(condition)
        payload, self.scenes, tasks = {}, [], []
        for i, seed in enumerate(seeds):
            if self.task is None:
                task, sc = pretrain_scene(seed)
            else:
                task, sc = self.task.id, scenes.scene_for(self.task.id, self.condition)[1]
            trained = []
            if self.task is not None and self.condition.is_novel:  # what a locked-in policy would achieve
                trained = _goal_of(scenes.scene_for(self.task.id, None)[1])
            payload[i] = (i, sc, trained, seed, int(_seed_rng(seed, 0xE7).integers(2**31)), task)
            self.scenes.append(sc)
            tasks.append(task)
        self.seeds = np.asarray(seeds, dtype=np.int64)
        n = self.num_envs
        self._steps = np.zeros(n, np.int64)
        self._done = np.zeros(n, bool)
        self._success = np.zeros(n, bool)
        self._locked = np.zeros(n, bool)
        self._acted: list[str | None] = [None] * n
        self.image_masks = {c: np.array([c in sc.cameras for sc in self.scenes]) for c in spec.CAMERAS}
        self._start()
        rows = self._call("reset", payload)
        self._obs = [rows[i][0] for i in range(n)]
        return self._observe()

    def _validate(self, actions) -> np.ndarray:
        a = np.asarray(actions, dtype=np.float64)
        if a.shape != (self.num_envs, ACTION_DIM):
            raise ValueError(f"actions must have shape ({self.num_envs}, {ACTION_DIM}), got {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError("actions contain NaN or inf")
        return a

    def to_delta(self, actions: np.ndarray) -> np.ndarray:
        """Actions in config.action_repr -> OSC_POSE deltas (absolute: position target -> clipped step)."""
        a = np.array(actions, dtype=np.float64)
        if self.config.action_repr == "absolute":
            a[:, :3] = (a[:, :3] - self._state[:, :3]) / POS_SCALE
        return np.clip(a, -1.0, 1.0)

    def to_absolute(self, delta: np.ndarray) -> np.ndarray:
        a = np.array(delta, dtype=np.float64)
        a[:, :3] = self._state[:, :3] + a[:, :3] * POS_SCALE
        return a

    def step(self, actions):
        if not self.scenes:
            raise RuntimeError("call reset() before step()")
        delta = self.to_delta(self._validate(actions))
        live = np.flatnonzero(~self._done)
        rows = self._call("step", {int(i): (int(i), delta[i]) for i in live})
        newly = np.zeros(self.num_envs, bool)
        for i in live:
            obs, info = rows[i]
            self._obs[i] = obs
            self._steps[i] += 1
            if info["success"] and not self._success[i]:
                newly[i] = True
            self._success[i] |= info["success"]
            self._locked[i] |= info["trained_goal"]
            self._acted[i] = info["acted_on"] or self._acted[i]
            if self._success[i] or self._steps[i] >= self.max_steps(i):
                self._done[i] = True
        info = {"is_success": self._success.copy(), "locked_in": self._locked.copy(), "acted_on": list(self._acted),
                "elapsed_steps": self._steps.copy()}
        return self._observe(), newly.astype(np.float32), self._success.copy(), self._done & ~self._success, info

    def expert_actions(self) -> np.ndarray:
        """The scripted expert's next action for every live episode (delta form; zeros when done)."""
        live = np.flatnonzero(~self._done)
        rows = self._call("expert", {int(i): int(i) for i in live})
        out = np.zeros((self.num_envs, ACTION_DIM))
        for i in live:
            out[i] = rows[i][0]
        return out

    def _observe(self) -> dict:
        self._state = np.stack([o["state"] for o in self._obs]).astype(np.float32)
        return {
            "images": {c: np.stack([o["images"][c] for o in self._obs]) for c in spec.CAMERAS},
            "image_masks": {c: m.copy() for c, m in self.image_masks.items()},
            "state": self._state.copy(),
        }


def _goal_of(scene: scenes.Scene) -> list[tuple[str, ...]]:
    """A scene's BDDL goal as predicates, read from its file (e.g. [("on", "green_porcelain_mug_1", "plate_1")])."""
    import re

    text = scene.path.read_text()
    body = text[text.index("(:goal"):]
    return [tuple(p.lower().split()) for p in re.findall(r"\((On [^()]+|Open [^()]+)\)", body)]
