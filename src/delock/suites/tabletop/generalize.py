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

import re
import zlib
from dataclasses import dataclass, replace
from functools import lru_cache
from typing import Mapping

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
# Scene seeds of this module never meet pre-training's or the benchmark's validation and test seeds:
# they come from their own generator (`scene_rng`), salted per split.
SPLIT_SALTS: dict[str, int] = {"test": 0x6E4E, "validation": 0x6E4F}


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


def shows_held_out(scene: Scene) -> bool:
    """Whether a scene shows a held-out composition: a held-out kind × colour anywhere in it, or a
    prompt that instructs a held-out relation × kind or block order."""
    for attribute, group, value in HELD_OUT:
        if attribute == "colour" and any(o.kind == group and o.colour == value for o in scene.objects):
            return True
        if attribute == "side":
            kind, setup = group.split("/")
            named = (re.fullmatch(rf"put {value} {kind} .*", scene.prompt) if setup == "objects"
                     else re.fullmatch(rf"put (\w+ )?{kind} on {value} plate", scene.prompt))
            if named:
                return True
        if attribute == "order" and scene.prompt.startswith(f"stack {value} block on "):
            return True
    return False


def mirror(cell: Cell) -> Cell:
    """The cell with the instructed and look-alike values swapped (its scenes share the layout)."""
    return cell if cell.attribute == "distractors" else Cell(cell.attribute, cell.group, cell.other, cell.instructed)


# Attributes whose held-out compositions a scene shows only through its prompt (`shows_held_out`):
# a cell whose mirror is held out shows nothing held out while it is instructed itself.
PROMPT_HELD_OUT: frozenset[str] = frozenset({"side", "order"})


def mirror_held_out_by_prompt(cell: Cell) -> bool:
    """A cell that is not held out whose mirror is, by its prompt alone (the banana on the right
    beside one on the left): its scene, instructed as itself, shows no held-out composition."""
    return not cell.held_out and mirror(cell).held_out and cell.attribute in PROMPT_HELD_OUT


def training_cells(mirrors: bool = False) -> list[Cell]:
    """The cells a pre-training may draw contrast scenes from: neither the cell nor its mirror is
    held out (a held-out colour must not even stand beside the instructed thing). With `mirrors`
    also the cells whose mirror is held out by its prompt alone (`mirror_held_out_by_prompt`):
    their contrast scenes instruct them under both variants, never the mirror."""
    return [c for c in cells() if not c.held_out and (not mirror(c).held_out or mirrors and mirror_held_out_by_prompt(c))]


@lru_cache(maxsize=2)
def _training_pool(mirrors: bool = False) -> tuple[tuple[Cell, ...], dict[str, tuple[Cell, ...]]]:
    """The training cells, and them by attribute (built once: every contrast scene draws from them)."""
    pool = tuple(training_cells(mirrors))
    return pool, {a: tuple(c for c in pool if c.attribute == a) for a in ATTRIBUTES}


def focus_weights(*reports: Mapping, mirrors: bool = False) -> tuple[tuple[str, float], ...]:
    """Contrast-cell weights from one or more `delock generalize` reports (their JSON, read): each
    training cell by its misses (trials − successes), summed over the reports, so a cell that several
    runs miss weighs more than one that one run missed by chance. Held-out cells (and those whose
    mirror is held out) are no training cells and get none, so a focus never shows a held-out
    composition. With `mirrors` the cells whose mirror is held out by its prompt alone weigh their
    misses too (`training_cells(mirrors=True)`). A report on test seeds is refused: the data a
    generalist is trained on must not be chosen by its test results."""
    if not reports:
        raise ValueError("a contrast focus needs at least one `delock generalize` report")
    pool = {c.name for c in _training_pool(mirrors)[0]}
    known = {c.name for c in cells()}
    weights: dict[str, float] = {}
    for report in reports:
        rows = report.get("cells") if isinstance(report, Mapping) else None
        if not isinstance(rows, list):
            raise ValueError("not a `delock generalize` report: no list of cells")
        if report.get("split") == "test":
            raise ValueError("a contrast focus from a report on test seeds would choose training data by "
                             "test results: evaluate with --split validation for a focus")
        for row in rows:
            name = row.get("cell")
            if name not in known:
                raise ValueError(f"the report names cell {name!r}, which this grammar does not build")
            misses = int(row["trials"]) - int(row["successes"])
            if name in pool and misses > 0:
                weights[name] = weights.get(name, 0.0) + float(misses)
    if not weights:
        raise ValueError("the report has no training cell with a miss: nothing to focus on")
    return tuple(sorted(weights.items()))


def check_focus(focus: tuple[tuple[str, float], ...], mirrors: bool = False) -> None:
    pool = {c.name for c in _training_pool(mirrors)[0]}
    bad = [n for n, _ in focus if n not in pool]
    if bad:
        raise ValueError(f"focus cells {bad[:5]} are not training cells (unknown, held out, or a held-out cell's mirror without --contrast-focus-mirrors)")
    if any(not w >= 0 for _, w in focus) or not sum(w for _, w in focus) > 0:
        raise ValueError("focus weights must be non-negative with a positive sum")


@lru_cache(maxsize=8)
def _focus_table(focus: tuple[tuple[str, float], ...]) -> tuple[tuple[Cell, ...], np.ndarray]:
    by_name = {c.name: c for c in _training_pool(mirrors=True)[0]}  # a lookup: check_focus chose the pool
    p = np.array([w for _, w in focus], dtype=float)
    return tuple(by_name[n] for n, _ in focus), p / p.sum()


def draw_training_cell(rng: np.random.Generator, weights: Mapping[str, float] | None = None,
                       focus: tuple[tuple[str, float], ...] = (), focus_share: float = 0.0,
                       mirrors: bool = False) -> Cell:
    """A random training cell: uniform over all of them, or, with `weights`, an attribute by its
    weight and then a cell uniformly within it. With a `focus` (cell name, weight pairs:
    `focus_weights`), a share `focus_share` of the draws picks a focus cell by its weight instead.
    `mirrors`: the pool of `training_cells(mirrors=True)`."""
    if focus and rng.random() < focus_share:  # no draw without a focus: earlier data stay as they were
        chosen, p = _focus_table(focus)
        return chosen[int(rng.choice(len(chosen), p=p))]
    pool, by_attribute = _training_pool(mirrors)
    if weights is None:
        return pool[int(rng.integers(len(pool)))]
    names = [a for a in ATTRIBUTES if weights.get(a, 0) > 0 and by_attribute[a]]
    p = np.array([weights[a] for a in names], dtype=float)
    group = by_attribute[names[int(rng.choice(len(names), p=p / p.sum()))]]
    return group[int(rng.integers(len(group)))]


def contrast_scene(rng: np.random.Generator, variant: int = 0, weights: Mapping[str, float] | None = None,
                   focus: tuple[tuple[str, float], ...] = (), focus_share: float = 0.0,
                   distractor_pairs: bool = False, kind_colour_share: float = 0.0,
                   conjunction_share: float = 0.0, lookalike_share: float = 0.0,
                   held_out_mirrors: bool = False) -> Scene:
    """A pre-training scene of a random training cell (`draw_training_cell`); odd variants instruct
    the look-alike instead (its mirror cell draws the same layout: a contrast pair, only the words
    tell the two apart). A distractor cell is its own mirror, so its variants are one scene twice;
    with `distractor_pairs` variant v names the scene's object v mod n instead (`name_object`).
    A kind cell names the bare kind beside a same-coloured other kind; with `kind_colour_share`
    that share of its scenes names the colour too ("red ball" beside a red cup: the colour word
    true of both, only the kind word tells them apart; both variants draw the same choice). With
    `conjunction_share` that share of kind-cell scenes is a `conjunction_scene` instead; with
    `lookalike_share` that share of distractor-cell scenes a `lookalike_crowd_scene`. With
    `held_out_mirrors` the cells whose mirror is held out by its prompt alone are drawn too, each
    instructed under both variants (one scene twice, as a distractor cell without pairs)."""
    for _ in range(100):  # a kind or distractor cell may draw a held-out kind × colour: draw again
        cell = draw_training_cell(rng, weights, focus, focus_share, held_out_mirrors)
        instructed = mirror(cell) if variant % 2 and not mirror(cell).held_out else cell
        # no draw at 0: earlier pre-training data stay as they were
        if conjunction_share > 0 and cell.attribute == "kind" and rng.random() < conjunction_share:
            scene = conjunction_scene(instructed, rng)
            if not shows_held_out(scene):
                return replace(scene, family="contrast")
            continue
        # no draw at 0: earlier pre-training data stay as they were
        if lookalike_share > 0 and cell.attribute == "distractors" and rng.random() < lookalike_share:
            scene = lookalike_crowd_scene(instructed, rng)
        else:
            scene = cell_scene(instructed, rng)
        if distractor_pairs and cell.attribute == "distractors":
            scene = name_object(scene, variant % len(scene.objects))
        # no draw at 0: earlier pre-training data stay as they were
        if kind_colour_share > 0 and cell.attribute == "kind" and rng.random() < kind_colour_share:
            scene = replace(scene, prompt=_place_prompt(scene, scene.goal.obj))
        if not shows_held_out(scene):  # the mirror has the same things, so both variants agree
            return replace(scene, family="contrast")
    raise RuntimeError("100 contrast scenes in a row showed a held-out composition")


def name_object(scene: Scene, k: int) -> Scene:
    """A distractor scene with its object `k` instructed (and labelled the target) instead of object 0:
    the same layout, another object named. Its objects are distinct kind × colour pairs, so each
    one's noun phrase names it alone; a held-out kind × colour is in the scene whichever is named."""
    if scene.family != "generalize/distractors":
        raise ValueError(f"name_object needs a distractor scene, got family {scene.family!r}")
    if not 0 <= k < len(scene.objects):
        raise ValueError(f"object {k} of a scene with {len(scene.objects)} objects")
    objects = tuple(replace(o, label="target" if i == k else "distractor") for i, o in enumerate(scene.objects))
    return replace(scene, objects=objects, prompt=_place_prompt(scene, k), goal=replace(scene.goal, obj=k))


def lookalike_crowd_scene(cell: Cell, rng: np.random.Generator) -> Scene:
    """A distractor cell's crowd (the target and `cell.other` distractors, distinct kind × colour
    pairs, the target named by colour and kind) in which the first distractor is a colourable kind
    other than the target's, in the target's colour: the colour word is true of both, so only the
    kind word picks the target out. In `delock generalize`'s crowds such a look-alike stands
    beside the target in about one scene in six at four distractors, and those fail most
    (`experiments/crowd_lookalikes.py`)."""
    if cell.attribute != "distractors":
        raise ValueError(f"a look-alike crowd extends a distractor cell, got {cell.name}")
    ee = _start(rng)
    lay = Layout(rng, [(ee, 0.05)])
    fixture = _fixture(rng, lay)
    kind = COLOURABLE[int(rng.integers(len(COLOURABLE)))]
    colour = str(COLOURS[int(rng.integers(len(COLOURS)))])
    others = [k for k in COLOURABLE if k != kind]
    return _crowd(rng, ee, lay, fixture, [(kind, colour), (others[int(rng.integers(len(others)))], colour)],
                  int(cell.other) + 1)


def _crowd(rng, ee, lay: Layout, fixture: Fixture, chosen: list[tuple[str, str | None]], size: int) -> Scene:
    """A distractor scene: `chosen` (kind, colour) pairs filled up to `size` distinct ones drawn
    from the vocabulary, placed anywhere; the first is the target, named by colour and kind."""
    while len(chosen) < size:
        kind = tuple(KINDS)[int(rng.integers(len(KINDS)))]
        pick = (kind, _colour_of(kind, rng))
        if pick not in chosen:
            chosen.append(pick)
    objects = tuple(Obj(k, c, lay.sample(KINDS[k].radius, ANYWHERE), "target" if i == 0 else "distractor")
                    for i, (k, c) in enumerate(chosen))
    return Scene(objects, (fixture,), (), (), ee, grammar.place(describe(*chosen[0]), fixture.kind),
                 Goal("place", 0, 0), BOTH, "generalize/distractors")


def conjunction_scene(cell: Cell, rng: np.random.Generator) -> Scene:
    """A kind cell's pair (two colourable kinds of one colour) with a third object: one of the two
    kinds again, in another colour; every object named by colour and kind. Where the instructed
    kind has the twin, only both words together pick it out ("red ball" beside a red cup and a
    green ball), so neither word alone decides, and no colour × kind is taught as a unit. A cell
    and its mirror draw the same layout (the twin is chosen in the pair's canonical order). A
    pair with a food has no shared colour to contrast: its plain `cell_scene`."""
    if cell.attribute != "kind":
        raise ValueError(f"a conjunction scene extends a kind cell, got {cell.name}")
    first, second = sorted((cell.instructed, cell.other))
    if not (KINDS[first].colourable and KINDS[second].colourable):
        return cell_scene(cell, rng)
    colour = str(COLOURS[int(rng.integers(len(COLOURS)))])
    twin = (first, second)[int(rng.integers(2))]
    others = [c for c in COLOURS if c != colour]
    specs = ((first, colour, first), (second, colour, second), (twin, str(others[int(rng.integers(len(others)))]), "twin"))
    ee = _start(rng)
    lay = Layout(rng, [(ee, 0.05)])
    fixture = _fixture(rng, lay)
    objects = [Obj(k, c, lay.sample(KINDS[k].radius, ANYWHERE), label) for k, c, label in specs]
    objects = [objects[int(i)] for i in rng.permutation(len(objects))]
    target = [o.label for o in objects].index(cell.instructed)
    named = objects[target]
    return Scene(tuple(objects), (fixture,), (), (), ee, grammar.place(describe(named.kind, named.colour), fixture.kind),
                 Goal("place", target, 0), BOTH, "generalize/conjunction")


def _place_prompt(scene: Scene, k: int) -> str:
    """"put <colour> <kind> on <fixture>": object k named by colour and kind, onto the scene's fixture."""
    named = scene.objects[k]
    return grammar.place(describe(named.kind, named.colour), scene.fixtures[0].kind)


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


def scene_rng(cell: Cell, trial: int, split: str = "test") -> np.random.Generator:
    """The generator of trial `trial` of `cell` on `split`: a function of the cell's name, not its position."""
    if split not in SPLIT_SALTS:
        raise ValueError(f"split must be one of {sorted(SPLIT_SALTS)}, got {split!r}")
    return np.random.default_rng([SPLIT_SALTS[split], zlib.crc32(cell.name.encode()), int(trial)])


def _start(rng) -> tuple[float, float]:
    return (uniform(rng, -0.3, 0.3), uniform(rng, -0.85, -0.7))


def _fixture(rng, lay: Layout, region=(-0.6, 0.6, 0.3, 0.7)) -> Fixture:
    kind = ("plate", "box")[int(rng.integers(2))]
    return Fixture(kind, lay.sample(0.23, region), kind)


def _colour_of(kind: str, rng) -> str | None:
    return str(COLOURS[int(rng.integers(len(COLOURS)))]) if KINDS[kind].colourable else None


def _place_pair(rng, specs: tuple[tuple[str, str | None, str], ...], instructed: str, name: str,
                family: str) -> Scene:
    """Two objects (kind, colour, label) in random order and a fixture; the one labelled
    `instructed` is the goal, named `name` in the prompt. `specs` come in the cell's canonical
    order, so a cell and its mirror (the values swapped) draw the same layout from the same rng."""
    ee = _start(rng)
    lay = Layout(rng, [(ee, 0.05)])
    fixture = _fixture(rng, lay)
    objects = [Obj(k, c, lay.sample(KINDS[k].radius, ANYWHERE), label) for k, c, label in specs]
    if rng.random() < 0.5:
        objects.reverse()
    target = [o.label for o in objects].index(instructed)
    return Scene(tuple(objects), (fixture,), (), (), ee, grammar.place(name, fixture.kind), Goal("place", target, 0),
                 BOTH, family)


def cell_scene(cell: Cell, rng: np.random.Generator) -> Scene:
    """One scene of `cell`: labels are attribute values (what `acted_on` reports)."""
    attr, a, b = cell.attribute, cell.instructed, cell.other
    first, second = sorted((a, b))  # the layout's order: the same for a cell and its mirror
    if attr == "colour":
        k = cell.group
        return _place_pair(rng, ((k, first, first), (k, second, second)), a, describe(k, a), "generalize/colour")
    if attr == "kind":
        colour = str(COLOURS[int(rng.integers(len(COLOURS)))])
        specs = tuple((k, colour if KINDS[k].colourable else None, k) for k in (first, second))
        return _place_pair(rng, specs, a, a, "generalize/kind")  # the bare kind names it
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
        blocks = [Obj("block", c, lay.sample(KINDS["block"].radius, (-0.8, 0.8, -0.6, 0.8)), c) for c in (first, second)]
        if rng.random() < 0.5:
            blocks.reverse()
        top, base = (0, 1) if blocks[0].colour == a else (1, 0)
        return Scene(tuple(blocks), (), (), (), ee, grammar.stack(a, b), Goal("stack", top, base), BOTH,
                     "generalize/order")
    if attr == "label":
        icons = (first, second) if rng.random() < 0.5 else (second, first)
        bodies, doors, ee = cabinet_scene(rng, icons)
        doors = [replace(d, label=icon) for d, icon in zip(doors, icons)]
        return Scene((), (), tuple(bodies), tuple(doors), ee, grammar.open_labeled_door(a),
                     Goal("open", -1, icons.index(a)), BOTH, "generalize/label", acted_role="door")
    if attr == "distractors":
        ee = _start(rng)
        lay = Layout(rng, [(ee, 0.05)])
        return _crowd(rng, ee, lay, _fixture(rng, lay), [], int(b) + 1)
    raise ValueError(f"unknown attribute {attr!r}")
