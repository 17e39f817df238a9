"""TinyVLA: a pi0.5-shaped flow-matching VLA small enough to pre-train on two CPU cores.

    vision.*   a small ViT (convolutional patch embedding + transformer blocks), shared by all
               cameras; prompt-independent, computed once per observation (θ_v: the anchor's).
    prefix.*   bidirectional transformer over [image tokens of all cameras; state; prompt]
               (the "language backbone"; LoRA r16 in the paper's recipe).
    expert.*   the action expert: a transformer over the noisy action chunk with adaptive-norm
               flow-time conditioning and cross-attention to the prefix (LoRA r32).

With `grounding_dim > 0` the prefix also has a grounding head (`prefix.grounding_head`): from the
prompt tokens' outputs it predicts where the prompt's goal is in the scene. Pre-training adds its
regression loss to the flow loss (as pi0.5 co-trains its VLM on localisation), so that the prompt
tokens must find the object the words name; the head plays no part in acting. With
`object_kinds > 0` the encoder has a kind head (`vision.kind_head`): from each image token the
prefix gets, which kinds of object stand in that token's cell; its loss (`kind_loss`) keeps the
objects' shapes in the tokens, which the flow loss alone lets the encoder drop (model card,
"What the encoder hands on"). It plays no part in acting either. The pointing loss
(`pointing_loss`, no parameters of its own) asks the first cross-attention head of every expert
block to put its attention on the image cells where the thing to grasp is: a classification,
which commits to one object where a regressed plan between two look-alikes averages them. It is
learnt, and it did not lift the generalist's grounding (model card, "A contrast focus, and a
pointing loss"); it stays an option, off by default.

The prefix's keys/values for every expert layer are computed once per chunk (`build_prefix()`) and
reused at every Euler step (`velocity()`), as OpenPI's KV cache does.
"""

from __future__ import annotations

import math
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from delock.backends.tiny.config import TinyVLAConfig
from delock.backends.tiny.tokenizer import PromptTokenizer
from delock.checkpoint import (CheckpointError, atomic_write_bytes, atomic_write_json, load_into, load_tensors,
                               replace_dir, save_tensors)
from delock.flow import flow_matching_pair, sample_flow_time
from delock.policy import Observation, PrefixAttention, TrainBatch

CO_TRAINING_HEADS = ("grounding", "kinds", "gray_kinds", "colours", "flat_colours", "words", "flat_words",
                     "key_colours", "pointing")  # `TinyVLA.co_training_losses`
VLM_LORA_PATTERN = r"prefix\.blocks\.\d+\.(attn\.(q|k|v|o)_proj|mlp\.(up|down)_proj)"
EXPERT_LORA_PATTERN = r"expert\.blocks\.\d+\.((self_attn|cross_attn)\.(q|k|v|o)_proj|mlp\.(up|down)_proj)"


class Attention(nn.Module):
    """Multi-head attention from plain Linear layers (so peft can wrap q/k/v/o)."""

    def __init__(self, dim: int, heads: int, kv_dim: int | None = None):
        super().__init__()
        kv_dim = kv_dim or dim
        self.heads = heads
        self.q_proj = nn.Linear(dim, dim)
        self.k_proj = nn.Linear(kv_dim, dim)
        self.v_proj = nn.Linear(kv_dim, dim)
        self.o_proj = nn.Linear(dim, dim)

    def _split(self, x: Tensor) -> Tensor:
        b, n, d = x.shape
        return x.view(b, n, self.heads, d // self.heads).transpose(1, 2)

    def kv(self, source: Tensor) -> tuple[Tensor, Tensor]:
        return self._split(self.k_proj(source)), self._split(self.v_proj(source))

    def head_probs(self, x: Tensor, kv: tuple[Tensor, Tensor], key_bias: Tensor, head: int = 0) -> Tensor:
        """One head's attention probabilities, (B, queries, keys): what `forward` computes inside
        scaled_dot_product_attention, which does not return them."""
        q = self.q_proj(x).view(*x.shape[:2], self.heads, -1)[:, :, head]
        scores = q @ kv[0][:, head].transpose(-1, -2) / math.sqrt(q.shape[-1])
        return (scores + key_bias[:, 0]).softmax(-1)

    def forward(self, x: Tensor, kv: tuple[Tensor, Tensor], key_bias: Tensor | None = None) -> Tensor:
        """key_bias: (B, 1, 1, L) additive, 0 for real keys and -inf for masked ones (`key_bias()`)."""
        q = self._split(self.q_proj(x))
        out = F.scaled_dot_product_attention(q, kv[0], kv[1], attn_mask=key_bias)
        b, h, n, dh = out.shape
        return self.o_proj(out.transpose(1, 2).reshape(b, n, h * dh))


def key_bias(mask: Tensor, dtype: torch.dtype = torch.float32) -> Tensor:
    """(B, L) bool key mask -> (B, 1, 1, L) additive attention bias in the queries' dtype. Built once
    per prefix and reused by every block and Euler step: scaled_dot_product_attention would convert
    a bool mask on every call."""
    zero = torch.zeros((), dtype=dtype, device=mask.device)
    return torch.where(mask, zero, float("-inf"))[:, None, None, :]


class MLP(nn.Module):
    def __init__(self, dim: int, ratio: int):
        super().__init__()
        self.up_proj = nn.Linear(dim, dim * ratio)
        self.down_proj = nn.Linear(dim * ratio, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.down_proj(F.silu(self.up_proj(x)))


class Block(nn.Module):
    """Pre-norm bidirectional transformer block (vision and prefix)."""

    def __init__(self, dim: int, heads: int, mlp_ratio: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, heads)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = MLP(dim, mlp_ratio)

    def forward(self, x: Tensor, key_bias: Tensor | None = None) -> Tensor:
        h = self.norm1(x)
        x = x + self.attn(h, self.attn.kv(h), key_bias)
        return x + self.mlp(self.norm2(x))


class WordGate(nn.Module):
    """`TinyVLAConfig.word_gate`: a query for each word's own embedding, and the vectors a matched
    image token gets for the prompt's first noun phrase and for its second (zero at first, so a
    model with a fresh gate computes what it did without one)."""

    PHRASES = 2  # the thing acted on, and where it goes ("put red ball on blue plate")

    def __init__(self, dim: int, colour_key: int = 0, hide_colours: bool = False, colour_reference: bool = False,
                 colour_key_gain: float = 1.0):
        """colour_key: the number of colour words given a `ColourKey` of their own (0: none);
        hide_colours: the one embedding that stands for every colour word in the prefix's text
        (`TinyVLAConfig.colours_by_gate`); colour_reference: the key also sees each image's mean
        colour; colour_key_gain: its input gain (`TinyVLAConfig.colour_key_gain`)."""
        super().__init__()
        self.query = nn.Linear(dim, dim)
        self.phrase_embed = nn.Parameter(torch.zeros(self.PHRASES, dim))
        if colour_key:
            self.colour_key = ColourKey(colour_key, reference=colour_reference, gain=colour_key_gain)
        if hide_colours:
            self.a_colour = nn.Parameter(torch.randn(dim) * 0.02)

    def marks(self, logits: Tensor, classes: Tensor, text_mask: Tensor) -> Tensor:
        """(B, image tokens, dim) to add to the image tokens: for each of the first `PHRASES` noun
        phrases (runs of prompt tokens whose class is >= 0), the product over its words of
        σ(logit), times that phrase's vector. logits: (B, T, N); classes: (B, T) label class per
        token (-1: none); text_mask: (B, T)."""
        named = (classes >= 0) & text_mask.to(classes.device)
        start = named & ~torch.cat([torch.zeros_like(named[:, :1]), named[:, :-1]], dim=1)
        phrase = torch.where(named, start.long().cumsum(1) - 1, -1)  # (B, T): 0, 1, … per run; -1 outside
        log_p = F.logsigmoid(logits)
        out = 0
        for k in range(self.PHRASES):
            member = (phrase == k).to(logits.dtype)  # (B, T)
            prob = torch.exp((log_p * member[:, :, None]).sum(1)) * (member.sum(1, keepdim=True) > 0)  # (B, N)
            out = out + prob[:, :, None] * self.phrase_embed[k]
        return out


class ColourKey(nn.Module):
    """`TinyVLAConfig.colour_key`: each colour word's logit on each image cell from the cell's pixels
    alone: a per-pixel MLP (one hidden layer on each pixel's RGB, so no pixel sees its neighbours
    and no shape enters; a 2 × 2 block's mean colour stands for its four pixels) gives each block
    a logit per colour word, and a cell's is its blocks' largest: whether some part of the cell
    wears the colour, however small the part (a mean over the cell would dilute an object's few
    blocks among the table's). Where in the cell, and which thing, is the kind word's to say.
    Kept this small because it runs on every pixel (its cost: `bench/colour_key.py`)."""

    def __init__(self, colours: int, hidden: int = 16, reference: bool = False, gain: float = 1.0):
        """reference: each block's input also holds its image's mean colour (`TinyVLAConfig.colour_reference`);
        gain: the inputs' scale before the first layer (`TinyVLAConfig.colour_key_gain`)."""
        super().__init__()
        if not gain > 0:
            raise ValueError(f"the colour key's gain must be > 0, got {gain}")
        self.reference, self.gain = reference, float(gain)
        self.pixel = nn.Sequential(nn.Linear(6 if reference else 3, hidden), nn.SiLU())
        self.read = nn.Linear(hidden, colours)

    def block_logits(self, blocks: Tensor) -> Tensor:
        """(..., 3 or 6) block colours in [-1, 1] (with the image's mean colour, for a reference key)
        -> (..., colours): each block's logit per colour word, the gain applied."""
        return self.read(self.pixel(blocks * self.gain if self.gain != 1.0 else blocks))

    def forward(self, pixels: Tensor, cells: int) -> Tensor:
        """(N, 3, H, W) in [-1, 1] -> (N, cells², colours), cells row-major (the tokens' order)."""
        n, _, rows, side = pixels.shape
        if rows != side or side % cells:
            raise ValueError(f"a {(rows, side)} image does not split into {cells} × {cells} cells")
        k = side // cells
        if k % 2 == 0:  # each 2 × 2 block's mean colour stands for its pixels: a quarter of the cost, as blind to shape
            pixels, k = F.avg_pool2d(pixels, 2), k // 2
        blocks = pixels.permute(0, 2, 3, 1)  # (N, H, W, 3)
        if self.reference:  # the image's mean colour beside each block's
            blocks = torch.cat([blocks, pixels.mean((2, 3))[:, None, None, :].expand_as(blocks)], dim=-1)
        logits = self.block_logits(blocks)  # (N, H, W, colours)
        cell = logits.reshape(n, cells, k, cells, k, -1).amax((2, 4))  # (N, cells, cells, colours)
        return cell.reshape(n, cells * cells, -1)


class ExpertBlock(nn.Module):
    """Action-expert block: adaptive-norm self-attention, cross-attention to the prefix, MLP."""

    def __init__(self, dim: int, prefix_dim: int, heads: int, mlp_ratio: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False)
        self.self_attn = Attention(dim, heads)
        self.norm_cross = nn.LayerNorm(dim)
        self.cross_attn = Attention(dim, heads, kv_dim=prefix_dim)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False)
        self.mlp = MLP(dim, mlp_ratio)
        # (shift, scale, gate) for self-attention and MLP, from the time embedding (adaLN-zero style)
        self.modulation = nn.Linear(dim, 6 * dim)
        nn.init.zeros_(self.modulation.weight)
        nn.init.zeros_(self.modulation.bias)
        # The 1 of (1 + scale) and (1 + gate), added to the whole modulation in one op (not saved).
        offset = torch.tensor([0.0, 1.0, 1.0, 0.0, 1.0, 1.0]).repeat_interleave(dim)
        self.register_buffer("modulation_offset", offset, persistent=False)

    def forward(self, x: Tensor, time_emb: Tensor, prefix_kv: tuple[Tensor, Tensor], prefix_bias: Tensor,
                pointer: list[Tensor] | None = None) -> Tensor:
        """pointer: a list that gets the first cross-attention head's probabilities (the pointing loss's)."""
        modulation = self.modulation(time_emb) + self.modulation_offset
        s1, c1, g1, s2, c2, g2 = modulation[:, None, :].chunk(6, dim=-1)  # c, g: 1 + scale, 1 + gate
        h = self.norm1(x) * c1 + s1
        x = x + g1 * self.self_attn(h, self.self_attn.kv(h))
        h = self.norm_cross(x)
        if pointer is not None:
            pointer.append(self.cross_attn.head_probs(h, prefix_kv, prefix_bias))
        x = x + self.cross_attn(h, prefix_kv, prefix_bias)
        h = self.norm2(x) * c2 + s2
        return x + g2 * self.mlp(h)


class VisionEncoder(nn.Module):
    def __init__(self, cfg: TinyVLAConfig):
        super().__init__()
        layers: list[nn.Module] = []
        channels = 3
        for c in cfg.stem_channels:
            layers += [nn.Conv2d(channels, c, kernel_size=3, stride=2, padding=1), nn.SiLU()]
            channels = c
        layers.append(nn.Conv2d(channels, cfg.width, kernel_size=2, stride=2))  # patch embedding
        self.stem = nn.Sequential(*layers)
        self.pos = nn.Parameter(torch.randn(cfg.vision_grid ** 2, cfg.width) * 0.02)
        self.blocks = nn.ModuleList(Block(cfg.width, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.vision_depth))
        self.norm = nn.LayerNorm(cfg.width)
        self.grid, self.merge_factor = cfg.vision_grid, cfg.token_merge
        if cfg.token_merge > 1:
            self.merge = nn.Linear(cfg.token_merge ** 2 * cfg.width, cfg.width)
        if cfg.object_kinds:
            self.kind_head = nn.Linear(cfg.width, cfg.object_kinds)  # on the handed-on tokens; not in forward
        if cfg.object_colours:
            self.colour_head = nn.Linear(cfg.width, cfg.object_colours)  # likewise
        if cfg.cell_colour:
            self.cell_colour = nn.Sequential(nn.Linear(3, cfg.width), nn.SiLU(), nn.Linear(cfg.width, cfg.width))
            nn.init.zeros_(self.cell_colour[2].weight)
            nn.init.zeros_(self.cell_colour[2].bias)

    def forward(self, images: Tensor) -> Tensor:
        """(N, 3, H, W) float in [-1, 1] -> (N, (vision_grid / token_merge)², width)."""
        x = self.stem(images).flatten(2).transpose(1, 2) + self.pos
        for block in self.blocks:
            x = block(x)
        x = self.norm(x)
        if hasattr(self, "cell_colour"):
            x = x + self.cell_colour(cell_means(images, self.grid))
        if self.merge_factor == 1:
            return x
        # Each m × m block of the grid -> one token: its m² tokens side by side, then projected.
        n, g, m, w = x.shape[0], self.grid, self.merge_factor, x.shape[-1]
        x = x.view(n, g // m, m, g // m, m, w).permute(0, 1, 3, 2, 4, 5).reshape(n, (g // m) ** 2, m * m * w)
        return self.merge(x)


@dataclass(frozen=True)
class ImageFeatures:
    tokens: Tensor  # (B, cameras·grid², width)
    mask: Tensor    # (B, cameras·grid²) bool, False for absent cameras
    colour_logits: Tensor | None = None  # (B, cameras·grid², colour words): the colour key's, if the model has one


@dataclass(frozen=True)
class Prefix:
    tokens: Tensor                       # (B, L, width)
    kv: tuple[tuple[Tensor, Tensor], ...]  # per expert block: cached cross-attention keys/values
    bias: Tensor                         # (B, 1, 1, L) the key mask as an additive attention bias


def kind_targets(points: Tensor, grid: int, kinds: int) -> Tensor:
    """Which kinds stand in each cell of a grid × grid image: (B, M, 3 or 4) object points (row,
    col as fractions of the image side, kind index[, colour index]; NaN rows: no object) ->
    (B, grid², kinds) of 0/1."""
    return _cell_targets(points, grid, kinds, 2, "kind")


def colour_targets(points: Tensor, grid: int, colours: int) -> Tensor:
    """Which colours stand in each cell of a grid × grid image: (B, M, 4) object points (row, col,
    kind index, colour index, -1 for an object without a colour; NaN rows: no object) ->
    (B, grid², colours) of 0/1."""
    if points.shape[-1] < 4:
        raise ValueError("colour targets need object points with a colour column (row, col, kind, colour)")
    return _cell_targets(points, grid, colours, 3, "colour", uncoloured=True)


def occupied_cells(points: Tensor, grid: int) -> Tensor:
    """(B, M, ≥ 2) object points (row, col as fractions; NaN rows: no object) -> (B, grid²) of 0/1:
    the cells that hold some object's centre, whatever its kind or colour."""
    seen, cell = _object_cells(points, grid)
    out = torch.zeros(points.shape[0], grid * grid, dtype=torch.float32, device=points.device)
    return out.scatter_reduce_(1, torch.where(seen, cell, 0), seen.float(), reduce="amax")


def _object_cells(points: Tensor, grid: int) -> tuple[Tensor, Tensor]:
    """(B, M) each object point's row-major cell index on a grid × grid image, and whether the point
    is an object at all (no NaN)."""
    seen = ~torch.isnan(points).any(-1)
    rc = (points[..., :2].nan_to_num(0.0) * grid).floor().long().clamp(0, grid - 1)
    return seen, rc[..., 0] * grid + rc[..., 1]


def _cell_targets(points: Tensor, grid: int, classes: int, column: int, what: str, uncoloured: bool = False) -> Tensor:
    """(B, grid², classes) of 0/1: which classes (column `column` of the points) stand in each cell;
    with `uncoloured`, a class index of -1 marks an object that has none."""
    batch = points.shape[0]
    seen, cell = _object_cells(points, grid)
    label = points[..., column].nan_to_num(0.0).long()
    if uncoloured:
        seen = seen & (label != -1)
    if bool(((label < 0) | (label >= classes))[seen].any()):
        raise ValueError(f"object {what} indices must lie in [0, {classes}), the {what} head's classes")
    out = torch.zeros(batch, grid * grid * classes, dtype=torch.float32, device=points.device)
    index = cell * classes + label
    # amax: an unseen row adds a 0 (at index 0), which never clears a seen object's 1
    out.scatter_reduce_(1, torch.where(seen, index, 0), seen.float(), reduce="amax")
    return out.view(batch, grid * grid, classes)


def grayscale(obs: Observation) -> Observation:
    """`obs` with every camera's image in luminance only (ITU-R BT.601 weights, the same value in
    the three channels): shape and shading without hue. The kind loss on such copies asks the
    encoder for kind features that do not depend on the colour a kind was seen in, and shows no
    colour, so no held-out kind × colour composition, that the data did not."""
    weights = torch.tensor([0.299, 0.587, 0.114])
    images = {c: (img.float() @ weights.to(img.device)).round().clamp(0, 255).to(torch.uint8)[..., None].expand(*img.shape)
              for c, img in obs.images.items()}
    return Observation(images, obs.state, obs.image_masks)


def share_of_rows(batch: TrainBatch, share: float, generator: torch.Generator | None = None
                  ) -> tuple[Observation, Mapping[str, Tensor], tuple[str, ...]]:
    """The batch's observation, object labels and prompts at a random `share` of its rows (at least
    one; every row, undrawn, at share 1), for a loss on copies of the images."""
    if share >= 1.0:
        return batch.obs, batch.objects, tuple(batch.prompts)
    rows = batch.actions.shape[0]
    keep = torch.randperm(rows, generator=generator)[:max(1, round(share * rows))]
    return (batch.obs.rows(keep), {c: o[keep.to(o.device)] for c, o in batch.objects.items()},
            tuple(batch.prompts[i] for i in keep.tolist()))


def cell_means(images: Tensor, cells: int) -> Tensor:
    """(N, 3, H, W) -> (N, cells², 3): each of the `cells` × `cells` blocks' mean colour, row-major
    (the encoder's token order)."""
    return F.avg_pool2d(images, images.shape[-1] // cells).flatten(2).transpose(1, 2)


def cell_flattened(obs: Observation, cells: int) -> Observation:
    """`obs` with every camera's image cut into `cells` × `cells` blocks, each block filled with its
    mean colour (rounded): hue kept, the shapes within a block gone. The colour loss on such copies
    at the encoder's own grid asks for colour features that do not depend on the kind a colour
    was seen on, and shows no kind, so no held-out kind × colour composition, that the data did not."""
    images = {}
    for c, img in obs.images.items():
        side = img.shape[1]
        if img.shape[1] != img.shape[2] or side % cells:
            raise ValueError(f"camera {c!r}: a {tuple(img.shape[1:3])} image does not split into {cells} × {cells} blocks")
        k = side // cells
        means = F.avg_pool2d(img.permute(0, 3, 1, 2).float(), k)  # (B, 3, cells, cells)
        flat = means.round().clamp(0, 255).to(torch.uint8).repeat_interleave(k, 2).repeat_interleave(k, 3)
        images[c] = flat.permute(0, 2, 3, 1).contiguous()
    return Observation(images, obs.state, obs.image_masks)


def word_classes(tokenizer: PromptTokenizer, kinds: Sequence[str], colours: Sequence[str]) -> Tensor:
    """(vocab size,) long: for each token id, the label class its word names (kind i -> i, colour j ->
    len(kinds) + j; -1: none). A kind named by two words ("moka pot") has no one token: none."""
    table = torch.full((tokenizer.vocab_size,), -1, dtype=torch.long)
    for i, word in enumerate((*kinds, *colours)):
        if word in tokenizer.index and word in tokenizer.words:
            table[tokenizer.index[word]] = i
    return table


def time_periods(dim: int) -> Tensor:
    """Periods of the flow-time embedding's sinusoids, 4e-3 to 4 (as pi0): dim // 2 of them."""
    return 4e-3 * (4.0 / 4e-3) ** torch.linspace(0, 1, dim // 2)


def time_embedding(t: Tensor, periods: Tensor) -> Tensor:
    """Sinusoidal embedding of flow time t ∈ [0, 1]: (B,) -> (B, 2·len(periods))."""
    angles = 2 * math.pi * t[:, None] / periods[None, :]
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


class TinyVLA(nn.Module):
    """Implements delock.policy.FlowVLA."""

    def __init__(self, cfg: TinyVLAConfig):
        super().__init__()
        self.cfg = cfg
        self.horizon = cfg.horizon
        self.action_dim = cfg.action_dim
        self.tokenizer = PromptTokenizer(cfg.words, cfg.max_prompt_len)
        w, ew = cfg.width, cfg.expert_width
        self.vision = VisionEncoder(cfg)
        self.prefix = nn.Module()
        self.prefix.token_embed = nn.Embedding(self.tokenizer.vocab_size, w)
        self.prefix.text_pos = nn.Parameter(torch.randn(cfg.max_prompt_len, w) * 0.02)
        self.prefix.camera_embed = nn.Parameter(torch.randn(len(cfg.cameras), w) * 0.02)
        self.prefix.state_proj = nn.Linear(cfg.state_dim, w)
        self.prefix.blocks = nn.ModuleList(Block(w, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.prefix_depth))
        self.prefix.norm = nn.LayerNorm(w)
        if cfg.grounding_dim:
            self.prefix.grounding_head = nn.Sequential(nn.Linear(w, w), nn.SiLU(), nn.Linear(w, cfg.grounding_dim))
        if cfg.word_gate:
            self.prefix.word_gate = WordGate(w, len(cfg.colour_words) if cfg.colour_key else 0, cfg.colours_by_gate,
                                             cfg.colour_reference, cfg.colour_key_gain)
        elif cfg.kind_words or cfg.colour_words:
            self.prefix.word_cell_head = nn.Linear(w, w)  # a prompt token's query against the image tokens
        if cfg.kind_words or cfg.colour_words:
            # Not saved: which label class each token id names (kinds, then colours; -1: none), from the config.
            self.prefix.register_buffer("word_classes", word_classes(self.tokenizer, cfg.kind_words, cfg.colour_words),
                                        persistent=False)
        self.expert = nn.Module()
        self.expert.action_in = nn.Linear(cfg.action_dim, ew)
        self.expert.pos = nn.Parameter(torch.randn(cfg.horizon, ew) * 0.02)
        # Not a parameter and not saved: a function of the width, kept so no Euler step rebuilds it.
        self.expert.register_buffer("time_periods", time_periods(ew), persistent=False)
        self.expert.time_mlp_in = nn.Linear(ew, ew)
        self.expert.time_mlp_out = nn.Linear(ew, ew)
        self.expert.blocks = nn.ModuleList(
            ExpertBlock(ew, w, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.expert_depth)
        )
        self.expert.norm_out = nn.LayerNorm(ew)
        self.expert.action_out = nn.Linear(ew, cfg.action_dim)

    # ---- FlowVLA protocol -------------------------------------------------------------------
    def _check_images(self, obs: Observation) -> None:
        size = self.cfg.image_size
        for cam in self.cfg.cameras:
            if cam not in obs.images:
                raise ValueError(f"observation lacks camera {cam!r}; the model uses {list(self.cfg.cameras)}")
            img = obs.images[cam]
            if img.dim() != 4 or tuple(img.shape[1:]) != (size, size, 3):
                raise ValueError(
                    f"camera {cam!r}: expected images of shape (B, {size}, {size}, 3), got {tuple(img.shape)}"
                )
            if img.dtype != torch.uint8:
                raise ValueError(f"camera {cam!r}: expected uint8 images, got {img.dtype}")
        if obs.state.dim() != 2 or obs.state.shape[1] != self.cfg.state_dim:
            raise ValueError(f"expected state of shape (B, {self.cfg.state_dim}), got {tuple(obs.state.shape)}")

    def encode_images(self, obs: Observation) -> ImageFeatures:
        self._check_images(obs)
        batch = obs.batch_size
        device = self.prefix.text_pos.device
        # All cameras through the shared encoder in one batch.
        pixels = torch.cat([obs.images[c] for c in self.cfg.cameras]).to(device)
        pixels = pixels.permute(0, 3, 1, 2).float().div_(127.5).sub_(1.0)
        tokens = self.vision(pixels)  # (cams·B, G², W)
        n_tok = tokens.shape[1]
        tokens = tokens.view(len(self.cfg.cameras), batch, n_tok, -1).transpose(0, 1).reshape(batch, -1, tokens.shape[-1])
        if obs.image_masks is None:
            mask = torch.ones(batch, tokens.shape[1], dtype=torch.bool, device=device)
        else:
            mask = torch.stack([obs.image_masks[c].to(device, torch.bool) for c in self.cfg.cameras], dim=1)
            mask = mask.repeat_interleave(n_tok, dim=1)
        colour_logits = None
        if self.cfg.colour_key:
            colour_logits = self.prefix.word_gate.colour_key(pixels, self.cfg.grid)  # (cams·B, g², C), as tokens
            colour_logits = colour_logits.view(len(self.cfg.cameras), batch, n_tok, -1).transpose(0, 1).reshape(
                batch, n_tok * len(self.cfg.cameras), -1)
        return ImageFeatures(tokens, mask, colour_logits)

    def stack_features(self, features: ImageFeatures, n: int) -> ImageFeatures:
        if n == 1:
            return features
        colour = None if features.colour_logits is None else features.colour_logits.repeat(n, 1, 1)
        return ImageFeatures(features.tokens.repeat(n, 1, 1), features.mask.repeat(n, 1), colour)

    def prefix_tokens(self, features: ImageFeatures, prompts: Sequence[str], state: Tensor,
                      return_layer: int | None = None) -> tuple[Tensor, Tensor, Tensor | None]:
        """Run the prefix transformer. Returns (tokens, mask, hidden image tokens after `return_layer`)."""
        batch = features.tokens.shape[0]
        if len(prompts) != batch or state.shape[0] != batch:
            raise ValueError(f"prefix rows differ: features {batch}, prompts {len(prompts)}, state {state.shape[0]}")
        device = features.tokens.device
        ids, text_mask = self.tokenizer(prompts)
        ids, text_mask = ids.to(device), text_mask.to(device)
        n_cam = len(self.cfg.cameras)
        img = features.tokens.view(batch, n_cam, -1, self.cfg.width) + self.prefix.camera_embed[None, :, None, :]
        if self.cfg.word_gate:
            mark = self.prefix.word_gate.marks(self.gate_logits(features, ids), self.prefix.word_classes[ids], text_mask)
            img = img + mark.view(batch, n_cam, -1, self.cfg.width)
        text = self.prefix.token_embed(ids)
        if self.cfg.colours_by_gate:  # the colour words reach the prefix as the gate's marks only
            colour = (self.prefix.word_classes[ids] >= len(self.cfg.kind_words))[:, :, None]
            text = torch.where(colour, self.prefix.word_gate.a_colour.to(text.dtype), text)
        text = text + self.prefix.text_pos
        state_tok = self.prefix.state_proj(state.to(device, torch.float32))[:, None, :]
        x = torch.cat([img.reshape(batch, -1, self.cfg.width), state_tok, text], dim=1)
        mask = torch.cat([features.mask, torch.ones(batch, 1, dtype=torch.bool, device=device), text_mask], dim=1)
        bias = key_bias(mask, x.dtype)
        hidden = None
        for i, block in enumerate(self.prefix.blocks):
            x = block(x, bias)
            if return_layer is not None and i == return_layer:
                hidden = x[:, : features.tokens.shape[1]]
        return self.prefix.norm(x), mask, hidden

    @torch.no_grad()
    def prefix_attention(self, features: ImageFeatures, prompts: Sequence[str], state: Tensor,
                         layers: Sequence[int] | None = None) -> PrefixAttention:
        """Attention probabilities of the prefix blocks `layers` (default: all), averaged over them.

        scaled_dot_product_attention does not return its weights, so each chosen block's input is
        captured with a forward pre-hook while the ordinary `prefix_tokens` runs, and
        softmax(q·kᵀ/√d + key bias) is recomputed from that block's own q/k projections.
        """
        depth = len(self.prefix.blocks)
        chosen = tuple(range(depth)) if layers is None else tuple(int(i) for i in layers)
        if not chosen or any(not 0 <= i < depth for i in chosen):
            raise ValueError(f"layers must be a non-empty subset of 0..{depth - 1}, got {layers!r}")
        probs: list[Tensor] = []

        def capture(block: Block, args: tuple) -> None:
            x, bias = args
            attn = block.attn
            h = block.norm1(x)
            q, k = attn._split(attn.q_proj(h)), attn._split(attn.k_proj(h))
            scores = q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1])
            probs.append((scores + bias).softmax(-1))

        hooks = [self.prefix.blocks[i].register_forward_pre_hook(capture) for i in sorted(set(chosen))]
        try:
            _, mask, _ = self.prefix_tokens(features, prompts, state)
        finally:
            for hook in hooks:
                hook.remove()
        n_img = self.cfg.grid ** 2
        image = {cam: slice(i * n_img, (i + 1) * n_img) for i, cam in enumerate(self.cfg.cameras)}
        start = len(self.cfg.cameras) * n_img + 1  # image tokens, then the state token, then the prompt
        return PrefixAttention(torch.stack(probs).mean(0), mask, image, (self.cfg.grid, self.cfg.grid),
                               slice(start, start + self.cfg.max_prompt_len))

    def build_prefix(self, features: ImageFeatures, prompts: Sequence[str], state: Tensor) -> Prefix:
        tokens, mask, _ = self.prefix_tokens(features, prompts, state)
        return self._make_prefix(tokens, mask)

    def _make_prefix(self, tokens: Tensor, mask: Tensor) -> Prefix:
        kv = tuple(block.cross_attn.kv(tokens) for block in self.expert.blocks)
        return Prefix(tokens, kv, key_bias(mask, tokens.dtype))

    def slice_prefix(self, prefix: Prefix, rows: int) -> Prefix:
        return Prefix(prefix.tokens[:rows], tuple((k[:rows], v[:rows]) for k, v in prefix.kv), prefix.bias[:rows])

    def velocity(self, prefix: Prefix, x_t: Tensor, t: float | Tensor, pointer: list[Tensor] | None = None) -> Tensor:
        """pointer: a list that gets, per expert block, the first cross-attention head's
        probabilities (B, horizon, prefix length), for the pointing loss."""
        batch = x_t.shape[0]
        if prefix.tokens.shape[0] != batch:
            raise ValueError(f"x_t has {batch} rows but the prefix has {prefix.tokens.shape[0]}")
        t = torch.as_tensor(t, dtype=torch.float32, device=x_t.device)
        if t.dim() == 0:
            t = t.expand(batch)
        time_emb = self.expert.time_mlp_out(F.silu(self.expert.time_mlp_in(time_embedding(t, self.expert.time_periods))))
        x = self.expert.action_in(x_t) + self.expert.pos
        for block, kv in zip(self.expert.blocks, prefix.kv):
            x = block(x, time_emb, kv, prefix.bias, pointer)
        return self.expert.action_out(self.expert.norm_out(x))

    def flow_loss(self, batch: TrainBatch, generator: torch.Generator | None = None) -> Tensor:
        return self.flow_loss_and_hidden(batch, generator)[0]

    def ground(self, tokens: Tensor, mask: Tensor) -> Tensor:
        """The grounding head on the prefix output: mean over the prompt tokens -> (B, grounding_dim)."""
        if not self.cfg.grounding_dim:
            raise ValueError("this model has no grounding head (grounding_dim = 0)")
        start = tokens.shape[1] - self.cfg.max_prompt_len  # image tokens, state, then the prompt
        text, keep = tokens[:, start:], mask[:, start:, None].to(tokens.dtype)
        return self.prefix.grounding_head((text * keep).sum(1) / keep.sum(1).clamp_min(1.0))

    def flow_and_grounding_loss(self, batch: TrainBatch, generator: torch.Generator | None = None
                                ) -> tuple[Tensor, Tensor]:
        """Per-sample flow loss and grounding regression loss (mean squared error over the labelled
        coordinates), one prefix pass."""
        losses = self.co_training_losses(batch, generator, ("grounding",))
        return losses["flow"], losses["grounding"]

    def co_training_losses(self, batch: TrainBatch, generator: torch.Generator | None = None,
                           heads: Sequence[str] = (), gray_share: float = 1.0, flat_share: float = 1.0
                           ) -> dict[str, Tensor]:
        """Per-sample losses of one forward: "flow", and those of the co-training `heads` named
        ("grounding": the prefix's localisation regression; "kinds": the encoder's kind head;
        "gray_kinds": the same head on luminance-only copies of the images (`grayscale`), on a
        random `gray_share` of the rows only (at least one; its tensor has one loss per row drawn):
        the second encoder pass over every row costs two-thirds of a step, `bench/copy_losses.py`;
        "colours": its colour head; "flat_colours": that head on copies flattened to the encoder's
        cells (`cell_flattened`), on a random `flat_share` of the rows likewise; "words": the
        prefix's word-cell head; "flat_words": with the word gate, its colour words' cell loss on
        those same flattened copies (one encoder pass for both); "key_colours": the colour key's
        every colour on the cells that hold a coloured thing (`key_colour_loss`); "pointing": the expert's first
        cross-attention head on the thing to grasp)."""
        unknown = set(heads) - set(CO_TRAINING_HEADS)
        if unknown:
            raise ValueError(f"unknown co-training heads {sorted(unknown)}; this model has {', '.join(CO_TRAINING_HEADS)}")
        for name, share in (("gray_share", gray_share), ("flat_share", flat_share)):
            if not 0.0 < share <= 1.0:
                raise ValueError(f"{name} must be in (0, 1], got {share}")
        rows = batch.actions.shape[0]
        if "grounding" in heads:
            if not self.cfg.grounding_dim:
                raise ValueError("this model has no grounding head (grounding_dim = 0)")
            if batch.grounding is None:
                raise ValueError("the batch has no grounding labels (data generated without them?)")
            if batch.grounding.shape != (rows, self.cfg.grounding_dim):
                raise ValueError(f"grounding labels of shape {tuple(batch.grounding.shape)}, the head predicts "
                                 f"({rows}, {self.cfg.grounding_dim})")
        if "kinds" in heads or "gray_kinds" in heads:
            if not self.cfg.object_kinds:
                raise ValueError("this model has no kind head (object_kinds = 0)")
            if batch.objects is None:
                raise ValueError("the batch has no object labels (data generated without them?)")
            missing = [c for c in self.cfg.cameras if c not in batch.objects]
            if missing:
                raise ValueError(f"the batch has no object labels for cameras {missing}")
        if "words" in heads:
            if not (self.cfg.kind_words or self.cfg.colour_words):
                raise ValueError("this model has no word-cell head (kind_words and colour_words are empty)")
            if batch.objects is None:
                raise ValueError("the batch has no object labels (data generated without them?)")
            if self.cfg.colour_words and any(o.shape[-1] < 4 for o in batch.objects.values()):
                raise ValueError("the word-cell head's colour words need colour labels (object labels of 4 columns)")
            missing = [c for c in self.cfg.cameras if c not in batch.objects]
            if missing:
                raise ValueError(f"the batch has no object labels for cameras {missing}")
        if "flat_words" in heads and not (self.cfg.word_gate and self.cfg.colour_words):
            raise ValueError("flat_words needs the word gate with colour words (word_gate, colour_words): "
                             "it trains the gate's colour words on flattened copies")
        if "key_colours" in heads and not self.cfg.colour_key:
            raise ValueError("key_colours needs the colour key (colour_key): it is the key's own loss")
        if {"colours", "flat_colours", "flat_words", "key_colours"} & set(heads):  # the losses that read the colour labels
            if {"colours", "flat_colours"} & set(heads) and not self.cfg.object_colours:
                raise ValueError("this model has no colour head (object_colours = 0)")
            if batch.objects is None or any(batch.objects[c].shape[-1] < 4 for c in self.cfg.cameras if c in batch.objects):
                raise ValueError("the batch has no colour labels (object labels of 4 columns; data generated without them?)")
            missing = [c for c in self.cfg.cameras if c not in batch.objects]
            if missing:
                raise ValueError(f"the batch has no object labels for cameras {missing}")
        pointer: list[Tensor] | None = None
        if "pointing" in heads:
            if batch.goal_places is None:
                raise ValueError("the batch has no goal places (data generated without them?)")
            missing = [c for c in self.cfg.cameras if c not in batch.goal_places]
            if missing:
                raise ValueError(f"the batch has no goal places for cameras {missing}")
            pointer = []
        flow, _, _, (tokens, mask), features = self._flow_pass(batch, generator, pointer=pointer)
        out = {"flow": flow}
        if pointer is not None:
            out["pointing"] = self.pointing_loss(pointer, batch.goal_places, features.mask)
        if "grounding" in heads:
            where = batch.grounding.to(flow.device, torch.float32)
            known = ~torch.isnan(where)  # NaN: no label at this frame (e.g. the object is in the gripper)
            err = (self.ground(tokens, mask) - where.nan_to_num()).pow(2) * known
            out["grounding"] = err.sum(1) / known.sum(1).clamp_min(1)
        if "kinds" in heads:
            out["kinds"] = self.kind_loss(features, batch.objects)
        # the copies' rows are drawn after the flow pass (gray first), so its noise is the one without a share
        if "gray_kinds" in heads:
            obs, objects, _ = share_of_rows(batch, gray_share, generator)
            out["gray_kinds"] = self.kind_loss(self.encode_images(grayscale(obs)), objects)
        if "colours" in heads:
            out["colours"] = self.colour_loss(features, batch.objects)
        if "flat_colours" in heads or "flat_words" in heads:
            obs, objects, prompts = share_of_rows(batch, flat_share, generator)
            flat = self.encode_images(cell_flattened(obs, self.cfg.vision_grid))
            if "flat_colours" in heads:
                out["flat_colours"] = self.colour_loss(flat, objects)
            if "flat_words" in heads:
                logits = self.gate_logits(flat, self.tokenizer(prompts)[0])
                out["flat_words"] = self.word_cell_loss(logits, flat.mask, prompts, objects, colours_only=True)
        if "words" in heads:
            if self.cfg.word_gate:
                logits = self.gate_logits(features, self.tokenizer(batch.prompts)[0])
            else:
                logits = self.word_cell_logits(tokens)
            out["words"] = self.word_cell_loss(logits, features.mask, batch.prompts, batch.objects)
        if "key_colours" in heads:
            out["key_colours"] = self.key_colour_loss(features, batch.objects)
        return out

    def gate_logits(self, features: ImageFeatures, ids: Tensor) -> Tensor:
        """(B, prompt length, image tokens): each prompt token's own embedding (no context), through
        the word gate's query, against the encoder's image tokens, scaled by 1/√width; with a colour
        key, a colour word's row is instead its colour's logits from the pixels (`ColourKey`)."""
        tokens = features.tokens
        ids = ids.to(tokens.device)
        query = self.prefix.word_gate.query(self.prefix.token_embed(ids))
        logits = query @ tokens.transpose(1, 2) / math.sqrt(self.cfg.width)
        if self.cfg.colour_key:
            if features.colour_logits is None:
                raise ValueError("this model has a colour key: its image features must carry colour_logits (encode_images)")
            colour = self.prefix.word_classes[ids] - len(self.cfg.kind_words)  # (B, T): colour word index, < 0: none
            keyed = torch.gather(features.colour_logits.transpose(1, 2), 1,
                                 colour.clamp_min(0)[:, :, None].expand(-1, -1, tokens.shape[1]))
            logits = torch.where((colour >= 0)[:, :, None], keyed, logits)
        return logits

    def word_cell_logits(self, tokens: Tensor) -> Tensor:
        """(B, prompt length, image tokens): each prompt token's word-cell query against every image
        token of the prefix output, scaled by 1/√width."""
        n_img = len(self.cfg.cameras) * self.cfg.grid ** 2
        text = tokens[:, n_img + 1:]
        if text.shape[1] != self.cfg.max_prompt_len:
            raise ValueError(f"prefix tokens of length {tokens.shape[1]}, expected {n_img + 1 + self.cfg.max_prompt_len}")
        query = self.prefix.word_cell_head(text)
        return query @ tokens[:, :n_img].transpose(1, 2) / math.sqrt(self.cfg.width)

    def word_cell_loss(self, logits: Tensor, image_mask: Tensor, prompts: Sequence[str],
                       objects: Mapping[str, Tensor], colours_only: bool = False) -> Tensor:
        """Per-sample binary cross-entropy of word-cell `logits` (`word_cell_logits`, or with the word
        gate `gate_logits`; (B, prompt length, image tokens)) against where the word's kind or
        colour stands (`kind_targets`, `colour_targets` of the labels), mean over the image tokens
        the policy gets and over the prompt tokens that name a label class; 0 for a prompt that
        names none. `colours_only`: the colour words alone count (images that show no kind). With a
        colour key, a colour word's cross-entropy counts only the cells that hold some object's
        centre (`occupied_cells`): the key tells colours, not things, so a same-coloured plate or
        an object's edge in the next cell is not held against it; which thing is the kind word's."""
        cfg, device = self.cfg, logits.device
        g, cams = cfg.grid, cfg.cameras
        maps = []  # (B, cams·g², classes), kinds then colours
        if cfg.kind_words:
            maps.append(torch.cat([kind_targets(objects[c].to(device, torch.float32), g, len(cfg.kind_words))
                                   for c in cams], dim=1))
        if cfg.colour_words:
            maps.append(torch.cat([colour_targets(objects[c].to(device, torch.float32), g, len(cfg.colour_words))
                                   for c in cams], dim=1))
        maps = torch.cat(maps, dim=-1)
        ids, text_mask = self.tokenizer(prompts)
        classes = self.prefix.word_classes[ids.to(device)]  # (B, T), numbered as `maps`' last axis
        named = (classes >= (len(cfg.kind_words) if colours_only else 0)) & text_mask.to(device)
        target = torch.gather(maps, 2, classes.clamp_min(0)[:, None, :].expand(-1, maps.shape[1], -1)).transpose(1, 2)
        bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
        seen = image_mask[:, None, :].to(bce.dtype).expand_as(bce)
        if cfg.colour_key:
            occupied = torch.cat([occupied_cells(objects[c].to(device, torch.float32), g) for c in cams], dim=1)
            colour_rows = (classes >= len(cfg.kind_words))[:, :, None]
            seen = torch.where(colour_rows, seen * occupied[:, None, :], seen)
        per_word = (bce * seen).sum(-1) / seen.sum(-1).clamp_min(1.0)
        return (per_word * named).sum(1) / named.sum(1).clamp_min(1)

    def key_colour_loss(self, features: ImageFeatures, objects: Mapping[str, Tensor]) -> Tensor:
        """Per-sample binary cross-entropy of the colour key's logits (`ImageFeatures.colour_logits`)
        against which colours stand in each cell (`colour_targets`), summed over the colours, mean
        over the cells that hold a coloured thing's centre, in every camera (0 for a sample with none).

        The word-cell loss trains a colour word only where a prompt names it, so "orange" meets a
        yellow thing as a negative only when a scene puts one beside the orange thing it names;
        this gives every colour every coloured cell. A food's cell (no colour label: a carrot is
        orange) and the table's are left out: the key says what colour a thing wears, not whether
        it is one."""
        if features.colour_logits is None:
            raise ValueError("this model has no colour key: its image features carry no colour_logits")
        device, classes = features.colour_logits.device, len(self.cfg.colour_words)
        targets = torch.cat([colour_targets(objects[c].to(device, torch.float32), self.cfg.grid, classes)
                             for c in self.cfg.cameras], dim=1)  # (B, cams·g², colours)
        coloured = targets.amax(-1)  # (B, cams·g²): a cell that holds some coloured thing's centre
        bce = F.binary_cross_entropy_with_logits(features.colour_logits, targets, reduction="none").sum(-1)
        return (bce * coloured).sum(1) / coloured.sum(1).clamp_min(1.0)

    def kind_loss(self, features: ImageFeatures, objects: Mapping[str, Tensor]) -> Tensor:
        """Per-sample binary cross-entropy of the kind head on every handed-on image token against
        which kinds stand in its cell (`kind_targets`): summed over kinds, mean over tokens and
        cameras (every camera's image, given to the policy or not: each is a real rendering)."""
        if not self.cfg.object_kinds:
            raise ValueError("this model has no kind head (object_kinds = 0)")
        return self._cell_loss(self.vision.kind_head, features, objects, self.cfg.object_kinds, kind_targets)

    def colour_loss(self, features: ImageFeatures, objects: Mapping[str, Tensor]) -> Tensor:
        """As `kind_loss`, for the colour head against which colours stand in each token's cell
        (`colour_targets`): one linear read-out of a colour for every kind."""
        if not self.cfg.object_colours:
            raise ValueError("this model has no colour head (object_colours = 0)")
        return self._cell_loss(self.vision.colour_head, features, objects, self.cfg.object_colours, colour_targets)

    def _cell_loss(self, head: nn.Module, features: ImageFeatures, objects: Mapping[str, Tensor], classes: int,
                   targets_of) -> Tensor:
        batch, g, cams = features.tokens.shape[0], self.cfg.grid, self.cfg.cameras
        logits = head(features.tokens).view(batch, len(cams), g * g, classes)
        device = features.tokens.device
        targets = torch.stack([targets_of(objects[c].to(device, torch.float32), g, classes) for c in cams], dim=1)
        bce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
        return bce.sum(-1).mean(dim=(1, 2))

    def pointing_cells(self, goal_places: Mapping[str, Tensor], image_mask: Tensor) -> Tensor:
        """(B, prefix length) bool: the image tokens whose cell holds the thing to grasp, in every
        camera that sees it and that the policy gets (absent cameras' tokens are masked keys)."""
        batch, g = image_mask.shape[0], self.cfg.grid
        n_img = g * g
        length = image_mask.shape[1] + 1 + self.cfg.max_prompt_len
        cells = torch.zeros(batch, length, dtype=torch.bool, device=image_mask.device)
        rows = torch.arange(batch, device=image_mask.device)
        for i, cam in enumerate(self.cfg.cameras):
            place = goal_places[cam].to(image_mask.device, torch.float32)
            seen = ~torch.isnan(place).any(-1) & image_mask[:, i * n_img]
            rc = (place.nan_to_num(0.0) * g).floor().long().clamp(0, g - 1)
            cells[rows[seen], (i * n_img + rc[:, 0] * g + rc[:, 1])[seen]] = True
        return cells

    def pointing_loss(self, pointer: Sequence[Tensor], goal_places: Mapping[str, Tensor], image_mask: Tensor) -> Tensor:
        """Per-sample −log of the attention mass that the first cross-attention head of every expert
        block (`pointer`: (B, horizon, L) each) puts on the thing to grasp's cells (`pointing_cells`),
        mean over blocks and action tokens; 0 for rows with no label (held, or seen by no camera)."""
        cells = self.pointing_cells(goal_places, image_mask)
        mass = torch.stack([(p * cells[:, None, :]).sum(-1) for p in pointer])  # (blocks, B, horizon)
        loss = -mass.clamp_min(1e-6).log().mean(dim=(0, 2))
        return loss * cells.any(1)

    def flow_loss_and_hidden(self, batch: TrainBatch, generator: torch.Generator | None = None,
                             hidden_layer: int | None = None) -> tuple[Tensor, Tensor | None, Tensor]:
        """Per-sample flow loss, the image tokens after prefix block `hidden_layer` (or None),
        and the image-token mask (for alignment losses such as Spatial Forcing)."""
        return self._flow_pass(batch, generator, hidden_layer)[:3]

    def _flow_pass(self, batch: TrainBatch, generator: torch.Generator | None, hidden_layer: int | None = None,
                   pointer: list[Tensor] | None = None):
        """One training forward: (per-sample flow loss, hidden image tokens, image mask, (prefix tokens, mask),
        image features); `pointer` gets the expert's pointing-head probabilities (`velocity`)."""
        actions = batch.actions.to(self.expert.pos.device, torch.float32)
        features = self.encode_images(batch.obs)
        tokens, mask, hidden = self.prefix_tokens(features, batch.prompts, batch.obs.state, return_layer=hidden_layer)
        prefix = self._make_prefix(tokens, mask)
        noise = torch.randn(actions.shape, generator=generator, device=actions.device)
        t = sample_flow_time(actions.shape[0], generator=generator, device=actions.device)
        x_t, target = flow_matching_pair(actions, noise, t)
        loss = (self.velocity(prefix, x_t, t, pointer) - target).pow(2).mean(dim=(1, 2))
        return loss, hidden, features.mask, (tokens, mask), features

    def vision_prefixes(self) -> tuple[str, ...]:
        """The name prefixes of θ_v: the encoder, and the colour key where there is one (it reads the
        pixels as the encoder does, so it is anchored, frozen or trained with it)."""
        return ("vision.",) + (("prefix.word_gate.colour_key.",) if self.cfg.colour_key else ())

    def vision_parameters(self) -> list[str]:
        return [n for n, _ in self.named_parameters() if n.startswith(self.vision_prefixes())]

    def lora_groups(self) -> dict[str, str]:
        return {"vlm": VLM_LORA_PATTERN, "action_expert": EXPERT_LORA_PATTERN}

    def projection_patterns(self) -> tuple[str, ...]:
        return ("expert.action_in.*", "expert.action_out.*", "expert.time_mlp_in.*", "expert.time_mlp_out.*",
                "prefix.state_proj.*")

    def forward(self, batch: TrainBatch, generator: torch.Generator | None = None,
                with_grounding: bool = False, heads: Sequence[str] = (), gray_share: float = 1.0,
                flat_share: float = 1.0) -> Tensor | tuple[Tensor, Tensor] | dict[str, Tensor]:
        """Per-sample flow loss (with_grounding: and grounding loss; heads: every loss by name,
        `co_training_losses`): the trainer calls the module, so DDP wrappers see a forward."""
        if heads:
            return self.co_training_losses(batch, generator, heads, gray_share, flat_share)
        if with_grounding:
            return self.flow_and_grounding_loss(batch, generator)
        return self.flow_loss(batch, generator)

    # ---- checkpoints ------------------------------------------------------------------------
    def save_pretrained(self, path: str | Path, metadata: dict | None = None) -> None:
        """Write `config.json` + `model.safetensors` (+ `metadata.json`) atomically into `path`."""
        path = Path(path)
        tmp = path.with_name(f".{path.name}.tmp")
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
        atomic_write_bytes(tmp / "config.json", self.cfg.to_json().encode())
        save_tensors(tmp / "model.safetensors", self.state_dict(), {"format": "delock-tiny"})
        if metadata is not None:
            atomic_write_json(tmp / "metadata.json", metadata)
        replace_dir(tmp, path)

    @classmethod
    def from_pretrained(cls, path: str | Path) -> "TinyVLA":
        path = Path(path)
        if not (path / "config.json").is_file():
            raise CheckpointError(f"{path} is not a tiny-VLA checkpoint (no config.json)")
        try:
            cfg = TinyVLAConfig.from_json((path / "config.json").read_text())
        except (ValueError, TypeError) as err:
            raise CheckpointError(f"corrupt config in {path}: {err}") from err
        model = cls(cfg)
        load_into(model, load_tensors(path / "model.safetensors"), source=str(path))
        return model.eval()
