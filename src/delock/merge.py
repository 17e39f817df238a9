"""RETAIN / WiSE-FT weight interpolation on state dicts: θ = α·θ_ft + (1 − α)·θ_pre.

Pure functions. α = 1 is the fine-tuned model, α = 0 the pre-trained one. `group_alphas`
gives per-group coefficients (RETAIN's vision / language / action-expert split) as an ordered
{pattern: α} mapping; the first matching pattern wins, other keys use `alpha`.

LoRA-exact: when `finetuned` is a LoRA state dict (`<m>.base_layer.weight`, `<m>.lora_A.<ad>.weight`,
`<m>.lora_B.<ad>.weight`) and `pretrained` the plain one (`<m>.weight`), the effective weight
W0 + s·B·A becomes W0 + α·s·B·A by scaling lora_B alone. Scaling both factors, as RETAIN's
openpi code does for every leaf, gives α²·ΔW. The base weight is interpolated like any other
key (a frozen base equals θ_pre, so it comes back unchanged). The result keeps the keys of
`finetuned`.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping

import torch
from torch import Tensor

from delock.params import name_matcher, plain_key, preview_names

# <module>.<factor>.<adapter>[.weight|.bias]; embedding factors are bare ParameterDict entries.
_LORA_KEY = re.compile(r"^(?P<module>.+)\.(?P<factor>lora_(?:embedding_)?[AB]|lora_magnitude_vector)\.(?P<adapter>[^.]+)(?:\.(?:weight|bias))?$")
def _check_alpha(alpha: float, what: str) -> float:
    if not (isinstance(alpha, (int, float)) and math.isfinite(alpha) and 0.0 <= alpha <= 1.0):
        raise ValueError(f"{what} must lie in [0, 1], got {alpha!r}")
    return float(alpha)


def _alpha_for(name: str, alpha: float, groups: list[tuple[str, object, float]], used: set[str]) -> float:
    for pattern, match, a in groups:
        if match(name):
            used.add(pattern)
            return a
    return alpha


def interpolate_state_dicts(
    finetuned: Mapping[str, Tensor],
    pretrained: Mapping[str, Tensor],
    alpha: float,
    group_alphas: Mapping[str, float] | None = None,
) -> dict[str, Tensor]:
    """α·θ_ft + (1 − α)·θ_pre per key (LoRA-exact, see the module docstring); returns new tensors.

    group_alphas: {glob or "re:regex": α} over the plain (pre-LoRA) names, first match wins;
    a LoRA factor uses the α of the weight it adapts ("<m>.weight"). Non-float tensors (step
    counters, index buffers) are taken from `finetuned`. Floats are mixed in fp32 and stored in
    the fine-tuned dtype.
    """
    alpha = _check_alpha(alpha, "alpha")
    groups = [(p, name_matcher(p), _check_alpha(a, f"group alpha for {p!r}")) for p, a in (group_alphas or {}).items()]

    lora_in_pre = [k for k in pretrained if _LORA_KEY.match(k)]
    if lora_in_pre:
        raise ValueError(f"pretrained must be a plain state dict, but holds LoRA keys: {preview_names(lora_in_pre)}")
    pre = {}
    for k, v in pretrained.items():
        pk = plain_key(k)
        if pk in pre:
            raise ValueError(f"pretrained holds both {pk!r} and a base_layer form of it")
        pre[pk] = v

    lora, plain, seen = {}, {}, set()
    for k in finetuned:
        m = _LORA_KEY.match(k)
        if m:
            if m["factor"] == "lora_magnitude_vector":
                raise NotImplementedError(f"{k}: DoRA magnitudes are not linear in α; merge DoRA adapters first")
            lora[k] = m
        else:
            pk = plain_key(k)
            if pk in seen:
                raise ValueError(f"finetuned holds both {pk!r} and a base_layer form of it")
            plain[k] = pk
            seen.add(pk)
    missing = sorted(seen - set(pre))
    extra = sorted(set(pre) - seen)
    if missing or extra:
        raise ValueError(
            "state dicts hold different keys: "
            f"only in finetuned: [{preview_names(missing)}]; only in pretrained: [{preview_names(extra)}]"
        )

    used: set[str] = set()
    out: dict[str, Tensor] = {}
    for k, ft in finetuned.items():
        if k in lora:
            m = lora[k]
            a = _alpha_for(f"{m['module']}.weight", alpha, groups, used)
            # ΔW is linear in B (and in B's bias): scaling B alone scales ΔW by α, not α².
            out[k] = ft.detach().clone() if m["factor"].endswith("A") else (ft.detach().float() * a).to(ft.dtype)
            continue
        pk = plain[k]
        base = pre[pk]
        if base.shape != ft.shape:
            raise ValueError(f"shape mismatch at {k!r}: finetuned {tuple(ft.shape)}, pretrained {tuple(base.shape)}")
        a = _alpha_for(pk, alpha, groups, used)
        if not ft.is_floating_point():
            out[k] = ft.detach().clone()
            continue
        # torch.lerp is exact at the ends (α = 0 → θ_pre, α = 1 → θ_ft) and where θ_ft == θ_pre.
        out[k] = torch.lerp(base.detach().to(device=ft.device, dtype=torch.float32), ft.detach().float(), a).to(ft.dtype)
    unused = [p for p, _, _ in groups if p not in used]
    if unused:
        raise ValueError(f"group_alphas patterns match no key: {unused}; keys: {preview_names(list(pre))}")
    return out
