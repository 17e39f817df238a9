"""Peak memory of a LeRobot post-training step, estimated before any weight loads.

    peak ≈ weights + gradients + optimizer + anchor + activations(micro-batch)

The policy is built on the meta device (no memory, any size) with the run's config and the
recipe applied (LoRA injected, trainables cast), so the first four terms are exact byte counts
of the tensors the run will hold: gradients and AdamW's two moments per trainable parameter,
the anchor's fp32 snapshot of θ_v plus the fp32 difference its penalty keeps until backward.
Activations are measured: one training forward on meta tensors at 1 and 2 rows per process,
counting the distinct storages autograd saves for backward (parameters excluded) at 2 and 4
rows per process; the slope is the per-sample cost, the intercept a constant. The forward runs without autocast (the
fp32 vision path saves fp32 activations), so under the trainer's bf16 autocast it is an upper bound. With gradient checkpointing the saved
tensors are the checkpoints' inputs, and backward recomputes one layer at a time: that layer's
share (the unchecked per-sample activations over the VLM's depth) is added as "recompute".
Not counted: the CUDA context and allocator fragmentation (a few GiB), the DataLoader's pinned
buffers. Tested against the same counts on real tensors of a tiny model (tests/lerobot_backend).
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import asdict, dataclass
from typing import Literal

import torch

GIB = 2**30


@dataclass(frozen=True)
class MemoryEstimate:
    weights: int
    gradients: int
    optimizer: int
    anchor: int
    activations_fixed: int        # saved tensors that do not grow with the batch
    activations_per_sample: int   # saved tensors per row (and, with checkpointing, one layer's recompute)
    micro_batch: int              # rows per forward/backward on one process
    dtype: str
    gradient_checkpointing: bool
    activations_measured: bool = True  # False: the model's forward cannot run on meta tensors (SmolVLA's nonzero)

    @property
    def activations(self) -> int:
        return self.activations_fixed + self.activations_per_sample * self.micro_batch

    @property
    def total(self) -> int:
        return self.weights + self.gradients + self.optimizer + self.anchor + self.activations

    def as_dict(self) -> dict:
        return {**asdict(self), "activations": self.activations, "total": self.total}

    def table(self) -> str:
        act = (f"activations ({self.micro_batch} rows × {self.activations_per_sample / GIB:.3f} GiB + "
               f"{self.activations_fixed / GIB:.3f})" if self.activations_measured
               else "activations (not measured: the forward needs real data)")
        rows = [("weights", self.weights), ("gradients", self.gradients), ("optimizer (AdamW)", self.optimizer),
                ("anchor (θ_pre + penalty diff)", self.anchor), (act, self.activations)]
        width = max(len(r[0]) for r in rows)
        head = (f"estimated peak memory per process ({self.dtype}, gradient checkpointing "
                f"{'on' if self.gradient_checkpointing else 'off'}):")
        lines = [head] + [f"  {name.ljust(width)}  {b / GIB:8.2f} GiB" for name, b in rows]
        lines.append(f"  {'total'.ljust(width)}  {self.total / GIB:8.2f} GiB")
        return "\n".join(lines)


def _nbytes(tensors) -> int:
    return sum(t.numel() * t.element_size() for t in tensors)


def meta_policy(family, config):
    """The policy of `config` built on the meta device (a copy of the config; nothing allocated)."""
    config = copy.deepcopy(config)
    config.device = "meta"  # set after validation: LeRobot's device check knows no meta
    with torch.device("meta"):
        return family.policy_class()(config)


def model_inputs(policy, family, rows: int, device: str = "meta") -> tuple:
    """Positional inputs of the flow model's training forward (`policy.model.forward`), at the
    sizes the model sees: every camera of the config at the model's resolution, the padded prompt,
    state and action chunk."""
    cfg = policy.config
    side = getattr(cfg, "image_resolution", None) or cfg.resize_imgs_with_padding
    images = [torch.zeros(rows, 3, *side, device=device) for _ in cfg.image_features]
    masks = [torch.ones(rows, dtype=torch.bool, device=device) for _ in cfg.image_features]
    tokens = torch.zeros(rows, cfg.tokenizer_max_length, dtype=torch.long, device=device)
    token_mask = torch.ones(rows, cfg.tokenizer_max_length, dtype=torch.bool, device=device)
    state = torch.zeros(rows, cfg.max_state_dim, device=device)
    actions = torch.zeros(rows, cfg.chunk_size, cfg.max_action_dim, device=device)
    time = torch.full((rows,), 0.5, device=device)
    return (images, masks, tokens, token_mask, *(() if family.state_in_prompt else (state,)), actions,
            torch.zeros_like(actions), time)


def saved_activation_bytes(policy, family, rows: int, device: str = "meta") -> int:
    """Bytes of the distinct storages autograd saves in one training forward of `rows` rows
    (parameters excluded): what the backward keeps alive."""
    params = {p.untyped_storage()._cdata for p in policy.parameters()}  # noqa: SLF001
    saved: dict[int, int] = {}

    def pack(t: torch.Tensor) -> torch.Tensor:
        storage = t.untyped_storage()
        if storage._cdata not in params:  # noqa: SLF001
            saved[storage._cdata] = storage.nbytes()  # noqa: SLF001
        return t

    policy.train()
    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        policy.model.forward(*model_inputs(policy, family, rows, device))
    return sum(saved.values())


# Rows per measured forward: the cost is linear in the rows from 2 on (at 1 row some
# broadcasts save a smaller tensor, so a line through 1 and 2 would undercount).
SIZES = (2, 4)


def _line(saved: list[int]) -> tuple[int, int]:
    """(per row, fixed) of the line through the bytes saved at SIZES rows."""
    (a, sa), (b, sb) = zip(SIZES, saved)
    per_row = (sb - sa) // (b - a)
    return per_row, max(sa - a * per_row, 0)


def _depth(policy) -> int:
    cfg = policy.config
    if hasattr(cfg, "num_vlm_layers"):
        return int(cfg.num_vlm_layers)
    from lerobot.policies.pi05.modeling_pi05 import get_gemma_config  # pi0 shares it

    return int(get_gemma_config(cfg.paligemma_variant).depth)


def estimate(family, config, recipe, micro_batch: int, anchor_projector: bool = False) -> MemoryEstimate:
    """The estimate for `config` (features, dtype and checkpointing set) under `recipe`."""
    from delock.recipes import prepare
    from delock.params import name_matcher, plain_key

    policy = meta_policy(family, config)
    checkpointing = bool(getattr(config, "gradient_checkpointing", False))
    bf16 = getattr(config, "dtype", "float32") == "bfloat16"
    # the meta forward is cheaper unchecked; measure both ways on the plain model first
    if checkpointing:
        policy.model.gradient_checkpointing_disable()
    try:
        plain = [saved_activation_bytes(policy, family, r) for r in SIZES]
    except NotImplementedError:  # an op with a data-dependent shape (SmolVLA's nonzero) has no meta kernel
        plain = None
    measured = plain is not None
    per_sample, fixed = _line(plain) if measured else (0, 0)
    if checkpointing and measured:
        policy.model.gradient_checkpointing_enable()
        ckpt = _line([saved_activation_bytes(policy, family, r) for r in SIZES])
        per_sample, fixed = ckpt[0] + per_sample // _depth(policy), ckpt[1]
    # prepare() would build a DriftAnchor, which reads its snapshot's values (meta tensors have
    # none): an anchored recipe trains what the free-vision one trains; the anchor is counted by name
    trains_like = dataclasses.replace(recipe, vision="train") if recipe.vision == "anchored" else recipe
    policy, _ = prepare(trains_like, policy, family.groups, anchor_projector)
    trainable = [p for p in policy.parameters() if p.requires_grad]
    anchored = 0
    if recipe.vision == "anchored":
        match = name_matcher(family.groups.anchored(anchor_projector))
        anchored = sum(p.numel() for n, p in policy.named_parameters() if match(plain_key(n)))
    return MemoryEstimate(weights=_nbytes(policy.parameters()) + _nbytes(policy.buffers()),
                          gradients=_nbytes(trainable), optimizer=2 * _nbytes(trainable),
                          anchor=2 * 4 * anchored, activations_fixed=fixed,
                          activations_per_sample=per_sample, micro_batch=micro_batch,
                          dtype="bfloat16" if bf16 else "float32", gradient_checkpointing=checkpointing,
                          activations_measured=measured)


def estimate_for(cfg, config, recipe) -> MemoryEstimate:
    """The estimate of a `delock lerobot posttrain` run (its config after feature matching)."""
    from accelerate import PartialState

    from delock.backends.lerobot.families import get_family

    world = PartialState().num_processes
    micro = cfg.micro_batch_size or cfg.batch_size // world
    return estimate(get_family(cfg.backend), config, recipe, micro, cfg.anchor_projector)


def check_fits(estimate: MemoryEstimate, device: torch.device, capacity: int | None = None) -> None:
    """Refuse, before loading, a run whose estimate exceeds the memory of this process's GPU
    (`capacity` in bytes; default: the device's total memory; a CPU is not checked)."""
    if device.type != "cuda" and capacity is None:
        return
    total = capacity if capacity is not None else torch.cuda.get_device_properties(device).total_memory
    if estimate.total > total:
        raise MemoryError(f"the estimated peak, {estimate.total / GIB:.1f} GiB, exceeds {device}'s "
                          f"{total / GIB:.1f} GiB: use --dtype bfloat16, --gradient-checkpointing, a smaller "
                          "--micro-batch-size (gradients accumulate to the same batch), or more processes")


@dataclass(frozen=True)
class MemoryConfig:
    """Print the peak-memory estimate of a LeRobot post-training step (nothing is loaded or downloaded:
    without --policy-path, the architecture's LeRobot defaults with its base checkpoint's features)."""

    backend: str = "lerobot-pi05"
    policy_path: str | None = None     # a local checkpoint (its config.json only); None: the base checkpoint's shape
    recipe: str = "delock"
    batch_size: int = 32               # the global batch
    micro_batch_size: int = 0          # 0: the whole share of each process
    processes: int = 1
    dtype: Literal["auto", "float32", "bfloat16"] = "auto"    # as `delock lerobot posttrain --dtype`
    gradient_checkpointing: Literal["auto", "on", "off"] = "auto"
    anchor_projector: bool = False

    def __post_init__(self) -> None:
        if self.processes < 1 or self.batch_size % self.processes:
            raise ValueError(f"batch_size {self.batch_size} must split over {self.processes} processes")


def base_config(backend: str):
    """The LeRobot config of a base checkpoint's architecture with its published features
    (`features.BASE_CHECKPOINTS`), built offline."""
    from lerobot.configs.types import FeatureType, PolicyFeature

    from delock.backends.lerobot.families import get_family
    from delock.backends.lerobot.features import BASE_CHECKPOINTS

    if backend not in BASE_CHECKPOINTS:
        raise ValueError(f"{backend}: its model is built from its VLM's hub config; pass --policy-path <local checkpoint>")
    base = BASE_CHECKPOINTS[backend]
    config_class = get_family(backend).policy_class().config_class
    side = config_class().image_resolution
    inputs = {c: PolicyFeature(type=FeatureType.VISUAL, shape=(3, *side)) for c in base.cameras}
    inputs["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(base.state_dim,))
    return config_class(device="cpu", input_features=inputs,
                        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(base.action_dim,))})


def run(cfg: MemoryConfig) -> MemoryEstimate:
    from delock.backends.lerobot import require_lerobot
    from delock.backends.lerobot.families import get_family
    from delock.backends.lerobot.checkpoints import load_config, resolve_checkpointing, resolve_dtype
    from delock.recipes import get_recipe

    require_lerobot()
    family = get_family(cfg.backend)
    config = load_config(cfg.backend, cfg.policy_path) if cfg.policy_path else base_config(cfg.backend)
    if family.memory_options:
        config.dtype = resolve_dtype(family, cfg.dtype)
        config.gradient_checkpointing = resolve_checkpointing(family, cfg.gradient_checkpointing)
    micro = cfg.micro_batch_size or cfg.batch_size // cfg.processes
    result = estimate(family, config, get_recipe(cfg.recipe), micro, cfg.anchor_projector)
    source = cfg.policy_path or f"{cfg.backend}'s base architecture"
    print(f"{source}, recipe {cfg.recipe}, batch {cfg.batch_size} over {cfg.processes} process(es), "
          f"micro-batch {micro}")
    print(result.table())
    return result
