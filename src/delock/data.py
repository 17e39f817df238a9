"""Demonstration datasets: generate them with the scripted expert, save, load, sample chunks.

On disk a dataset is a directory:

    manifest.json   format version, source, seed, suite config, array shapes, one entry per
                    episode (seed, prompt, start, length, family, condition, acted_on, cameras)
    data.npz        compressed arrays, one row per frame (episodes back to back):
                      images_<camera>       uint8 (F, H, W, 3)   both cameras, always rendered
                      image_masks_<camera>  bool (F,)            whether the policy gets it
                      state                 float32 (F, 3)       ee x, y, gripper aperture
                      actions_delta         float32 (F, 3)       (dx, dy) / max_step, grip
                      actions_absolute      float32 (F, 3)       commanded ee x, y, grip
                      episode_index, frame_index  int32 (F,)
                      grounding            float32 (F, 4)       optional: where the goal is now, the
                                                               thing to grasp and where it goes (x, y
                                                               each; privileged, for a grounding loss)

Frame t holds the observation before action t; both action columns describe the same command
(absolute = ee + delta * max_step), so a model can be trained on either. Episodes are kept only
if the expert succeeded; their seeds are >= 2**31, so evaluating on seeds below 2**31 never
meets a training scene. Saving is atomic (a temporary directory renamed into place).
"""

from __future__ import annotations

import json
import os
import shutil
import time
import uuid
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from delock import __version__
from delock.suites import spec
from delock.suites.tabletop.config import SuiteConfig
from delock.suites.tabletop.env import ACTION_DIM, SOURCES, STATE_DIM, VARIANT_STRIDE, TabletopEnv
from delock.suites.tabletop.expert import SLIP_PHASES, commands_to_actions, expert_commands, slip_grip

FORMAT_VERSION = 1
ACTION_REPRS = ("delta", "absolute")
_SEED_BASE = 2**31


def episode_seeds(seed: int, count: int) -> np.ndarray:
    """Scene seeds of a dataset's episodes (>= 2**31, disjoint from small evaluation seeds)."""
    raw = np.random.SeedSequence([int(seed), 0xDA7A]).generate_state(count, dtype=np.uint32)
    return _SEED_BASE + (raw.astype(np.int64) % _SEED_BASE)


@dataclass
class DemoDataset:
    """Frames of expert episodes, back to back, with per-episode metadata."""

    images: dict[str, np.ndarray]
    image_masks: dict[str, np.ndarray]
    state: np.ndarray
    actions_delta: np.ndarray
    actions_absolute: np.ndarray
    episode_index: np.ndarray
    frame_index: np.ndarray
    episodes: list[dict]
    meta: dict = field(default_factory=dict)
    grounding: np.ndarray | None = None

    def __post_init__(self) -> None:
        f = len(self.state)
        for name, a in [*self.images.items(), *self.image_masks.items(),
                        ("actions_delta", self.actions_delta), ("actions_absolute", self.actions_absolute),
                        ("episode_index", self.episode_index), ("frame_index", self.frame_index),
                        *([("grounding", self.grounding)] if self.grounding is not None else [])]:
            if len(a) != f:
                raise ValueError(f"array {name!r} has {len(a)} rows, expected {f} frames")
        lengths = np.array([e["length"] for e in self.episodes], dtype=np.int64)
        if lengths.sum() != f:
            raise ValueError(f"episode lengths sum to {lengths.sum()}, but there are {f} frames")
        self.episode_start = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
        self.episode_length = lengths

    @property
    def num_frames(self) -> int:
        return len(self.state)

    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    @property
    def prompts(self) -> list[str]:
        return [e["prompt"] for e in self.episodes]

    def nbytes(self) -> int:
        arrays = [*self.images.values(), *self.image_masks.values(), self.state, self.actions_delta,
                  self.actions_absolute, self.episode_index, self.frame_index]
        arrays += [self.grounding] if self.grounding is not None else []
        return int(sum(a.nbytes for a in arrays))

    def actions(self, action_repr: str = "delta") -> np.ndarray:
        if action_repr not in ACTION_REPRS:
            raise ValueError(f"action_repr must be one of {ACTION_REPRS}, got {action_repr!r}")
        return self.actions_delta if action_repr == "delta" else self.actions_absolute

    # -- sampling ----------------------------------------------------------------------------------
    def sample_batch(self, rng: np.random.Generator, batch_size: int, horizon: int = 10,
                     action_repr: str = "delta", first_frame_share: float = 0.0,
                     grip_frame_share: float = 0.0) -> dict:
        """A batch of (observation, prompt, action chunk) at uniformly random frames; a share
        `first_frame_share` of the rows at episodes' first frames instead (the decision frames:
        before the arm moves, only the words say which object to go for), and a share
        `grip_frame_share` at `grip_frames()` (where the expert is about to close or open: the
        frames whose chunk decides how precisely it grasps, stacks or releases).

        Chunks running past their episode's end are padded with its final "hold still" action
        (delta: zero motion with the final grip; absolute: the last waypoint, LIBERO's rotation
        delta zeroed); `action_is_pad`
        marks those steps.
        """
        if batch_size < 1 or horizon < 1:
            raise ValueError(f"batch_size and horizon must be positive, got {batch_size}, {horizon}")
        if not (0.0 <= first_frame_share <= 1.0 and 0.0 <= grip_frame_share <= 1.0
                and first_frame_share + grip_frame_share <= 1.0):
            raise ValueError("first_frame_share and grip_frame_share must be in [0, 1] with a sum <= 1, got "
                             f"{first_frame_share} and {grip_frame_share}")
        acts = self.actions(action_repr)
        f = rng.integers(0, self.num_frames, size=batch_size)
        n_first = int(round(first_frame_share * batch_size))
        if n_first:
            f[:n_first] = self.episode_start[rng.integers(0, self.num_episodes, size=n_first)]
        n_grip = int(round(grip_frame_share * batch_size))
        if n_grip:
            grip = self.grip_frames()
            if not grip.size:
                raise ValueError("grip_frame_share > 0, but no episode of this dataset toggles the gripper")
            f[n_first:n_first + n_grip] = grip[rng.integers(0, grip.size, size=n_grip)]
        ep = self.episode_index[f].astype(np.int64)
        last = self.episode_start[ep] + self.episode_length[ep] - 1
        idx = f[:, None] + np.arange(horizon)[None, :]
        pad = idx > last[:, None]
        chunk = acts[np.minimum(idx, last[:, None])].copy()
        hold = acts[last].copy()
        if action_repr == "delta":
            hold[:, :-1] = 0.0  # zero motion, the final grip (tabletop: dx, dy; LIBERO: position + rotation)
        elif self.meta.get("suite") == "libero":
            hold[:, 3:6] = 0.0  # LIBERO absolute: the position target stays, its rotation part is a delta
        chunk[pad] = np.broadcast_to(hold[:, None, :], chunk.shape)[pad]
        extra = {} if self.grounding is None else {"grounding": self.grounding[f]}
        return extra | {
            "images": {c: im[f] for c, im in self.images.items()},
            "image_masks": {c: m[f] for c, m in self.image_masks.items()},
            "state": self.state[f],
            "prompts": [self.episodes[e]["prompt"] for e in ep],
            "actions": chunk.astype(np.float32),
            "action_is_pad": pad,
            "episode_index": ep,
            "frame_index": self.frame_index[f],
        }

    def grip_frames(self, lead: int = 2) -> np.ndarray:
        """Frames (sorted, unique) at which the recorded gripper command changes within an episode,
        and the `lead` frames before each in the same episode."""
        grip = self.actions_delta[:, -1] > 0  # the gripper channel is the same in both representations
        same_ep = self.episode_index[1:] == self.episode_index[:-1]
        change = np.flatnonzero(same_ep & (grip[1:] != grip[:-1])) + 1
        frames = (change[:, None] - np.arange(lead + 1)[None, :]).ravel()
        start = self.episode_start[self.episode_index[np.repeat(change, lead + 1)]]
        return np.unique(frames[frames >= start])

    # -- persistence -------------------------------------------------------------------------------
    def _arrays(self) -> dict[str, np.ndarray]:
        out = {f"images_{c}": a for c, a in self.images.items()}
        out |= {f"image_masks_{c}": a for c, a in self.image_masks.items()}
        out |= {"state": self.state, "actions_delta": self.actions_delta, "actions_absolute": self.actions_absolute,
                "episode_index": self.episode_index, "frame_index": self.frame_index}
        if self.grounding is not None:
            out["grounding"] = self.grounding
        return out

    def save(self, path: str | Path, overwrite: bool = False, compress: bool = True) -> Path:
        """Write the dataset directory atomically (temporary directory, then rename)."""
        path = Path(path)
        if path.exists() and not overwrite:
            raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.parent / f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        tmp.mkdir()
        try:
            arrays = self._arrays()
            (np.savez_compressed if compress else np.savez)(tmp / "data.npz", **arrays)
            manifest = {
                "format_version": FORMAT_VERSION,
                "delock_version": __version__,
                "num_frames": self.num_frames,
                "num_episodes": self.num_episodes,
                "cameras": list(self.images),
                "arrays": {k: {"shape": list(a.shape), "dtype": str(a.dtype)} for k, a in arrays.items()},
                "meta": self.meta,
                "episodes": self.episodes,
            }
            (tmp / "manifest.json").write_text(json.dumps(manifest, indent=1))
            if path.exists():
                old = path.parent / f".{path.name}.old-{uuid.uuid4().hex[:8]}"
                path.rename(old)
                tmp.rename(path)
                shutil.rmtree(old)
            else:
                tmp.rename(path)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return path

    @classmethod
    def load(cls, path: str | Path) -> "DemoDataset":
        """Read a dataset directory written by `save`; a clear error if it is missing or corrupt."""
        path = Path(path)
        manifest_path, data_path = path / "manifest.json", path / "data.npz"
        if not path.is_dir():
            raise FileNotFoundError(f"no dataset directory at {path}")
        for p in (manifest_path, data_path):
            if not p.is_file():
                raise FileNotFoundError(f"dataset {path} is incomplete: {p.name} is missing")
        try:
            manifest = json.loads(manifest_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ValueError(f"dataset {path}: manifest.json is corrupt ({e})") from None
        if manifest.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"dataset {path}: format version {manifest.get('format_version')!r}, "
                             f"this delock reads {FORMAT_VERSION}")
        try:
            with np.load(data_path, allow_pickle=False) as npz:
                arrays = {k: npz[k] for k in npz.files}
        except (zipfile.BadZipFile, EOFError, OSError, ValueError) as e:
            raise ValueError(f"dataset {path}: data.npz is corrupt ({e})") from None
        expected = manifest.get("arrays", {})
        for name, info in expected.items():
            if name not in arrays:
                raise ValueError(f"dataset {path}: array {name!r} is missing from data.npz")
            a = arrays[name]
            if list(a.shape) != info["shape"] or str(a.dtype) != info["dtype"]:
                raise ValueError(f"dataset {path}: array {name!r} is {a.dtype}{list(a.shape)}, "
                                 f"the manifest says {info['dtype']}{info['shape']}")
        cams = manifest["cameras"]
        try:
            return cls(
                images={c: arrays[f"images_{c}"] for c in cams},
                image_masks={c: arrays[f"image_masks_{c}"] for c in cams},
                state=arrays["state"], actions_delta=arrays["actions_delta"],
                actions_absolute=arrays["actions_absolute"], episode_index=arrays["episode_index"],
                frame_index=arrays["frame_index"], episodes=manifest["episodes"], meta=manifest.get("meta", {}),
                grounding=arrays.get("grounding"),
            )
        except KeyError as e:
            raise ValueError(f"dataset {path}: missing {e}") from None


# -- generation ------------------------------------------------------------------------------------
_FRAME_KEYS = ("state", "actions_delta", "actions_absolute")  # (F, 3) each; plus grounding (F, 4)


class _Columns:
    """Growable frame columns. Memory is touched only where frames are written, and the first
    touch of fresh memory is what generation mostly costs, so frames are written once, in order."""

    def __init__(self, capacity: int):
        self.capacity, self.size, self.arrays = capacity, 0, {}

    def append(self, rows: dict[str, np.ndarray]) -> None:
        k = len(next(iter(rows.values())))
        if not self.arrays:
            self.arrays = {n: np.empty((self.capacity, *a.shape[1:]), a.dtype) for n, a in rows.items()}
        if self.size + k > self.capacity:
            self.capacity = max(2 * self.capacity, self.size + k)
            for n, a in self.arrays.items():
                grown = np.empty((self.capacity, *a.shape[1:]), a.dtype)
                grown[: self.size] = a[: self.size]
                self.arrays[n] = grown
        for n, a in rows.items():
            self.arrays[n][self.size: self.size + k] = a
        self.size += k

    def finish(self) -> dict[str, np.ndarray]:
        return {n: a[: self.size] for n, a in self.arrays.items()}


def _slip_plan(env: TabletopEnv, seeds: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per episode, from its seed: which slip (index into SLIP_PHASES; pre-training only, armed
    with probability `pretrain_recovery`, the four kinds equally likely), how far short of the
    tolerance an early slip happens (0.05-0.30 table units), and for how many steps it may slip
    (early: once; late: 1-3 steps)."""
    n = env.num_envs
    share = env.config.pretrain_recovery if env.source == "pretrain" else 0.0
    if share <= 0.0:
        return np.zeros(n, dtype=int), np.zeros(n), np.zeros(n, dtype=int)
    draws = np.array([np.random.default_rng(np.random.SeedSequence([int(s), 0x5119])).uniform(size=4) for s in seeds])
    phase = np.minimum((draws[:, 1] * len(SLIP_PHASES)).astype(int), len(SLIP_PHASES) - 1)
    reach = env.config.max_step * (0.5 + 2.5 * draws[:, 2])
    late = np.char.startswith(np.asarray(SLIP_PHASES)[phase], "late")
    budget = np.where(late, 1 + (draws[:, 3] * 3).astype(int), 1) * (draws[:, 0] < share)
    return phase, reach, budget


def _rollout_batch(env: TabletopEnv, seeds: np.ndarray, condition, rng: np.random.Generator,
                   scratch: dict[str, np.ndarray]) -> list[dict]:
    """Run the expert on one batch. Frames go to `scratch` (time-major: env i's step t at [t, i],
    reused across batches); returns per environment its frames (views into it) and metadata."""
    obs = env.reset(seeds, condition)
    n, horizon = env.num_envs, env.config.max_steps
    if not scratch or next(iter(scratch.values())).shape[1] < n:
        scratch.clear()
        scratch |= {f"images_{c}": np.empty((horizon, n, *im.shape[1:]), np.uint8) for c, im in obs["images"].items()}
        scratch |= {f"image_masks_{c}": np.empty((horizon, n), bool) for c in obs["image_masks"]}
        scratch |= {k: np.empty((horizon, n, 3), np.float32) for k in _FRAME_KEYS}
        scratch["grounding"] = np.empty((horizon, n, 4), np.float32)
    phase, reach, budget = _slip_plan(env, seeds)
    slipped = np.zeros(n, dtype=bool)
    t = 0
    while not env.done.all():  # every live env is at step t: all episodes started together
        live = np.flatnonzero(~env.done)
        disp, grip = expert_commands(env, rng)
        delta = commands_to_actions(env, disp, grip, "delta")
        absolute = commands_to_actions(env, disp, grip, "absolute")
        for c in obs["images"]:
            scratch[f"images_{c}"][t, live] = obs["images"][c][live]
            scratch[f"image_masks_{c}"][t, live] = obs["image_masks"][c][live]
        for k, v in zip(_FRAME_KEYS, (obs["state"], delta, absolute)):
            scratch[k][t, live] = v[live]
        scratch["grounding"][t, live] = env.goal_points()[live]
        # The recorded actions are the expert's; a slip changes only the executed gripper.
        action = delta if env.config.action_repr == "delta" else absolute
        if budget.any():  # episodes armed with a slip not yet spent (none without recovery demos)
            executed, slips = slip_grip(env, disp, grip, phase, reach, (budget > 0) & ~env.done)
            budget -= slips
            slipped |= slips
            if slips.any():
                action = commands_to_actions(env, disp, executed)
        obs, _, _, _, info = env.step(action)
        t += 1
    out = []
    for i, sc in enumerate(env.scenes):
        length = int(env.elapsed_steps[i])
        out.append({
            "success": bool(info["is_success"][i]),
            "arrays": {k: a[:length, i] for k, a in scratch.items()},
            "meta": {"seed": int(seeds[i]), "prompt": sc.prompt, "family": sc.family, "cameras": list(sc.cameras),
                     "condition": None if env.condition is None else env.condition.name,
                     "acted_on": info["acted_on"][i], "length": length,
                     "slip": SLIP_PHASES[phase[i]] if slipped[i] else None},
        })
    return out


def generate_demos(source: str, episodes: int, seed: int = 0, config: SuiteConfig | None = None,
                   condition: spec.Condition | str | None = None, batch_size: int = 256,
                   max_attempts_factor: float = 1.5) -> DemoDataset:
    """`episodes` successful expert demos of `source` ("T1".."T8": one condition, by default the
    trained prompt in distribution; "pretrain": the broad distribution), deterministic in `seed`
    (and independent of `batch_size` only up to the expert's noise draws)."""
    if source not in SOURCES:
        raise KeyError(f"unknown source {source!r}; expected one of {list(SOURCES)}")
    if episodes < 1:
        raise ValueError(f"episodes must be positive, got {episodes}")
    config = config or SuiteConfig()
    budget = int(np.ceil(episodes * max_attempts_factor)) + 8
    seeds = episode_seeds(seed, budget)
    if source == "pretrain" and config.pretrain_instructions > 1:
        # Each scene back to back under its instruction variants (contrast pairs).
        k = config.pretrain_instructions
        seeds = (seeds[: -(-budget // k), None] + VARIANT_STRIDE * np.arange(k)).reshape(-1)[:budget]
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xE1]))
    env: TabletopEnv | None = None
    scratch: dict[str, np.ndarray] = {}
    columns = _Columns(capacity=episodes * 32)
    metas: list[dict] = []
    tried = failed = 0
    while len(metas) < episodes:
        if tried >= budget:
            raise RuntimeError(f"the expert succeeded on only {len(metas)} of {tried} episodes of {source}")
        n = min(batch_size, budget - tried, episodes - len(metas) + 4)
        if env is None or env.num_envs != n:
            env = TabletopEnv(source, n, config)
        for ep in _rollout_batch(env, seeds[tried: tried + n], condition, rng, scratch):
            if not ep["success"]:
                failed += 1
            elif len(metas) < episodes:
                columns.append(ep["arrays"])
                metas.append(dict(ep["meta"], index=len(metas)))
        tried += n
    cols = columns.finish()
    lengths = [m["length"] for m in metas]
    cond = env.condition.name if env is not None and env.condition is not None else None
    return DemoDataset(
        images={c: cols[f"images_{c}"] for c in spec.CAMERAS},
        image_masks={c: cols[f"image_masks_{c}"] for c in spec.CAMERAS},
        state=cols["state"], actions_delta=cols["actions_delta"], actions_absolute=cols["actions_absolute"],
        episode_index=np.repeat(np.arange(len(metas), dtype=np.int32), lengths),
        frame_index=np.concatenate([np.arange(k, dtype=np.int32) for k in lengths]),
        episodes=metas, grounding=cols["grounding"],
        meta={"suite": "tabletop", "source": source, "seed": int(seed), "condition": cond,
              "expert_failures": failed, "config": asdict(config), "state_dim": STATE_DIM, "action_dim": ACTION_DIM},
    )


# -- command line ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class GenerateConfig:
    """Generate expert demos: post-training data of one task (--task T2 --episodes 100) or
    pre-training data (--pretrain 2000)."""

    suite: str = "tabletop"
    task: str | None = None
    """T1..T8: demos of the task's trained prompt (or of --condition)"""
    episodes: int = 100
    """number of post-training episodes (with --task)"""
    pretrain: int | None = None
    """number of pre-training episodes (instead of --task)"""
    condition: str | None = None
    """condition name of the task (default: the trained prompt, in distribution)"""
    seed: int = 0
    out: Path | None = None
    """output directory (default: data/<suite>/<task or pretrain>-<episodes>-s<seed>)"""
    image_size: int = 64
    overwrite: bool = False

    def __post_init__(self) -> None:
        if self.suite not in ("tabletop", "libero"):
            raise ValueError(f"unknown suite {self.suite!r}; expected 'tabletop' or 'libero'")
        if (self.task is None) == (self.pretrain is None):
            raise ValueError("pass exactly one of --task T1..T8 or --pretrain N")
        if self.task is not None:
            spec.get_task(self.task)
            if self.episodes < 1:
                raise ValueError("--episodes must be positive")
        if self.pretrain is not None and self.pretrain < 1:
            raise ValueError("--pretrain must be positive")
        if self.condition is not None and self.task is None:
            raise ValueError("--condition needs --task")

    @property
    def source(self) -> str:
        return self.task if self.task is not None else "pretrain"

    @property
    def count(self) -> int:
        return self.episodes if self.task is not None else int(self.pretrain)

    def out_dir(self) -> Path:
        return self.out or Path("data") / self.suite / f"{self.source}-{self.count}-s{self.seed}"


def run(cfg: GenerateConfig) -> None:
    t0 = time.perf_counter()
    if cfg.suite == "tabletop":
        ds = generate_demos(cfg.source, cfg.count, cfg.seed, SuiteConfig(image_size=cfg.image_size), cfg.condition)
    else:  # the suite registry builds the other suites' data (same dataset format)
        from delock.suites import registry

        ds = registry.generate_demos(cfg.suite, cfg.source, cfg.count, cfg.seed,
                                     registry.suite_config(cfg.suite, image_size=cfg.image_size), cfg.condition)
    t1 = time.perf_counter()
    path = ds.save(cfg.out_dir(), overwrite=cfg.overwrite)
    t2 = time.perf_counter()
    print(f"{cfg.source}: {ds.num_episodes} episodes ({ds.meta['expert_failures']} expert failures dropped), {ds.num_frames} frames, "
          f"{ds.nbytes() / 2**20:.0f} MiB in memory; generated in {t1 - t0:.1f} s, saved in {t2 - t1:.1f} s -> {path}")
