"""Which BDDL file, expert and `acted_on` rule each (task, condition) of the LIBERO suite uses.

Pure data (no LIBERO import), so the prompts can be checked against `delock.suites.spec` anywhere.
Every condition of a task has its own BDDL file with the *same* objects, regions and init block
(only the language and goal differ), so a seed gives the same first frame under every condition
except `ood_location` (T1's pot starts in a shifted region).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from delock.suites import spec

BDDL_DIR = Path(__file__).parent / "bddl"
TASK_IDS: tuple[str, ...] = ("T1", "T2", "T5", "T6")


@dataclass(frozen=True)
class Scene:
    """One BDDL problem and how to act on / report it."""

    bddl: str                     # file name in BDDL_DIR
    prompt: str
    cameras: tuple[str, ...]      # what the policy gets
    expert: str                   # "mug", "moka" or "door"
    obj: str                      # the object to pick (or the microwave to open)
    target: str = ""              # where to put it ("" for doors)
    contact_with: str = ""        # the body the object must touch (default: target)
    acted_role: str = "object"
    max_steps: int = 300
    init_qpos: tuple[float, ...] | None = None   # Panda joints at reset (None: LIBERO's home pose)
    shuffle: tuple[str, ...] = ()  # objects whose start regions are permuted per seed (sim.LiberoSim)

    @property
    def path(self) -> Path:
        return BDDL_DIR / self.bddl


_MUGS = {c: f"{c}_porcelain_mug_1" for c in ("green", "red", "blue")}
_BOTH, _WRIST = ("third_person", "wrist"), ("wrist",)
# The three mugs have one start region each (so they never overlap); which mug starts in which
# region is permuted per seed, so the colour does not give away the position.
_SHUFFLE = tuple(_MUGS.values())

# T5's start pose: the gripper raised to z ~1.31 m and pitched 45 deg forward (joints 2/4/6 of the
# Panda; 6 = 2.2 + 45 deg - LIBERO's 3.3 deg home tilt), so the wrist camera's first frame shows both
# stacked doors, the upper one at the top. LIBERO's home pose looks straight down at the stack's roof.
T5_INIT_QPOS: tuple[float, ...] = (0.0, 0.0, 0.0, -2.2, 0.0, 2.9284, 0.7854)


def _t1(name: str, bddl: str) -> Scene:
    return Scene(bddl, "put moka pot on stove", _BOTH, "moka", "moka_pot_1", "flat_stove_1_cook_region",
                 contact_with="flat_stove_1")


SCENES: dict[tuple[str, str], Scene] = {
    ("T1", "in_distribution"): _t1("in_distribution", "T1.bddl"),
    ("T1", "ood_location"): _t1("ood_location", "T1_ood.bddl"),
    **{("T2", cond): Scene(f"T2_{c}.bddl", f"put {c} mug on plate", _BOTH, "mug", _MUGS[c], "plate_1",
                           shuffle=_SHUFFLE)
       for cond, c in (("in_distribution", "green"), ("novel_red", "red"), ("novel_blue", "blue"))},
    **{("T5", cond): Scene(f"T5_{p}.bddl", f"open {p} microwave", _WRIST, "door", f"microwave_{m}", acted_role="door",
                           init_qpos=T5_INIT_QPOS)
       for cond, p, m in (("in_distribution", "lower", 1), ("novel_upper", "upper", 2))},
    **{("T6", cond): Scene(f"T6_{side}.bddl", f"put mug on {side} plate", _WRIST, "mug", "porcelain_mug_1", plate,
                           acted_role="target")
       for cond, side, plate in (("in_distribution", "left", "plate_1"), ("novel_right", "right", "plate_2"))},
}

# The pre-training mix: every condition of the four tasks (trained and novel prompts, both T1
# regions) plus a scene the benchmark does not evaluate: three mugs, two plates, any colour to
# either side.
PRETRAIN_EXTRA: tuple[Scene, ...] = tuple(
    Scene(f"P_mugs_{c}_{side}.bddl", f"put {c} mug on {side} plate", _BOTH, "mug", _MUGS[c],
          "plate_1" if side == "left" else "plate_2", shuffle=_SHUFFLE)
    for c in ("green", "red", "blue") for side in ("left", "right")
)

# What `acted_on` names each LIBERO object by.
LABELS: dict[str, str] = {
    **{m: f"{c} mug" for c, m in _MUGS.items()},
    "porcelain_mug_1": "mug", "moka_pot_1": "moka pot",
    "microwave_1": "lower microwave", "microwave_2": "upper microwave",
}
PLATE_LABELS: dict[str, dict[str, str]] = {"T6": {"plate_1": "left plate", "plate_2": "right plate"}}


def task_scenes(task: str) -> dict[str, Scene]:
    """condition name -> Scene for one task; a clear error for tasks this suite does not have."""
    if task not in TASK_IDS:
        raise KeyError(f"the LIBERO suite has tasks {list(TASK_IDS)}, not {task!r}")
    return {c: s for (t, c), s in SCENES.items() if t == task}


def scene_for(task: str, condition: spec.Condition | str | None) -> tuple[spec.Condition, Scene]:
    """The condition object and its scene (None: the trained prompt, in distribution)."""
    t = spec.get_task(task)
    cond = t.conditions()[0] if condition is None else (t.condition(condition) if isinstance(condition, str) else condition)
    if cond not in t.conditions():
        raise ValueError(f"{cond!r} is not a condition of {task} (probes are tabletop-only)")
    return cond, task_scenes(task)[cond.name]


def bddl_language(path: Path) -> str:
    """The `(:language ...)` line of a BDDL file."""
    m = re.search(r"\(:language ([^)]*)\)", path.read_text())
    if m is None:
        raise ValueError(f"{path} has no (:language ...)")
    return m.group(1).strip()
