"""Pre-train the embedded generalist on the suite's broad distribution: `delock pretrain`.

`--suite tabletop` (default) or `--suite libero`: the demos come from the suite's own generator
(source "pretrain") and the model is sized from them (state, action, image size, cameras).

Where the demos carry grounding labels (the tabletop suite's: where the prompt's object and
target are), the loss adds `grounding_weight` × the prefix's grounding loss, so the prompt tokens
must locate what the words name, and a share `first_frame_share` of every batch comes from the
episodes' first frames, where nothing but the words says which object to go for (later frames
let the arm's heading give the answer away). On the tabletop suite each scene is recorded under
`instructions_per_scene` of its instructions (contrast pairs: the same images, another object
named), so a scene's layout cannot stand in for its words. See docs/model_card.md for why each
is needed.

Writes <out>/model (config.json + model.safetensors + metadata.json), the trainer's
metrics.jsonl and loss.png. The shipped checkpoint in
delock/assets/generalist was produced by this command (see docs/model_card.md).

Data parallel over local processes with `--processes N`: the demos are generated once, saved
uncompressed under <out>/.frames (removed at the end) and mapped read-only by every process, so
their frames are in memory once; each process trains on its share of every batch (delock.train)
and the main process writes the outputs. Under an outside `torchrun` / `accelerate launch` every
process generates the same demos itself.
"""

from __future__ import annotations

import dataclasses
import os
import re
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import torch

from delock.backends.tiny import TinyVLA, TinyVLAConfig
from delock.backends.tiny.backend import TINY
from delock.batches import DatasetBatches
from delock.data import DemoDataset
from delock.run import RunRecord
from delock.suites.registry import DEFAULT_SUITE, SUITES, get_suite
from delock.train import TrainConfig, plot_loss_curve, train


# The suite-specific options of PretrainConfig and their defaults (a suite that does not list an
# option in its `pretrain_options` refuses a value other than the default).
SUITE_OPTION_DEFAULTS = {"instructions_per_scene": 1, "recovery_share": 0.0, "grip_timing": "arrive",
                         "landing_speed": 1.0,
                         "contrast_share": 0.0, "hold_out": False, "hold_out_scenes": False, "broad_mix": "base", "setup_range": None,
                         "contrast_focus": None, "contrast_focus_share": 0.5, "contrast_focus_mirrors": False}


@dataclass(frozen=True)
class PretrainConfig:
    """Pre-train the tiny generalist VLA."""

    suite: str = DEFAULT_SUITE     # tabletop or libero (suites.registry.SUITES)
    episodes: int = 6000
    data_seed: int = 0
    steps: int = 36000
    batch_size: int = 32
    lr: float = 1e-3
    warmup_steps: int = 500
    ema_decay: float = 0.0         # an exponential moving average of the weights is the saved model (0: the last weights)
    size: str = "base"
    action_repr: Literal["delta", "absolute"] = "absolute"
    out: Path = Path("runs/generalist")
    seed: int = 0
    threads: int = 1
    image_size: int = 64           # camera images, square (the suite's renderer)
    sim_workers: int = 2           # simulator processes (LIBERO only)
    grounding_weight: float = 5.0  # grounding loss weight where labelled (0: none; model card "Binding the concept words")
    # the encoder's kind loss weight where the demos label objects (0: none, no kind head; model card
    # "What the encoder hands on"): each image token must say which kinds stand in its cell
    kind_weight: float = 0.0
    # with the kind head: its loss again on luminance-only copies of the images (0: none; model card
    # "A deeper prefix, weight averages and a word gate"): the encoder saw every kind in a few
    # colours only and calls a held-out green ball no ball at all; without hue it must tell kinds
    # by shape, and no held-out kind × colour composition is shown
    gray_kind_weight: float = 0.0
    # the share of each batch's rows whose gray copies that loss sees (a random draw per step): the
    # second encoder pass over every row costs two-thirds of a step, over a quarter of them a fifth,
    # for the same expected gradient (bench/copy_losses.py)
    gray_share: float = 1.0
    # the encoder's colour loss weight, likewise (0: none, no colour head; model card "Screening
    # stage-2 changes by fine-tuning"): each image token must say which colours stand in its cell,
    # one linear read-out for a colour on every kind
    colour_weight: float = 0.0
    # with the colour head: its loss again on copies whose every encoder cell is flattened to its
    # mean colour (0: none; `model.cell_flattened`), the mirror of the gray copies: colours told
    # without shape, and no kind shown, so no held-out kind × colour composition either
    flat_colour_weight: float = 0.0
    # with the word gate: its colour words' cell loss on the same flattened copies (0: none): a
    # colour word must find its colour where no kind shows, so that "green" matches a green thing
    # of a kind it was never seen on
    flat_word_weight: float = 0.0
    flat_share: float = 1.0        # the share of each batch's rows whose flattened copies those losses see
    # the prefix's word-cell loss weight, likewise (0: none, no head; model card "Screening stage-2
    # changes by fine-tuning"): each prompt word that names a kind or a colour must pick out the
    # image cells where it stands (`TinyVLA.word_cell_loss`)
    word_weight: float = 0.0
    # with --word-weight: the word gate instead of the word-cell head (`TinyVLAConfig.word_gate`):
    # the word-cell loss then trains each word's out-of-context match, whose per-phrase product
    # marks the image tokens before the prefix
    word_gate: bool = False
    # each encoder token also gets its cell's mean colour through its own small MLP
    # (`TinyVLAConfig.cell_colour`; zero at first, so it can be added to a checkpoint by --init)
    cell_colour: bool = False
    # with --word-gate: its colour words matched on each cell's pixels alone (`TinyVLAConfig.colour_key`,
    # a per-pixel MLP, a cell its blocks' largest logit), the kind words on the encoder's tokens as before
    colour_key: bool = False
    # with --word-gate: the prefix's text has one "a colour" embedding for every colour word, so the
    # colours reach the policy as the gate's marks only (`TinyVLAConfig.colours_by_gate`)
    colours_by_gate: bool = False
    # with --colour-key: the key also sees each image's mean colour, a reference for the light
    # (`TinyVLAConfig.colour_reference`)
    colour_reference: bool = False
    # with --colour-key: its input gain (`TinyVLAConfig.colour_key_gain`; 1: none)
    colour_key_gain: float = 1.0
    # with --colour-key: the key's own loss weight (0: none; `TinyVLA.key_colour_loss`): every colour
    # on every cell that holds a coloured thing, whatever the prompt names
    key_colour_weight: float = 0.0
    # the action expert's pointing loss weight where the demos say where the thing to grasp is in
    # each image (0: none; model card "A contrast focus, and a pointing loss"): its first
    # cross-attention head must attend there
    pointing_weight: float = 0.0
    first_frame_share: float = 0.25  # batch share at episodes' first frames (model card "Binding the concept words")
    grip_frame_share: float = 0.0    # share at the frames just before the expert closes or opens the gripper
    instructions_per_scene: int | None = None  # tabletop: each scene under this many instructions (None: 2; LIBERO 1)
    recovery_share: float = 0.0    # tabletop: share of episodes with one executed gripper slip and its recovery
    grip_timing: Literal["arrive", "settle"] = "arrive"  # tabletop: the expert grips on landing, or a step later
    landing_speed: float = 1.0     # tabletop: the expert's speed share within a step of what it grips (SuiteConfig)
    # tabletop: share of the broad scenes drawn from the grammar's contrast cells (`delock generalize`'s kinds of
    # scene, held-out cells excluded)
    contrast_share: float = 0.0
    hold_out: bool = False         # tabletop: scenes showing a held-out composition are drawn again
    # tabletop, with hold_out: a scene drawn again when any of its instructions shows one (SuiteConfig)
    hold_out_scenes: bool = False
    # tabletop: `delock generalize` reports (generalize.json, validation seeds); a share `contrast_focus_share`
    # of the contrast scenes draws their training cells by their misses, summed over the reports (held-out
    # cells never; model card "Look-alikes")
    contrast_focus: tuple[Path, ...] | None = None
    contrast_focus_share: float = 0.5
    # tabletop: the focus may also weigh the cells whose mirror is held out by its prompt alone (the banana on
    # the right beside one on the left); needs a broad mix that draws them (`held_out_mirrors`). False: as v7
    contrast_focus_mirrors: bool = False
    broad_mix: str = "base"        # tabletop: how the broad scenes are drawn (suites.tabletop.pretrain.BROAD_MIXES)
    # tabletop: each scene in a set-up drawn from this range (suites.tabletop.setup.SETUP_RANGES; None: the default set-up)
    setup_range: str | None = None
    init: Path | None = None       # start from this checkpoint (same model config) instead of from scratch
    # the visual encoder's stride-2 conv channels (None: the size's own); each conv fewer doubles the
    # token grid's side: at 64 px, (16, 48) gives 8 × 8 image tokens per camera instead of 4 × 4
    stem_channels: tuple[int, ...] | None = None
    # each m × m block of the encoder's grid handed on as one token (None: the size's own, no merge):
    # with (16, 48), 2 lets the encoder see 8 × 8 while the prefix and the expert get 4 × 4 tokens
    token_merge: int | None = None
    # the action expert's width (None: the size's own, 64 at base; a multiple of the heads); the
    # expert is the part that turns the prefix's "where" into waypoints, and a cheap one to widen
    expert_width: int | None = None
    # the prefix's block count (None: the size's own, 2 at base). With --init from a shallower prefix
    # the new blocks are appended as identities (zero output projections), so training starts from
    # exactly the checkpoint's function: a deeper prefix without a new stage 1
    prefix_depth: int | None = None
    # data parallel over this many local processes (each `threads` torch threads, its share of
    # every batch; torch's elastic launcher, as torchrun): 2 uses both cores of a 2-core machine
    processes: int = 1

    def __post_init__(self) -> None:
        if self.processes < 1:
            raise ValueError(f"processes must be >= 1, got {self.processes}")
        if self.batch_size % self.processes:
            raise ValueError(f"batch_size {self.batch_size} does not split over {self.processes} processes")
        if self.grounding_weight < 0:
            raise ValueError(f"grounding_weight must be >= 0, got {self.grounding_weight}")
        if self.kind_weight < 0:
            raise ValueError(f"kind_weight must be >= 0, got {self.kind_weight}")
        if self.colour_weight < 0:
            raise ValueError(f"colour_weight must be >= 0, got {self.colour_weight}")
        # the losses on copies of the images: each weight and what it needs, each share and the losses that see it
        for copy, needs, what in (("gray_kind_weight", "kind_weight", "the kind head on gray copies"),
                                  ("flat_colour_weight", "colour_weight", "the colour head on flattened copies"),
                                  ("flat_word_weight", "word_gate", "the gate's colour words on flattened copies")):
            weight = getattr(self, copy)
            if weight < 0:
                raise ValueError(f"{copy} must be >= 0, got {weight}")
            if weight > 0 and not getattr(self, needs):
                flag = "--word-gate" if needs == "word_gate" else f"--{needs.replace('_', '-')} > 0"
                raise ValueError(f"{copy} needs {flag}: it trains {what}")
        for share, users in (("gray_share", ("gray_kind_weight",)), ("flat_share", ("flat_colour_weight", "flat_word_weight"))):
            rows = getattr(self, share)
            if not 0.0 < rows <= 1.0:
                raise ValueError(f"{share} must be in (0, 1], got {rows}")
            if rows < 1.0 and not any(getattr(self, u) > 0 for u in users):
                flags = " or ".join(f"--{u.replace('_', '-')}" for u in users)
                raise ValueError(f"{share} needs {flags} > 0: it is the share of rows those losses see")
        if self.word_weight < 0:
            raise ValueError(f"word_weight must be >= 0, got {self.word_weight}")
        for flag in ("colour_key", "colours_by_gate"):
            if getattr(self, flag) and not self.word_gate:
                raise ValueError(f"{flag} needs --word-gate: it changes how the gate's colour words are read")
        if self.colour_reference and not self.colour_key:
            raise ValueError("colour_reference needs --colour-key: it is the key's reference")
        if not self.colour_key_gain > 0:
            raise ValueError(f"colour_key_gain must be > 0, got {self.colour_key_gain}")
        if self.key_colour_weight < 0:
            raise ValueError(f"key_colour_weight must be >= 0, got {self.key_colour_weight}")
        for flag, active in (("colour_key_gain", self.colour_key_gain != 1.0), ("key_colour_weight", self.key_colour_weight > 0)):
            if active and not self.colour_key:
                raise ValueError(f"{flag} needs --colour-key: it belongs to the key")
        if self.word_gate and not self.word_weight > 0:
            raise ValueError("word_gate needs --word-weight > 0: the word-cell loss is what teaches each word its cells")
        if self.pointing_weight < 0:
            raise ValueError(f"pointing_weight must be >= 0, got {self.pointing_weight}")
        if not 0.0 <= self.first_frame_share <= 1.0:
            raise ValueError(f"first_frame_share must be in [0, 1], got {self.first_frame_share}")
        if not 0.0 <= self.grip_frame_share <= 1.0 - self.first_frame_share:
            raise ValueError(f"grip_frame_share must be in [0, 1 - first_frame_share], got {self.grip_frame_share}")
        suite = get_suite(self.suite)
        for weight, label, flag, what in ((self.kind_weight, "objects", "--kind-weight", "object labels"),
                                          (self.colour_weight, "objects", "--colour-weight", "object labels"),
                                          (self.word_weight, "objects", "--word-weight", "object labels"),
                                          (self.pointing_weight, "goal_places", "--pointing-weight", "goal places")):
            if weight > 0 and label not in suite.demo_labels:
                raise ValueError(f"{flag} {weight}: the {self.suite} demos carry no {what}")
        if self.instructions_per_scene is None:  # resolved here, so the checkpoint's metadata records it
            object.__setattr__(self, "instructions_per_scene", suite.default_instructions_per_scene)
        if not 1 <= self.instructions_per_scene <= 4:
            raise ValueError(f"instructions_per_scene must be in [1, 4], got {self.instructions_per_scene}")
        if not 0.0 <= self.recovery_share <= 1.0:
            raise ValueError(f"recovery_share must be in [0, 1], got {self.recovery_share}")
        if not 0.0 <= self.contrast_share <= 1.0:
            raise ValueError(f"contrast_share must be in [0, 1], got {self.contrast_share}")
        unsupported = [k for k, default in SUITE_OPTION_DEFAULTS.items()
                       if k not in suite.pretrain_options and getattr(self, k) != default]
        if unsupported:
            owners = [s.name for s in SUITES.values() if all(k in s.pretrain_options for k in unsupported)]
            raise ValueError(f"{', '.join(unsupported)} apply to the {' / '.join(owners) or 'no'} suite only, "
                             f"not {self.suite}")
        if not 0.0 < self.contrast_focus_share <= 1.0:
            raise ValueError(f"contrast_focus_share must be in (0, 1], got {self.contrast_focus_share}")
        if isinstance(self.contrast_focus, (str, os.PathLike)):  # one report, given from Python
            object.__setattr__(self, "contrast_focus", (Path(self.contrast_focus),))
        if self.contrast_focus is not None and not self.contrast_focus:
            raise ValueError("--contrast-focus needs at least one generalize report")
        for path in self.contrast_focus or ():
            if not Path(path).is_file():
                raise ValueError(f"--contrast-focus {path}: no such file")
        if self.contrast_focus is not None and not self.contrast_share > 0:
            raise ValueError("--contrast-focus needs contrast scenes: give --contrast-share > 0")
        if self.contrast_focus_mirrors and self.contrast_focus is None:
            raise ValueError("--contrast-focus-mirrors widens a contrast focus: give --contrast-focus too")
        if self.stem_channels is not None and any(c < 1 for c in self.stem_channels):
            raise ValueError(f"stem_channels must be positive, got {self.stem_channels}")
        if self.token_merge is not None and self.token_merge < 1:
            raise ValueError(f"token_merge must be >= 1, got {self.token_merge}")
        if self.expert_width is not None and self.expert_width < 1:
            raise ValueError(f"expert_width must be >= 1, got {self.expert_width}")
        if self.prefix_depth is not None and self.prefix_depth < 1:
            raise ValueError(f"prefix_depth must be >= 1, got {self.prefix_depth}")


def launch(cfg: PretrainConfig) -> Path:
    """The data generated once here, then training in cfg.processes local processes (what
    `torchrun --standalone` does) that map the same frames: one copy in memory, not one each."""
    from torch.distributed.launcher.api import LaunchConfig, elastic_launch

    t0 = time.time()
    data = generate(cfg)
    frames = Path(cfg.out) / ".frames"
    data.save(frames, overwrite=True, mappable=True)
    del data  # the workers map the saved frames; this process keeps no copy
    config = LaunchConfig(min_nodes=1, max_nodes=1, nproc_per_node=cfg.processes, run_id=f"delock-pretrain-{os.getpid()}",
                          rdzv_backend="c10d", rdzv_endpoint="localhost:0", max_restarts=0, start_method="spawn")
    os.environ.setdefault("OMP_NUM_THREADS", str(cfg.threads))
    try:
        return elastic_launch(config, train_on_frames)(cfg, frames, time.time() - t0, t0)[0]
    finally:
        shutil.rmtree(frames, ignore_errors=True)


def train_on_frames(cfg: PretrainConfig, frames: Path, t_data: float, t0: float) -> Path:
    """One training process of `launch`: the frames mapped read-only, shared with the others."""
    return pretrain_on(cfg, DemoDataset.load(frames, mmap=True), t_data, t0)


def generate(cfg: PretrainConfig):
    """The suite's pre-training episodes that cfg asks for."""
    suite = get_suite(cfg.suite)
    options = {field: getattr(cfg, option) for option, field in suite.pretrain_options.items()}
    suite_config = suite.config(image_size=cfg.image_size, action_repr=cfg.action_repr, sim_workers=cfg.sim_workers,
                                **options)
    print(f"generating {cfg.episodes} {cfg.suite} pre-training episodes (seed {cfg.data_seed}) ...")
    data = suite.generate_demos("pretrain", cfg.episodes, cfg.data_seed, suite_config)
    print(f"  {data.num_frames} frames")
    return data


def vocabulary(prompts) -> tuple[str, ...]:
    """Every word of the given prompts and of the benchmark's prompts, sorted."""
    from delock.suites.spec import TASKS

    words = set()
    for p in list(prompts) + [q for t in TASKS.values() for q in t.prompts]:
        words.update(re.findall(r"[a-z0-9'-]+", p.lower()))
    return tuple(sorted(words))


def co_trained_loss(weights: dict[str, float], gray_share: float = 1.0, flat_share: float = 1.0):
    """loss_fn for the trainer: flow loss + Σ weight · loss of each co-training head named
    ("grounding": the prefix's localisation head; "kinds": the encoder's kind head; "gray_kinds":
    it on luminance-only copies of a `gray_share` of the rows; "colours": its colour head;
    "flat_colours": it on cell-flattened copies of a `flat_share` of the rows; "words": the
    prefix's word-cell head; "flat_words": the word gate's colour words on those flattened copies;
    "key_colours": the colour key's every colour on the cells of coloured things;
    "pointing": the expert's first cross-attention head on the thing to grasp)."""
    if not weights or any(not w > 0 for w in weights.values()):
        raise ValueError(f"co-training weights must be > 0, got {weights}")
    for name, value in (("gray_share", gray_share), ("flat_share", flat_share)):
        if not 0.0 < value <= 1.0:
            raise ValueError(f"{name} must be in (0, 1], got {value}")
    heads = tuple(weights)
    share = ({"gray_share": gray_share} if "gray_kinds" in heads else {}) | (
        {"flat_share": flat_share} if {"flat_colours", "flat_words"} & set(heads) else {})

    def loss_fn(model, batch, generator):
        losses = {k: v.mean() for k, v in model(batch, generator, heads=heads, **share).items()}
        total = losses["flow"] + sum(w * losses[k] for k, w in weights.items())
        return total, {f"{k}_loss": v.item() for k, v in losses.items()}

    return loss_fn


def grounded_flow_loss(weight: float):
    """loss_fn for the trainer: flow loss + weight · grounding loss (the prefix's localisation head)."""
    if not weight > 0:
        raise ValueError(f"grounding weight must be > 0, got {weight}")
    return co_trained_loss({"grounding": weight})


# The co-training heads (and the zero-started cell-colour MLP, the gate's colour key and "a colour"
# embedding) a continued run may add or drop: config field -> parameter prefix.
CO_TRAINING_HEAD_FIELDS = {"object_kinds": "vision.kind_head.", "object_colours": "vision.colour_head.",
                           "kind_words": "prefix.word_cell_head.", "colour_words": "prefix.word_cell_head.",
                           "word_gate": "prefix.word_gate.", "cell_colour": "vision.cell_colour.",
                           "colour_key": "prefix.word_gate.colour_key.", "colours_by_gate": "prefix.word_gate.a_colour",
                           "colour_reference": "prefix.word_gate.colour_key.",
                           "colour_key_gain": "prefix.word_gate.colour_key."}


def with_fresh_heads(model: TinyVLA, cfg: TinyVLAConfig) -> TinyVLA:
    """`model`'s weights in a model of `cfg`, which differs from its config in the co-training heads'
    fields only (`CO_TRAINING_HEAD_FIELDS`): a head whose field changes starts fresh (or is dropped)."""
    same = dataclasses.replace(model.cfg, **{f: getattr(cfg, f) for f in CO_TRAINING_HEAD_FIELDS})
    if same != cfg:
        raise ValueError(f"with_fresh_heads: the configs differ in more than {', '.join(CO_TRAINING_HEAD_FIELDS)}")
    fresh = TinyVLA(cfg)
    renewed = tuple(p for f, p in CO_TRAINING_HEAD_FIELDS.items() if getattr(model.cfg, f) != getattr(cfg, f))
    heads = tuple(CO_TRAINING_HEAD_FIELDS.values())
    kept = fresh.state_dict()
    # a head the new config has no place for (the word-cell head once the word gate replaces it) is dropped
    own = {k: v for k, v in model.state_dict().items()
           if not k.startswith(renewed) and (k in kept or not k.startswith(heads))}
    head = {k: v for k, v in fresh.state_dict().items() if k.startswith(renewed)}
    fresh.load_state_dict(own | head)
    return fresh


def with_deeper_prefix(model: TinyVLA, depth: int) -> TinyVLA:
    """`model` with its prefix grown to `depth` blocks: the new ones appended after the old, each an
    identity at first (its attention's and MLP's output projections zero, so both residual branches
    add nothing) while its other weights start as a fresh block's; the model computes exactly what
    `model` did until training moves them."""
    if depth < model.cfg.prefix_depth:
        raise ValueError(f"with_deeper_prefix: cannot shrink a prefix of {model.cfg.prefix_depth} blocks to {depth}")
    grown = TinyVLA(dataclasses.replace(model.cfg, prefix_depth=depth))
    state = grown.state_dict() | model.state_dict()
    for i in range(model.cfg.prefix_depth, depth):
        for proj in ("attn.o_proj", "mlp.down_proj"):
            for p in ("weight", "bias"):
                state[f"prefix.blocks.{i}.{proj}.{p}"] = torch.zeros_like(state[f"prefix.blocks.{i}.{proj}.{p}"])
    grown.load_state_dict(state)
    return grown.train(model.training)



def machine() -> str:
    from delock.run import cpu_name

    return f"{cpu_name()}, {torch.get_num_threads()} torch thread(s), torch {torch.__version__}"


def data_shapes(data) -> dict:
    """The model's input/output sizes as the demo data have them (so each suite sizes its own model)."""
    cams = tuple(data.images)
    return {"cameras": cams, "image_size": int(data.images[cams[0]].shape[1]),
            "state_dim": int(data.state.shape[1]), "action_dim": int(data.actions_delta.shape[1])}


def _jsonable(value):
    """A config value as the run record stores it: paths (alone or in a tuple) as strings."""
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, tuple):
        return [_jsonable(v) for v in value]
    return value


def run(cfg: PretrainConfig) -> Path:
    if cfg.processes > 1 and "WORLD_SIZE" not in os.environ:
        return launch(cfg)
    t0 = time.time()
    data = generate(cfg)
    return pretrain_on(cfg, data, time.time() - t0, t0)


def pretrain_on(cfg: PretrainConfig, data, t_data: float, t0: float) -> Path:
    """Train the generalist cfg describes on `data` (generated from cfg, `t_data` seconds of the
    run that started at `t0`) and save it with its run record."""
    from accelerate import PartialState

    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    words = vocabulary(data.prompts)
    grounded = cfg.grounding_weight > 0 and data.grounding is not None
    if cfg.grounding_weight > 0 and not grounded:
        print(f"  the {cfg.suite} demos carry no grounding labels: training on the flow loss alone")
    kinds = cfg.kind_weight > 0  # the suite's demos carry object labels (checked in PretrainConfig)
    colours = cfg.colour_weight > 0
    words_grounded = cfg.word_weight > 0
    if (colours or words_grounded) and "object_colours" not in data.meta:
        raise ValueError("--colour-weight/--word-weight: these demos' object labels carry no colours (made before they did?)")
    sizes = {k: v for k, v in (("stem_channels", cfg.stem_channels), ("token_merge", cfg.token_merge),
                               ("expert_width", cfg.expert_width), ("prefix_depth", cfg.prefix_depth)) if v is not None}
    model_cfg = TinyVLAConfig.preset(cfg.size, words=words, **data_shapes(data), **sizes,
                                     grounding_dim=data.grounding.shape[1] if grounded else 0,
                                     object_kinds=len(data.meta["object_kinds"]) if kinds else 0,
                                     object_colours=len(data.meta["object_colours"]) if colours else 0,
                                     kind_words=tuple(data.meta["object_kinds"]) if words_grounded else (),
                                     colour_words=tuple(data.meta["object_colours"]) if words_grounded else (),
                                     word_gate=cfg.word_gate, cell_colour=cfg.cell_colour,
                                     colour_key=cfg.colour_key, colours_by_gate=cfg.colours_by_gate,
                                     colour_reference=cfg.colour_reference, colour_key_gain=cfg.colour_key_gain)
    if cfg.init is None:
        model = TinyVLA(model_cfg)
    else:
        model = TINY.load_base(cfg.init)
        if model.cfg.prefix_depth < model_cfg.prefix_depth:
            model = with_deeper_prefix(model, model_cfg.prefix_depth)
        heads_of = {f: getattr(model_cfg, f) for f in CO_TRAINING_HEAD_FIELDS}
        if model.cfg != model_cfg and dataclasses.replace(model.cfg, **heads_of) == model_cfg:
            model = with_fresh_heads(model, model_cfg)  # a checkpoint without a head gets a fresh one
        if model.cfg != model_cfg:
            differ = [f"{f.name}: {getattr(model.cfg, f.name)!r} there, {getattr(model_cfg, f.name)!r} here"
                      for f in dataclasses.fields(model_cfg) if getattr(model.cfg, f.name) != getattr(model_cfg, f.name)]
            raise ValueError(f"--init {cfg.init}: its model config differs from the one these data, --size and "
                             f"--stem-channels/--token-merge/--expert-width/--prefix-depth give, so it cannot be continued on them ({'; '.join(differ)})")
    train_cfg = TrainConfig(steps=cfg.steps, batch_size=cfg.batch_size, lr=cfg.lr, warmup_steps=cfg.warmup_steps,
                            seed=cfg.seed, log_every=50, checkpoint_every=1000, schedule="cosine",
                            ema_decay=cfg.ema_decay)
    out = Path(cfg.out)
    weights = {"grounding": cfg.grounding_weight} if grounded else {}
    weights |= {"kinds": cfg.kind_weight} if kinds else {}
    weights |= {"gray_kinds": cfg.gray_kind_weight} if cfg.gray_kind_weight > 0 else {}
    weights |= {"colours": cfg.colour_weight} if colours else {}
    weights |= {"flat_colours": cfg.flat_colour_weight} if cfg.flat_colour_weight > 0 else {}
    weights |= {"words": cfg.word_weight} if words_grounded else {}
    weights |= {"flat_words": cfg.flat_word_weight} if cfg.flat_word_weight > 0 else {}
    weights |= {"key_colours": cfg.key_colour_weight} if cfg.key_colour_weight > 0 else {}
    weights |= {"pointing": cfg.pointing_weight} if cfg.pointing_weight > 0 else {}
    loss = {"loss_fn": co_trained_loss(weights, cfg.gray_share, cfg.flat_share)} if weights else {}
    batches = DatasetBatches([data], action_repr=cfg.action_repr, horizon=model_cfg.horizon,
                             first_frame_share=cfg.first_frame_share, grip_frame_share=cfg.grip_frame_share)
    train(model, batches, train_cfg, out, **loss)
    wall = time.time() - t0
    record = RunRecord(kind="generalist", suite=cfg.suite, action_repr=cfg.action_repr, extra={
        "pretrain": {k: _jsonable(v) for k, v in asdict(cfg).items()},
        "frames": data.num_frames,
        "data_seconds": round(t_data, 1),
        "wall_seconds": round(wall, 1),
        "machine": machine(),
        "date": time.strftime("%Y-%m-%d"),
        "parameters": sum(p.numel() for p in model.parameters()),
        "processes": PartialState().num_processes,
    })
    if PartialState().is_main_process:  # under accelerate launch / torchrun every process gets here
        model.eval().save_pretrained(out / "model", metadata=record.to_json())
        plot_loss_curve(out)
        print(f"saved {out / 'model'} after {wall / 60:.1f} min")
    return out / "model"
