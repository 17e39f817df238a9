"""Parameter names: patterns over them, what a backend calls its parts, and the one parameter table.

A backend names its parts with `ParamGroups` (vision encoder = θ_v, the anchor's and frozen_vis's
target; the VLM's and the action expert's LoRA targets; the small projections that stay
trainable under LoRA; the rows of the table). `recipes.prepare` and the trainer's table read it,
the same way for the tiny VLA and for LeRobot's pi0.5 / pi0 / SmolVLA.
"""

from __future__ import annotations

import fnmatch
import re
from collections import OrderedDict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

from torch import nn

REGEX_PREFIX = "re:"


def name_matcher(patterns: str | Iterable[str]) -> Callable[[str], bool]:
    """A predicate over parameter names: fnmatch globs ("vision.*"), or full-match regexes ("re:…")."""
    if isinstance(patterns, str):
        patterns = [patterns]
    globs, regexes = [], []
    for p in patterns:
        if p.startswith(REGEX_PREFIX):
            regexes.append(re.compile(p[len(REGEX_PREFIX):]))
        else:
            globs.append(p)

    def match(name: str) -> bool:
        # fnmatchcase: no OS-dependent case folding; '*' also crosses dots, as a path glob would not.
        return any(fnmatch.fnmatchcase(name, g) for g in globs) or any(r.fullmatch(name) for r in regexes)

    return match


def select_names(names: Sequence[str], include: str | Iterable[str], exclude: str | Iterable[str] = ()) -> list[str]:
    """The names matching any `include` pattern and no `exclude` pattern, in their original order."""
    inc, exc = name_matcher(include), name_matcher(exclude)
    return [n for n in names if inc(n) and not exc(n)]


def preview_names(names: Sequence[str], k: int = 8) -> str:
    """The first k names and the count, for error messages."""
    shown = ", ".join(names[:k])
    return f"{shown}, … ({len(names)} in all)" if len(names) > k else shown


def top_group(name: str, depth: int = 1) -> str:
    """The first `depth` dotted components of a parameter name ("vision.blocks.0.q.weight" → "vision")."""
    return ".".join(name.split(".")[:depth])


def is_lora_name(name: str) -> bool:
    """peft's adapter parameters: "….lora_A.<adapter>.weight", "….lora_B…", "….lora_embedding_A…"."""
    return ".lora_" in name or name.startswith("lora_")


_BASE_LAYER = re.compile(r"\.base_layer(?=\.)")


def plain_key(name: str) -> str:
    """The pre-LoRA name of a parameter: "<m>.base_layer.weight" → "<m>.weight"."""
    return _BASE_LAYER.sub("", name)


def check_patterns(model: nn.Module, patterns: Sequence[str], what: str) -> None:
    """Every glob must name at least one parameter (a typo must not silently anchor nothing)."""
    names = [plain_key(n) for n, _ in model.named_parameters()]
    for p in patterns:
        if not any(name_matcher(p)(n) for n in names):
            raise ValueError(f"{what} pattern {p!r} matches no parameter of this model; "
                             f"its parameters: {preview_names(names)}")


@dataclass(frozen=True)
class ParamGroups:
    """What a backend's model calls its parts (globs over plain parameter names, `plain_key`).

    vision: θ_v, the visual encoder (anchored, trainable or frozen per recipe).
    projector: the vision → language projector (anchored with θ_v only when asked: DESIGN.md).
    vlm_lora, expert_lora: regexes over module names (peft target_modules, full match) for the
        VLM's r16/α16 and the action expert's r32/α32 adapters.
    projections: parameters that stay trainable under LoRA (action in/out, time MLP, state).
    parts: the parameter table's rows, (name, globs), first match wins; the rest is "other".
    """

    vision: tuple[str, ...]
    vlm_lora: str
    expert_lora: str
    projections: tuple[str, ...] = ()
    projector: tuple[str, ...] = ()
    parts: tuple[tuple[str, tuple[str, ...]], ...] = ()

    def __post_init__(self) -> None:
        if not self.vision:
            raise ValueError("ParamGroups needs the vision encoder's globs")
        for name, _ in self.parts:
            if name == "other":
                raise ValueError("'other' is the table's row for unnamed parameters; name a part otherwise")

    def anchored(self, anchor_projector: bool = False) -> tuple[str, ...]:
        """The globs the vision anchor acts on."""
        return self.vision + (self.projector if anchor_projector else ())

    def part_of(self, name: str) -> str:
        plain = plain_key(name)
        for part, globs in self.parts:
            if name_matcher(globs)(plain):
                return part
        return "other"


COLUMNS = ("tensors", "params", "trainable", "frozen", "anchored", "lora")


def param_table(model: nn.Module, groups: ParamGroups | None = None, anchor=None) -> tuple[str, dict]:
    """A plain-text table per part (`groups.parts`; without groups: per top-level name) of tensors,
    parameters, trainable / frozen / anchored / LoRA counts, and those counts as a dict."""
    anchored = {id(p) for p in anchor.params} if anchor is not None else set()
    order = [name for name, _ in groups.parts] + ["other"] if groups is not None else []
    rows: OrderedDict[str, list[int]] = OrderedDict((k, [0] * 6) for k in order)
    for name, p in model.named_parameters():
        r = rows.setdefault(groups.part_of(name) if groups is not None else top_group(name), [0] * 6)
        n = p.numel()
        r[0] += 1
        r[1] += n
        r[2 if p.requires_grad else 3] += n
        r[4] += n if id(p) in anchored else 0
        r[5] += n if is_lora_name(name) else 0
    counts = {k: dict(zip(COLUMNS, v)) for k, v in rows.items()}
    total = [sum(v[i] for v in rows.values()) for i in range(6)]
    header = ["part", *COLUMNS]
    body = [[k] + [f"{x:,}" for x in v] for k, v in rows.items()] + [["total"] + [f"{x:,}" for x in total]]
    widths = [max(len(r[i]) for r in [header] + body) for i in range(len(header))]

    def fmt(row: list[str]) -> str:
        return "  ".join([row[0].ljust(widths[0])] + [c.rjust(w) for c, w in zip(row[1:], widths[1:])])

    rule = "-" * len(fmt(header))
    return "\n".join([fmt(header), rule, *map(fmt, body[:-1]), rule, fmt(body[-1])]), counts
