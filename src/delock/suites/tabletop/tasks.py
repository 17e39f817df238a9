"""Scene samplers of the eight benchmark tasks.

The scene distribution of a task does not depend on the prompt: a novel condition samples the
very same scene as the trained one (same seed, same scene) and only the instruction and goal
change. T1 and T4 place one thing (the moka pot, the plate) in a training region or, for the
OOD-location condition, in a disjoint shifted region.

Camera conventions (all images share the table's orientation, +x right, +y up):
  T5  upper/lower = higher/lower in the wrist image; the two microwaves are stacked vertically in
      its view at the first frame.
  T6  left/right = left/right of the wrist image at the first frame (the end-effector starts
      midway between the plates, which are 0.6 apart, so each plate lies in its half of the view).
  T7  left/right = left/right in the third-person image (the cups are >= 0.35 apart in x).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from delock.suites import spec
from delock.suites.tabletop import grammar
from delock.suites.tabletop.scene import Body, Fixture, Goal, Obj, Scene, cabinet_doors, footprint, microwave_doors
from delock.suites.tabletop.world import COLOURS

Region = tuple[float, float, float, float]  # x0, x1, y0, y1


@dataclass(frozen=True)
class OodRegions:
    """Where the shifted thing of an OOD-location task is placed in each condition."""

    thing: str
    train: Region
    ood: Region


OOD_REGIONS: dict[str, OodRegions] = {
    "T1": OodRegions("moka pot", train=(-0.75, -0.25, -0.55, -0.05), ood=(0.25, 0.75, -0.55, -0.05)),
    "T4": OodRegions("plate", train=(0.2, 0.7, 0.25, 0.7), ood=(-0.7, -0.2, 0.25, 0.7)),
}
ANYWHERE: Region = (-0.8, 0.8, -0.65, 0.8)
GAP = 0.06  # free space kept between sampled things


class Layout:
    """Rejection sampling of non-overlapping positions, deterministic given the generator."""

    def __init__(self, rng: np.random.Generator, taken: list[tuple[tuple[float, float], float]] | None = None):
        self.rng = rng
        self.taken = list(taken or [])

    def add(self, pos: tuple[float, float], radius: float) -> tuple[float, float]:
        self.taken.append((pos, radius))
        return pos

    def sample(self, radius: float, region: Region, tries: int = 500) -> tuple[float, float]:
        x0, x1, y0, y1 = region
        for _ in range(tries):
            p = (float(self.rng.uniform(x0, x1)), float(self.rng.uniform(y0, y1)))
            if all(np.hypot(p[0] - q[0], p[1] - q[1]) >= radius + r + GAP for q, r in self.taken):
                return self.add(p, radius)
        raise RuntimeError(f"could not place a thing of radius {radius} in {region}")


def uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def home(rng: np.random.Generator) -> tuple[float, float]:
    """Start pose of the third-person tasks: near the table's lower edge (the robot's side)."""
    return (uniform(rng, -0.1, 0.1), uniform(rng, -0.85, -0.75))


def start(rng: np.random.Generator) -> tuple[Layout, tuple[float, float]]:
    """A layout that keeps things off the end-effector's start pose, and that pose."""
    ee = home(rng)
    return Layout(rng, [(ee, 0.05)]), ee


def _objects(layout: Layout, specs, region: Region) -> list[Obj]:
    out = []
    for kind, colour, label in specs:
        probe = Obj(kind, colour, (0.0, 0.0), label)
        out.append(Obj(kind, colour, layout.sample(footprint(probe), region), label))
    return out


def _shuffled(rng: np.random.Generator, items: list) -> list:
    return [items[i] for i in rng.permutation(len(items))]


# -- the eight tasks -------------------------------------------------------------------------------
# Each builder returns the scene for `prompt` (one of the task's prompts) and `ood`.

def _t1(rng, prompt, ood):
    lay, home_pos = start(rng)
    stove = Fixture("stove", lay.sample(footprint(Fixture("stove", (0, 0), "")), (-0.35, 0.35, 0.4, 0.65)), "stove")
    reg = OOD_REGIONS["T1"]
    pot = _objects(lay, [("moka pot", None, "moka pot")], reg.ood if ood else reg.train)
    return dict(objects=pot, fixtures=[stove], ee=home_pos, goals={prompt: Goal("place", 0, 0)})


def _t2(rng, prompt, ood):
    lay, home_pos = start(rng)
    plate = Fixture("plate", lay.sample(0.22, (-0.7, 0.7, -0.3, 0.7)), "plate")
    mugs = _objects(lay, _shuffled(rng, [("mug", c, f"{c} mug") for c in ("green", "red", "blue")]), ANYWHERE)
    goals = {grammar.place(o.label, "plate"): Goal("place", i, 0) for i, o in enumerate(mugs)}
    return dict(objects=mugs, fixtures=[plate], ee=home_pos, goals=goals)


def _t3(rng, prompt, ood):
    lay, home_pos = start(rng)
    extra = str(rng.choice(["red", "yellow", "purple", "orange"]))
    blocks = _objects(lay, _shuffled(rng, [("block", c, f"{c} block") for c in ("blue", "green", extra)]),
                      (-0.8, 0.8, -0.6, 0.8))
    at = {o.colour: i for i, o in enumerate(blocks)}
    goals = {grammar.stack("blue", "green"): Goal("stack", at["blue"], at["green"]),
             grammar.stack("green", "blue"): Goal("stack", at["green"], at["blue"])}
    return dict(objects=blocks, fixtures=[], ee=home_pos, goals=goals)


def _t4(rng, prompt, ood):
    lay, home_pos = start(rng)
    reg = OOD_REGIONS["T4"]
    plate = Fixture("plate", lay.sample(0.22, reg.ood if ood else reg.train), "plate")
    foods = _objects(lay, _shuffled(rng, [(f, None, f) for f in ("bread", "apple", "carrot")]), (-0.8, 0.8, -0.65, 0.05))
    goals = {grammar.place(o.label, "plate"): Goal("place", i, 0) for i, o in enumerate(foods)}
    return dict(objects=foods, fixtures=[plate], ee=home_pos, goals=goals)


def microwave_scene(rng):
    """Two microwaves stacked vertically around an anchor; the end-effector starts over the lower
    one, where the wrist camera (which looks ahead) sees both."""
    ax, ay = uniform(rng, -0.55, 0.55), uniform(rng, 0.0, 0.45)
    lower, upper = Body("microwave", (ax, ay - 0.33)), Body("microwave", (ax, ay + 0.33))
    doors = [microwave_doors(lower, "lower microwave"), microwave_doors(upper, "upper microwave")]
    ee = (ax + uniform(rng, -0.05, 0.05), ay - 0.3 + uniform(rng, -0.04, 0.04))
    return [lower, upper], doors, ee


def _t5(rng, prompt, ood):
    bodies, doors, ee = microwave_scene(rng)
    goals = {grammar.open_microwave("lower"): Goal("open", -1, 0), grammar.open_microwave("upper"): Goal("open", -1, 1)}
    return dict(objects=[], fixtures=[], bodies=bodies, doors=doors, ee=ee, goals=goals)


def side_plates_scene(rng, kind: str, colour: str | None, label: str):
    """An object below two plates 0.6 apart; the end-effector starts just above the object, midway
    between the plates in x, where the wrist camera sees all three."""
    ax, ay = uniform(rng, -0.4, 0.4), uniform(rng, -0.42, 0.42)
    plates = [Fixture("plate", (ax + s * 0.3 + uniform(rng, -0.03, 0.03), ay + 0.22 + uniform(rng, -0.03, 0.03)),
                      f"{name} plate") for s, name in ((-1, "left"), (1, "right"))]
    obj = Obj(kind, colour, (ax + uniform(rng, -0.22, 0.22), ay - 0.32 + uniform(rng, -0.04, 0.04)), label)
    ee = (ax + uniform(rng, -0.05, 0.05), ay - 0.22 + uniform(rng, -0.04, 0.04))
    return [obj], plates, ee


def _t6(rng, prompt, ood):
    objects, plates, ee = side_plates_scene(rng, "mug", str(rng.choice(COLOURS)), "mug")
    goals = {grammar.place("mug", "plate", "left"): Goal("place", 0, 0),
             grammar.place("mug", "plate", "right"): Goal("place", 0, 1)}
    return dict(objects=objects, fixtures=plates, ee=ee, goals=goals)


def two_apart(lay: Layout, radius: float, region: Region, min_dx: float = 0.35, tries: int = 200):
    """Two positions at least `min_dx` apart in x, returned left first."""
    for _ in range(tries):
        trial = Layout(lay.rng, lay.taken)
        a, b = trial.sample(radius, region), trial.sample(radius, region)
        if abs(a[0] - b[0]) >= min_dx:
            lay.taken = trial.taken
            return (a, b) if a[0] < b[0] else (b, a)
    raise RuntimeError("could not place two things apart")


def _t7(rng, prompt, ood):
    lay, home_pos = start(rng)
    box = Fixture("box", lay.sample(0.23, (-0.5, 0.5, 0.35, 0.65)), "box")
    colour = str(rng.choice(COLOURS))
    left, right = two_apart(lay, 0.14, (-0.8, 0.8, -0.65, 0.0))
    cups = [Obj("cup", colour, left, "left cup"), Obj("cup", colour, right, "right cup")]
    goals = {grammar.place("right cup", "box"): Goal("place", 1, 0), grammar.place("left cup", "box"): Goal("place", 0, 0)}
    return dict(objects=cups, fixtures=[box], ee=home_pos, goals=goals)


def cabinet_scene(rng, icons: tuple[str, str]):
    body = Body("cabinet", (uniform(rng, -0.42, 0.42), uniform(rng, 0.35, 0.6)), icons)
    doors = list(cabinet_doors(body, (f"{icons[0]} door", f"{icons[1]} door")))
    ee = (uniform(rng, -0.1, 0.1), uniform(rng, -0.75, -0.6))
    return [body], doors, ee


def _t8(rng, prompt, ood):
    icons = ("banana", "apple") if rng.random() < 0.5 else ("apple", "banana")
    bodies, doors, ee = cabinet_scene(rng, icons)
    goals = {grammar.open_labeled_door(icon): Goal("open", -1, i) for i, icon in enumerate(icons)}
    return dict(objects=[], fixtures=[], bodies=bodies, doors=doors, ee=ee, goals=goals)


_BUILDERS = {"T1": _t1, "T2": _t2, "T3": _t3, "T4": _t4, "T5": _t5, "T6": _t6, "T7": _t7, "T8": _t8}


def task_scene(task_id: str, rng: np.random.Generator, prompt: str, ood: bool, trained_goal: bool) -> Scene:
    """The scene of task `task_id` instructed with `prompt` (any of its prompts).

    With `trained_goal`, the scene also records the goal of the task's trained prompt (so that
    doing the trained behaviour under a novel prompt is detected as lock-in).
    """
    task = spec.get_task(task_id)
    if prompt not in task.prompts:
        raise ValueError(f"{prompt!r} is not a prompt of task {task_id}; its prompts are {task.prompts}")
    if ood and not task.has_ood:
        raise ValueError(f"task {task_id} has no OOD-location condition")
    parts = _BUILDERS[task_id](rng, prompt, ood)
    goals = parts["goals"]
    missing = set(task.prompts) - set(goals)
    if missing:
        raise AssertionError(f"task {task_id} builds no goal for {missing}")
    trained = goals[task.train_prompt] if trained_goal and prompt != task.train_prompt else None
    return Scene(
        objects=tuple(parts["objects"]), fixtures=tuple(parts["fixtures"]), bodies=tuple(parts.get("bodies", ())),
        doors=tuple(parts.get("doors", ())), ee=parts["ee"], prompt=prompt, goal=goals[prompt],
        cameras=task.cameras, family=task_id, trained_goal=trained, acted_role=task.acted_role,
    )

