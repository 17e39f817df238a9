"""What differs between LeRobot's pi0.5, pi0 and SmolVLA, as data plus two small seams.

Each `Family` names the policy class, the parameter globs of the visual encoder (θ_v) and its
projector, the LoRA groups (VLM r16/α16, action expert r32/α32, attention + FFN Linear layers)
and the small projections that stay trainable under LoRA. The two seams are the only model
calls CPG makes: `prefix(model, images, img_masks, tokens, masks, state)` runs the prefix once
(KV cache), `denoise(model, prefix, state, x_t, t)` runs the action expert once.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from delock.params import ParamGroups

_PALI = "model.paligemma_with_expert.paligemma.model"
_ATTN_FFN = r"(self_attn\.(q|k|v|o)_proj|mlp\.(gate|up|down)_proj)"


@dataclass(frozen=True)
class Prefix:
    """The prompt-dependent context of a chunk: the prefix pad mask and its KV cache, rows as stacked."""

    pad_masks: Tensor
    cache: Any


@dataclass(frozen=True)
class Family:
    backend: str                          # the --backend name
    policy_path: str                      # "module:Class"
    vision: tuple[str, ...]               # globs of θ_v (the visual encoder)
    projector: tuple[str, ...]            # globs of the vision → VLM projector
    vlm_lora: str                         # regex over module names (peft target_modules, full match)
    expert_lora: str
    projections: tuple[str, ...]          # trainable under LoRA (action in/out, time MLP, state)
    state_in_prefix: bool                 # SmolVLA: state is a prefix token
    state_in_suffix: bool                 # pi0: state enters the expert's input
    state_in_prompt: bool                 # pi0.5: discretized state is part of the prompt text
    prefix: Callable[..., Prefix]
    denoise: Callable[..., Tensor]
    # pi0/pi0.5's samplers take `num_steps`; SmolVLA's ignores it and always runs config.num_steps
    takes_num_steps: bool = True
    # pi0/pi0.5's configs have `dtype` (bfloat16 keeps the vision path fp32) and `gradient_checkpointing`;
    # SmolVLA's config has neither in LeRobot 0.6
    memory_options: bool = True

    @property
    def groups(self) -> ParamGroups:
        """The family's parts as `recipes.prepare` and the parameter table read them."""
        return ParamGroups(vision=self.vision, projector=self.projector, vlm_lora=self.vlm_lora,
                           expert_lora=self.expert_lora, projections=self.projections,
                           parts=(("vision_tower", self.vision), ("projector", self.projector),
                                  ("projections", self.projections),
                                  # PaliGemma's / SmolVLM's language model, Gemma's / SmolVLA's expert
                                  ("vlm", ("*.language_model.*", "*.text_model.*")),
                                  ("action_expert", ("*.gemma_expert.*", "*.lm_expert.*"))))

    def policy_class(self):
        module, name = self.policy_path.split(":")
        return getattr(importlib.import_module(module), name)


# --- pi0 / pi0.5 (PaliGemma + Gemma expert) ------------------------------------------------------

def _pi_prefix(model, images, img_masks, tokens, masks, state) -> Prefix:
    from lerobot.policies.common.vla_utils import make_att_2d_masks, prepare_attention_masks_4d

    embs, pad_masks, att_masks = model.embed_prefix(images, img_masks, tokens, masks)
    att_4d = prepare_attention_masks_4d(make_att_2d_masks(pad_masks, att_masks))
    # The stock sampler selects eager attention for the prefix pass; so do we (same numbers).
    model.paligemma_with_expert.paligemma.model.language_model.config._attn_implementation = "eager"  # noqa: SLF001
    _, cache = model.paligemma_with_expert.forward(attention_mask=att_4d, position_ids=torch.cumsum(pad_masks, 1) - 1,
                                                   past_key_values=None, inputs_embeds=[embs, None], use_cache=True)
    return Prefix(pad_masks, cache)


def _pi05_denoise(model, prefix: Prefix, state, x_t, t) -> Tensor:
    return model.denoise_step(prefix_pad_masks=prefix.pad_masks, past_key_values=prefix.cache, x_t=x_t, timestep=t)


def _pi0_denoise(model, prefix: Prefix, state, x_t, t) -> Tensor:
    return model.denoise_step(state=state, prefix_pad_masks=prefix.pad_masks, past_key_values=prefix.cache,
                              x_t=x_t, timestep=t)


# --- SmolVLA (SmolVLM + expert) --------------------------------------------------------------------

def _smolvla_prefix(model, images, img_masks, tokens, masks, state) -> Prefix:
    from lerobot.policies.smolvla.modeling_smolvla import make_att_2d_masks

    embs, pad_masks, att_masks = model.embed_prefix(images, img_masks, tokens, masks, state=state)
    _, cache = model.vlm_with_expert.forward(attention_mask=make_att_2d_masks(pad_masks, att_masks),
                                             position_ids=torch.cumsum(pad_masks, 1) - 1, past_key_values=None,
                                             inputs_embeds=[embs, None], use_cache=model.config.use_cache)
    return Prefix(pad_masks, cache)


def _smolvla_denoise(model, prefix: Prefix, state, x_t, t) -> Tensor:
    return model.denoise_step(prefix_pad_masks=prefix.pad_masks, past_key_values=prefix.cache, x_t=x_t, timestep=t)


_PI_COMMON = dict(
    vision=(f"{_PALI}.vision_tower.*",),
    projector=(f"{_PALI}.multi_modal_projector.*",),
    vlm_lora=rf"model\.paligemma_with_expert\.paligemma\.model\.language_model\.layers\.\d+\.{_ATTN_FFN}",
    expert_lora=rf"model\.paligemma_with_expert\.gemma_expert\.model\.layers\.\d+\.{_ATTN_FFN}",
    state_in_prefix=False,
    prefix=_pi_prefix,
)

FAMILIES: dict[str, Family] = {f.backend: f for f in (
    Family(backend="lerobot-pi05", policy_path="lerobot.policies.pi05.modeling_pi05:PI05Policy",
           projections=("model.action_in_proj.*", "model.action_out_proj.*", "model.time_mlp_in.*",
                        "model.time_mlp_out.*"),
           state_in_suffix=False, state_in_prompt=True, denoise=_pi05_denoise, **_PI_COMMON),
    Family(backend="lerobot-pi0", policy_path="lerobot.policies.pi0.modeling_pi0:PI0Policy",
           projections=("model.state_proj.*", "model.action_in_proj.*", "model.action_out_proj.*",
                        "model.action_time_mlp_in.*", "model.action_time_mlp_out.*"),
           state_in_suffix=True, state_in_prompt=False, denoise=_pi0_denoise, **_PI_COMMON),
    Family(backend="lerobot-smolvla", policy_path="lerobot.policies.smolvla.modeling_smolvla:SmolVLAPolicy",
           vision=("model.vlm_with_expert.vlm.model.vision_model.*",),
           projector=("model.vlm_with_expert.vlm.model.connector.*",),
           vlm_lora=rf"model\.vlm_with_expert\.vlm\.model\.text_model\.layers\.\d+\.{_ATTN_FFN}",
           expert_lora=rf"model\.vlm_with_expert\.lm_expert\.layers\.\d+\.{_ATTN_FFN}",
           projections=("model.state_proj.*", "model.action_in_proj.*", "model.action_out_proj.*",
                        "model.action_time_mlp_in.*", "model.action_time_mlp_out.*"),
           state_in_prefix=True, state_in_suffix=False, state_in_prompt=False,
           prefix=_smolvla_prefix, denoise=_smolvla_denoise, takes_num_steps=False,
           memory_options=False),
)}


def get_family(backend: str) -> Family:
    if backend not in FAMILIES:
        raise ValueError(f"unknown LeRobot backend {backend!r}; choose from {sorted(FAMILIES)}")
    return FAMILIES[backend]


def family_of(policy) -> Family:
    """The family of a LeRobot policy instance: by its config type (pi05, pi0, smolvla), else by the
    stock class it subclasses (a plugin type such as delock_pi05 is a PI05Policy)."""
    name = f"lerobot-{policy.config.type}"
    if name in FAMILIES:
        return FAMILIES[name]
    bases = {f"{c.__module__}:{c.__name__}" for c in type(policy).__mro__}
    for family in FAMILIES.values():
        if family.policy_path in bases:
            return family
    raise ValueError(f"policy type {policy.config.type!r} is not a flow VLA delock supports; "
                     f"choose from {sorted(FAMILIES)}")
