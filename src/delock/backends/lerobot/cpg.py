"""Contrastive prompt guidance inside LeRobot's shared Euler loop (`euler_integrate`).

    v = v(o, τ⁻, t) + w·(v(o, τ⁺, t) − v(o, τ⁻, t))          (delock.guidance)

`guided_sample_actions` stands in for a policy's `model.sample_actions` for one call: the
prefix runs once on the stacked [positive (B); negative₁ (B); …] batch, the vision encoder runs
once on the B observations and its output is tiled for the prompt groups (it is
prompt-independent), and each Euler step runs the action expert once on all stacked rows. The
guided closure is what LeRobot's `euler_integrate` receives, so RTC (when enabled) wraps the
CPG velocity, exactly as it wraps the stock one.

`predict_action_chunk(policy, batch, guidance, negatives)` keeps the stock preprocessing of
the policy (image resize/normalise, action unpadding); with w = 1 it *is* the stock call.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Iterator, Sequence

import torch
from torch import Tensor

from delock.backends.lerobot.families import Family, Prefix, family_of
from delock.guidance import GuidanceConfig, guided_velocity

TOKENS = "observation.language.tokens"
MASK = "observation.language.attention_mask"


def stack_tokens(groups: Sequence[tuple[Tensor, Tensor]]) -> tuple[Tensor, Tensor]:
    """[positive; negative₁; …] token ids and masks, right-padded (id 0, mask False) to one length."""
    length = max(t.shape[1] for t, _ in groups)
    tokens, masks = [], []
    for t, m in groups:
        pad = length - t.shape[1]
        tokens.append(torch.nn.functional.pad(t, (0, pad), value=0))
        masks.append(torch.nn.functional.pad(m.bool(), (0, pad), value=False))
    return torch.cat(tokens), torch.cat(masks)


@contextlib.contextmanager
def shadowed(obj, name: str, value) -> Iterator[None]:
    """While open, the instance attribute `name` of `obj` is `value`; then whatever was there
    before comes back: the class's method, or an instance attribute of its own (LeRobot's
    `compile_model` stores the compiled `sample_actions` on the instance, which must survive)."""
    missing = object()
    before = obj.__dict__.get(name, missing)
    setattr(obj, name, value)
    try:
        yield
    finally:
        if before is missing:
            delattr(obj, name)
        else:
            setattr(obj, name, before)


def _image_encoder_owner(model):
    return model.paligemma_with_expert if hasattr(model, "paligemma_with_expert") else model.vlm_with_expert


@contextlib.contextmanager
def _encode_images_once(model, rows: int, groups: int) -> Iterator[None]:
    """While open, the vision encoder embeds only the first `rows` images and tiles the result
    `groups` times: the stacked batch repeats each observation once per prompt group."""
    owner = _image_encoder_owner(model)
    encode = owner.embed_image  # the bound method

    def tiled(image: Tensor) -> Tensor:
        features = encode(image[:rows])
        return features.repeat(groups, *([1] * (features.dim() - 1)))

    with shadowed(owner, "embed_image", tiled):
        yield


def _sliced(prefix: Prefix, rows: int) -> Prefix:
    """The positive rows of a stacked prefix (a copy of the cache; the stacked one stays intact)."""
    from lerobot.policies.common.vla_utils import clone_past_key_values

    cache = clone_past_key_values(prefix.cache)
    cache.batch_select_indices(torch.arange(rows, device=prefix.pad_masks.device))
    return Prefix(prefix.pad_masks[:rows], cache)


@torch.no_grad()
def guided_sample_actions(model, family: Family, guidance: GuidanceConfig,
                          negatives: Sequence[tuple[Tensor, Tensor]], images, img_masks, tokens, masks,
                          state: Tensor | None = None, noise: Tensor | None = None, num_steps: int | None = None,
                          **kwargs) -> Tensor:
    """CPG in place of `model.sample_actions(images, img_masks, tokens, masks[, state], noise=…, **rtc)`."""
    from lerobot.policies.common.flow_matching import euler_integrate

    if len(negatives) != len(guidance.negative_prompts):
        raise ValueError(f"{len(guidance.negative_prompts)} negative prompts configured, "
                         f"{len(negatives)} tokenized negatives given")
    batch = tokens.shape[0]
    for t, _ in negatives:
        if t.shape[0] != batch:
            raise ValueError(f"negative tokens have {t.shape[0]} rows, the batch has {batch}")
    cfg = model.config
    if num_steps is None:
        num_steps = getattr(cfg, "num_inference_steps", None) or cfg.num_steps
    if noise is None:
        noise = model.sample_noise((batch, cfg.chunk_size, cfg.max_action_dim), tokens.device)
    groups = 1 + len(negatives)
    all_tokens, all_masks = stack_tokens([(tokens, masks), *negatives])
    stacked_images = [img.repeat(groups, *([1] * (img.dim() - 1))) for img in images]
    stacked_img_masks = [m.repeat(groups) for m in img_masks]
    stacked_state = state.repeat(groups, 1) if state is not None else None
    with _encode_images_once(model, batch, groups):
        prefix = family.prefix(model, stacked_images, stacked_img_masks, all_tokens, all_masks, stacked_state)
    lo, hi = guidance.interval
    positive = _sliced(prefix, batch) if (lo, hi) != (0.0, 1.0) else None

    def velocity(x: Tensor, t: Tensor) -> Tensor:
        rows = x.shape[0]
        p = prefix if rows == groups * batch else positive
        s = stacked_state[:rows] if stacked_state is not None else None
        return family.denoise(model, p, s, x, t[:1].expand(rows))

    def denoise(x: Tensor, t: Tensor) -> Tensor:
        # delock's field decides per step (interval) whether the negatives run; t is (B,) here.
        field = guided_velocity(lambda xs, _t: velocity(xs, t), guidance, batch)
        return field(x, float(t[0]))

    return euler_integrate(denoise, noise, num_steps, rtc_processor=model.rtc_processor,
                           rtc_enabled=model._rtc_enabled(),  # noqa: SLF001 (the stock samplers' own check)
                           inference_delay=kwargs.get("inference_delay"),
                           prev_chunk_left_over=kwargs.get("prev_chunk_left_over"),
                           execution_horizon=kwargs.get("execution_horizon"))


@contextlib.contextmanager
def cpg_sampling(policy, guidance: GuidanceConfig, negatives: Sequence[tuple[Tensor, Tensor]]) -> Iterator[None]:
    """While open, `policy.predict_action_chunk` samples with CPG (w = 1: unchanged)."""
    if guidance.never_active:
        yield
        return
    model = policy.model
    with shadowed(model, "sample_actions", functools.partial(guided_sample_actions, model, family_of(policy),
                                                             guidance, list(negatives))):
        yield


def predict_action_chunk(policy, batch: dict, guidance: GuidanceConfig,
                         negatives: Sequence[tuple[Tensor, Tensor]] = (), **kwargs) -> Tensor:
    """The policy's `predict_action_chunk(batch, **kwargs)` with CPG. `batch` is preprocessed
    (the positive prompt's tokens in it); `negatives` are (tokens, attention_mask) per negative
    prompt, tokenized by the same preprocessor (see `negative_tokens`)."""
    family = family_of(policy)
    steps = kwargs.get("num_steps")
    if not family.takes_num_steps and steps is not None and steps != policy.config.num_steps:
        # the stock sampler would silently run config.num_steps; CPG must not run a different count
        raise ValueError(f"{family.backend} samples config.num_steps = {policy.config.num_steps} Euler steps "
                         f"and ignores num_steps={steps}; set policy.config.num_steps instead")
    with cpg_sampling(policy, guidance, negatives):
        return policy.predict_action_chunk(batch, **kwargs)


def negative_tokens(preprocessor, raw_batch: dict, prompts: Sequence[str]) -> list[tuple[Tensor, Tensor]]:
    """Tokenize each negative prompt by running the policy's own preprocessor on the raw batch
    with its task replaced, so the negative is formatted exactly like the positive (pi0.5
    writes the discretized state into the prompt text: the negative gets the same state string)."""
    task = raw_batch.get("task")
    if task is None:
        raise ValueError("the raw batch has no 'task' (the positive prompt); the preprocessor formats it")
    out = []
    for prompt in prompts:
        processed = preprocessor({**raw_batch, "task": [prompt] * len(task) if isinstance(task, (list, tuple)) else prompt})
        out.append((processed[TOKENS], processed[MASK]))
    return out
