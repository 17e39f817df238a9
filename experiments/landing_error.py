"""Where a checkpoint's chunk closes the gripper, open loop: on held-out pre-training demo frames
just before the expert grasps, how far the model's planned closing waypoint lies from the object.

For frames whose recorded chunk closes the hand on an object (the grip command goes from open to
closed at step k, the first grasp of the episode, not padded), the model samples its chunk from
the same observation (the suite's sampler: noise 0, 10 flow steps), and three distances are
printed (table units, default set-up, absolute actions only):

    model    its waypoint at its own first close in the chunk, to the object's centre
    expert   the recorded waypoint at step k, to the object's centre (the expert's own spread:
             grasp points within a third of the radius)
    model@k  its waypoint at step k, to the expert's (the chunk's shape, timing aside)

and how often the model closes at k, earlier, later or not at all within the chunk. A closed-loop
landing (`experiments/grasp_failures.py`, last column) that is much coarser than `model` here is
compounding; one as coarse as `model` is the chunk's own error.

    python experiments/landing_error.py --checkpoint runs/v7m-stage2/model

Used by docs/model_card.md, "The landing, not the encoder".
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from delock.backends.tiny import TinyVLA
from delock.evaluate import model_policy
from delock.guidance import GuidanceConfig
from delock.run import checkpoint_record
from delock.suites.tabletop.demos import generate_demos


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", nargs="+", required=True)
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--frames", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=11)  # pre-training uses data seed 0
    args = ap.parse_args()
    torch.set_num_threads(1)
    data = generate_demos("pretrain", args.episodes, seed=args.seed)
    batch = data.sample_batch(np.random.default_rng(args.seed), args.frames, action_repr="absolute", grip_frame_share=1.0)
    acts, pad, goal = batch["actions"], batch["action_is_pad"], batch["grounding"][:, :2]
    closing = (acts[:, :, 2] > 0) & ~pad
    opened = acts[:, 0, 2] <= 0  # the hand is commanded open at this frame: the close lies ahead
    k = np.where(closing.any(1), closing.argmax(1), -1)
    rows = np.flatnonzero(opened & (k > 0) & ~np.isnan(goal).any(1))
    obs = {"images": {c: v[rows] for c, v in batch["images"].items()},
           "image_masks": {c: v[rows] for c, v in batch["image_masks"].items()}, "state": batch["state"][rows]}
    prompts = [batch["prompts"][i] for i in rows]
    expert = np.linalg.norm(acts[rows, k[rows], :2] - goal[rows], axis=1)
    q = lambda x: " / ".join(f"{v:.3f}" for v in np.quantile(x, [0.5, 0.9]))  # noqa: E731
    print(f"{rows.size} frames before a grasp ({args.episodes} demos, seed {args.seed}); distances median / p90, "
          f"table units; the expert's own landing: {q(expert)}\n")
    print("| checkpoint | model: its close to the object | model@k: to the expert's waypoint | closes at k / earlier / later / never |")
    print("|---|---|---|---|")
    for path in args.checkpoint:
        if checkpoint_record(path).action_repr != "absolute":
            print(f"| {path} | (delta actions: not measured) | | |")
            continue
        model = TinyVLA.from_pretrained(path)
        chunk = model_policy(model, GuidanceConfig(), flow_steps=10, noise_seed=0, noise_scale=0.0)(obs, prompts, 0)
        closes = chunk[:, :, 2] > 0
        mk = np.where(closes.any(1), closes.argmax(1), -1)
        has = mk >= 0
        own = np.linalg.norm(chunk[np.arange(rows.size), np.maximum(mk, 0), :2] - goal[rows], axis=1)[has]
        at_k = np.linalg.norm(chunk[np.arange(rows.size), k[rows], :2] - acts[rows, k[rows], :2], axis=1)
        timing = [(mk == k[rows]).mean(), (has & (mk < k[rows])).mean(), (mk > k[rows]).mean(), (~has).mean()]
        print(f"| {path} | {q(own)} | {q(at_k)} | " + " / ".join(f"{t:.2f}" for t in timing) + " |", flush=True)


if __name__ == "__main__":
    main()
