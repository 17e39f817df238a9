"""Tiny, offline LeRobot pi0.5 / pi0 / SmolVLA models and a local tokenizer, for tests and the CPU benchmark.

LeRobot hard-codes the model sizes: `get_gemma_config` knows only gemma_300m / gemma_2b, the
PaliGemma vision tower is SigLIP-So400m, every vocabulary table has 257 152 rows, and the
attention code reshapes to exactly 8 heads. `tiny_lerobot()` swaps those three builders inside
LeRobot's pi0/pi0.5 modules for the duration of a `with` block, so `PI05Policy(config)` and
`PI05Policy.from_pretrained(path)` build a ~0.2 M-parameter model with the stock classes and
code paths. These workarounds live here and nowhere else: real use never enters this module.

Keep the block open while a tiny model is built or loaded (construction reads the patched
builders); running an already built model needs nothing.

SmolVLA needs no patching: it reads its VLM's config and processor (`AutoConfig` /
`AutoProcessor.from_pretrained(vlm_model_name)`) and builds the VLM from the config when
`load_vlm_weights=False`. `tiny_smolvlm_dir()` writes a tiny `SmolVLMConfig` and `SmolVLMProcessor`
(with the local tokenizer) to a temporary directory, and the tiny SmolVLA config names that
directory as its `vlm_model_name`, so the stock classes and processors run offline.
"""

from __future__ import annotations

import atexit
import contextlib
import functools
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

TINY_WIDTH = 64          # Gemma width of the VLM and the expert (8 heads × head_dim 8)
TINY_DEPTH = 2
TINY_VOCAB = 512
TINY_IMAGE = 28          # SigLIP patch 14 → 2×2 = 4 image tokens per camera

_WORDS = ["[PAD]", "[UNK]", "Task", "State", "Action", ":", ";", ",", "."]
# SmolVLA's model reads these ids from its VLM's tokenizer (image start/end tokens)
_SMOLVLM_SPECIAL = {"fake_image_token": "<fake_token_around_image>", "global_image_token": "<global-img>",
                    "image_token": "<image>", "end_of_utterance_token": "<end_of_utterance>"}


@contextlib.contextmanager
def tiny_lerobot() -> Iterator[None]:
    """Patch LeRobot's pi0/pi0.5 builders to tiny sizes inside the block (8 heads stay: LeRobot needs them),
    and give their processor factories the local tokenizer instead of the hub's PaliGemma one."""
    from lerobot.policies import pi_gemma
    from lerobot.policies.pi0 import modeling_pi0, processor_pi0
    from lerobot.policies.pi05 import modeling_pi05, processor_pi05
    from lerobot.processor import TokenizerProcessorStep

    tokenizer = tiny_tokenizer()

    def tokenizer_step(**kwargs):
        return TokenizerProcessorStep(**{**kwargs, "tokenizer": tokenizer})

    def gemma_config(variant: str):
        if variant not in ("gemma_300m", "gemma_2b"):
            raise ValueError(f"Unknown variant: {variant}")
        return modeling_pi05.GemmaConfig(width=TINY_WIDTH, depth=TINY_DEPTH, mlp_dim=2 * TINY_WIDTH,
                                         num_heads=8, num_kv_heads=1, head_dim=TINY_WIDTH // 8)

    def paligemma(config):
        vision = config.vision_config
        vision.hidden_size, vision.num_hidden_layers, vision.num_attention_heads = 32, 1, 2
        vision.intermediate_size = 64
        vision.projection_dim = config.text_config.hidden_size
        config.text_config.vocab_size = TINY_VOCAB
        config._vocab_size = TINY_VOCAB  # noqa: SLF001
        return pi_gemma.PaliGemmaForConditionalGenerationWithPiGemma(config=config)

    def expert(config):
        config.vocab_size = TINY_VOCAB
        return pi_gemma.PiGemmaForCausalLM(config=config)

    patched = [(m, name, new) for m in (modeling_pi05, modeling_pi0)
               for name, new in (("get_gemma_config", gemma_config),
                                 ("PaliGemmaForConditionalGenerationWithPiGemma", paligemma),
                                 ("PiGemmaForCausalLM", expert))]
    patched += [(m, "TokenizerProcessorStep", tokenizer_step) for m in (processor_pi05, processor_pi0)]
    saved = [(m, name, getattr(m, name)) for m, name, _ in patched]
    try:
        for m, name, new in patched:
            setattr(m, name, new)
        yield
    finally:
        for m, name, old in saved:
            setattr(m, name, old)


def tiny_features(state_dim: int = 3, action_dim: int = 3, cameras: tuple[str, ...] = ("front", "wrist"),
                  image_size: int = 64) -> tuple[dict, dict]:
    """LeRobot input/output features of the embedded suite (two RGB cameras, 3-d state and action)."""
    from lerobot.configs.types import FeatureType, PolicyFeature

    inputs = {f"observation.images.{c}": PolicyFeature(type=FeatureType.VISUAL, shape=(3, image_size, image_size))
              for c in cameras}
    inputs["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(state_dim,))
    outputs = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))}
    return inputs, outputs


def base_features(backend: str) -> tuple[dict, dict]:
    """The input/output features a published base checkpoint declares (`features.BASE_CHECKPOINTS`:
    pi05_base's three OpenPI cameras at 224², 32-d state and action)."""
    from lerobot.configs.types import FeatureType, PolicyFeature

    from delock.backends.lerobot.features import BASE_CHECKPOINTS

    base = BASE_CHECKPOINTS[backend]
    inputs = {c: PolicyFeature(type=FeatureType.VISUAL, shape=(3, 224, 224)) for c in base.cameras}
    inputs["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(base.state_dim,))
    return inputs, {"action": PolicyFeature(type=FeatureType.ACTION, shape=(base.action_dim,))}


def tiny_config(kind: str = "pi05", chunk_size: int = 10, plugin: dict | None = None, base: bool = False,
                dtype: str = "float32", **features):
    """A PI05Config / PI0Config / DelockPI05Config for the tiny model (CPU, short prompts, small
    padded dims); `plugin` holds the delock_pi05 fields (guidance_scale, negative_prompt, tokenizer_name).
    `base`: the features and padded sizes of the published base checkpoint (pi0 / pi0.5), in place
    of the embedded suite's."""
    if plugin and kind != "delock_pi05":
        raise ValueError("plugin fields apply to kind 'delock_pi05' only")
    plugin = plugin or {}
    inputs, outputs = base_features(f"lerobot-{kind}") if base else tiny_features(**features)
    padded = 32 if base else 8
    common = dict(chunk_size=chunk_size, n_action_steps=chunk_size, max_state_dim=padded, max_action_dim=padded,
                  image_resolution=(TINY_IMAGE, TINY_IMAGE), tokenizer_max_length=48, dtype=dtype,
                  device="cpu", input_features=inputs, output_features=outputs)
    if kind == "pi05":
        from lerobot.policies.pi05.configuration_pi05 import PI05Config

        return PI05Config(**common)
    if kind == "pi0":
        from lerobot.policies.pi0.configuration_pi0 import PI0Config

        return PI0Config(**common)
    if kind == "delock_pi05":  # the plugin's type (plugins/lerobot_policy_delock), same tiny pi0.5
        from lerobot_policy_delock import DelockPI05Config

        return DelockPI05Config(**common, **plugin)
    if kind == "smolvla":  # the VLM comes from the saved tiny config/processor, built without weights
        from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

        del common["image_resolution"], common["dtype"]
        return SmolVLAConfig(**common, vlm_model_name=str(tiny_smolvlm_dir()), load_vlm_weights=False,
                             resize_imgs_with_padding=(TINY_IMAGE, TINY_IMAGE), num_vlm_layers=TINY_DEPTH)
    raise ValueError(f"tiny models exist for 'pi05', 'pi0', 'smolvla' and 'delock_pi05', not {kind!r}")


def tiny_policy(kind: str = "pi05", seed: int = 0, **kwargs):
    """A freshly initialised tiny PI05Policy / PI0Policy / SmolVLAPolicy (stock classes)."""
    import torch

    from delock.backends.lerobot.families import get_family

    torch.manual_seed(seed)
    family = get_family(f"lerobot-{kind}")
    with tiny_lerobot():
        return family.policy_class()(tiny_config(kind, **kwargs)).eval()


def tiny_tokenizer(extra_words: tuple[str, ...] = (), special: dict[str, str] | None = None):
    """A word-level fast tokenizer (ids < TINY_VOCAB) built offline: the prompt scaffolding of pi0.5,
    the 256 state bins, the embedded suite's vocabulary; anything else maps to [UNK]. `special`
    names extra special tokens (attribute name → token), e.g. SmolVLM's image tokens."""
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    from delock.suites.spec import TASKS

    suite = sorted({w for t in TASKS.values() for p in t.prompts for w in p.lower().split()})
    special = special or {}
    words = list(dict.fromkeys(_WORDS + list(special.values()) + [str(i) for i in range(256)] + suite
                               + list(extra_words)))
    if len(words) > TINY_VOCAB:
        raise ValueError(f"{len(words)} words do not fit the tiny vocabulary of {TINY_VOCAB}")
    tok = Tokenizer(models.WordLevel({w: i for i, w in enumerate(words)}, unk_token="[UNK]"))
    tok.pre_tokenizer = pre_tokenizers.Sequence([pre_tokenizers.WhitespaceSplit(), pre_tokenizers.Punctuation()])
    return PreTrainedTokenizerFast(tokenizer_object=tok, unk_token="[UNK]", pad_token="[PAD]",
                                   **({"extra_special_tokens": special} if special else {}))


@functools.cache
def tiny_smolvlm_dir() -> Path:
    """A temporary directory (removed at exit) holding a tiny SmolVLM config and processor, for
    SmolVLA's `vlm_model_name`: a 1-layer 32-wide vision tower on 28² images (patch 14 → 4 image
    tokens; `scale_factor=1`, no pixel shuffle), a 2-layer 64-wide Llama text model (8 heads of 8,
    1 KV head) with the tiny vocabulary, and the local tokenizer with SmolVLM's image tokens."""
    from transformers import SmolVLMConfig, SmolVLMImageProcessor, SmolVLMProcessor, SmolVLMVideoProcessor

    out = Path(tempfile.mkdtemp(prefix="delock-tiny-smolvlm-"))
    atexit.register(shutil.rmtree, out, ignore_errors=True)
    tokenizer = tiny_tokenizer(special=_SMOLVLM_SPECIAL)
    config = SmolVLMConfig(
        vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                           image_size=TINY_IMAGE, patch_size=14),
        text_config=dict(model_type="llama", hidden_size=TINY_WIDTH, intermediate_size=2 * TINY_WIDTH,
                         num_hidden_layers=TINY_DEPTH, num_attention_heads=8, num_key_value_heads=1,
                         head_dim=TINY_WIDTH // 8, vocab_size=TINY_VOCAB),
        scale_factor=1, image_token_id=tokenizer.convert_tokens_to_ids(_SMOLVLM_SPECIAL["image_token"]))
    config.save_pretrained(out)
    images = SmolVLMImageProcessor(size={"longest_edge": TINY_IMAGE}, max_image_size={"longest_edge": TINY_IMAGE},
                                   do_image_splitting=False)
    SmolVLMProcessor(image_processor=images, tokenizer=tokenizer, video_processor=SmolVLMVideoProcessor(),
                     image_seq_len=4).save_pretrained(out)
    return out


def tiny_processors(policy, dataset_stats: dict | None = None):
    """The stock pre/post-processor pipelines of the policy's type, with the local tokenizer."""
    from lerobot.policies.factory import make_pre_post_processors

    with tiny_lerobot():
        return make_pre_post_processors(policy.config, dataset_stats=dataset_stats)


def save_tiny_checkpoint(out: str | Path, kind: str = "pi05", seed: int = 0, dataset_stats: dict | None = None,
                         base: bool = False, **kwargs) -> Path:
    """Write a tiny policy as `lerobot-train` writes one (config.json, model.safetensors, processor
    JSON) plus the local tokenizer in tokenizer/, as a `--policy-path` for the CLI. Load it back
    inside `tiny_lerobot()`, with `--tokenizer <out>/tokenizer`.

    `base=True` writes what a published base checkpoint carries (pi05_base, pi0_base): its camera
    names, 32-d state and action, fp32 weights, and its processor JSON's quirk: the normaliser and
    unnormaliser list no features (`"features": {}`), so stats alone normalise nothing."""
    import json

    out = Path(out)
    policy = tiny_policy(kind, seed=seed, base=base, **kwargs)
    policy.save_pretrained(out)
    pre, post = tiny_processors(policy, dataset_stats)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    if base:
        for path in out.glob("policy_*processor.json"):
            pipeline = json.loads(path.read_text())
            for step in pipeline["steps"]:
                if step.get("registry_name") in ("normalizer_processor", "unnormalizer_processor"):
                    step["config"]["features"] = {}
            path.write_text(json.dumps(pipeline, indent=2))
    tiny_tokenizer().save_pretrained(out / "tokenizer")
    return out


def raw_batch(rows: int, seed: int = 0, prompt: str = "pick up the red block",
              cameras: tuple[str, ...] = ("front", "wrist")) -> dict:
    """A raw LeRobot observation batch as a dataset/env gives it: float images in [0, 1], a 3-d state
    in [-1, 1], one task string per row."""
    import torch

    g = torch.Generator().manual_seed(seed)
    batch = {f"observation.images.{c}": torch.rand(rows, 3, 64, 64, generator=g) for c in cameras}
    batch["observation.state"] = torch.rand(rows, 3, generator=g) * 2 - 1
    batch["task"] = [prompt] * rows
    return batch
