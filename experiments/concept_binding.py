"""Can the tiny VLA learn to bind a concept word to an object? (the generalist's open problem)

Trains a TinyVLA on concept-only demos (T2's three mugs and T8's two labelled doors, every
prompt of each, 150 episodes per prompt, data seed 7) and rolls it out on validation seeds.
A model that binds the word succeeds far above chance and moves the named object; one that
ignores it spreads its choice over the candidates ("acted on").

    python experiments/concept_binding.py --steps 5000                           # from scratch, base size
    python experiments/concept_binding.py --steps 5000 --set prefix_depth=4      # a deeper prefix
    python experiments/concept_binding.py --steps 5000 --set stem_channels=16,48 # 8x8 tokens per camera
    python experiments/concept_binding.py --steps 4000 --lr 5e-4 --init src/delock/assets/generalist
    python experiments/concept_binding.py --steps 5000 --grounding 1.0           # + the grounding loss
    python experiments/concept_binding.py --steps 5000 --grounding 5.0 --first-frame-share 0.25  # v3's recipe
    python experiments/concept_binding.py --steps 5000 --grounding 5.0 --first-frame-share 0.25 --unpaired

By default every prompt's demos use the same scene seeds (data seed 7), so each scene appears
under each of its prompts: contrast pairs, as `delock pretrain --instructions-per-scene 2` makes
them. --unpaired draws each prompt's scenes from its own seed (the same amount of data, no pairs).
--init continues from a checkpoint (the shipped generalist: does more concept-only training
bind the words it already has?). --seed sets the torch seed; 20 trials per prompt.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from delock.backends.tiny import TinyVLA, TinyVLAConfig
from delock.batches import DatasetBatches
from delock.suites.tabletop.demos import generate_demos
from delock.evaluate import EvalConfig, model_policy, run_condition
from delock.guidance import GuidanceConfig
from delock.pretrain import grounded_flow_loss, vocabulary
from delock.suites.spec import TASKS
from delock.suites.tabletop import SuiteConfig
from delock.train import TrainConfig, train

BINDING_TASKS = ("T2", "T8")


def _override(text: str) -> tuple[str, object]:
    key, _, value = text.partition("=")
    if "," in value:
        return key, tuple(int(v) for v in value.split(","))
    return key, int(value) if value.lstrip("-").isdigit() else float(value)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--init", type=Path, default=None, help="continue from this checkpoint (default: from scratch)")
    ap.add_argument("--set", nargs="*", default=[], help="TinyVLAConfig overrides for a scratch model, key=value")
    ap.add_argument("--grounding", type=float, default=0.0,
                    help="weight of the prefix's grounding loss (scratch model; 0: flow loss only)")
    ap.add_argument("--first-frame-share", type=float, default=0.0,
                    help="share of each batch drawn from episodes' first frames")
    ap.add_argument("--episodes", type=int, default=150, help="per prompt")
    ap.add_argument("--unpaired", action="store_true", help="each prompt's scenes from its own data seed")
    ap.add_argument("--seed", type=int, default=0, help="torch seed (initialisation, batches, flow noise)")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--out", type=Path, default=Path("runs/concept_binding"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    t0 = time.time()
    suite = SuiteConfig(action_repr="absolute")
    conditions = [(t, c) for t in BINDING_TASKS for c in TASKS[t].conditions() if not c.name.startswith("ood")]
    data = [generate_demos(t, args.episodes, seed=7 + (1000 * k if args.unpaired else 0), config=suite, condition=c)
            for k, (t, c) in enumerate(conditions)]
    print(f"data: {sum(d.num_frames for d in data)} frames in {time.time() - t0:.0f}s")
    if args.init is None:
        words = vocabulary([p for d in data for p in d.prompts])
        cfg = TinyVLAConfig.preset("base", words=words, image_size=suite.image_size,
                                   state_dim=int(data[0].state.shape[1]), grounding_dim=4 if args.grounding else 0,
                                   **dict(_override(s) for s in args.set))
        model = TinyVLA(cfg)
    else:
        if args.set or args.grounding:
            raise SystemExit("--set and --grounding apply to a scratch model only")
        model = TinyVLA.from_pretrained(args.init).train()
    train_cfg = TrainConfig(steps=args.steps, batch_size=32, lr=args.lr, warmup_steps=200, schedule="cosine", seed=args.seed,
                            log_every=100, checkpoint_every=10**9)
    loss = {"loss_fn": grounded_flow_loss(args.grounding)} if args.grounding else {}
    train(model, DatasetBatches(data, action_repr="absolute", horizon=model.horizon,
                                     first_frame_share=args.first_frame_share), train_cfg, args.out, **loss)
    model.eval()
    t_train = time.time() - t0
    policy = model_policy(model, GuidanceConfig(1.0, ()), noise_scale=EvalConfig().noise_scale_for("tabletop"))
    rows = []
    for task, cond in conditions:
        r = run_condition(policy, task, cond, suite, EvalConfig(trials=args.trials, split="validation"))
        rows.append({"task": task, "condition": cond.name, "prompt": cond.prompt, "successes": r.successes,
                     "trials": r.trials, "acted_on": r.acted_on})
        print(f"{task} {cond.prompt!r}: {r.successes}/{r.trials}  acted on {r.acted_on}")
    report = {"args": {k: str(v) for k, v in vars(args).items()}, "train_seconds": round(t_train, 1), "results": rows}
    (args.out / "binding.json").write_text(json.dumps(report, indent=2))
    print(f"train {t_train / 60:.1f} min; report {args.out / 'binding.json'}")


if __name__ == "__main__":
    main()
