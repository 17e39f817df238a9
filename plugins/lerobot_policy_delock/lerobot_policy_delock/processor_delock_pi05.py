"""Pre/post-processors of `delock_pi05`: pi0.5's own pipelines, with the prompt tokenizer named by
`config.tokenizer_name` (the one the policy also tokenizes τ⁻ with), so both prompts use one
tokenizer and the saved pipeline names it. (pi0.5's factory builds its own tokenizer step first, so
its default tokenizer must be loadable too; checkpoints reload from the saved pipeline alone.)"""

from __future__ import annotations

from lerobot.policies.pi05.processor_pi05 import make_pi05_pre_post_processors
from lerobot.processor import TokenizerProcessorStep

from lerobot_policy_delock.configuration_delock_pi05 import DelockPI05Config


def make_delock_pi05_pre_post_processors(config: DelockPI05Config, dataset_stats=None):
    pre, post = make_pi05_pre_post_processors(config, dataset_stats=dataset_stats)
    tokenizers = [i for i, s in enumerate(pre.steps) if isinstance(s, TokenizerProcessorStep)]
    if len(tokenizers) != 1:
        raise RuntimeError(f"expected one tokenizer step in pi0.5's preprocessor, found {len(tokenizers)}")
    old = pre.steps[tokenizers[0]]
    pre.steps[tokenizers[0]] = TokenizerProcessorStep(tokenizer_name=config.tokenizer_name, max_length=old.max_length,
                                                      padding_side=old.padding_side, padding=old.padding)
    return pre, post
