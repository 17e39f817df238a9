"""One training loop for pre-training and every post-training recipe.

AdamW, grad-norm clip, linear warm-up then constant LR, no EMA (the benchmark's post-training
settings; pre-training may decay the LR with a cosine and keep an exponential moving average of
the weights, `ema_decay`, which the trained model then takes).
Runs under `accelerate launch` / `torchrun` (DDP; the model is called through its forward so DDP
sees it): each process trains on its own contiguous share of the step's global batch of
`batch_size` rows (a source with a `shard` method loads only that share; otherwise the global
batch is drawn and sliced by `shard_batch`), so a 2-process run sees the samples a 1-process run
sees, in half the compute per process. `micro_batch_size` splits a process's share into
micro-batches whose gradients accumulate (DDP synchronises once, on the last); the anchor's
penalty is added once per step. Each step's batch and flow noise are derived from (seed,
step, process) alone, so a run that is killed and resumed from its last checkpoint (with as
many processes) reproduces the uninterrupted loss curve. The main process alone writes
metrics.jsonl (losses averaged over the processes) and checkpoints.

Run directory layout:
    metrics.jsonl        one JSON object per logged step (loss, anchor penalty, vision drift, lr)
    checkpoint/          last training state: model.safetensors, optimizer.pt, state.json
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import shutil
import time
from collections.abc import Callable
from dataclasses import MISSING, asdict, dataclass, fields
from pathlib import Path
from typing import Literal, Protocol

import torch
from torch import Tensor, nn

from delock.anchor import DriftAnchor, optimizer_param_groups
from delock.checkpoint import (CheckpointError, atomic_write_bytes, atomic_write_json, load_into, load_tensors,
                               read_json, replace_dir, save_tensors)
from delock.batches import shard_batch
from delock.params import ParamGroups, param_table
from delock.policy import TrainBatch


@dataclass(frozen=True)
class TrainConfig:
    steps: int
    batch_size: int = 32
    lr: float = 1e-3
    warmup_steps: int = 100
    schedule: Literal["constant", "cosine"] = "constant"  # after warm-up; post-training uses constant
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    anchor_lambda: float = 0.0            # λ on Σ‖θ_v − θ_v_pre‖² (0: no anchor term)
    anchor_mode: Literal["coupled", "decoupled"] = "coupled"  # coupled = the paper's loss-side penalty
    seed: int = 0
    log_every: int = 25
    checkpoint_every: int = 500
    micro_batch_size: int = 0             # rows per forward/backward (0: a process's whole share, no accumulation)
    ema_decay: float = 0.0                # an EMA of the weights (torch's AveragedModel) returned at the end (0: none)

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1:
            raise ValueError("steps and batch_size must be >= 1")
        if self.micro_batch_size < 0 or (self.micro_batch_size and self.batch_size % self.micro_batch_size):
            raise ValueError(f"micro_batch_size must be 0 or divide batch_size {self.batch_size}, "
                             f"got {self.micro_batch_size}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if self.warmup_steps < 0 or self.anchor_lambda < 0 or self.weight_decay < 0 or self.grad_clip <= 0:
            raise ValueError("warmup_steps, anchor_lambda, weight_decay must be >= 0 and grad_clip > 0")
        if self.schedule not in ("constant", "cosine"):
            raise ValueError(f"schedule must be 'constant' or 'cosine', got {self.schedule!r}")
        if self.anchor_mode not in ("coupled", "decoupled"):
            raise ValueError(f"anchor_mode must be 'coupled' or 'decoupled', got {self.anchor_mode!r}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        if self.log_every < 1 or self.checkpoint_every < 1:
            raise ValueError("log_every and checkpoint_every must be >= 1")


class BatchSource(Protocol):
    """Training batches. A source may also define `shard(step, batch_size, seed, rank, world)`:
    process `rank`'s share of `batch(step, batch_size, seed)`, loaded alone (the trainer uses it
    when present, so no process loads rows it does not train on)."""

    def batch(self, step: int, batch_size: int, seed: int) -> TrainBatch:
        """The training batch of `step`: a pure function of (step, batch_size, seed)."""


def process_share(data: BatchSource, step: int, batch_size: int, seed: int, rank: int, world: int):
    """Process `rank`'s contiguous share of the step's global batch."""
    shard = getattr(data, "shard", None)
    if shard is not None:
        return shard(step, batch_size, seed, rank, world)
    return shard_batch(data.batch(step, batch_size, seed), rank, world)


def process_device(cpu: bool) -> torch.device:
    """This process's device under accelerate (cuda:<local rank> under `accelerate launch` /
    `torchrun`): a model must be placed there before its anchor snapshots θ_pre. The state is
    accelerate's process-wide one, which `train`'s Accelerator then shares."""
    from accelerate import PartialState

    return PartialState(cpu=cpu).device


# loss_fn(model, batch, generator) -> (scalar loss, extra metrics)
LossFn = Callable[[nn.Module, TrainBatch, torch.Generator], tuple[Tensor, dict[str, float]]]


def flow_bc_loss(model: nn.Module, batch: TrainBatch, generator: torch.Generator) -> tuple[Tensor, dict[str, float]]:
    """The behaviour-cloning flow-matching loss (mean over samples)."""
    return model(batch, generator).mean(), {}


def adamw(groups: list[dict], lr: float) -> torch.optim.AdamW:
    """AdamW with the fused kernel where torch has one (CPU, CUDA). torch's default on a CPU is a
    loop over the tensors: with it a tiny-model pre-training step takes ~5% longer
    (bench/train_step.py)."""
    params = [p for g in groups for p in g["params"]]
    return torch.optim.AdamW(groups, lr=lr, fused=all(p.device.type in ("cpu", "cuda") for p in params))


def _lr_lambda(cfg: TrainConfig) -> Callable[[int], float]:
    """Linear warm-up, then constant or cosine decay to 10% of the peak."""

    def factor(step: int) -> float:
        if step < cfg.warmup_steps:
            return (step + 1) / cfg.warmup_steps
        if cfg.schedule == "constant":
            return 1.0
        progress = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
        return 0.1 + 0.45 * (1 + math.cos(math.pi * min(1.0, progress)))

    return factor


def _step_seed(seed: int, step: int, rank: int = 0) -> int:
    # rank 0's seeds are those of a single-process run; other ranks' never meet them (step < 1e7)
    return (seed * 1_000_003 + step * 7_919 + 17 + rank * 104_729_000_003) % (2**63 - 1)


def _checkpoint_dir(run_dir: Path) -> Path | None:
    for name in ("checkpoint", "checkpoint.old"):  # .old survives a crash mid-replace
        if (run_dir / name / "state.json").is_file():
            return run_dir / name
    return None


def train(
    model: nn.Module,
    data: BatchSource,
    cfg: TrainConfig,
    run_dir: str | Path,
    anchor: DriftAnchor | None = None,
    loss_fn: LossFn = flow_bc_loss,
    resume: bool = True,
    stop_after: int | None = None,
    progress: bool = True,
    extra_parameters: list[nn.Parameter] | None = None,
    cpu: bool | None = None,
    find_unused_parameters: bool = False,
    autocast_dtype: torch.dtype | None = None,
    save_checkpoints: bool = True,
    param_groups: ParamGroups | None = None,
) -> nn.Module:
    """Train `model` in place for cfg.steps steps and return it.

    Which parameters train is decided before this call (requires_grad, set by the recipe);
    the anchor (if any) must have been created on the starting weights. `stop_after`
    interrupts the run after that many steps (tests use it to simulate a kill).
    `extra_parameters` are trained too (e.g. a recipe's projector head). `cpu` forces the CPU
    (default: CUDA when there is one); `find_unused_parameters` tells DDP that some trainable
    parameters get no gradient (LeRobot's last VLM layer feeds nothing the loss sees);
    `autocast_dtype` runs the loss under torch.autocast (bf16 models, as lerobot-train does); the
    anchor's penalty always runs outside it, in fp32. `save_checkpoints=False` writes no
    checkpoint (timing benchmarks of multi-GB models). `param_groups` (the backend's parts) sets
    the rows of run_dir/param_groups.txt (default: one row per top-level parameter name).
    """
    from accelerate import Accelerator
    from accelerate.utils import DistributedDataParallelKwargs
    from tqdm.auto import tqdm

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    if cfg.anchor_lambda > 0 and anchor is None:
        raise ValueError("anchor_lambda > 0 needs a DriftAnchor on the visual encoder")
    accelerator = Accelerator(cpu=not torch.cuda.is_available() if cpu is None else cpu,
                              kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=find_unused_parameters)])
    rank, world, main = accelerator.process_index, accelerator.num_processes, accelerator.is_main_process
    if cfg.batch_size % world:
        raise ValueError(f"batch_size {cfg.batch_size} does not split over {world} processes")
    share = cfg.batch_size // world
    micro = cfg.micro_batch_size or share
    if share % micro:
        raise ValueError(f"a process's share of {share} rows does not split into micro-batches of {micro}")
    n_micro = share // micro
    groups = optimizer_param_groups(model, anchor=anchor, weight_decay=cfg.weight_decay, lr=cfg.lr)
    if extra_parameters:
        groups.append({"params": list(extra_parameters), "weight_decay": cfg.weight_decay, "lr": cfg.lr})
    if not any(g["params"] for g in groups):
        raise ValueError("no trainable parameters: the recipe froze everything")
    optimizer = adamw(groups, lr=cfg.lr)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, _lr_lambda(cfg))
    trainable = [p for g in groups for p in g["params"]]

    start = 0
    ckpt = _checkpoint_dir(run_dir) if resume else None
    if ckpt is not None:
        state = read_json(ckpt / "state.json")
        if _with_defaults(state.get("config") or {}) != asdict(cfg):
            raise CheckpointError(f"{ckpt} was written with a different training config; use a new run directory")
        load_into(model, load_tensors(ckpt / "model.safetensors"), source=str(ckpt))
        extra = load_tensors(ckpt / "extra.safetensors") if extra_parameters else {}
        for i, p in enumerate(extra_parameters or []):
            p.data.copy_(extra[f"extra.{i}"])
        try:
            opt_state = torch.load(ckpt / "optimizer.pt", weights_only=True)
        except Exception as err:  # torch raises several types for a truncated pickle
            raise CheckpointError(f"corrupt optimizer state in {ckpt}: {err}") from err
        optimizer.load_state_dict(opt_state["optimizer"])
        scheduler.load_state_dict(opt_state["scheduler"])
        start = int(state["step"])
    if main:
        if ckpt is None and resume and (run_dir / "metrics.jsonl").exists():
            (run_dir / "metrics.jsonl").unlink()  # a run that never checkpointed starts over
        _truncate_metrics(run_dir / "metrics.jsonl", start)
        if start == 0:
            (run_dir / "param_groups.txt").write_text(param_table(model, param_groups, anchor)[0] + "\n")
    model, optimizer = accelerator.prepare(model, optimizer)
    # the average lives beside the weights, on their device
    ema = _ema(accelerator.unwrap_model(model), cfg.ema_decay) if cfg.ema_decay > 0 else None
    if ema is not None and ckpt is not None:
        if not (ckpt / "ema.safetensors").exists():
            raise CheckpointError(f"{ckpt} has no ema.safetensors, though its config keeps an EMA")
        ema.load_state_dict(load_tensors(ckpt / "ema.safetensors"))
    model.train()
    end = cfg.steps if stop_after is None else min(cfg.steps, start + stop_after)
    bar = tqdm(range(start, end), initial=start, total=cfg.steps, disable=not progress or not main,
               desc=run_dir.name, dynamic_ncols=True)
    t0 = time.time()
    with open(run_dir / "metrics.jsonl", "a") if main else contextlib.nullcontext() as log:
        for step in bar:
            generator = torch.Generator().manual_seed(_step_seed(cfg.seed, step, rank))
            batch = process_share(data, step, cfg.batch_size, cfg.seed, rank, world)
            optimizer.zero_grad(set_to_none=True)
            penalty = None
            step_losses: list[Tensor] = []
            step_metrics: list[dict[str, float]] = []
            for k in range(n_micro):
                part = shard_batch(batch, k, n_micro)
                last = k == n_micro - 1
                # DDP all-reduces the gradients once per step, on the last micro-batch's backward
                with contextlib.nullcontext() if last or world == 1 else accelerator.no_sync(model):
                    with torch.autocast(accelerator.device.type, dtype=autocast_dtype) if autocast_dtype \
                            else contextlib.nullcontext():
                        loss, metrics = loss_fn(model, part, generator)
                    total = loss / n_micro
                    if last and anchor is not None and cfg.anchor_mode == "coupled" and cfg.anchor_lambda > 0:
                        penalty = anchor.penalty()  # once per step, fp32, outside autocast
                        total = total + cfg.anchor_lambda * penalty
                    if not torch.isfinite(total):
                        raise FloatingPointError(f"non-finite loss at step {step}: {total.item()}")
                    accelerator.backward(total)
                step_losses.append(loss.detach().float())
                step_metrics.append(metrics)
            loss = torch.stack(step_losses).mean()
            metrics = {k: sum(m[k] for m in step_metrics) / n_micro for k in step_metrics[0]}
            grad_norm = accelerator.clip_grad_norm_(trainable, cfg.grad_clip)
            optimizer.step()
            if ema is not None:  # every process holds the same weights after the step, so the same average
                ema.update_parameters(accelerator.unwrap_model(model))
            lr = scheduler.get_last_lr()[0]
            scheduler.step()
            if anchor is not None and cfg.anchor_mode == "decoupled" and cfg.anchor_lambda > 0:
                anchor.decoupled_step(lr, cfg.anchor_lambda)
            done = step + 1
            if done % cfg.log_every == 0 or done == cfg.steps:
                losses = {"loss": loss.item(), **metrics}
                if world > 1:  # every process logs at the same steps, so all reach this reduce
                    mean = accelerator.reduce(torch.tensor(list(losses.values()), device=accelerator.device), "mean")
                    losses = dict(zip(losses, mean.tolist()))
                row = {"step": done, **losses, "lr": lr, "grad_norm": float(grad_norm),
                       "elapsed_s": round(time.time() - t0, 3)}
                if penalty is not None:
                    row["anchor_penalty"] = penalty.item()
                if anchor is not None:
                    s = anchor.stats()
                    row["vision_drift"] = s["total"]["drift"]
                    row["vision_rel_drift"] = s["total"]["relative"]
                if main:
                    log.write(json.dumps(row) + "\n")
                    log.flush()
                bar.set_postfix(loss=f"{row['loss']:.4f}")
            if main and save_checkpoints and (done % cfg.checkpoint_every == 0 or done == cfg.steps):
                _save_checkpoint(run_dir, accelerator.unwrap_model(model), optimizer, scheduler, done, cfg,
                                 extra_parameters, ema)
    bar.close()
    model = accelerator.unwrap_model(model)
    if ema is not None and end == cfg.steps:  # the finished run hands on the average (the checkpoint keeps the raw weights)
        with torch.no_grad():
            for p, averaged in zip(model.parameters(), ema.module.parameters()):
                p.copy_(averaged)
    return model


def _ema(model: nn.Module, decay: float):
    from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

    # parameters only (a backend's buffers may be integer, and are not trained); its first update
    # copies the weights
    return AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(decay), use_buffers=False)


def _with_defaults(saved: dict) -> dict:
    """A checkpoint's training config with the fields added since it was written at their defaults
    (a run checkpointed before `micro_batch_size` existed resumes as it would have run)."""
    defaults = {f.name: f.default for f in fields(TrainConfig) if f.default is not MISSING}
    return {**defaults, **saved}


def _truncate_metrics(path: Path, upto_step: int) -> None:
    """Drop log rows past the checkpoint we resume from (they will be recomputed identically)."""
    if not path.exists():
        return
    keep = [line for line in path.read_text().splitlines() if line.strip() and json.loads(line)["step"] <= upto_step]
    atomic_write_bytes(path, ("".join(line + "\n" for line in keep)).encode())


def _save_checkpoint(run_dir: Path, model: nn.Module, optimizer, scheduler, step: int, cfg: TrainConfig,
                     extra_parameters: list[nn.Parameter] | None, ema: nn.Module | None = None) -> None:
    tmp = run_dir / ".checkpoint.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    save_tensors(tmp / "model.safetensors", model.state_dict())
    if extra_parameters:
        save_tensors(tmp / "extra.safetensors", {f"extra.{i}": p for i, p in enumerate(extra_parameters)})
    if ema is not None:
        save_tensors(tmp / "ema.safetensors", ema.state_dict())
    buffer = io.BytesIO()
    torch.save({"optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict()}, buffer)
    atomic_write_bytes(tmp / "optimizer.pt", buffer.getvalue())
    atomic_write_json(tmp / "state.json", {"step": step, "config": asdict(cfg)})
    replace_dir(tmp, run_dir / "checkpoint")


def read_metrics(run_dir: str | Path) -> list[dict]:
    path = Path(run_dir) / "metrics.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []


def plot_loss_curve(run_dir: str | Path, out: str | Path | None = None) -> Path:
    """Loss (and anchor penalty, if logged) against step, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_metrics(run_dir)
    if not rows:
        raise ValueError(f"no metrics logged in {run_dir}")
    out = Path(out or Path(run_dir) / "loss.png")
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot([r["step"] for r in rows], [r["loss"] for r in rows], label="flow loss")
    if "anchor_penalty" in rows[0]:
        ax2 = ax.twinx()
        ax2.plot([r["step"] for r in rows], [r["anchor_penalty"] for r in rows], color="tab:orange", label="anchor penalty")
        ax2.set_ylabel("Σ‖θ_v − θ_v_pre‖²")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.set_title(Path(run_dir).name)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out

