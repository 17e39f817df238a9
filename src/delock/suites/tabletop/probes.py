"""Scenes of the appendix probes (`spec.PROBES`): a task's own scene plus the probe's changes.

Each probe scene starts from the very scene its task samples for the seed (same generator
draws, so the task's own things sit exactly where they do under its conditions) and only then
draws the added objects. The goal is the prompt's (`expect="prompt"`) or, for an invalid prompt,
the trained one (`expect="trained"`); the trained goal is kept for lock-in detection whenever it
differs from the goal.

    T4  probe_banana / probe_grapes: a banana and grapes join the bread, apple and carrot.
    T6  probe_invalid: "put mug on write plate", the scene unchanged.
        probe_book: a book beside the mug, on the other side of the plates' midline, in view.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from delock.suites import spec
from delock.suites.tabletop.scene import Goal, Obj, Scene, describe
from delock.suites.tabletop.tasks import Layout, task_scene, uniform
from delock.suites.tabletop.world import ALL_KINDS

T4_FOODS = (-0.8, 0.8, -0.65, 0.05)  # the region T4 samples its foods in (tasks._t4)
T4_FALLBACK = (-0.8, 0.8, -0.65, 0.8)
BOOK_DX = 0.4  # book centre from the mug's, in x: clear of the mug and within the wrist view


def _add_foods(scene: Scene, rng: np.random.Generator, kinds: tuple[str, ...]) -> tuple[Obj, ...]:
    taken = [(scene.ee, 0.05)] + [(f.pos, 0.22) for f in scene.fixtures]
    taken += [(o.pos, ALL_KINDS[o.kind].radius) for o in scene.objects]
    lay = Layout(rng, taken)
    added = []
    for kind in kinds:
        r = ALL_KINDS[kind].radius
        try:
            pos = lay.sample(r, T4_FOODS)
        except RuntimeError:  # the food strip is full: anywhere free on the table
            pos = lay.sample(r, T4_FALLBACK)
        added.append(Obj(kind, None, pos, describe(kind, None)))
    return tuple(added)


def _add_book(scene: Scene, rng: np.random.Generator) -> tuple[Obj, ...]:
    (mug,) = scene.objects
    mid = sum(f.pos[0] for f in scene.fixtures) / 2
    dx = BOOK_DX if mug.pos[0] < mid else -BOOK_DX
    return (Obj("book", None, (mug.pos[0] + dx, mug.pos[1] + uniform(rng, -0.03, 0.03)), "book"),)


def _goal(task_id: str, probe: spec.Probe, scene: Scene, objects: tuple[Obj, ...]) -> Goal:
    trained = scene.goal  # the base scene was built for the trained prompt
    if probe.expect == "trained":
        return trained
    labels = [o.label for o in objects]
    if task_id == "T4":  # "put {food} on plate"
        return Goal("place", labels.index(probe.prompt.split()[1]), 0)
    if task_id == "T6":  # "put book on {left|right} plate"
        side = probe.prompt.split()[-2]
        return Goal("place", labels.index("book"), [f.label for f in scene.fixtures].index(f"{side} plate"))
    raise AssertionError(f"no goal rule for probe {probe.name} of {task_id}")


def probe_scene(task_id: str, rng: np.random.Generator, probe: spec.Probe) -> Scene:
    task = spec.get_task(task_id)
    if probe not in task.probes():
        raise ValueError(f"{probe.name!r} is not a probe of task {task_id}")
    base = task_scene(task_id, rng, task.train_prompt, ood=False, trained_goal=False)
    added: tuple[Obj, ...] = ()
    if "book" in probe.adds:
        added += _add_book(base, rng)
    foods = tuple(k for k in probe.adds if k != "book")
    if foods:
        added += _add_foods(base, rng, foods)
    objects = base.objects + added
    goal = _goal(task_id, probe, base, objects)
    return dataclasses.replace(base, objects=objects, prompt=probe.prompt, goal=goal,
                               trained_goal=None if goal == base.goal else base.goal)


def condition_scene(task_id: str, rng: np.random.Generator, condition: spec.Condition) -> Scene:
    """The evaluation scene of one condition or probe (the trained goal is kept for lock-in detection)."""
    if isinstance(condition, spec.Probe):
        return probe_scene(task_id, rng, condition)
    return task_scene(task_id, rng, condition.prompt, condition.ood, trained_goal=True)
