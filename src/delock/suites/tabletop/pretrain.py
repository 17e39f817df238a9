"""The broad pre-training distribution over the same world and the same grammar.

A share `pretrain_task_mix` of episodes are benchmark scenes (a random task, any of its prompts,
either placement region), so the generalist meets every benchmark prompt; the rest come from
broad families over the whole table: more kinds (bowls, balls, bananas), every colour, every
spatial relation, other door labels. Cameras follow the family: the wrist-only families (two
plates side by side, stacked microwaves) mask the third-person camera, as T5/T6 do.

Every sampler takes a `variant`: the same random draws give the same layout, and the variant
rotates which of the scene's candidates the instruction names (variant 0 is the sampler's own
random choice). Recording a scene under two variants gives a contrast pair: the same images,
other words, another goal, so only the words tell the episodes apart (`SuiteConfig.
pretrain_instructions`). A scene with one candidate (T1, a lone object) repeats its instruction.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import MappingProxyType
from typing import Mapping

import numpy as np

from delock.suites import spec
from delock.suites.tabletop import grammar
from delock.suites.tabletop.scene import Fixture, Goal, Obj, Scene, describe
from delock.suites.tabletop.tasks import (
    ANYWHERE, Layout, cabinet_scene, microwave_scene, side_plates_scene, task_scene, two_apart, uniform,
)
from delock.suites.tabletop.world import COLOURS, ICONS, KINDS

_BOTH = ("third_person", "wrist")
_WRIST = ("wrist",)


@dataclass(frozen=True)
class BroadMix:
    """How the broad (non-benchmark) pre-training scenes are drawn.

    bare_share: the chance that a colourable kind alone of its kind in a place scene is named
        without its colour ("put mug on plate"); a food is always named bare.
    place_max_objects: most objects in a place scene (the env holds 5).
    contrast_weights: each attribute's share of the contrast scenes (`SuiteConfig.
        pretrain_contrast`), a cell then drawn uniformly within it; None draws uniformly over all
        training cells, so the attributes with most cells (colour: 150 of 330) dominate.
    distractor_pairs: a contrast scene of a distractor cell names another of its objects under its
        second instruction (`generalize.contrast_scene`); False records it twice under one
        instruction, as every generalist up to v7zl saw it (their data stay byte-identical).
    kind_colour_share: the share of kind-cell contrast scenes whose prompt names the colour with
        the kind ("put red ball on plate" beside a red cup); 0 names the bare kind, as up to v7zm.
    conjunction_share: the share of kind-cell contrast scenes of two colourable kinds drawn as
        `generalize.conjunction_scene` (a third object, one of the kinds in another colour; colour
        and kind named): 0 draws none, as up to v7zp.
    lookalike_share: the share of distractor-cell contrast scenes drawn as
        `generalize.lookalike_crowd_scene` (a same-coloured other kind among the distractors, the
        target named by colour and kind, as every crowd names it): 0 draws none, as up to v7zt.
    held_out_mirrors: contrast scenes also of the cells whose mirror is held out by its prompt
        alone (`generalize.mirror_held_out_by_prompt`: the banana on the right beside one on the
        left, instructed as itself under both variants); False leaves them out, as up to v7ba.
    """

    bare_share: float = 0.3
    place_max_objects: int = 4
    contrast_weights: Mapping[str, float] | None = None
    distractor_pairs: bool = False
    kind_colour_share: float = 0.0
    conjunction_share: float = 0.0
    lookalike_share: float = 0.0
    held_out_mirrors: bool = False

    def __post_init__(self) -> None:
        from delock.suites.tabletop.generalize import ATTRIBUTES, MAX_DISTRACTORS

        if not 0.0 <= self.bare_share <= 1.0:
            raise ValueError(f"bare_share must be in [0, 1], got {self.bare_share!r}")
        if not 0.0 <= self.kind_colour_share <= 1.0:
            raise ValueError(f"kind_colour_share must be in [0, 1], got {self.kind_colour_share!r}")
        if not 0.0 <= self.conjunction_share <= 1.0:
            raise ValueError(f"conjunction_share must be in [0, 1], got {self.conjunction_share!r}")
        if not 0.0 <= self.lookalike_share <= 1.0:
            raise ValueError(f"lookalike_share must be in [0, 1], got {self.lookalike_share!r}")
        if not 1 <= self.place_max_objects <= MAX_DISTRACTORS + 1:
            raise ValueError(f"place_max_objects must be in [1, {MAX_DISTRACTORS + 1}], got {self.place_max_objects!r}")
        if self.contrast_weights is not None:
            unknown = sorted(set(self.contrast_weights) - set(ATTRIBUTES))
            if unknown or any(w < 0 for w in self.contrast_weights.values()) or not sum(self.contrast_weights.values()) > 0:
                raise ValueError(f"contrast_weights must be non-negative weights of {ATTRIBUTES} with a positive sum, "
                                 f"got {dict(self.contrast_weights)}")
            object.__setattr__(self, "contrast_weights", MappingProxyType(dict(self.contrast_weights)))


# `SuiteConfig.pretrain_mix` names one of these. "base": the broad families as v6 and earlier
# generalists saw them (their data stay byte-identical). "balanced": what `delock generalize` found
# missing from base (docs/model_card.md, "Contrast scenes in pre-training"): colourable kinds
# named bare as often as not, so a bare noun is not "the thing without a colour"; scenes with up to
# the env's five objects; contrast scenes spread over the attributes instead of 45% colour cells,
# with door labels and distractor counts (4% and 1% of uniform cell draws) given their own share.
BROAD_MIXES: Mapping[str, BroadMix] = MappingProxyType({
    "base": BroadMix(),
    "balanced": BroadMix(bare_share=0.6, place_max_objects=5, contrast_weights={
        "colour": 0.25, "kind": 0.35, "side": 0.1, "height": 0.02, "order": 0.08, "label": 0.1, "distractors": 0.1,
    }),
    # balanced with more of what it left below the bar: same-colour kinds (told apart by shape
    # alone) and door labels
    "shapes": BroadMix(bare_share=0.6, place_max_objects=5, contrast_weights={
        "colour": 0.2, "kind": 0.4, "side": 0.08, "height": 0.02, "order": 0.05, "label": 0.15, "distractors": 0.1,
    }),
    # shapes with real contrast pairs in crowded scenes (each of a distractor scene's two
    # instructions names another object) and half again their share: the cells with three and four
    # distractors were the lowest of v7zl and v7zl1 on validation at 100 trials (80-84%); v7zm:
    # they did not move (docs/model_card.md, "Read at 100 trials")
    "crowded": BroadMix(bare_share=0.6, place_max_objects=5, distractor_pairs=True, contrast_weights={
        "colour": 0.2, "kind": 0.4, "side": 0.08, "height": 0.02, "order": 0.05, "label": 0.15, "distractors": 0.15,
    }),
    # shapes with half the kind contrast scenes naming the colour too ("red ball" beside a red cup):
    # in v7zl's and v7zm's crowded validation scenes a target with a same-coloured distractor of
    # another kind, named by colour and kind, succeeded in 23-33% of trials, without one in 94-97%;
    # v7zo: those cells pass, the held-out kind × colour compositions fall (same section)
    "named_kinds": BroadMix(bare_share=0.6, place_max_objects=5, kind_colour_share=0.5, contrast_weights={
        "colour": 0.2, "kind": 0.4, "side": 0.08, "height": 0.02, "order": 0.05, "label": 0.15, "distractors": 0.1,
    }),
    # named_kinds at 0.15: does a smaller share keep the crowd's gain without the compositions' loss?
    # v7zp: neither (docs/model_card.md, "Colour and kind named together")
    "named_kinds_low": BroadMix(bare_share=0.6, place_max_objects=5, kind_colour_share=0.15, contrast_weights={
        "colour": 0.2, "kind": 0.4, "side": 0.08, "height": 0.02, "order": 0.05, "label": 0.15, "distractors": 0.1,
    }),
    # named_kinds (half the kind contrast scenes of two colourable kinds named by colour and kind)
    # with a third object in them, one of the two kinds in another colour: the kind word has to
    # count beside a shared colour word (v7zo's crowd gain) while the colour word still decides
    # where the twin stands, so colour × kind is not learnt as a unit (v7zo's loss on the held-out
    # compositions); v7zq: the held-out compositions fall nearly as far (same section)
    "conjunctions": BroadMix(bare_share=0.6, place_max_objects=5, conjunction_share=0.5, contrast_weights={
        "colour": 0.2, "kind": 0.4, "side": 0.08, "height": 0.02, "order": 0.05, "label": 0.15, "distractors": 0.1,
    }),
    # shapes with every distractor contrast scene a crowd holding a same-coloured other kind (the
    # target named by colour and kind, as in every crowd): over nine runs of v7zl's recipe the
    # four-distractor cell stayed at 80-84%, held there by such scenes (8-13 of 39 trials), while
    # naming colour with kind in the two-object kind scenes (named_kinds, conjunctions) cost the
    # held-out compositions; this names them so only inside crowds. v7zv: the crowd unmoved
    "lookalikes": BroadMix(bare_share=0.6, place_max_objects=5, lookalike_share=1.0, contrast_weights={
        "colour": 0.2, "kind": 0.4, "side": 0.08, "height": 0.02, "order": 0.05, "label": 0.15, "distractors": 0.1,
    }),
    # lookalikes with real distractor pairs: the second instruction of each crowd names its first
    # distractor, the same-coloured other kind ("put red cup" beside "put red ball" on one image):
    # lookalikes and named_kinds put colour-and-kind names beside a same-coloured other kind in the
    # same share of contrast scenes (6%), but only named_kinds' are contrast pairs, and only
    # named_kinds moved the crowd (v7zv, v7zo; docs/model_card.md "Screening stage-2 changes");
    # v7zw: the crowd fixed (24 of 39), the held-out compositions lost (1,822 of 2,200)
    "lookalike_pairs": BroadMix(bare_share=0.6, place_max_objects=5, lookalike_share=1.0, distractor_pairs=True,
                                contrast_weights={"colour": 0.2, "kind": 0.4, "side": 0.08, "height": 0.02, "order": 0.05,
                                                  "label": 0.15, "distractors": 0.1}),
    # lookalike_pairs with twice the side scenes (from the kind ones, all at the bar): the one
    # held-out cell v7gs left is the banana on the left, its first close a blend of the two bananas'
    # places, so "left" and "right" are to be bound over more kinds
    "lookalike_pairs_sides": BroadMix(bare_share=0.6, place_max_objects=5, lookalike_share=1.0, distractor_pairs=True,
                                      contrast_weights={"colour": 0.2, "kind": 0.32, "side": 0.16, "height": 0.02,
                                                        "order": 0.05, "label": 0.15, "distractors": 0.1}),
    # lookalike_pairs with twice the door-label scenes (from the kind ones, all at the bar): on v7g's
    # stage 1 (the gray kind loss from the start) the label cells come back only part-way in stage 2
    "lookalike_pairs_labels": BroadMix(bare_share=0.6, place_max_objects=5, lookalike_share=1.0, distractor_pairs=True,
                                       contrast_weights={"colour": 0.2, "kind": 0.25, "side": 0.08, "height": 0.02,
                                                         "order": 0.05, "label": 0.3, "distractors": 0.1}),
    # lookalike_pairs_labels with a third more door-label scenes (from colour and kind): v7gu (v7gl's
    # recipe with --hold-out-scenes) put every held-out cell at the bar but one label cell at 80,
    # its failures opening no door; v7gv: every label cell at the bar (model card "Two bananas")
    "lookalike_pairs_labels_heavy": BroadMix(bare_share=0.6, place_max_objects=5, lookalike_share=1.0, distractor_pairs=True,
                                             contrast_weights={"colour": 0.15, "kind": 0.2, "side": 0.08, "height": 0.02,
                                                               "order": 0.05, "label": 0.4, "distractors": 0.1}),
    # lookalike_pairs_labels_heavy with twice the side scenes (from kind): under --hold-out-scenes
    # both banana sides are carried by the side words alone (v7gv: 85 and 78)
    "lookalike_pairs_labels_heavy_sides": BroadMix(
        bare_share=0.6, place_max_objects=5, lookalike_share=1.0, distractor_pairs=True,
        contrast_weights={"colour": 0.15, "kind": 0.12, "side": 0.16, "height": 0.02, "order": 0.05, "label": 0.4,
                          "distractors": 0.1}),
    # both: twice the door-label scenes (v7gl: every label cell at the bar) and twice the side ones
    # (the banana on the left, the one held-out cell v7gl left), from the kind ones
    "lookalike_pairs_labels_sides": BroadMix(bare_share=0.6, place_max_objects=5, lookalike_share=1.0, distractor_pairs=True,
                                             contrast_weights={"colour": 0.2, "kind": 0.17, "side": 0.16, "height": 0.02,
                                                               "order": 0.05, "label": 0.3, "distractors": 0.1}),
    # lookalike_pairs_labels_heavy with the mirrors of the prompt-held-out cells: under
    # --hold-out-scenes no scene shows the banana on the right beside one on the left (v7gv: 78, its
    # failures closing on nothing beside the named banana), so its contrast scenes come back, each
    # instructed as itself under both variants, the left one still never named
    "lookalike_pairs_labels_heavy_mirrors": BroadMix(
        bare_share=0.6, place_max_objects=5, lookalike_share=1.0, distractor_pairs=True, held_out_mirrors=True,
        contrast_weights={"colour": 0.15, "kind": 0.2, "side": 0.08, "height": 0.02, "order": 0.05, "label": 0.4,
                          "distractors": 0.1}),
    # lookalike_pairs_labels_sides with the mirrors of the prompt-held-out cells: the contrast pool
    # left both banana/objects side cells out as each other's mirror, and the banana on the left,
    # held out, was the one validation cell v7gl and v7gs left; the banana on the right (not held
    # out) is shown, the left one still never. v7bm: no gain, the broad spatial scenes already
    # showed the right one only (model card "Two bananas")
    "lookalike_pairs_labels_sides_mirrors": BroadMix(
        bare_share=0.6, place_max_objects=5, lookalike_share=1.0, distractor_pairs=True, held_out_mirrors=True,
        contrast_weights={"colour": 0.2, "kind": 0.17, "side": 0.16, "height": 0.02, "order": 0.05, "label": 0.3,
                          "distractors": 0.1}),
    # a stage-1 mix: colour keeps most of its uniform share (v7f, shapes from scratch, lost 40 colour
    # cells) while colourable kinds are named bare beside same-colour look-alikes from the start
    "colour_kinds": BroadMix(bare_share=0.6, place_max_objects=5, contrast_weights={
        "colour": 0.4, "kind": 0.35, "side": 0.06, "height": 0.02, "order": 0.05, "label": 0.1, "distractors": 0.02,
    }),
})


def broad_mix(name: str) -> BroadMix:
    if name not in BROAD_MIXES:
        raise ValueError(f"unknown pre-training mix {name!r}; choose from {sorted(BROAD_MIXES)}")
    return BROAD_MIXES[name]


BASE_MIX = BROAD_MIXES["base"]


def _choice(rng: np.random.Generator, items):
    return items[int(rng.integers(len(items)))]


def _start(rng) -> tuple[float, float]:
    return (uniform(rng, -0.5, 0.5), uniform(rng, -0.85, -0.55))


def _random_object(rng, kinds=tuple(KINDS)) -> tuple[str, str | None]:
    kind = _choice(rng, kinds)
    return kind, (_choice(rng, COLOURS) if KINDS[kind].colourable else None)


def _fixture_kind(rng) -> str:
    return _choice(rng, ("plate", "plate", "stove", "box"))


def _pick(rng, n: int, variant: int) -> int:
    """A random one of n candidates, rotated by `variant` (the draw is the same for every variant)."""
    return (int(rng.integers(n)) + variant) % n


def place_family(rng, variant: int = 0, mix: BroadMix = BASE_MIX) -> Scene:
    """Put one of 1 … `mix.place_max_objects` distinct objects on a plate / stove / into a box,
    anywhere on the table."""
    ee = _start(rng)
    lay = Layout(rng, [(ee, 0.05)])
    fkind = _fixture_kind(rng)
    fixture = Fixture(fkind, lay.sample(0.23, (-0.75, 0.75, -0.6, 0.75)), fkind)
    picked: list[tuple[str, str | None]] = []
    for _ in range(int(rng.integers(1, mix.place_max_objects + 1))):
        for _ in range(20):
            o = _random_object(rng)
            if o not in picked:
                picked.append(o)
                break
    kinds = [k for k, _ in picked]
    objects = []
    for kind, colour in picked:
        # A unique colourable kind is sometimes named without its colour ("put mug on plate").
        bare = colour is None or (kinds.count(kind) == 1 and rng.random() < mix.bare_share)
        label = kind if bare else describe(kind, colour)
        objects.append(Obj(kind, colour, lay.sample(KINDS[kind].radius, ANYWHERE), label))
    target = _pick(rng, len(objects), variant)
    prompt = grammar.place(objects[target].label, fkind)
    return Scene(tuple(objects), (fixture,), (), (), ee, prompt, Goal("place", target, 0), _BOTH, "place")


def spatial_object_family(rng, variant: int = 0, mix: BroadMix = BASE_MIX) -> Scene:
    """Two identical objects side by side (left/right in the third-person image), maybe a distractor."""
    ee = _start(rng)
    lay = Layout(rng, [(ee, 0.05)])
    fkind = _choice(rng, ("plate", "box"))
    fixture = Fixture(fkind, lay.sample(0.23, (-0.6, 0.6, 0.3, 0.7)), fkind)
    kind, colour = _random_object(rng)
    left, right = two_apart(lay, KINDS[kind].radius, (-0.8, 0.8, -0.65, 0.1))
    objects = [Obj(kind, colour, left, f"left {kind}"), Obj(kind, colour, right, f"right {kind}")]
    if rng.random() < 0.5:
        other = _random_object(rng, tuple(k for k in KINDS if k != kind))
        objects.append(Obj(*other, lay.sample(KINDS[other[0]].radius, ANYWHERE), describe(*other)))
    target = _pick(rng, 2, variant)
    prompt = grammar.place(objects[target].label, fkind)
    return Scene(tuple(objects), (fixture,), (), (), ee, prompt, Goal("place", target, 0), _BOTH, "spatial_object")


def side_plate_family(rng, variant: int = 0, mix: BroadMix = BASE_MIX) -> Scene:
    """T6's layout with any object: put it on the left or right plate (wrist camera only)."""
    kind, colour = _random_object(rng)
    label = describe(kind, colour) if colour and rng.random() < 0.5 else kind
    objects, plates, ee = side_plates_scene(rng, kind, colour, label)
    side = _pick(rng, 2, variant)
    prompt = grammar.place(label, "plate", ("left", "right")[side])
    return Scene(tuple(objects), tuple(plates), (), (), ee, prompt, Goal("place", 0, side), _WRIST, "side_plate",
                 acted_role="target")


def stack_family(rng, variant: int = 0, mix: BroadMix = BASE_MIX) -> Scene:
    ee = _start(rng)
    lay = Layout(rng, [(ee, 0.05)])
    colours = [COLOURS[i] for i in rng.permutation(len(COLOURS))[: int(rng.integers(2, 4))]]
    blocks = [Obj("block", c, lay.sample(KINDS["block"].radius, (-0.8, 0.8, -0.6, 0.8)), f"{c} block") for c in colours]
    top, base = (int(i) for i in rng.permutation(len(blocks))[:2])
    # The reversed order first (as T3 contrasts them), then pairs with the third block.
    pairs = [(top, base), (base, top)] + [q for o in range(len(blocks)) if o not in (top, base)
                                          for q in ((top, o), (o, top))]
    top, base = pairs[variant % len(pairs)]
    prompt = grammar.stack(colours[top], colours[base])
    return Scene(tuple(blocks), (), (), (), ee, prompt, Goal("stack", top, base), _BOTH, "stack")


def microwave_family(rng, variant: int = 0, mix: BroadMix = BASE_MIX) -> Scene:
    bodies, doors, ee = microwave_scene(rng)
    k = _pick(rng, 2, variant)
    prompt = grammar.open_microwave(("lower", "upper")[k])
    return Scene((), (), tuple(bodies), tuple(doors), ee, prompt, Goal("open", -1, k), _WRIST, "microwave",
                 acted_role="door")


def door_family(rng, variant: int = 0, mix: BroadMix = BASE_MIX) -> Scene:
    """A two-door cabinet with two different food labels; open by label or by side."""
    i, j = rng.permutation(len(ICONS))[:2]
    icons = (ICONS[int(i)], ICONS[int(j)])
    bodies, doors, ee = cabinet_scene(rng, icons)
    k = _pick(rng, 2, variant)
    prompt = grammar.open_labeled_door(icons[k]) if rng.random() < 0.7 else grammar.open_side_door(("left", "right")[k])
    return Scene((), (), tuple(bodies), tuple(doors), ee, prompt, Goal("open", -1, k), _BOTH, "door", acted_role="door")


FAMILIES = {
    "place": (place_family, 0.3),
    "spatial_object": (spatial_object_family, 0.15),
    "side_plate": (side_plate_family, 0.15),
    "stack": (stack_family, 0.15),
    "microwave": (microwave_family, 0.1),
    "door": (door_family, 0.15),
}


def pretrain_scene(rng: np.random.Generator, task_mix: float, variant: int = 0, contrast: float = 0.0,
                   hold_out: bool = False, mix: BroadMix = BASE_MIX, focus: tuple[tuple[str, float], ...] = (),
                   focus_share: float = 0.0, scene_variants: int = 0) -> Scene:
    """One pre-training scene: a benchmark scene with a random prompt, or a broad family.

    `variant` rotates the instruction among the scene's candidates (see the module docstring).
    `contrast`: the share of broad-family scenes drawn from the grammar's contrast cells instead
    (`generalize.contrast_scene`: a look-alike that differs only in one attribute). `hold_out`:
    a scene that shows a held-out composition (`generalize.HELD_OUT`) is drawn again. `mix`: how
    the broad scenes are drawn (`BROAD_MIXES`). `focus`, `focus_share`: contrast cells drawn more
    often (`generalize.draw_training_cell`). `scene_variants` (with `hold_out`): the number of
    instructions the scene is recorded under; a draw is rejected when any of them shows a held-out
    composition, so no scene keeps the instruction that answers it (two bananas under "right" alone
    taught that the right one of two bananas is meant). 0 rejects on this variant's instruction
    alone, as every generalist up to v7gl saw it."""
    if variant < 0:
        raise ValueError(f"variant must be >= 0, got {variant}")
    if scene_variants < 0:
        raise ValueError(f"scene_variants must be >= 0, got {scene_variants}")
    if not hold_out:
        return _draw(rng, task_mix, variant, contrast, mix, focus, focus_share)
    from delock.suites.tabletop.generalize import shows_held_out

    for _ in range(100):
        if not scene_variants:
            scene = _draw(rng, task_mix, variant, contrast, mix, focus, focus_share)
            if not shows_held_out(scene):
                return scene
            continue
        # every instruction of the scene drawn from the same state, so they share its layout; the
        # next attempt starts where the first instruction's draw left off, whichever variant this is
        start, after_first, scene, rejected = rng.bit_generator.state, None, None, False
        for v in sorted(set(range(scene_variants)) | {variant}):
            rng.bit_generator.state = start
            drawn = _draw(rng, task_mix, v, contrast, mix, focus, focus_share)
            after_first = after_first or rng.bit_generator.state
            rejected = rejected or shows_held_out(drawn)
            scene = drawn if v == variant else scene
        if not rejected:
            return scene
        rng.bit_generator.state = after_first
    raise RuntimeError("100 pre-training scenes in a row showed a held-out composition")


def _draw(rng: np.random.Generator, task_mix: float, variant: int, contrast: float, mix: BroadMix,
          focus: tuple[tuple[str, float], ...] = (), focus_share: float = 0.0) -> Scene:
    if rng.random() < task_mix:
        task = spec.TASKS[_choice(rng, sorted(spec.TASKS))]
        i = _pick(rng, len(task.prompts), variant)
        ood = bool(task.has_ood and rng.random() < 0.5)
        # A task's scene does not depend on its prompt, so every variant gets the same layout.
        return task_scene(task.id, rng, task.prompts[i], ood, trained_goal=False)
    if contrast > 0 and rng.random() < contrast:  # no draw at 0: earlier pre-training data stay as they were
        from delock.suites.tabletop.generalize import contrast_scene

        return contrast_scene(rng, variant, mix.contrast_weights, focus, focus_share, mix.distractor_pairs,
                              mix.kind_colour_share, mix.conjunction_share, mix.lookalike_share,
                              mix.held_out_mirrors)
    names = list(FAMILIES)
    weights = np.array([FAMILIES[n][1] for n in names])
    name = names[int(rng.choice(len(names), p=weights / weights.sum()))]
    return FAMILIES[name][0](rng, variant, mix)
