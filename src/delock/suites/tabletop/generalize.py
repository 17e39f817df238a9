"""Scenes of the grammar that no benchmark task builds, one contrast per cell: does the policy
ground each word, or only the eight benchmark layouts?

A `Cell` names an attribute of the grammar, the value the prompt instructs and the value of a
look-alike that differs from the instructed thing **only** in that attribute:

    colour       a {c₁} K and a {c₂} K (K colourable), "put c₁ K on {plate|box}"
    kind         a K₁ and a K₂ of one colour (when both are colourable), "put K₁ on …"
    side         two identical K side by side, "put {left|right} K on …" (both cameras), or one K
                 below two plates, "put K on {left|right} plate" (wrist camera only, as T6)
    height       two stacked microwaves, "open {upper|lower} microwave" (wrist only, as T5, or both)
    order        a c₁ block and a c₂ block, "stack c₁ block on c₂ block"
    label        a cabinet labelled f₁ and f₂, "open door labeled with f₁"
    distractors  one instructed object among 1 … MAX_OBJECTS − 1 others of the vocabulary

Every ordered pair of values is a cell (every colour against every other colour for each
colourable kind, every kind against every other kind, …). An object's label is its attribute
value, so the env's `acted_on` (what was grasped, or the plate placed on) reads directly as the
column of a confusion matrix. `HELD_OUT` declares compositions that a pre-training meant to be
tested on them must leave out (`is_held_out`); the cells that instruct them are evaluated like
the rest.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, replace

import numpy as np

from delock.suites.tabletop import grammar
from delock.suites.tabletop.scene import Fixture, Goal, Obj, Scene, describe
from delock.suites.tabletop.tasks import (
    ANYWHERE, Layout, cabinet_scene, microwave_scene, side_plates_scene, two_apart, uniform,
)
from delock.suites.tabletop.world import COLOURS, FOODS, KINDS

BOTH, WRIST = ("third_person", "wrist"), ("wrist",)
ATTRIBUTES: tuple[str, ...] = ("colour", "kind", "side", "height", "order", "label", "distractors")
COLOURABLE: tuple[str, ...] = tuple(k for k, v in KINDS.items() if v.colourable)
MAX_DISTRACTORS = 4  # the env holds 5 objects
# Compositions of the grammar held out of a pre-training that is to be tested on them:
# (attribute, group, instructed value) — a kind × colour, a relation × kind, a label pair.
HELD_OUT: frozenset[tuple[str, str, str]] = frozenset({
    ("colour", "bowl", "purple"), ("colour", "cup", "orange"), ("colour", "ball", "green"),
    ("side", "banana/objects", "left"), ("side", "bowl/plates", "right"), ("order", "block", "yellow"),
})
SALT = 0x6E4E  # scene seeds of this module never meet pre-training's, validation's or test's


@dataclass(frozen=True)
class Cell:
    attribute: str
    group: str        # what else is fixed: the kind (colour), the colour or "plain" (kind), kind/setup (side), …
    instructed: str   # the value the prompt names
    other: str        # the look-alike's value (distractors: how many distractors)

    def __post_init__(self) -> None:
        if self.attribute not in ATTRIBUTES:
            raise ValueError(f"unknown attribute {self.attribute!r}; choose from {ATTRIBUTES}")

    @property
    def name(self) -> str:
        return f"{self.attribute}:{self.group}:{self.instructed}>{self.other}"

    @property
    def held_out(self) -> bool:
        return is_held_out(self)


def is_held_out(cell: Cell) -> bool:
    return (cell.attribute, cell.group, cell.instructed) in HELD_OUT


def _pairs(values) -> list[tuple[str, str]]:
    return [(a, b) for a in values for b in values if a != b]


def cells(attributes: tuple[str, ...] = ATTRIBUTES) -> list[Cell]:
    """Every cell of the named attributes, in a fixed order."""
    unknown = [a for a in attributes if a not in ATTRIBUTES]
    if unknown:
        raise ValueError(f"unknown attributes {unknown}; choose from {ATTRIBUTES}")
    out: list[Cell] = []
    for attr in attributes:
        if attr == "colour":
            out += [Cell(attr, k, a, b) for k in COLOURABLE for a, b in _pairs(COLOURS)]
        elif attr == "kind":
            out += [Cell(attr, "same colour", a, b) for a, b in _pairs(tuple(KINDS))]
        elif attr == "side":
            out += [Cell(attr, f"{k}/{setup}", a, b) for setup in ("objects", "plates") for k in KINDS
                    for a, b in _pairs(("left", "right"))]
        elif attr == "height":
            out += [Cell(attr, f"microwave/{setup}", a, b) for setup in ("wrist", "both")
                    for a, b in _pairs(("lower", "upper"))]
        elif attr == "order":
            out += [Cell(attr, "block", a, b) for a, b in _pairs(COLOURS)]
        elif attr == "label":
            out += [Cell(attr, "cabinet", a, b) for a, b in _pairs(FOODS)]
        elif attr == "distractors":
            out += [Cell(attr, "any", "target", str(n)) for n in range(1, MAX_DISTRACTORS + 1)]
    return out


def scene_rng(cell: Cell, trial: int) -> np.random.Generator:
    """The generator of trial `trial` of `cell`: a function of the cell's name, not its position."""
    return np.random.default_rng([SALT, zlib.crc32(cell.name.encode()), int(trial)])


def _start(rng) -> tuple[float, float]:
    return (uniform(rng, -0.3, 0.3), uniform(rng, -0.85, -0.7))


def _fixture(rng, lay: Layout, region=(-0.6, 0.6, 0.3, 0.7)) -> Fixture:
    kind = ("plate", "box")[int(rng.integers(2))]
    return Fixture(kind, lay.sample(0.23, region), kind)


def _colour_of(kind: str, rng) -> str | None:
    return str(COLOURS[int(rng.integers(len(COLOURS)))]) if KINDS[kind].colourable else None


def _place_pair(rng, kind_a: str, colour_a, kind_b: str, colour_b, label_a: str, label_b: str,
                name_a: str, family: str) -> Scene:
    """The instructed object (a) and its look-alike (b), in random order, and a fixture."""
    ee = _start(rng)
    lay = Layout(rng, [(ee, 0.05)])
    fixture = _fixture(rng, lay)
    a = Obj(kind_a, colour_a, lay.sample(KINDS[kind_a].radius, ANYWHERE), label_a)
    b = Obj(kind_b, colour_b, lay.sample(KINDS[kind_b].radius, ANYWHERE), label_b)
    objects, target = ((a, b), 0) if rng.random() < 0.5 else ((b, a), 1)
    return Scene(objects, (fixture,), (), (), ee, grammar.place(name_a, fixture.kind), Goal("place", target, 0),
                 BOTH, family)


def cell_scene(cell: Cell, rng: np.random.Generator) -> Scene:
    """One scene of `cell`: labels are attribute values (what `acted_on` reports)."""
    attr, a, b = cell.attribute, cell.instructed, cell.other
    if attr == "colour":
        k = cell.group
        return _place_pair(rng, k, a, k, b, a, b, describe(k, a), "generalize/colour")
    if attr == "kind":
        colour = str(COLOURS[int(rng.integers(len(COLOURS)))])
        ca = colour if KINDS[a].colourable else None
        cb = colour if KINDS[b].colourable else None
        return _place_pair(rng, a, ca, b, cb, a, b, a, "generalize/kind")  # the bare kind names it
    if attr == "side":
        kind, setup = cell.group.split("/")
        colour = _colour_of(kind, rng)
        if setup == "plates":  # the object goes to the named plate: the plates carry the values
            objects, plates, ee = side_plates_scene(rng, kind, colour, kind)
            plates = [replace(p, label=side) for p, side in zip(plates, ("left", "right"))]
            k = ("left", "right").index(a)
            return Scene(tuple(objects), tuple(plates), (), (), ee, grammar.place(kind, "plate", a),
                         Goal("place", 0, k), WRIST, "generalize/side_plates", acted_role="target")
        ee = _start(rng)
        lay = Layout(rng, [(ee, 0.05)])
        fixture = _fixture(rng, lay)
        left, right = two_apart(lay, KINDS[kind].radius, (-0.8, 0.8, -0.65, 0.1))
        objects = (Obj(kind, colour, left, "left"), Obj(kind, colour, right, "right"))
        return Scene(objects, (fixture,), (), (), ee, grammar.place(f"{a} {kind}", fixture.kind),
                     Goal("place", ("left", "right").index(a), 0), BOTH, "generalize/side_objects")
    if attr == "height":
        bodies, doors, ee = microwave_scene(rng)
        doors = [replace(d, label=side) for d, side in zip(doors, ("lower", "upper"))]
        cams = WRIST if cell.group.endswith("/wrist") else BOTH
        return Scene((), (), tuple(bodies), tuple(doors), ee, grammar.open_microwave(a),
                     Goal("open", -1, ("lower", "upper").index(a)), cams, "generalize/height", acted_role="door")
    if attr == "order":
        ee = _start(rng)
        lay = Layout(rng, [(ee, 0.05)])
        blocks = [Obj("block", c, lay.sample(KINDS["block"].radius, (-0.8, 0.8, -0.6, 0.8)), c) for c in (a, b)]
        if rng.random() < 0.5:
            blocks.reverse()
        top, base = (0, 1) if blocks[0].colour == a else (1, 0)
        return Scene(tuple(blocks), (), (), (), ee, grammar.stack(a, b), Goal("stack", top, base), BOTH,
                     "generalize/order")
    if attr == "label":
        icons = (a, b) if rng.random() < 0.5 else (b, a)
        bodies, doors, ee = cabinet_scene(rng, icons)
        doors = [replace(d, label=icon) for d, icon in zip(doors, icons)]
        return Scene((), (), tuple(bodies), tuple(doors), ee, grammar.open_labeled_door(a),
                     Goal("open", -1, icons.index(a)), BOTH, "generalize/label", acted_role="door")
    if attr == "distractors":
        ee = _start(rng)
        lay = Layout(rng, [(ee, 0.05)])
        fixture = _fixture(rng, lay)
        chosen: list[tuple[str, str | None]] = []
        while len(chosen) < int(b) + 1:
            kind = tuple(KINDS)[int(rng.integers(len(KINDS)))]
            pick = (kind, _colour_of(kind, rng))
            if pick not in chosen:
                chosen.append(pick)
        objects = tuple(Obj(k, c, lay.sample(KINDS[k].radius, ANYWHERE), "target" if i == 0 else "distractor")
                        for i, (k, c) in enumerate(chosen))
        return Scene(objects, (fixture,), (), (), ee, grammar.place(describe(*chosen[0]), fixture.kind),
                     Goal("place", 0, 0), BOTH, "generalize/distractors")
    raise ValueError(f"unknown attribute {attr!r}")
