"""The vision anchor: keep selected weights (θ_v, the visual encoder) near their pre-trained values.

    penalty = weight · Σ_i (θ_i − θ_pre,i)²

A sum over coordinates, so `weight` is λ per coordinate and the gradient is 2·weight·(θ − θ_pre).
Coupled form (the paper): add `penalty()` to the flow loss. Under Adam that pull is divided by
each coordinate's gradient RMS, so λ loses its SGD meaning; `decoupled_step` is the AdamW-style
alternative, applied after `optimizer.step()`: θ ← θ − lr·strength·(θ − θ_pre).

θ_pre is a detached fp32 (or fp64) clone taken at construction, so the comparison stays exact for bf16/fp16
weights and in-place updates of the model never touch it. Anchored parameters must get weight
decay 0 (`optimizer_param_groups`): AdamW decays toward 0, i.e. away from θ_pre.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import torch
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from delock.params import preview_names, select_names, top_group

# --- the math ------------------------------------------------------------------------------


def _sq_norms(tensors: Sequence[Tensor]) -> list[Tensor]:
    # One BLAS dot per tensor: a single read, and fp32 accumulation ~20× more accurate than
    # torch._foreach_norm(...)² on 1M-element tensors (which also needs a sqrt and a square).
    return [torch.dot(x.reshape(-1), x.reshape(-1)) for x in tensors]


class _SquaredDrift(torch.autograd.Function):
    """Σ‖θ − θ_pre‖² in fp32, with the exact gradient 2·(θ − θ_pre).

    torch._foreach_sub/_foreach_norm are differentiable in this torch, but autograd through
    ‖d‖² = norm(d)² returns d·(2‖d‖/‖d‖) (not exact, and one more pass), and through
    _foreach_mul(d, d) + sum it is three passes forward. Here: one foreach_sub and one dot per
    tensor forward, one in-place foreach_mul backward, on the saved difference.
    """

    @staticmethod
    def forward(ctx, snapshots: list[Tensor], *params: Tensor) -> Tensor:
        # Mixed dtypes promote: bf16/fp16 θ minus fp32 θ_pre gives an fp32 difference.
        diff = torch._foreach_sub(list(params), snapshots)
        ctx.diff = diff
        ctx.dtypes = [p.dtype for p in params]
        return torch.stack(_sq_norms(diff)).sum()

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: Tensor):
        if not hasattr(ctx, "diff"):
            raise RuntimeError("anchor penalty: backward ran twice on one penalty(); call penalty() again")
        diff = ctx.diff
        del ctx.diff  # the saved difference becomes the gradient, in place (no new buffer)
        torch._foreach_mul_(diff, 2.0 * grad_out)
        grads = [g if g.dtype == dt else g.to(dt) for g, dt in zip(diff, ctx.dtypes)]
        return (None, *grads)


def squared_drift(params: Sequence[Tensor], snapshots: Sequence[Tensor]) -> Tensor:
    """Σ_i ‖params_i − snapshots_i‖², a differentiable fp32 scalar."""
    if len(params) != len(snapshots):
        raise ValueError(f"{len(params)} parameters but {len(snapshots)} snapshots")
    if not params:
        raise ValueError("nothing to compare: no parameters")
    return _SquaredDrift.apply(list(snapshots), *params)


# --- the anchor ----------------------------------------------------------------------------


class DriftAnchor:
    """Penalize the drift of the parameters of `model` whose names match `include` (minus `exclude`).

    Build it from the pre-trained weights (before any post-training step) and on the device the
    model trains on; to resume training, restore θ_pre with `load_state_dict`, not by rebuilding.
    Memory: the fp32 snapshot, plus one fp32 difference held from `penalty()` to its backward.
    """

    def __init__(
        self,
        model: nn.Module,
        include: str | Iterable[str],
        exclude: str | Iterable[str] = (),
        weight: float = 1.0,
    ) -> None:
        if not (math.isfinite(weight) and weight >= 0.0):
            raise ValueError(f"anchor weight must be finite and >= 0, got {weight}")
        include = [include] if isinstance(include, str) else list(include)
        exclude = [exclude] if isinstance(exclude, str) else list(exclude)
        if not include:
            raise ValueError("DriftAnchor needs at least one include pattern (e.g. 'vision.*')")
        named = dict(model.named_parameters())
        names = select_names(list(named), include, exclude)
        if not names:
            raise ValueError(
                f"no parameter matches include={include} exclude={exclude}; "
                f"the model's parameters are: {preview_names(list(named))}"
            )
        self.weight = float(weight)
        self.names: tuple[str, ...] = tuple(names)
        self.params: tuple[nn.Parameter, ...] = tuple(named[n] for n in names)
        with torch.no_grad():  # fp32 at least (fp64 weights keep fp64)
            self.snapshots: tuple[Tensor, ...] = tuple(
                p.detach().to(torch.promote_types(p.dtype, torch.float32), copy=True) for p in self.params
            )
        self.numel: int = sum(p.numel() for p in self.params)
        self._snapshot_sq = self._per_tensor(_sq_norms(self.snapshots))

    def __repr__(self) -> str:
        return f"DriftAnchor({len(self.names)} tensors, {self.numel:,} parameters, weight={self.weight:g})"

    def follow(self) -> None:
        """Move θ_pre to wherever its parameter now lives: a model moved after the anchor was built
        (`accelerator.prepare`, `.to(device)` on each rank) keeps its anchor on the same device."""
        if any(s.device != p.device for p, s in zip(self.params, self.snapshots)):
            self.snapshots = tuple(s.to(p.device) for p, s in zip(self.params, self.snapshots))

    def penalty(self) -> Tensor:
        """weight · Σ‖θ − θ_pre‖² (fp32 scalar, differentiable w.r.t. the anchored parameters)."""
        self.follow()
        return self.weight * squared_drift(self.params, self.snapshots)

    @torch.no_grad()
    def decoupled_step(self, lr: float, strength: float) -> None:
        """θ ← θ − lr·strength·(θ − θ_pre); call after optimizer.step(). Shrinks the drift by 1 − lr·strength."""
        self.follow()
        c = float(lr) * float(strength)
        if not (0.0 <= c <= 1.0):
            raise ValueError(f"lr·strength must lie in [0, 1] (beyond 1 overshoots θ_pre), got {c}")
        if c == 0.0:
            return
        same = [(p, s) for p, s in zip(self.params, self.snapshots) if p.dtype == s.dtype]
        if same:
            torch._foreach_lerp_([p for p, _ in same], [s for _, s in same], c)
        for p, s in zip(self.params, self.snapshots):
            if p.dtype != s.dtype:  # bf16/fp16: lerp in fp32, then round once to the parameter's dtype
                p.copy_(torch.lerp(p.to(s.dtype), s, c))

    @torch.no_grad()
    def stats(self, depth: int = 1) -> dict[str, dict]:
        """Drift of the anchored weights: {"total": {...}, "groups": {group: {...}}}.

        Each entry holds drift ‖θ−θ_pre‖, relative ‖θ−θ_pre‖/‖θ_pre‖ and drift_sq ‖θ−θ_pre‖²;
        a group is the first `depth` dotted components of the names ("vision").
        """
        self.follow()
        drift_sq = self._per_tensor(_sq_norms(torch._foreach_sub(list(self.params), list(self.snapshots))))
        groups: dict[str, list[str]] = {}
        for n in self.names:
            groups.setdefault(top_group(n, depth), []).append(n)
        return {
            "total": _drift_summary(self.names, drift_sq, self._snapshot_sq),
            "groups": {g: _drift_summary(m, drift_sq, self._snapshot_sq) for g, m in groups.items()},
        }

    def state_dict(self) -> dict[str, Tensor]:
        """θ_pre by parameter name (save it with a checkpoint so a resumed run anchors to the same point)."""
        return dict(zip(self.names, self.snapshots))

    @torch.no_grad()
    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        known = set(self.names)
        missing = [n for n in self.names if n not in state]
        extra = [n for n in state if n not in known]
        if missing or extra:
            raise ValueError(f"anchor state mismatch: missing {preview_names(missing)}; unexpected {preview_names(extra)}")
        for n, s in zip(self.names, self.snapshots):
            if state[n].shape != s.shape:
                raise ValueError(f"anchor state {n!r}: shape {tuple(state[n].shape)} != {tuple(s.shape)}")
            s.copy_(state[n])
        self._snapshot_sq = self._per_tensor(_sq_norms(self.snapshots))

    def _per_tensor(self, values: Sequence[Tensor]) -> dict[str, float]:
        return dict(zip(self.names, torch.stack(list(values)).tolist()))


def _drift_summary(names: Iterable[str], drift_sq: dict[str, float], ref_sq: dict[str, float]) -> dict[str, float]:
    d2 = sum(drift_sq[n] for n in names)
    ref = math.sqrt(sum(ref_sq[n] for n in names))
    d = math.sqrt(d2)
    # θ_pre = 0 (e.g. a zero-initialised layer): relative drift is undefined unless nothing moved.
    rel = d / ref if ref > 0 else (0.0 if d == 0 else math.inf)
    return {"drift": d, "relative": rel, "drift_sq": d2}


# --- optimizer groups ----------------------------------------------------------------------


def optimizer_param_groups(
    model: nn.Module,
    anchor: DriftAnchor | None = None,
    weight_decay: float = 0.01,
    lr: float | None = None,
    no_decay_1d: bool = True,
) -> list[dict]:
    """torch optimizer param groups over the trainable (requires_grad) parameters.

    "anchored": the anchor's parameters, weight decay 0 (decay would pull them toward 0, away from
    θ_pre). "decay": other parameters with ≥ 2 dims (LoRA factors included: decaying them pulls
    the merged weight toward the base). "no_decay": other biases and norm gains when
    `no_decay_1d` (nanoGPT's habit). Empty groups are left out; each group has a "name" key.
    """
    if weight_decay < 0:
        raise ValueError(f"weight_decay must be >= 0, got {weight_decay}")
    anchored_ids = {id(p) for p in anchor.params} if anchor is not None else set()
    buckets: dict[str, list[nn.Parameter]] = {"anchored": [], "decay": [], "no_decay": []}
    for _, p in model.named_parameters():
        if not p.requires_grad:
            continue
        if id(p) in anchored_ids:
            buckets["anchored"].append(p)
        elif no_decay_1d and p.dim() < 2:
            buckets["no_decay"].append(p)
        else:
            buckets["decay"].append(p)
    decay = {"anchored": 0.0, "decay": weight_decay, "no_decay": 0.0}
    groups = []
    for name, params in buckets.items():
        if params:
            group = {"name": name, "params": params, "weight_decay": decay[name]}
            if lr is not None:
                group["lr"] = lr
            groups.append(group)
    if not groups:
        raise ValueError("the model has no trainable parameters (requires_grad is False everywhere)")
    return groups
