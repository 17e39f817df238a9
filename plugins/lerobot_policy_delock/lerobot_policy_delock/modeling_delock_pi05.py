"""`DelockPI05Policy`: LeRobot's PI05Policy with CPG at sampling time and the vision anchor in
its training loss.

Training (`vision_anchor_lambda` = λ > 0): the loss is pi0.5's flow loss + λ·Σ‖θ_v − θ_v_pre‖²
over the vision tower (delock's `DriftAnchor`). θ_v_pre is snapshotted when the optimizer's
parameters are asked for (`get_optim_params`, after lerobot-train loaded the checkpoint, before
the first step) or at the first training forward, whichever comes first; the anchored
parameters get weight decay 0. A resumed run snapshots the weights it resumes from.

Sampling: `predict_action_chunk` (and so `select_action`, which `lerobot-eval` calls) tokenizes
τ⁻ exactly as the preprocessor tokenized τ⁺ — LeRobot's own pi0.5 prompt step on the batch's
normalised state, then its tokenizer step — and runs delock's guided sampler inside pi0.5's Euler
loop (`delock.backends.lerobot.cpg`). With w = 1, no negative prompt, or τ⁺ = τ⁻ on every row,
it is the stock call.
"""

from __future__ import annotations

import functools

import torch
from torch import Tensor

from lerobot.policies.pi05.modeling_pi05 import PI05Policy

from delock.anchor import DriftAnchor
from delock.backends.lerobot.cpg import MASK, TOKENS, cpg_sampling
from delock.backends.lerobot.families import get_family
from lerobot_policy_delock.configuration_delock_pi05 import DelockPI05Config


class DelockPI05Policy(PI05Policy):
    config_class = DelockPI05Config
    name = "delock_pi05"

    @functools.cached_property
    def _tokenizer_step(self):
        from lerobot.processor import TokenizerProcessorStep

        # the same settings as pi0.5's preprocessor tokenizer step (processor_delock_pi05)
        return TokenizerProcessorStep(tokenizer_name=self.config.tokenizer_name,
                                      max_length=self.config.tokenizer_max_length,
                                      padding_side="right", padding="max_length")

    def negative_tokens(self, batch: dict[str, Tensor]) -> list[tuple[Tensor, Tensor]]:
        """τ⁻'s (tokens, mask) for every row of a preprocessed batch: pi0.5 writes the discretised
        state into the prompt, so τ⁻ gets the same state string as τ⁺."""
        from lerobot.policies.pi05.processor_pi05 import Pi05PrepareStateTokenizerProcessorStep
        from lerobot.processor.converters import create_transition
        from lerobot.lerobot_types import TransitionKey
        from lerobot.utils.constants import OBS_STATE

        if OBS_STATE not in batch:
            raise ValueError("the batch has no observation.state (pi0.5 formats it into the prompt)")
        state = batch[OBS_STATE]
        t = create_transition(observation={OBS_STATE: state},
                              complementary_data={"task": [self.config.negative_prompt] * state.shape[0]})
        t = Pi05PrepareStateTokenizerProcessorStep(max_state_dim=self.config.max_state_dim)(t)
        obs = self._tokenizer_step(t)[TransitionKey.OBSERVATION]
        return [(obs[TOKENS].to(state.device), obs[MASK].to(state.device))]

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        guidance = self.config.guidance()
        if guidance.never_active:
            return super().predict_action_chunk(batch, **kwargs)
        negatives = self.negative_tokens(batch)
        tokens, mask = negatives[0]
        if torch.equal(tokens, batch[TOKENS]) and torch.equal(mask, batch[MASK].bool()):
            # τ⁺ = τ⁻ on every row (in distribution): CPG is exactly plain sampling, skip it
            return super().predict_action_chunk(batch, **kwargs)
        with cpg_sampling(self, guidance, negatives):
            return super().predict_action_chunk(batch, **kwargs)

    # --- training: the vision anchor ------------------------------------------------------------

    def vision_anchor(self) -> DriftAnchor | None:
        """The anchor of the vision tower (None when λ = 0); the first call snapshots θ_v_pre."""
        if self.config.vision_anchor_lambda == 0:
            return None
        if "_delock_anchor" not in self.__dict__:  # a plain attribute: not a submodule, not in the state dict
            self.__dict__["_delock_anchor"] = DriftAnchor(self, include=list(get_family("lerobot-pi05").vision))
        return self.__dict__["_delock_anchor"]

    def get_optim_params(self):
        anchor = self.vision_anchor()
        if anchor is None:
            return super().get_optim_params()
        anchored = {id(p) for p in anchor.params}
        # weight decay would pull θ_v toward 0, away from θ_v_pre; the rest keeps the optimizer's decay
        return [{"params": [p for p in self.parameters() if id(p) in anchored], "weight_decay": 0.0},
                {"params": [p for p in self.parameters() if id(p) not in anchored]}]

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        loss, info = super().forward(batch, reduction=reduction)
        anchor = self.vision_anchor() if self.training else None
        if anchor is not None:
            penalty = anchor.penalty()
            loss = loss + self.config.vision_anchor_lambda * penalty  # broadcasts over per-sample losses too
            info["vision_anchor_penalty"] = float(penalty.detach())
        return loss, info
