"""Each method = (training setup, inference setup), as data.

| recipe               | vision encoder        | prefix / action expert | inference         |
|----------------------|-----------------------|------------------------|-------------------|
| sft                  | full fine-tune        | full fine-tune         | plain             |
| no_vis_anchor        | trainable, no penalty | LoRA r16 / r32         | CPG               |
| frozen_vis           | frozen                | LoRA                   | CPG               |
| delock_no_cpg        | trainable + anchor    | LoRA                   | plain             |
| delock               | trainable + anchor    | LoRA                   | CPG, τ⁻ = trained |
| retain               | full FT, then θ = α·θ_ft + (1−α)·θ_pre (α on validation seeds) | same | plain |
| generalist_reference | full FT on broad data covering every prompt of the task's scene | same | plain |
| spatial_forcing      | full FT + alignment of a middle prefix layer's image tokens to a frozen spatial teacher | same | plain |

`prepare(recipe, model, groups)` sets requires_grad (and injects LoRA) on a model of any backend,
whose `ParamGroups` name its parts, and returns the anchor when the recipe has one; the trainer
does the rest.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn

from delock.anchor import DriftAnchor
from delock.lora import apply_lora, paper_lora_setup
from delock.params import ParamGroups, check_patterns, name_matcher, plain_key


@dataclass(frozen=True)
class Recipe:
    name: str
    description: str
    vision: Literal["train", "frozen", "anchored"]
    adapter: Literal["full", "lora"]
    cpg: bool
    merge_alphas: tuple[float, ...] = ()     # RETAIN: α candidates, chosen on validation seeds
    broad_data: bool = False                 # generalist reference: curated data for all prompts
    spatial_forcing: bool = False

    def __post_init__(self) -> None:
        if self.vision not in ("train", "frozen", "anchored"):
            raise ValueError(f"vision must be train, frozen or anchored, got {self.vision!r}")
        if self.adapter not in ("full", "lora"):
            raise ValueError(f"adapter must be full or lora, got {self.adapter!r}")
        if any(not 0.0 <= a <= 1.0 for a in self.merge_alphas):
            raise ValueError(f"merge alphas must lie in [0, 1], got {self.merge_alphas}")

    @property
    def training(self) -> str:
        """What post-training does, inference aside. Recipes with the same value train the same
        model from the same seed and data (delock and delock_no_cpg; sft and retain), so a
        benchmark run trains it once and evaluates it once per recipe."""
        return "-".join((f"vision_{self.vision}", self.adapter, *(["broad"] if self.broad_data else []),
                         *(["sf"] if self.spatial_forcing else [])))


RECIPES: dict[str, Recipe] = {r.name: r for r in (
    Recipe("sft", "plain supervised fine-tuning of every weight", vision="train", adapter="full", cpg=False),
    Recipe("no_vis_anchor", "DeLock w/o vision anchor: LoRA, vision trainable without penalty (OpenPI's LoRA recipe), CPG",
           vision="train", adapter="lora", cpg=True),
    Recipe("frozen_vis", "DeLock w/ frozen vision encoder: LoRA, vision frozen, CPG",
           vision="frozen", adapter="lora", cpg=True),
    Recipe("delock_no_cpg", "DeLock w/o CPG: LoRA, anchored vision, plain sampling",
           vision="anchored", adapter="lora", cpg=False),
    Recipe("delock", "DeLock: LoRA, anchored vision (λ‖θ_v − θ_v_pre‖²), CPG with τ⁻ = trained prompt",
           vision="anchored", adapter="lora", cpg=True),
    # α's grid: as many candidates as the CPG recipes' w (the same validation budget), reaching 0.1 and
    # 0.9 because the v6 benchmark picked its old edge, 0.25, on every task (docs/results.md).
    Recipe("retain", "RETAIN: full fine-tune, then weight interpolation with the pre-trained model",
           vision="train", adapter="full", cpg=False, merge_alphas=(0.1, 0.25, 0.5, 0.75, 0.9)),
    Recipe("generalist_reference", "large-data reference: full fine-tune on broad data covering every prompt of the scene",
           vision="train", adapter="full", cpg=False, broad_data=True),
    Recipe("spatial_forcing", "Spatial Forcing: full fine-tune + alignment of middle prefix image tokens to a spatial teacher",
           vision="train", adapter="full", cpg=False, spatial_forcing=True),
)}


def get_recipe(name: str) -> Recipe:
    if name not in RECIPES:
        raise ValueError(f"unknown recipe {name!r}; choose from {sorted(RECIPES)}")
    return RECIPES[name]


def prepare(recipe: Recipe, model: nn.Module, groups: ParamGroups, anchor_projector: bool = False
            ) -> tuple[nn.Module, DriftAnchor | None]:
    """Set `model` up in place as the recipe says (any backend: its `ParamGroups` name the parts);
    returns it (LoRA-injected for LoRA recipes) and its vision anchor (or None).

    LoRA: the VLM's and the action expert's attention + FFN layers get r16/α16 and r32/α32
    adapters, base weights frozen; the projections stay trainable, the visual encoder too unless
    the recipe freezes it. Full fine-tune: every weight trains, the visual encoder frozen for
    frozen_vis. Under LoRA every trained parameter is fp32 whatever the model's dtype (in bf16 an
    AdamW update of lr 2.5e-5 on a weight of ~1e-2 rounds away; a fp32 model is unchanged); a full
    fine-tune trains the weights in the model's dtype, as lerobot-train does.
    """
    vision = groups.anchored(anchor_projector)
    check_patterns(model, vision, "vision")
    if recipe.adapter == "lora":
        trainable = groups.projections + (vision if recipe.vision != "frozen" else ())
        model = apply_lora(model, paper_lora_setup(groups.vlm_lora, groups.expert_lora, trainable=trainable))
        upcast_trainable(model)
    else:
        frozen = name_matcher(vision)
        for name, p in model.named_parameters():
            p.requires_grad_(not (recipe.vision == "frozen" and frozen(plain_key(name))))
    anchor = DriftAnchor(model, include=list(vision)) if recipe.vision == "anchored" else None
    model.train()
    return model, anchor


def upcast_trainable(model: nn.Module) -> int:
    """Cast every trainable floating-point parameter to fp32 in place; returns how many were cast."""
    cast = 0
    for p in model.parameters():
        if p.requires_grad and p.is_floating_point() and p.dtype != torch.float32:
            p.data = p.data.float()
            cast += 1
    return cast
