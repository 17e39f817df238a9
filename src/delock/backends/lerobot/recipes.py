"""delock's recipes (delock.recipes) on a LeRobot pi0.5 / pi0 / SmolVLA policy, in place.

LoRA is delock's peft route (`delock.lora.apply_lora`: peft's `inject_adapter_in_model`, so the
policy keeps its LeRobot class and `forward`/`predict_action_chunk`): the VLM's and the action
expert's attention + FFN Linear layers get r16/α16 and r32/α32; the small projections stay fully
trainable; the vision tower is trainable, frozen or anchored as the recipe says. The anchor is
delock's `DriftAnchor` on the vision tower (plus the projector with `anchor_projector`); the
trainer gives anchored parameters weight decay 0.

Under LoRA every trained parameter is fp32 whatever the model's dtype: peft creates adapters in
their base layer's dtype, and in bf16 an AdamW update of lr 2.5e-5 on a weight of ~1e-2 rounds
away (bf16 keeps 8 bits of mantissa). LeRobot's bf16 mode already keeps the vision path fp32;
the adapters and trained projections are cast here, and the loss runs under autocast.
A full fine-tune (`sft`) trains the weights in the model's dtype, as lerobot-train does.
"""

from __future__ import annotations

from collections import OrderedDict

import torch
from torch import nn

from delock.anchor import DriftAnchor, is_lora_name, name_matcher, plain_key, preview_names
from delock.backends.lerobot.families import Family
from delock.lora import apply_lora, paper_lora_setup
from delock.recipes import Recipe


def vision_globs(family: Family, anchor_projector: bool) -> tuple[str, ...]:
    return family.vision + (family.projector if anchor_projector else ())


def check_patterns(model: nn.Module, patterns: tuple[str, ...], what: str) -> None:
    """Every glob must name at least one parameter (a typo must not silently anchor nothing)."""
    names = [plain_key(n) for n, _ in model.named_parameters()]
    for p in patterns:
        if not any(name_matcher(p)(n) for n in names):
            raise ValueError(f"{what} pattern {p!r} matches no parameter of this policy; "
                             f"its parameters: {preview_names(names)}")


def prepare(recipe: Recipe, policy: nn.Module, family: Family, anchor_projector: bool = False
            ) -> tuple[nn.Module, DriftAnchor | None]:
    """Set up `policy` in place as the recipe says; returns it and its anchor (or None)."""
    if recipe.merge_alphas or recipe.broad_data or recipe.spatial_forcing:
        raise ValueError(f"recipe {recipe.name!r} is not available on the LeRobot backends "
                         "(use sft, no_vis_anchor, frozen_vis, delock_no_cpg or delock)")
    vision = vision_globs(family, anchor_projector)
    check_patterns(policy, vision, "vision")
    if recipe.adapter == "lora":
        trainable = family.projections + (vision if recipe.vision != "frozen" else ())
        policy = apply_lora(policy, paper_lora_setup(family.vlm_lora, family.expert_lora, trainable=trainable))
        upcast_trainable(policy)
    else:
        frozen = name_matcher(vision)
        for name, p in policy.named_parameters():
            p.requires_grad_(not (recipe.vision == "frozen" and frozen(name)))
    anchor = DriftAnchor(policy, include=list(vision)) if recipe.vision == "anchored" else None
    policy.train()
    return policy, anchor


def upcast_trainable(policy: nn.Module) -> int:
    """Cast every trainable floating-point parameter to fp32 in place; returns how many were cast."""
    cast = 0
    for p in policy.parameters():
        if p.requires_grad and p.is_floating_point() and p.dtype != torch.float32:
            p.data = p.data.float()
            cast += 1
    return cast


def part_of(name: str, family: Family) -> str:
    """Which part of the policy a parameter belongs to (for the param-group table)."""
    plain = plain_key(name)
    for part, globs in (("vision_tower", family.vision), ("projector", family.projector),
                        ("projections", family.projections)):
        if name_matcher(globs)(plain):
            return part
    if ".language_model." in plain or ".text_model." in plain:  # PaliGemma's / SmolVLM's language model
        return "vlm"
    if ".gemma_expert." in plain or ".lm_expert." in plain:
        return "action_expert"
    return "other"


def param_table(policy: nn.Module, family: Family, anchor: DriftAnchor | None = None) -> tuple[str, dict]:
    """A plain-text table per part (tensors, params, trainable, frozen, anchored, lora) and its counts."""
    anchored = {id(p) for p in anchor.params} if anchor is not None else set()
    rows: OrderedDict[str, list[int]] = OrderedDict(
        (k, [0] * 6) for k in ("vision_tower", "projector", "vlm", "action_expert", "projections", "other"))
    for name, p in policy.named_parameters():
        r = rows[part_of(name, family)]
        n = p.numel()
        r[0] += 1
        r[1] += n
        r[2 if p.requires_grad else 3] += n
        r[4] += n if id(p) in anchored else 0
        r[5] += n if is_lora_name(name) else 0
    counts = {k: dict(zip(("tensors", "params", "trainable", "frozen", "anchored", "lora"), v)) for k, v in rows.items()}
    total = [sum(v[i] for v in rows.values()) for i in range(6)]
    header = ["part", "tensors", "params", "trainable", "frozen", "anchored", "lora"]
    body = [[k] + [f"{x:,}" for x in v] for k, v in rows.items()] + [["total"] + [f"{x:,}" for x in total]]
    widths = [max(len(r[i]) for r in [header] + body) for i in range(len(header))]
    fmt = lambda r: "  ".join([r[0].ljust(widths[0])] + [c.rjust(w) for c, w in zip(r[1:], widths[1:])])  # noqa: E731
    rule = "-" * len(fmt(header))
    return "\n".join([fmt(header), rule, *map(fmt, body[:-1]), rule, fmt(body[-1])]), counts
