"""Per-phase action-direction agreement with the expert: `delock diagnose`.

The training loss can look fine while a policy never learns to *reach* (it averages over
phases, and carrying to a large target is easy). This measures, on held-out expert frames,
the cosine between the motion the policy's chunk makes and the motion the expert's chunk
makes, separately for the phases of a manipulation:

    reach   gripper open and staying open
    grasp   the expert toggles the gripper within the chunk
    carry   gripper closed and staying closed (holding an object or a handle)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

PHASES = ("reach", "grasp", "carry")


def chunk_motion(actions: np.ndarray, state: np.ndarray, action_repr: str, steps: int = 5) -> np.ndarray:
    """End-effector displacement (B, 2) over the first `steps` actions of chunks (B, H, 3).

    Absolute chunks are targets: displacement = target − current position (state[:, :2]).
    Delta chunks are displacements: their sum.
    """
    if action_repr == "absolute":
        return actions[:, steps - 1, :2] - state[:, :2]
    if action_repr == "delta":
        return actions[:, :steps, :2].sum(axis=1)
    raise ValueError(f"action_repr must be 'delta' or 'absolute', got {action_repr!r}")


def phase_labels(actions: np.ndarray, steps: int = 5) -> np.ndarray:
    """'reach' / 'grasp' / 'carry' per expert chunk, from its gripper channel (> 0 = closed)."""
    closed = actions[:, :steps, 2] > 0
    return np.where(closed.all(1), "carry", np.where(~closed.any(1), "reach", "grasp"))


def cosine(a: np.ndarray, b: np.ndarray, eps: float = 1e-8) -> np.ndarray:
    return (a * b).sum(-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1) + eps)


def phase_cosines(predict: Callable[[dict], np.ndarray], batch: dict, action_repr: str,
                  min_motion: float = 1e-3) -> dict[str, dict[str, float]]:
    """Mean cosine (and count) per phase between predicted and expert chunk motion.

    `predict(batch)` returns chunks (B, H, 3) for the batch's observations and prompts. Frames
    where the expert barely moves are skipped (their direction is undefined).
    """
    pred = predict(batch)
    expert = batch["actions"]
    mp = chunk_motion(pred, batch["state"], action_repr)
    me = chunk_motion(expert, batch["state"], action_repr)
    labels = phase_labels(expert)
    moving = np.linalg.norm(me, axis=-1) > min_motion
    cos = cosine(mp, me)
    out = {}
    for phase in PHASES:
        sel = (labels == phase) & moving
        out[phase] = {"cosine": float(cos[sel].mean()) if sel.any() else float("nan"), "frames": int(sel.sum())}
    return out


@dataclass(frozen=True)
class DiagnoseConfig:
    """Per-phase direction cosine of a checkpoint against fresh expert demos."""

    checkpoint: Path
    source: str = "pretrain"   # "pretrain" or a task id (T1..T8)
    episodes: int = 100
    frames: int = 512
    seed: int = 12345
    threads: int = 1


def run(cfg: DiagnoseConfig) -> dict:
    import torch

    from delock.backends.tiny.backend import TINY
    from delock.batches import observation_from_numpy
    from delock.policy import sample_chunk
    from delock.run import checkpoint_record
    from delock.suites.tabletop.suite import TABLETOP

    torch.set_num_threads(cfg.threads)
    model = TINY.load_base(cfg.checkpoint)
    action_repr = checkpoint_record(cfg.checkpoint).action_repr
    data = TABLETOP.generate_demos(cfg.source, cfg.episodes, cfg.seed, TABLETOP.config(action_repr=action_repr))
    batch = data.sample_batch(np.random.default_rng(cfg.seed), cfg.frames, horizon=model.horizon, action_repr=action_repr)

    def predict(b: dict) -> np.ndarray:
        g = torch.Generator().manual_seed(cfg.seed)
        return sample_chunk(model, observation_from_numpy(b), b["prompts"], generator=g).numpy()

    result = phase_cosines(predict, batch, action_repr)
    for phase, r in result.items():
        print(f"{phase:<6} cosine {r['cosine']:+.3f}  ({r['frames']} frames)")
    return result
