"""What every thing looks like, as painter functions over table-unit offsets from its anchor.

A shape maps arrays (u, v) (offsets in table units, +v up) to palette indices, 0 = transparent.
Layers are painted in order, so a later layer covers an earlier one. Shapes are large and
high-contrast on purpose (>= 8 px across in the 64 px third-person image): a small pixel encoder
in a CPU prototype learned to carry to large plates but never to reach 5-pixel objects.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from types import MappingProxyType

import numpy as np

from delock.suites.tabletop.palette import idx
from delock.suites.tabletop.world import ALL_KINDS, BODIES, FIXTURES, BodyKind

Shape = Callable[[np.ndarray, np.ndarray], np.ndarray]


def _disc(u, v, cx, cy, r):
    return (u - cx) ** 2 + (v - cy) ** 2 <= r * r


def _box(u, v, cx, cy, hx, hy):
    return (np.abs(u - cx) <= hx) & (np.abs(v - cy) <= hy)


def _rbox(u, v, cx, cy, hx, hy, rr):
    dx = np.maximum(np.abs(u - cx) - (hx - rr), 0.0)
    dy = np.maximum(np.abs(v - cy) - (hy - rr), 0.0)
    return (dx * dx + dy * dy <= rr * rr) & _box(u, v, cx, cy, hx, hy)


def _poly(u, v, pts):
    """Inside a convex polygon given counter-clockwise."""
    inside = np.ones(np.broadcast(u, v).shape, dtype=bool)
    for (x0, y0), (x1, y1) in zip(pts, pts[1:] + pts[:1]):
        inside &= (x1 - x0) * (v - y0) - (y1 - y0) * (u - x0) >= 0
    return inside


def _ellipse(u, v, cx, cy, rx, ry):
    return ((u - cx) / rx) ** 2 + ((v - cy) / ry) ** 2 <= 1.0


def _paint(shape_u: np.ndarray, layers) -> np.ndarray:
    out = np.zeros(shape_u.shape, dtype=np.uint8)
    for mask, colour in layers:
        out[mask] = idx(colour)
    return out


def _octagon(r):
    a = np.pi / 8 + np.arange(8) * np.pi / 4
    return [(float(r * np.cos(t)), float(r * np.sin(t))) for t in a]


def _object_layers(kind: str, colour: str | None, u, v):
    c, dark, light = (colour, f"{colour}_dark", f"{colour}_light") if colour else (None, None, None)
    if kind == "mug":
        return [(_box(u, v, 0.17, 0, 0.06, 0.05), dark), (_disc(u, v, 0, 0, 0.15), dark),
                (_disc(u, v, 0, 0, 0.12), c), (_disc(u, v, 0, 0, 0.065), dark)]
    if kind == "cup":
        return [(_disc(u, v, 0, 0, 0.14), dark), (_disc(u, v, 0, 0, 0.115), light),
                (_disc(u, v, 0, 0, 0.075), c)]
    if kind == "block":
        return [(_box(u, v, 0, 0, 0.14, 0.14), dark), (_box(u, v, 0, 0, 0.11, 0.11), c)]
    if kind == "bowl":
        return [(_disc(u, v, 0, 0, 0.16), dark), (_disc(u, v, 0, 0, 0.135), c),
                (_disc(u, v, 0, 0, 0.085), light)]
    if kind == "ball":
        return [(_disc(u, v, 0, 0, 0.13), dark), (_disc(u, v, 0, 0, 0.105), c),
                (_disc(u, v, -0.04, 0.04, 0.035), "white")]
    if kind == "bread":
        scores = [(np.abs((u - x) + 0.6 * v) <= 0.015) & _box(u, v, 0, 0, 0.13, 0.07) for x in (-0.06, 0.06)]
        return [(_rbox(u, v, 0, 0, 0.17, 0.115, 0.06), "crust"), (_rbox(u, v, 0, 0, 0.14, 0.085, 0.045), "bread"),
                *((s, "crust") for s in scores)]
    if kind == "apple":
        return [(_disc(u, v, 0, -0.01, 0.14), "apple"), (_box(u, v, 0, 0.135, 0.018, 0.045), "stem"),
                (_ellipse(u, v, 0.065, 0.14, 0.055, 0.028), "leaf")]
    if kind == "carrot":
        leaves = [_box(u, v, 0.16, y, 0.06, 0.022) for y in (-0.055, 0.0, 0.055)]
        return [*((m, "carrot_top") for m in leaves), (_poly(u, v, [(-0.21, 0), (0.1, -0.105), (0.1, 0.105)]), "carrot")]
    if kind == "banana":
        # A crescent: a disc minus a shifted disc, lifted so the anchor (its grasp point) sits
        # inside the fruit, on its pixels' centroid as every other kind's does (before commit
        # ef3aef0 it was drawn 0.14 below it, the anchor in the crescent's hollow; model card
        # "The banana's anchor")
        w = v - 0.07
        body = _disc(u, w, 0, 0, 0.2) & ~_disc(u, w, 0, 0.11, 0.17)
        tips = _disc(u, w, -0.165, 0.095, 0.03) | _disc(u, w, 0.165, 0.095, 0.03)
        return [(body, "banana"), (tips & _disc(u, w, 0, 0, 0.21), "banana_tip")]
    if kind == "moka pot":
        return [(_box(u, v, 0.19, 0, 0.06, 0.035), "moka_dark"),
                (_poly(u, v, [(-0.13, -0.045), (-0.13, 0.045), (-0.23, 0.0)][::-1]), "moka_dark"),
                (_poly(u, v, _octagon(0.155)), "moka_dark"), (_poly(u, v, _octagon(0.125)), "moka"),
                (_disc(u, v, 0, 0, 0.045), "moka_dark")]
    if kind == "book":  # probe only: a closed book, pages along its right edge and a title band
        return [(_rbox(u, v, 0, 0, 0.12, 0.155, 0.02), "book_spine"), (_box(u, v, 0.0, 0, 0.095, 0.13), "book"),
                (_box(u, v, 0.105, 0, 0.02, 0.13), "label"), (_box(u, v, -0.01, 0.05, 0.06, 0.022), "label")]
    if kind == "grapes":  # probe only: a bunch of berries under a stem
        berries = [(-0.065, 0.05), (0.0, 0.06), (0.065, 0.05), (-0.035, -0.01), (0.035, -0.01), (0.0, -0.07)]
        layers = [(_disc(u, v, x, y, 0.05), "purple_dark") for x, y in berries]
        layers += [(_disc(u, v, x, y, 0.034), "purple") for x, y in berries]
        return [*layers, (_box(u, v, 0.0, 0.125, 0.016, 0.035), "stem"), (_ellipse(u, v, 0.05, 0.13, 0.045, 0.022), "leaf")]
    raise KeyError(f"no shape for kind {kind!r}")


def object_shape(kind: str, colour: str | None) -> Shape:
    if kind not in ALL_KINDS:
        raise KeyError(f"unknown object kind {kind!r}")
    return lambda u, v: _paint(u, _object_layers(kind, colour, u, v))


# Where a door label's shape sits below its place, in units of its size: the banana label keeps
# the drawing every benchmark run and shipped generalist has read T8 by (commit ef3aef0 moved the
# banana object onto its anchor, where it is grasped; a label is read, not grasped).
ICON_DROP: Mapping[str, float] = MappingProxyType({"banana": 0.14})


def icon_layers(icon: str, u, v, cx: float, cy: float, size: float):
    """A food shape used as a door label at (cx, cy), scaled by `size` (centred but for `ICON_DROP`)."""
    return _object_layers(icon, None, (u - cx) / size, (v - cy) / size + ICON_DROP.get(icon, 0.0))


def fixture_shape(kind: str) -> Shape:
    if kind == "plate":
        return lambda u, v: _paint(u, [(_disc(u, v, 0, 0, 0.22), "plate_rim"), (_disc(u, v, 0, 0, 0.2), "plate"),
                                       (_disc(u, v, 0, 0, 0.15) & ~_disc(u, v, 0, 0, 0.13), "plate_rim")])
    if kind == "stove":
        return lambda u, v: _paint(u, [(_box(u, v, 0, 0, 0.23, 0.23), "dark_grey"), (_box(u, v, 0, 0, 0.205, 0.205), "stove"),
                                       (_disc(u, v, 0, 0, 0.15) & ~_disc(u, v, 0, 0, 0.1), "burner"),
                                       (_disc(u, v, 0, 0, 0.04), "burner")])
    if kind == "box":
        return lambda u, v: _paint(u, [(_box(u, v, 0, 0, 0.23, 0.23), "crust"), (_box(u, v, 0, 0, 0.205, 0.205), "box"),
                                       (_box(u, v, 0, 0, 0.16, 0.16), "box_inside")])
    raise KeyError(f"unknown fixture kind {kind!r}" if kind not in FIXTURES else f"no shape for {kind!r}")


def door_frame(side: int, angle: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """Unit vectors (along the door from its hinge, into the body) of a door at `angle`.

    side +1: hinge on the left, closed along +x, opens clockwise (its free end swings to -y);
    side -1: the mirror image (hinge on the right).
    """
    c, s = float(np.cos(angle)), float(np.sin(angle))
    return (side * c, -s), (side * s, c)


def door_shape(body: str, side: int, angle: float) -> Shape:
    """A door panel with its handle knob, anchored at the hinge."""
    b = BODIES[body]
    (ax, ay), (bx, by) = door_frame(side, angle)
    panel = "glass" if body == "microwave" else "cabinet_door"

    def shape(u, v):
        a = u * ax + v * ay
        n = u * bx + v * by
        h = b.handle_half
        return _paint(u, [
            ((a >= -0.01) & (a <= b.door_len) & (n >= -0.01) & (n <= b.door_thick), panel),
            ((np.abs(a - b.handle_at) <= h + 0.02) & (np.abs(n + b.handle_out) <= h + 0.02), "handle_edge"),
            ((np.abs(a - b.handle_at) <= h) & (np.abs(n + b.handle_out) <= h), "handle"),
        ])

    return shape


def body_shape(kind: str, icons: tuple[str, ...] = ()) -> Shape:
    """A microwave or a two-door cabinet (with its door labels), without the doors."""
    b: BodyKind = BODIES[kind]
    hx, hy = b.half

    def interior(u, v, side):
        x0 = -hx if side > 0 else hx - b.door_len
        return _box(u, v, x0 + b.door_len / 2, -hy + b.door_thick / 2, b.door_len / 2, b.door_thick / 2)

    if kind == "microwave":
        return lambda u, v: _paint(u, [
            (_box(u, v, 0, 0, hx + 0.02, hy + 0.02), "dark_grey"), (_box(u, v, 0, 0, hx, hy), "microwave"),
            (_box(u, v, hx - 0.065, 0.01, 0.04, hy - 0.045), "microwave_panel"), (interior(u, v, +1), "lit"),
        ])
    if len(icons) != 2:
        raise ValueError(f"a cabinet needs two door labels, got {icons!r}")

    def cabinet(u, v):
        layers = [(_box(u, v, 0, 0, hx + 0.02, hy + 0.02), "crust"), (_box(u, v, 0, 0, hx, hy), "cabinet"),
                  (interior(u, v, +1), "cabinet_inside"), (interior(u, v, -1), "cabinet_inside")]
        for icon, cx in zip(icons, (-hx / 2, hx / 2)):
            layers.append((_box(u, v, cx, 0.045, 0.155, 0.145), "label"))
            layers += icon_layers(icon, u, v, cx, 0.045, 0.72)
        return _paint(u, layers)

    return cabinet


def gripper_shape(closed: bool) -> Shape:
    """Two fingers and a palm seen from above; the grasp point is the anchor."""
    g = 0.1 if closed else 0.17

    def shape(u, v):
        layers = []
        for pad, colour in ((0.016, "gripper_edge"), (0.0, "gripper")):
            layers += [(_box(u, v, -g, -0.01, 0.02 + pad, 0.085 + pad), colour),
                       (_box(u, v, g, -0.01, 0.02 + pad, 0.085 + pad), colour),
                       (_box(u, v, 0, 0.085, g + 0.02 + pad, 0.02 + pad), colour)]
        return _paint(u, layers)

    return shape


def shadow_shape() -> Shape:
    return lambda u, v: _paint(u, [(_disc(u, v, 0, 0, 0.13), "shadow")])
