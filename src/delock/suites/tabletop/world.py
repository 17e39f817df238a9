"""Geometry of the tabletop world: units, object kinds, fixtures, articulated parts, tolerances.

Coordinates: the table is [-1, 1]^2 in table units (u); +x is right and +y is up in both camera
images (the third-person camera looks straight down on the whole table; the wrist camera is a
`wrist_fov`-wide crop centred on the end-effector, same orientation, never rotated). So
"left" = smaller x and "upper" = larger y in every image.

Height is a notion, not a coordinate: an object is on the table, stacked on a block, or held
(lifted, drawn with a shadow).
"""

from __future__ import annotations

from dataclasses import dataclass

EE_BOUND = 0.95  # the end-effector stays within [-EE_BOUND, EE_BOUND]^2

# Colours an object of a colourable kind can have (the concept words of the grammar).
COLOURS: tuple[str, ...] = ("red", "green", "blue", "yellow", "purple", "orange")


@dataclass(frozen=True)
class Kind:
    """A movable object kind. `radius` is its grasp radius and its footprint for placement."""

    name: str
    radius: float
    colourable: bool


KINDS: dict[str, Kind] = {
    k.name: k
    for k in (
        Kind("mug", 0.15, True),
        Kind("cup", 0.14, True),
        Kind("block", 0.14, True),
        Kind("bowl", 0.16, True),  # no benchmark task uses bowls or balls
        Kind("ball", 0.13, True),
        Kind("bread", 0.17, False),
        Kind("apple", 0.15, False),
        Kind("carrot", 0.16, False),
        Kind("banana", 0.17, False),  # a door label in T8; never moved by a benchmark task
        Kind("moka pot", 0.16, False),
    )
}
# Kinds that only the appendix probes place (a book in T6, grapes in T4). Kept out of KINDS so
# the pre-training distribution, which samples from KINDS, is unchanged.
PROBE_KINDS: dict[str, Kind] = {k.name: k for k in (Kind("book", 0.16, False), Kind("grapes", 0.15, False))}
ALL_KINDS: dict[str, Kind] = {**KINDS, **PROBE_KINDS}
# Class indices of the kinds in the encoder's co-training labels (`TabletopEnv.object_points`).
KIND_CLASSES: tuple[str, ...] = tuple(ALL_KINDS)
FOODS: tuple[str, ...] = ("bread", "apple", "carrot", "banana")
ICONS: tuple[str, ...] = FOODS  # door labels are drawn with the food shapes


@dataclass(frozen=True)
class FixtureKind:
    """A static placement target. Success: a released object's centre within `place_tol`."""

    name: str
    radius: float
    place_tol: float
    prep: str  # the grammar's preposition: "put X on plate", "put X to box"


FIXTURES: dict[str, FixtureKind] = {
    f.name: f
    for f in (
        FixtureKind("plate", 0.22, 0.15, "on"),
        FixtureKind("stove", 0.23, 0.15, "on"),
        FixtureKind("box", 0.23, 0.15, "to"),
    )
}


@dataclass(frozen=True)
class BodyKind:
    """Furniture with hinged doors along its bottom edge (each door swings toward -y).

    half: body half-extents (x, y). A door is a panel of `door_len` from its hinge, `door_thick`
    deep into the body when closed; its handle knob sits `handle_out` outside the panel at
    `handle_at` from the hinge. Open = door angle above `open_angle` (radians), at most `max_angle`.
    """

    name: str
    half: tuple[float, float]
    door_len: float
    door_thick: float
    handle_at: float
    handle_out: float
    handle_half: float
    open_angle: float
    max_angle: float


MICROWAVE = BodyKind("microwave", (0.25, 0.13), 0.46, 0.08, 0.40, 0.05, 0.075, 0.9, 1.2)
CABINET = BodyKind("cabinet", (0.48, 0.22), 0.46, 0.08, 0.30, 0.05, 0.075, 0.9, 1.2)
BODIES: dict[str, BodyKind] = {b.name: b for b in (MICROWAVE, CABINET)}

# Interaction tolerances (table units). Generous on purpose: in a CPU prototype, grasp
# tolerance decided whether a small policy's base success was ~25% or ~60%.
HANDLE_TOL = 0.10  # close within this of a handle knob to grasp it
STACK_TOL = 0.12  # release a block within this of a free block's centre to stack it
STACK_OFFSET = (0.05, 0.06)  # a stacked block rests slightly offset, so the one below shows
SHADOW_OFFSET = (0.04, -0.05)  # a held object's shadow on the table (the height cue)
