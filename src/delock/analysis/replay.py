"""Counterfactual replay: what would the policy have done at the same moments with another w?

`record` rolls out a (task, condition) with CPG at scale w and keeps every decision's
observation and executed chunk; `replay` re-samples a chunk at each recorded observation with
other scales and the same flow noise (the evaluator draws it from the decision's step), so the
only difference is the guidance. Replaying at the recorded w gives back the recorded chunks.
`heading` says, per scale, how often the chunk ends nearer the prompt's goal than the trained
one at the first decision of the phase where they part (T7: which cup it heads for).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import partial

import numpy as np

from delock.analysis.scenes import chunk_path, divergence, goal_point, pixel_coords
from delock.evaluate import EvalConfig, model_policy, run_condition
from delock.guidance import GuidanceConfig
from delock.suites.registry import suite_of


@dataclass
class Recording:
    task: str
    condition: str
    prompt: str
    negative: str
    scale: float
    action_repr: str
    seeds: list[int]
    steps: list[int] = field(default_factory=list)         # env step of each decision
    obs: list[dict] = field(default_factory=list)          # observation at each decision
    chunks: list[np.ndarray] = field(default_factory=list)  # (N, H, A) sampled at each decision
    episode_steps: np.ndarray | None = None                # (N,) steps each episode lasted
    success: np.ndarray | None = None
    acted_on: list = field(default_factory=list)
    noise_scale: float = 1.0                               # the starting-noise scale the chunks were sampled at

    def live(self, k: int) -> np.ndarray:
        """(N,) whether each episode was still running at decision k."""
        return self.steps[k] < self.episode_steps


def _copy_obs(obs: dict) -> dict:
    return {"images": {c: v.copy() for c, v in obs["images"].items()},
            "image_masks": {c: v.copy() for c, v in obs["image_masks"].items()}, "state": obs["state"].copy()}


def _condition(task: str, name: str):
    from delock.suites import TASKS

    spec = TASKS[task]
    return spec.probe(name) if name.startswith("probe_") else spec.condition(name)


def record(model, task: str, condition: str, scale: float, suite_config, trials: int = 6, split: str = "test",
           noise_seed: int = 0) -> Recording:
    """Roll out `trials` episodes with CPG at `scale` (τ⁻ = the trained prompt), keeping every decision."""
    from delock.suites import TASKS

    spec = TASKS[task]
    cond = _condition(task, condition)
    guidance = GuidanceConfig(scale=scale, negative_prompts=(spec.train_prompt,))
    cfg = EvalConfig(trials=trials, split=split, noise_seed=noise_seed)
    rec = Recording(task, cond.name, cond.prompt, spec.train_prompt, scale, suite_config.action_repr, cfg.seeds(),
                    noise_scale=cfg.noise_scale_for(suite_of(suite_config).name))
    policy = model_policy(model, guidance, noise_seed=noise_seed, noise_scale=rec.noise_scale)

    def recording_policy(obs: dict, prompts: Sequence[str], step: int) -> np.ndarray:
        chunk = policy(obs, prompts, step)
        rec.steps.append(step)
        rec.obs.append(_copy_obs(obs))
        rec.chunks.append(chunk.copy())
        return chunk

    result = run_condition(recording_policy, task, cond, suite_config, cfg, guidance_scale=scale)
    rec.episode_steps = np.array([t["steps"] for t in result.per_trial])
    rec.success = np.array([t["success"] for t in result.per_trial])
    rec.acted_on = [t["acted_on"] for t in result.per_trial]
    return rec


def replay(model, rec: Recording, scales: Sequence[float], noise_seed: int = 0) -> dict[float, list[np.ndarray]]:
    """Chunks at every recorded observation for each scale, with the recording's noise."""
    out = {}
    for w in scales:
        act = model_policy(model, GuidanceConfig(scale=float(w), negative_prompts=(rec.negative,)), noise_seed=noise_seed,
                           noise_scale=rec.noise_scale)
        out[float(w)] = [act(o, [rec.prompt] * len(rec.seeds), s) for o, s in zip(rec.obs, rec.steps)]
    return out


def _scene_env(rec: Recording, suite_config):
    from delock.suites.tabletop import TabletopEnv

    env = TabletopEnv(rec.task, len(rec.seeds), suite_config)
    env.reset(rec.seeds, _condition(rec.task, rec.condition))
    return env


def decision_points(rec: Recording, suite_config) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """Per episode: the first decision in the phase where the prompt's and the trained goal part
    (-1 if none), and the two goals' points there (N, 2)."""
    env = _scene_env(rec, suite_config)
    if (env.trained_goal[:, 0] < 0).any():
        raise ValueError(f"{rec.task} {rec.condition}: no trained goal differs from the prompt's")
    phase = divergence(env.goal[0], env.trained_goal[0])
    n = len(rec.seeds)
    first = np.full(n, -1)
    for k in range(len(rec.steps)):
        holding = rec.obs[k]["state"][:, 2] == 0.0  # aperture 0: closed on something
        ok = rec.live(k) & (first < 0) & (holding if phase == "carry" else k == 0)
        first[ok] = k
    # reach: objects have not moved at decision 0; carry: destinations are fixtures or still blocks
    prompt_xy = np.array([goal_point(env, i, env.goal[i], phase) for i in range(n)])
    trained_xy = np.array([goal_point(env, i, env.trained_goal[i], phase) for i in range(n)])
    return first, prompt_xy, trained_xy, phase


def heading(rec: Recording, chunks: dict[float, list[np.ndarray]], suite_config) -> dict[str, dict]:
    """Per scale: the share of episodes whose chunk, at the first decision where the goals part,
    ends nearer the prompt's goal than the trained goal; and the mean distances."""
    first, prompt_xy, trained_xy, phase = decision_points(rec, suite_config)
    rows = np.flatnonzero(first >= 0)
    out = {}
    for w, per_step in chunks.items():
        if not rows.size:
            out[f"{w:g}"] = {"episodes": 0}
            continue
        ends = np.array([chunk_path(per_step[first[i]][i:i + 1], rec.obs[first[i]]["state"][i:i + 1],
                                    rec.action_repr, suite_config.max_step)[0, -1] for i in rows])
        d_prompt = np.linalg.norm(ends - prompt_xy[rows], axis=1)
        d_trained = np.linalg.norm(ends - trained_xy[rows], axis=1)
        out[f"{w:g}"] = {"episodes": int(rows.size), "nearer_prompt_goal": float((d_prompt < d_trained).mean()),
                         "distance_prompt_goal": float(d_prompt.mean()), "distance_trained_goal": float(d_trained.mean())}
    return {"phase": phase, "scales": out}


def _frame_pixels(cam, ee: np.ndarray, i: int, points: np.ndarray) -> np.ndarray:
    """Table points (M, 2) as pixel coordinates (M, 2) in row i's view (wrist views follow `ee`)."""
    return pixel_coords(cam, np.repeat(points[None], ee.shape[0], 0), ee)[i]


def plot_replay(rec: Recording, chunks: dict[float, list[np.ndarray]], suite_config, path, episodes: int = 3,
                camera: str | None = None, label: str = "") -> None:
    """The scene at the first decision where the goals part, with each scale's chunk path drawn
    (the recorded scale solid and thick), the prompt's goal (star) and the trained goal (cross)."""
    from delock.analysis.plots import draw_path, pyplot, show_image
    from delock.analysis.scenes import default_camera
    from delock.suites import TASKS

    camera = camera or default_camera(TASKS[rec.task])
    env = _scene_env(rec, suite_config)
    first, prompt_xy, trained_xy, _ = decision_points(rec, suite_config)
    # episodes the guided rollout solved first: they show what guidance changed
    shown = sorted((i for i in range(len(rec.seeds)) if first[i] >= 0), key=lambda i: not rec.success[i])[:episodes]
    if not shown:
        raise ValueError("no episode reached the decision where the goals part")
    plt = pyplot()
    fig, axes = plt.subplots(1, len(shown), figsize=(3.1 * len(shown), 3.5), squeeze=False)
    colours = plt.get_cmap("viridis")
    scales = sorted(chunks)
    cam = env.cameras[camera]
    for ax, i in zip(axes[0], shown):
        k = int(first[i])
        obs = rec.obs[k]
        pixels = partial(_frame_pixels, cam, obs["state"][:, :2], i)
        show_image(ax, obs["images"][camera][i])
        # where the recorded (guided) rollout went: the end-effector at each of its decisions
        went = np.array([rec.obs[j]["state"][i, :2] for j in range(len(rec.steps)) if rec.live(j)[i]])
        px = pixels(went)
        ax.plot(px[:, 1], px[:, 0], color="black", linewidth=1.0, linestyle=":", label="recorded rollout (end-effector)")
        for j, w in enumerate(scales):
            path_xy = chunk_path(chunks[w][k][i:i + 1], obs["state"][i:i + 1], rec.action_repr, suite_config.max_step)
            recorded = bool(np.isclose(w, rec.scale))
            draw_path(ax, pixels(path_xy[0]), color="red" if recorded else colours(j / max(1, len(scales) - 1)),
                      linewidth=2.2 if recorded else 1.2, linestyle="-" if recorded or w != 1.0 else "--",
                      label=f"w = {w:g}" + (" (recorded)" if recorded else " (no CPG)" if w == 1.0 else ""))
        for xy, marker in ((prompt_xy, "*"), (trained_xy, "x")):
            p = pixels(xy[i][None])[0]
            ax.plot(p[1], p[0], marker=marker, color="white", markersize=9, markeredgecolor="black")
        ax.set_title(f"seed {rec.seeds[i]}, decision {k}, "
                     f"{'success' if rec.success[i] else 'failure'} ({rec.acted_on[i] or 'nothing'})", fontsize=7)
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=7, frameon=False)
    fig.suptitle(f"{label + ': ' if label else ''}{rec.task} \u201c{rec.prompt}\u201d (\u2605 prompt's goal, "
                 f"\u00d7 trained goal); rollout at w = {rec.scale:g}, replayed at each w", fontsize=8)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    fig.savefig(path, dpi=130)
    plt.close(fig)
