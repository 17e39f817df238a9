"""The demonstration dataset format: save, load, sample chunks (any suite's demos, one format).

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
                      objects_<camera>      float32 (F, M, 3|4)  optional: each object's place in that
                                                               camera's image (row, col as fractions),
                                                               its kind's index in the manifest's
                                                               meta["object_kinds"] and (a 4th column)
                                                               its colour's in meta["object_colours"]
                                                               (-1: none); NaN: no object there
                                                               (privileged, for the encoder's kind and
                                                               colour losses)
                      goal_place_<camera>   float32 (F, 2)       optional: where the thing to grasp is in
                                                               that camera's image (row, col as
                                                               fractions); NaN: held, or not in view
                                                               (privileged, for the expert's pointing loss)

`save(..., mappable=True)` writes the same arrays uncompressed, one `arrays/<name>.npy` each
(manifest "layout": "npy"), so that `load(..., mmap=True)` maps them instead of reading them:
processes that train on one dataset then share its frames through the page cache.

Frame t holds the observation before action t; both action columns describe the same command
(absolute = ee + delta * max_step), so a model can be trained on either. Episodes are kept only
if the expert succeeded; their seeds are >= 2**31, so evaluating on seeds below 2**31 never
meets a training scene. Saving is atomic (a temporary directory renamed into place).
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from delock import __version__

FORMAT_VERSION = 1
ACTION_REPRS = ("delta", "absolute")
_SEED_BASE = 2**31
# datasets written before their generator declared `absolute_delta_dims` in the manifest
_LEGACY_ABSOLUTE_DELTA_DIMS = {"libero": (3, 4, 5)}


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
    objects: dict[str, np.ndarray] | None = None
    goal_places: dict[str, np.ndarray] | None = None

    def __post_init__(self) -> None:
        f = len(self.state)
        if self.goal_places is not None and set(self.goal_places) != set(self.images):
            raise ValueError(f"goal places are given for cameras {sorted(self.goal_places)}, "
                             f"the images are {sorted(self.images)}")
        if self.objects is not None:
            if set(self.objects) != set(self.images):
                raise ValueError(f"objects are given for cameras {sorted(self.objects)}, the images are {sorted(self.images)}")
            if "object_kinds" not in self.meta:
                raise ValueError("object labels need meta['object_kinds'] (the kinds their indices name)")
            columns = {a.shape[-1] for a in self.objects.values()}
            if columns not in ({3}, {4}):
                raise ValueError(f"object labels have {sorted(columns)} columns; expected 3 (row, col, kind) or 4 (+ colour)")
            if columns == {4} and "object_colours" not in self.meta:
                raise ValueError("colour labels need meta['object_colours'] (the colours their indices name)")
        for name, a in [*self.images.items(), *self.image_masks.items(), *(self.objects or {}).items(),
                        *(self.goal_places or {}).items(),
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
    def absolute_delta_dims(self) -> tuple[int, ...]:
        """The dims of the absolute action column that are deltas (zero = hold still), as the
        generator declared them; datasets written before the declaration by their suite's name."""
        if "absolute_delta_dims" in self.meta:
            return tuple(int(d) for d in self.meta["absolute_delta_dims"])
        return _LEGACY_ABSOLUTE_DELTA_DIMS.get(self.meta.get("suite"), ())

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
        arrays += list((self.objects or {}).values()) + list((self.goal_places or {}).values())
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
        else:  # e.g. LIBERO absolute: the position target stays, its rotation part is a delta
            hold[:, list(self.absolute_delta_dims)] = 0.0
        chunk[pad] = np.broadcast_to(hold[:, None, :], chunk.shape)[pad]
        extra = {} if self.grounding is None else {"grounding": self.grounding[f]}
        if self.objects is not None:
            extra["objects"] = {c: o[f] for c, o in self.objects.items()}
        if self.goal_places is not None:
            extra["goal_places"] = {c: g[f] for c, g in self.goal_places.items()}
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
        out |= {f"objects_{c}": a for c, a in (self.objects or {}).items()}
        out |= {f"goal_place_{c}": a for c, a in (self.goal_places or {}).items()}
        return out

    def save(self, path: str | Path, overwrite: bool = False, compress: bool = True, mappable: bool = False) -> Path:
        """Write the dataset directory atomically (temporary directory, then rename); `mappable`:
        one uncompressed .npy per array (for `load(..., mmap=True)`) instead of data.npz."""
        path = Path(path)
        if path.exists() and not overwrite:
            raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.parent / f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        tmp.mkdir()
        try:
            arrays = self._arrays()
            if mappable:
                (tmp / "arrays").mkdir()
                for name, a in arrays.items():
                    np.save(tmp / "arrays" / f"{name}.npy", a, allow_pickle=False)
            else:
                (np.savez_compressed if compress else np.savez)(tmp / "data.npz", **arrays)
            manifest = {
                "format_version": FORMAT_VERSION,
                "layout": "npy" if mappable else "npz",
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
    def load(cls, path: str | Path, mmap: bool = False) -> "DemoDataset":
        """Read a dataset directory written by `save`; a clear error if it is missing or corrupt.
        `mmap`: map a mappable dataset's arrays read-only instead of reading them (the data.npz
        layout cannot be mapped: an error)."""
        path = Path(path)
        manifest_path = path / "manifest.json"
        if not path.is_dir():
            raise FileNotFoundError(f"no dataset directory at {path}")
        if not manifest_path.is_file():
            raise FileNotFoundError(f"dataset {path} is incomplete: manifest.json is missing")
        try:
            manifest = json.loads(manifest_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ValueError(f"dataset {path}: manifest.json is corrupt ({e})") from None
        if manifest.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"dataset {path}: format version {manifest.get('format_version')!r}, "
                             f"this delock reads {FORMAT_VERSION}")
        layout = manifest.get("layout", "npz")
        if layout not in ("npz", "npy"):
            raise ValueError(f"dataset {path}: unknown layout {layout!r} (npz or npy)")
        if mmap and layout != "npy":
            raise ValueError(f"dataset {path} is compressed (data.npz) and cannot be mapped: "
                             "save it with mappable=True, or load it without mmap")
        expected = manifest.get("arrays", {})
        arrays = _read_npz(path) if layout == "npz" else _read_npy(path, expected, mmap)
        source = "data.npz" if layout == "npz" else "arrays/"
        for name, info in expected.items():
            if name not in arrays:
                raise ValueError(f"dataset {path}: array {name!r} is missing from {source}")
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
                objects={c: arrays[f"objects_{c}"] for c in cams} if f"objects_{cams[0]}" in arrays else None,
                goal_places={c: arrays[f"goal_place_{c}"] for c in cams} if f"goal_place_{cams[0]}" in arrays else None,
            )
        except KeyError as e:
            raise ValueError(f"dataset {path}: missing {e}") from None


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    data_path = path / "data.npz"
    if not data_path.is_file():
        raise FileNotFoundError(f"dataset {path} is incomplete: data.npz is missing")
    try:
        with np.load(data_path, allow_pickle=False) as npz:
            return {k: npz[k] for k in npz.files}
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as e:
        raise ValueError(f"dataset {path}: data.npz is corrupt ({e})") from None


def _read_npy(path: Path, expected: dict, mmap: bool) -> dict[str, np.ndarray]:
    """The arrays the manifest names, each from arrays/<name>.npy (mapped read-only if `mmap`)."""
    arrays = {}
    for name in expected:
        file = path / "arrays" / f"{name}.npy"
        if not file.is_file():
            continue  # reported as missing by the caller
        try:
            arrays[name] = np.load(file, mmap_mode="r" if mmap else None, allow_pickle=False)
        except (EOFError, OSError, ValueError) as e:
            raise ValueError(f"dataset {path}: arrays/{name}.npy is corrupt ({e})") from None
    return arrays
