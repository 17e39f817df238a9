"""Load and save a LeRobot policy: its config, weights and processors as lerobot-train loads them,
and the merged export of a post-trained run (written as LeRobot writes a checkpoint)."""

from __future__ import annotations

from pathlib import Path

import torch

from delock.lora import merged_state_dict


def resolve_dtype(family, dtype: str) -> str:
    """'auto' → bfloat16 where the family's config has a dtype (pi0 / pi0.5), else float32."""
    return ("bfloat16" if family.memory_options else "float32") if dtype == "auto" else dtype


def resolve_checkpointing(family, checkpointing: str) -> bool:
    """'auto' → on where the family's config has the option (pi0 / pi0.5)."""
    return family.memory_options if checkpointing == "auto" else checkpointing == "on"


def resolve_device(device: str) -> torch.device:
    """This process's device: 'cpu', or 'cuda' = the GPU accelerate gives this process. CUDA
    asked for and not usable is an error, never a silent CPU run."""
    from delock.train import process_device

    if device not in ("cpu", "cuda"):
        raise ValueError(f"device must be 'cuda' or 'cpu', got {device!r}")
    if device == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(f"--device cuda: CUDA is not usable here (torch {torch.__version__}, built for CUDA "
                           f"{torch.version.cuda}; torch.cuda.is_available() is False: no GPU, or a driver older "
                           "than the build needs). Pass --device cpu to train on the CPU.")
    return process_device(cpu=device == "cpu")


def load_config(backend: str, policy_path: str):
    """The checkpoint's policy config (no weights)."""
    from delock.backends.lerobot import require_lerobot
    from delock.backends.lerobot.families import get_family

    require_lerobot()
    return get_family(backend).policy_class().config_class.from_pretrained(policy_path)


def load_policy(backend: str, policy_path: str, device: str | torch.device | None = None, config=None):
    """The checkpoint's policy on `device` (None: cuda when available), with `config` in place of
    the checkpoint's own when given (features matched to a dataset, dtype, checkpointing)."""
    from delock.backends.lerobot.families import get_family

    family = get_family(backend)
    config = config if config is not None else load_config(backend, policy_path)
    config.device = str(device) if device is not None else ("cuda" if torch.cuda.is_available() else "cpu")
    return family.policy_class().from_pretrained(policy_path, config=config), family


def load_processors(policy, policy_path: str, dataset_stats: dict | None = None, tokenizer: str | None = None,
                    rename_map: dict[str, str] | None = None):
    """The checkpoint's pre/post-processors as lerobot-train loads them: the normaliser and
    unnormaliser get the dataset's stats (renamed as the data are) *and* the policy's features and
    norm map (a published preprocessor may list no features: with stats alone nothing would be
    normalised), the rename step the map; a local tokenizer replaces the hub one when given."""
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.processor import rename_stats

    config = policy.config
    norm = {"features": {**config.input_features, **config.output_features}, "norm_map": config.normalization_mapping}
    unnorm = {"features": dict(config.output_features), "norm_map": config.normalization_mapping}
    if dataset_stats is not None:
        stats = rename_stats(dataset_stats, rename_map or {})
        norm["stats"] = unnorm["stats"] = stats
    pre_over: dict = {"device_processor": {"device": str(config.device)}, "normalizer_processor": norm,
                      "rename_observations_processor": {"rename_map": dict(rename_map or {})}}
    if tokenizer is not None:
        from transformers import AutoTokenizer

        pre_over["tokenizer_processor"] = {"tokenizer": AutoTokenizer.from_pretrained(tokenizer)}
    return make_pre_post_processors(config, pretrained_path=policy_path, preprocessor_overrides=pre_over,
                                    postprocessor_overrides={"unnormalizer_processor": unnorm})


def export_merged(policy, out: Path, preprocessor, postprocessor, tokenizer: str | None = None) -> Path:
    """The policy with its LoRA folded in, written as LeRobot writes a checkpoint (plus the local
    tokenizer the run used: the saved preprocessor names no tokenizer when one was passed in)."""
    from safetensors.torch import save_file

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    policy.config.save_pretrained(out)
    state = {k: v.contiguous() for k, v in merged_state_dict(policy).items()}
    save_file(state, str(out / "model.safetensors"))
    preprocessor.save_pretrained(out)
    postprocessor.save_pretrained(out)
    if tokenizer is not None:
        from transformers import AutoTokenizer

        AutoTokenizer.from_pretrained(tokenizer).save_pretrained(out / "tokenizer")
    return out
