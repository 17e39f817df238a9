"""LoRA per module group, through peft (no hand-written LoRA layers).

A `LoraSetup` names groups of Linear modules (regex over module names, full match, as peft's
`target_modules` string) with their own rank and alpha, plus glob patterns of parameters kept
fully trainable (the visual encoder under DeLock); every other weight is frozen.

`apply_lora` injects the adapters with `peft.inject_adapter_in_model`, which keeps the model's
own class and methods. Wrapped Linear weights become `<module>.base_layer.weight`, adapters
`<module>.lora_A.<adapter>.weight` / `<module>.lora_B.<adapter>.weight`; ΔW = (alpha/rank)·B·A.
`merged_state_dict` folds the adapters back into plain `<module>.weight` keys, loadable into a
fresh copy of the original model.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field

import torch
from peft import LoraConfig, inject_adapter_in_model
from peft.tuners.lora import LoraLayer
from torch import Tensor, nn

from delock.params import is_lora_name, name_matcher, plain_key, preview_names

@dataclass(frozen=True)
class LoraGroup:
    """Linear modules whose full name matches `pattern` get rank-`rank` adapters scaled by alpha/rank."""

    pattern: str
    rank: int
    alpha: float

    def __post_init__(self) -> None:
        if not isinstance(self.rank, int) or isinstance(self.rank, bool) or self.rank < 1:
            raise ValueError(f"LoRA rank must be an integer >= 1, got {self.rank!r}")
        if not (isinstance(self.alpha, (int, float)) and math.isfinite(self.alpha) and self.alpha > 0):
            raise ValueError(f"LoRA alpha must be finite and > 0, got {self.alpha!r}")
        if not self.pattern:
            raise ValueError("LoRA group pattern must be a non-empty regex")
        try:
            re.compile(self.pattern)
        except re.error as e:
            raise ValueError(f"LoRA group pattern {self.pattern!r} is not a valid regex: {e}") from None

    @property
    def scaling(self) -> float:
        return self.alpha / self.rank


@dataclass(frozen=True)
class LoraSetup:
    """LoRA groups (name → LoraGroup), parameter globs kept fully trainable, and adapter dropout."""

    groups: Mapping[str, LoraGroup]
    trainable: tuple[str, ...] = ()
    dropout: float = 0.0
    adapter_name: str = field(default="default")

    def __post_init__(self) -> None:
        if not self.groups:
            raise ValueError("LoraSetup needs at least one group")
        for name, group in self.groups.items():
            if not isinstance(group, LoraGroup):
                raise TypeError(f"LoRA group {name!r} must be a LoraGroup, got {type(group).__name__}")
        if isinstance(self.trainable, str):
            raise TypeError("trainable must be a tuple of patterns, not one string")
        if not (0.0 <= self.dropout < 1.0):
            raise ValueError(f"LoRA dropout must lie in [0, 1), got {self.dropout}")


def paper_lora_setup(vlm_pattern: str, expert_pattern: str, trainable: tuple[str, ...] = ()) -> LoraSetup:
    """The paper's LoRA: rank 16 / alpha 16 on the VLM, rank 32 / alpha 32 on the action expert."""
    return LoraSetup(
        groups={"vlm": LoraGroup(vlm_pattern, 16, 16.0), "action_expert": LoraGroup(expert_pattern, 32, 32.0)},
        trainable=tuple(trainable),
    )


def _anchored(pattern: str) -> str:
    # peft resolves rank_pattern/alpha_pattern keys with re.match(rf"(.*\.)?({key})$", name): the
    # optional prefix would let one group's key claim a module of another group whose name ends
    # like it ("expert.blocks.0.q" ends in "blocks.0.q"). A leading ^ forces the empty prefix,
    # i.e. the full-match semantics of target_modules.
    return f"^(?:{pattern})"


def build_lora_config(setup: LoraSetup) -> LoraConfig:
    """One peft LoraConfig: target_modules = the union of the group regexes, per-group rank/alpha."""
    groups = list(setup.groups.values())
    return LoraConfig(
        target_modules="|".join(f"(?:{g.pattern})" for g in groups),
        r=groups[0].rank,
        lora_alpha=groups[0].alpha,
        rank_pattern={_anchored(g.pattern): g.rank for g in groups},
        alpha_pattern={_anchored(g.pattern): g.alpha for g in groups},
        lora_dropout=setup.dropout,
        bias="none",
    )


def lora_targets(model: nn.Module, setup: LoraSetup) -> dict[str, list[str]]:
    """Group name → the module names it adapts. Raises if a group matches no Linear, a non-Linear, or overlaps."""
    modules = dict(model.named_modules())
    linear = [n for n, m in modules.items() if isinstance(m, nn.Linear)]
    owner: dict[str, str] = {}
    targets: dict[str, list[str]] = {}
    for gname, group in setup.groups.items():
        rx = re.compile(group.pattern)
        hits = [n for n in modules if n and rx.fullmatch(n)]
        not_linear = [n for n in hits if not isinstance(modules[n], nn.Linear)]
        if not_linear:
            raise ValueError(f"LoRA group {gname!r} ({group.pattern!r}) matches non-Linear modules: {preview_names(not_linear)}")
        if not hits:
            raise ValueError(
                f"LoRA group {gname!r} ({group.pattern!r}) matches no Linear module; "
                f"the model's Linear modules are: {preview_names(linear)}"
            )
        for n in hits:
            if n in owner:
                raise ValueError(f"LoRA groups {owner[n]!r} and {gname!r} both match module {n!r}")
            owner[n] = gname
        targets[gname] = hits
    return targets


def _trainable_names(model: nn.Module, setup: LoraSetup, targets: dict[str, list[str]]) -> set[str]:
    """Names (pre-LoRA form) of the parameters kept fully trainable; checks each pattern matches."""
    names = [n for n, _ in model.named_parameters()]
    adapted = {t for hits in targets.values() for t in hits}
    chosen: set[str] = set()
    for pattern in setup.trainable:
        hits = [n for n in names if name_matcher(pattern)(n)]
        if not hits:
            raise ValueError(f"trainable pattern {pattern!r} matches no parameter; parameters: {preview_names(names)}")
        clash = [n for n in hits if n.rpartition(".")[0] in adapted]
        if clash:
            raise ValueError(f"trainable pattern {pattern!r} covers LoRA-adapted weights: {preview_names(clash)}")
        chosen.update(hits)
    return chosen


def apply_lora(model: nn.Module, setup: LoraSetup) -> nn.Module:
    """Inject LoRA adapters in place; only adapters and `setup.trainable` parameters require grad."""
    if any(is_lora_name(n) for n, _ in model.named_parameters()):
        raise ValueError("the model already has LoRA parameters; apply_lora once, on the plain model")
    targets = lora_targets(model, setup)  # validate everything before mutating the model
    keep = _trainable_names(model, setup, targets)
    model = inject_adapter_in_model(build_lora_config(setup), model, adapter_name=setup.adapter_name)
    for name, p in model.named_parameters():
        p.requires_grad_(is_lora_name(name) or plain_key(name) in keep)
    return model


def lora_state_dict(model: nn.Module) -> dict[str, Tensor]:
    """The adapter tensors only, under the model's own names (load back with strict=False)."""
    return {k: v.detach().clone() for k, v in model.state_dict().items() if is_lora_name(k)}


@torch.no_grad()
def merged_state_dict(model: nn.Module) -> dict[str, Tensor]:
    """A plain state dict with every adapter folded in: W = W_base + Σ_adapters (alpha/rank)·B·A.

    Keys are those of the model before `apply_lora`; the LoRA model itself is left unchanged.
    """
    merged: dict[str, Tensor] = {}
    state = model.state_dict()
    out: dict[str, Tensor] = {}
    for mname, module in model.named_modules():
        if not isinstance(module, LoraLayer):
            continue
        if any(module.use_dora.get(a, False) for a in module.lora_A):
            raise NotImplementedError(f"{mname}: DoRA adapters cannot be merged by merged_state_dict")
        base = module.get_base_layer().weight
        weight = base.detach().float().clone()
        if not module.merged:  # peft's merge() already added ΔW into the base weight
            for adapter in module.active_adapters:
                if adapter in module.lora_A:
                    weight += module.get_delta_weight(adapter).float()
        merged[f"{mname}.weight"] = weight.to(base.dtype)
    for key, value in state.items():
        if is_lora_name(key):
            continue
        plain = plain_key(key)
        out[plain] = merged.get(plain, value.detach().clone())
    return out


def merge_lora(model: nn.Module) -> dict[str, Tensor]:
    """The merged export of a LoRA model (see `merged_state_dict`)."""
    return merged_state_dict(model)
