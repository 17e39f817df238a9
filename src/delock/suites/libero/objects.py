"""Registers the suite's custom objects with LIBERO (import this before building an environment).

BDDL names them `green_porcelain_mug`, `red_porcelain_mug`, `blue_porcelain_mug` and
`upper_microwave`; their files come from `assets.ensure_assets()`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from libero.libero.envs.base_object import OBJECTS_DICT, register_object
from libero.libero.envs.objects.articulated_objects import Microwave
from robosuite.models.objects import MujocoXMLObject

from delock.suites.libero.assets import MUG_TINTS, ensure_assets

_DIR: Path = ensure_assets()
_FREE = [dict(type="free", damping="0.0005")]


class _TintedMug(MujocoXMLObject):
    """LIBERO's porcelain mug with a tinted texture (grasped and placed exactly like it)."""

    colour = ""

    def __init__(self, name: str, obj_name: str, joints=_FREE):
        super().__init__(str(_DIR / obj_name / f"{obj_name}.xml"), name=name, joints=joints,
                         obj_type="all", duplicate_collision_geoms=False)
        self.category_name = obj_name
        self.rotation = (-np.pi / 2, -np.pi / 2)  # as LIBERO's PorcelainMug: handle toward +y
        self.rotation_axis = "x"
        self.object_properties = {"vis_site_names": {}}


def _mug_class(colour: str) -> type:
    obj = f"{colour}_porcelain_mug"

    def __init__(self, name=obj, obj_name=obj, joints=_FREE):
        _TintedMug.__init__(self, name, obj_name, joints)

    cls = type(f"{colour.capitalize()}PorcelainMug", (_TintedMug,), {"__init__": __init__, "colour": colour})
    return cls


class UpperMicrowave(Microwave):
    """A microwave raised by `assets.STACK_HEIGHT`: placed where a `microwave` is, it sits on top."""

    def __init__(self, name="upper_microwave", obj_name="upper_microwave", joints=_FREE):
        # A fixture gets joints=None from LIBERO (no free joint): pass it through.
        MujocoXMLObject.__init__(self, str(_DIR / "upper_microwave.xml"), name=name, joints=joints,
                                 obj_type="all", duplicate_collision_geoms=False)
        self.category_name = "microwave"
        self.rotation = (np.pi / 4, np.pi / 2)
        self.rotation_axis = "x"
        self.object_properties = {
            "articulation": {"default_open_ranges": [-2.094, -1.3], "default_close_ranges": [-0.005, 0.0]},
            "vis_site_names": {},
        }


# register_object derives the BDDL name from the class name; it ignores a second registration.
for _c in MUG_TINTS:
    if f"{_c}_porcelain_mug" not in OBJECTS_DICT:
        register_object(_mug_class(_c))
if "upper_microwave" not in OBJECTS_DICT:
    register_object(UpperMicrowave)

CUSTOM_OBJECTS: tuple[str, ...] = (*(f"{c}_porcelain_mug" for c in MUG_TINTS), "upper_microwave")
