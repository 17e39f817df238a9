"""`DelockPI05Policy`: LeRobot's PI05Policy with CPG at sampling time (and the vision anchor in
its training loss when `vision_anchor_lambda` > 0).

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

from delock.backends.lerobot.cpg import MASK, TOKENS, cpg_sampling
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
