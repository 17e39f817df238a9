"""`delock_pi05`: LeRobot's pi0.5 config plus DeLock's sampling-time and training-time knobs.

    --policy.guidance_scale   w of CPG, v = v(o,τ⁻,t) + w·(v(o,τ⁺,t) − v(o,τ⁻,t)); 1 = stock pi0.5
    --policy.negative_prompt  τ⁻ (the prompt the policy was post-trained on)
    --policy.tokenizer_name   the tokenizer of both prompts (pi0.5's PaliGemma one by default)
    --policy.vision_anchor_lambda   λ of λ·‖θ_v − θ_v_pre‖² on the vision tower while training (0 = off)

LeRobot configs are mutable dataclasses parsed by draccus, so the values are checked in
`__post_init__` (bad input fails when the config is built, before any model loads).
"""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig
from lerobot.policies.pi05.configuration_pi05 import PI05Config

from delock.guidance import GuidanceConfig


@PreTrainedConfig.register_subclass("delock_pi05")
@dataclass
class DelockPI05Config(PI05Config):
    guidance_scale: float = 1.0
    negative_prompt: str | None = None
    tokenizer_name: str = "google/paligemma-3b-pt-224"
    vision_anchor_lambda: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.guidance_scale != 1.0 and not self.negative_prompt:
            raise ValueError(f"guidance_scale={self.guidance_scale} needs --policy.negative_prompt "
                             "(τ⁻: the prompt the policy was post-trained on)")
        if self.vision_anchor_lambda < 0:
            raise ValueError(f"vision_anchor_lambda must be >= 0, got {self.vision_anchor_lambda}")
        self.guidance()  # GuidanceConfig's own checks (w >= 0, …)

    def guidance(self) -> GuidanceConfig:
        negatives = (self.negative_prompt,) if self.negative_prompt else ()
        return GuidanceConfig(scale=self.guidance_scale, negative_prompts=negatives)
