"""Sizes of the tiny VLA. Frozen and validated; serialized as JSON beside the weights."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class TinyVLAConfig:
    # Inputs
    cameras: tuple[str, ...] = ("third_person", "wrist")
    image_size: int = 64
    state_dim: int = 3                  # the tabletop: end-effector x, y and gripper aperture
    action_dim: int = 3
    horizon: int = 10
    words: tuple[str, ...] = ()          # the tokenizer's word vocabulary (from the suite grammar)
    max_prompt_len: int = 24
    # Visual encoder (θ_v): convolutional stem + patch embedding to a 4×4 grid per camera, then ViT blocks
    stem_channels: tuple[int, ...] = (16, 32, 48)
    vision_depth: int = 1
    # Tokens the encoder hands on: each m × m block of its grid becomes one token (concatenated,
    # then projected: SmolVLM's pixel shuffle), so the encoder sees a fine grid while the prefix
    # and the expert pay for a coarse one. 1 = no merge.
    token_merge: int = 1
    # Prefix ("language backbone"): bidirectional over [image tokens; state token; prompt tokens]
    width: int = 64
    heads: int = 4
    prefix_depth: int = 2
    # Action expert: self-attention over the chunk + cross-attention to the prefix, adaptive norm on t
    expert_width: int = 64
    expert_depth: int = 2
    mlp_ratio: int = 2
    # Grounding head on the prefix (pi0.5-style localisation co-training): predicts, from the prompt
    # tokens, where the goal's things are (0 = no head). Trained in pre-training only.
    grounding_dim: int = 0
    # Kind head on the encoder's tokens (pi0.5's detection co-training, in miniature): which object
    # kinds stand in each token's image cell, `object_kinds` classes (0 = no head). Pre-training only.
    object_kinds: int = 0
    # Colour head beside it: which colours stand in each token's image cell, `object_colours`
    # classes (0 = no head), one code for a colour whatever kind wears it. Pre-training only.
    object_colours: int = 0
    # Word-cell head on the prefix (GLIP's word-region alignment, in miniature): each prompt token
    # that names a kind of `kind_words` or a colour of `colour_words` (the object labels' class
    # names, in index order) must pick out the image cells where that kind or colour stands, so
    # every attribute word keeps its own grounding beside the others (() and (): no head).
    kind_words: tuple[str, ...] = ()
    colour_words: tuple[str, ...] = ()
    # Word gate (instead of the word-cell head): each kind or colour word's own embedding, out of
    # context, is matched against the encoder's image tokens (a linear read-out, as the kind and
    # colour heads); the matches of a noun phrase's words (a run of such words: "red ball") are
    # multiplied, and each image token gets its phrase's product times a learned vector (zero at
    # first) before the prefix. "red ball" then marks the cells that are red and a ball however
    # rarely the two were seen together; trained by the word-cell loss and the flow loss.
    word_gate: bool = False
    # Cell colour: each encoder token also gets its cell's mean colour (the image averaged over the
    # cell, as `model.cell_flattened` computes it) through a small MLP of its own, added after the
    # encoder's blocks (its output layer zero at first, so a fresh one leaves the model's function
    # as it was): a colour feature that no kind shapes, the same on a green ball as on a green cup.
    cell_colour: bool = False
    # Colour key for the word gate's colour words: a colour word is matched not against the
    # encoder's tokens but against each token's cell as its pixels alone say (a per-pixel MLP
    # gives each 2 × 2 block a logit per colour word; a cell's is its blocks' largest): whether
    # some part of the cell wears that colour, which no shape enters, so "green" finds a green
    # ball as it finds a green cup. The kind words keep the encoder's tokens.
    colour_key: bool = False
    # Colour words through the gate only: in the prefix's text every colour word is replaced by one
    # learned "a colour" embedding, so which colour is meant reaches the policy only as the gate's
    # marks (with the colour key: from the pixels), never as a word the prefix could bind to the
    # kinds it saw that colour on.
    colours_by_gate: bool = False
    # The colour key also sees each image's mean colour (mostly the table, under the set-up's light
    # and tint): a colour told against the scene's light, as a pixel alone cannot (orange under a
    # green-gained tint is yellow's RGB). Still no shape: one reference per image.
    colour_reference: bool = False
    # The colour key's input gain: each block's RGB in [-1, 1] times this before the key's first
    # layer. Orange lies between red and yellow, and telling it apart needs a steep boundary, which
    # Adam's steps of lr reach only slowly at a unit gain (experiments/colour_key_fit.py).
    colour_key_gain: float = 1.0

    def __post_init__(self) -> None:
        if not self.cameras:
            raise ValueError("at least one camera is needed")
        grid = self.image_size // 2 ** (len(self.stem_channels) + 1)
        if grid < 1 or self.image_size % 2 ** (len(self.stem_channels) + 1):
            raise ValueError(
                f"image_size {self.image_size} must be divisible by 2^{len(self.stem_channels) + 1} (the stem's strides)"
            )
        if self.token_merge < 1 or grid % self.token_merge:
            raise ValueError(f"token_merge={self.token_merge} must be >= 1 and divide the encoder's grid ({grid})")
        for name in ("width", "expert_width"):
            if getattr(self, name) % self.heads:
                raise ValueError(f"{name}={getattr(self, name)} must be divisible by heads={self.heads}")
        if self.grounding_dim < 0:
            raise ValueError(f"grounding_dim must be >= 0, got {self.grounding_dim}")
        if self.object_kinds < 0:
            raise ValueError(f"object_kinds must be >= 0, got {self.object_kinds}")
        if self.object_colours < 0:
            raise ValueError(f"object_colours must be >= 0, got {self.object_colours}")
        if (self.kind_words or self.colour_words) and not set(self.kind_words + self.colour_words) & set(self.words):
            raise ValueError("kind_words/colour_words name no word of the vocabulary: the word-cell head would learn nothing")
        if self.word_gate and not (self.kind_words or self.colour_words):
            raise ValueError("word_gate needs kind_words/colour_words: the words it matches against the image")
        if self.colour_key and not (self.word_gate and self.colour_words):
            raise ValueError("colour_key needs the word gate with colour words (word_gate, colour_words): it is their key")
        if self.colour_reference and not self.colour_key:
            raise ValueError("colour_reference needs colour_key: it is the key's reference")
        if not self.colour_key_gain > 0:
            raise ValueError(f"colour_key_gain must be > 0, got {self.colour_key_gain}")
        if self.colour_key_gain != 1.0 and not self.colour_key:
            raise ValueError("colour_key_gain needs colour_key: it is the key's input gain")
        if self.colours_by_gate and not (self.word_gate and self.colour_words):
            raise ValueError("colours_by_gate needs the word gate with colour words (word_gate, colour_words): "
                             "the gate is then the colour words' only way in")
        for name in ("state_dim", "action_dim", "horizon", "max_prompt_len", "mlp_ratio", "prefix_depth", "expert_depth"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")

    @property
    def vision_grid(self) -> int:
        """Side of the visual encoder's own token grid per camera."""
        return self.image_size // 2 ** (len(self.stem_channels) + 1)

    @property
    def grid(self) -> int:
        """Side of the token grid per camera that the prefix sees (after `token_merge`)."""
        return self.vision_grid // self.token_merge

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> "TinyVLAConfig":
        presets = {
            "debug": dict(image_size=16, stem_channels=(8,), width=16, heads=2, expert_width=16,
                          vision_depth=1, prefix_depth=1, expert_depth=1, max_prompt_len=32),
            "base": {},
        }
        if name not in presets:
            raise ValueError(f"unknown size {name!r}; choose from {sorted(presets)}")
        return cls(**{**presets[name], **overrides})

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2)

    @classmethod
    def from_json(cls, text: str) -> "TinyVLAConfig":
        raw = json.loads(text)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(raw) - known
        if unknown:
            raise ValueError(f"unknown config fields {sorted(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in raw.items()})
