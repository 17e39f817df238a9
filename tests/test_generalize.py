"""`delock generalize`: the contrast scenes are well formed (the scripted expert solves them, the
look-alike differs only in the cell's attribute, prompts are sentences of the grammar), and a
checkpoint that confuses two colours is reported as confusing them."""

import json
import re
from collections import Counter

import numpy as np
import pytest
import torch

from delock.suites.tabletop.generalize import COLOURABLE, HELD_OUT, Cell, cell_scene, cells, scene_rng
from delock.suites.tabletop.world import COLOURS, FOODS, KINDS
from test_suite_spec import GRAMMAR

torch.set_num_threads(1)


def test_every_ordered_pair_of_every_attribute_is_a_cell():
    counts = Counter(c.attribute for c in cells())
    k, n_col, n_food = len(KINDS), len(COLOURS), len(FOODS)
    assert counts == {"colour": len(COLOURABLE) * n_col * (n_col - 1), "kind": k * (k - 1), "side": 2 * k * 2,
                      "height": 2 * 2, "order": n_col * (n_col - 1), "label": n_food * (n_food - 1),
                      "distractors": 4}
    names = [c.name for c in cells()]
    assert len(set(names)) == len(names)
    held = [c for c in cells() if c.held_out]
    assert {(c.attribute, c.group, c.instructed) for c in held} == set(HELD_OUT)  # every declared one is a cell
    with pytest.raises(ValueError, match="unknown attributes"):
        cells(("colour", "size"))


def test_the_look_alike_differs_only_in_the_attribute():
    for cell in cells():
        for trial in range(3):
            sc = cell_scene(cell, scene_rng(cell, trial))
            assert GRAMMAR.fullmatch(sc.prompt), (cell.name, sc.prompt)
            assert sc == cell_scene(cell, scene_rng(cell, trial))  # a function of (cell, trial)
            if cell.attribute in ("colour", "kind", "order") or cell.group.endswith("/objects"):
                a, b = sorted(sc.objects, key=lambda o: o.label != cell.instructed)
                assert (a.label, b.label) == (cell.instructed, cell.other)
                same = {"colour": ("kind",), "kind": ("colour",) if all(KINDS[o.kind].colourable for o in (a, b))
                        else (), "order": ("kind",), "side": ("kind", "colour")}[cell.attribute]
                assert all(getattr(a, f) == getattr(b, f) for f in same), cell.name
                target = sc.objects[sc.goal.obj]
                assert target.label == cell.instructed


def test_the_scripted_expert_solves_every_cell():
    from delock.suites.tabletop import SuiteConfig
    from delock.suites.tabletop.env import TabletopEnv
    from delock.suites.tabletop.expert import expert_actions

    all_cells = cells()
    env = TabletopEnv("pretrain", 2 * len(all_cells), SuiteConfig())
    env.reset_to([cell_scene(c, scene_rng(c, t)) for c in all_cells for t in range(2)])
    rng = np.random.default_rng(0)
    info = {}
    while not env.done.all():
        _, _, _, _, info = env.step(expert_actions(env, rng))
    ok = info["is_success"]
    episodes = [c for c in all_cells for _ in range(2)]
    assert ok.mean() > 0.97, Counter(c.name for c, good in zip(episodes, ok) if not good)
    # where the expert succeeded, the env reports the instructed value as what was acted on
    for c, good, acted in zip(episodes, ok, info["acted_on"]):
        if good:
            assert acted == ("target" if c.attribute == "distractors" else c.instructed), c.name


def _confused_generalist(out):
    """The shipped generalist with the word "red" embedded as "green", and, where a colour key reads
    the colour words off the pixels (`TinyVLAConfig.colour_key`), the key's "red" read-out made its
    "green" one: it cannot tell them apart."""
    from delock.backends.tiny import TinyVLA
    from delock.backends.tiny.generalist import GENERALIST

    model = TinyVLA.from_pretrained(GENERALIST)
    index = model.tokenizer.index
    with torch.no_grad():
        table = model.prefix.token_embed.weight
        table[index["red"]] = table[index["green"]]
        if model.cfg.colour_key:
            read = model.prefix.word_gate.colour_key.read
            red, green = model.cfg.colour_words.index("red"), model.cfg.colour_words.index("green")
            read.weight[red], read.bias[red] = read.weight[green].clone(), read.bias[green].clone()
    model.save_pretrained(out)
    (out / "metadata.json").write_text((GENERALIST / "metadata.json").read_text())
    return out


def test_a_checkpoint_that_confuses_two_colours_is_reported_as_such(tmp_path):
    from delock.evaluate import EvalConfig
    from delock.generalize import GeneralizeConfig, checkpoint_policy, confusion, evaluate_cells, run

    pair = [Cell("colour", "mug", "red", "green"), Cell("colour", "mug", "green", "red")]
    ckpt = _confused_generalist(tmp_path / "confused")
    acted = {}
    for name, path in (("shipped", None), ("confused", ckpt)):
        policy, suite = checkpoint_policy(path, EvalConfig(trials=1))
        calls = []
        results = evaluate_cells(policy, pair, 8, suite, EvalConfig(trials=1), observer=lambda env, live: calls.append(live.sum()))
        acted[name] = {r.cell.instructed: r.acted_on for r in results}
        assert calls[0] == 16 and len(calls) > 1  # the observer sees the reset and every step
        assert all(len(r.per_trial) == 8 and sum(r.per_trial) == r.successes for r in results)
        matrix = confusion(results)
        if name == "confused":
            row = matrix["counts"][matrix["rows"].index("red")]
            assert matrix["cols"][int(np.argmax(row))] == "green"  # "red" is acted on as green
    assert acted["confused"]["red"].get("green", 0) >= 6, acted
    assert acted["shipped"]["red"].get("red", 0) >= 6, acted  # the unmodified generalist tells them apart
    assert acted["confused"]["green"].get("green", 0) >= 6, acted

    # the command end to end on the confused checkpoint, every attribute at one trial per cell
    # (the reduced run CI makes): JSON, markdown, a heat map per attribute
    from delock import cli
    from delock.suites.tabletop.generalize import ATTRIBUTES

    cli.main(["generalize", "--checkpoint", str(ckpt), "--trials", "1", "--out", str(tmp_path / "gen")])
    assert {p.name for p in (tmp_path / "gen").iterdir()} == {"generalize.json", "generalize.md", "parts",
                                                               *(f"{a}.png" for a in ATTRIBUTES)}
    saved = json.loads((tmp_path / "gen" / "generalize.json").read_text())
    assert set(saved["summary"]) == set(ATTRIBUTES) and len(saved["cells"]) == len(cells())
    assert saved["summary"]["colour"]["cells"] == 150 and saved["trials"] == 1
    red_green = next(c for c in saved["cells"] if c["cell"] == "colour:mug:red>green")
    assert red_green["acted_on"] != {"red": 1}  # the confused checkpoint does not take the red mug
    mtime = (tmp_path / "gen" / "parts" / "colour.json").stat().st_mtime_ns
    report = run(GeneralizeConfig(checkpoint=ckpt, trials=1, attributes=("colour",), out=tmp_path / "gen"))
    assert (tmp_path / "gen" / "parts" / "colour.json").stat().st_mtime_ns == mtime  # resumed, not rerun
    assert len(report["cells"]) == 150
    with pytest.raises(ValueError, match="unknown attributes"):
        GeneralizeConfig(attributes=("size",))


def _scenes(n, **kw):
    from delock.suites.tabletop.env import _seed_rng
    from delock.suites.tabletop.pretrain import pretrain_scene

    return [pretrain_scene(_seed_rng(s), 0.5, 0, **kw) for s in range(n)]


def test_hold_out_keeps_every_held_out_composition_out_of_pretraining():
    from delock.suites.tabletop.generalize import shows_held_out

    shown = [sc for sc in _scenes(3000, contrast=0.3) if shows_held_out(sc)]
    assert len(shown) > 10  # without hold_out they do occur (the test can fail)
    assert not any(shows_held_out(sc) for sc in _scenes(3000, contrast=0.3, hold_out=True))
    # each declared composition is what shows_held_out detects in its own cell's scenes
    for cell in (c for c in cells() if c.held_out):
        assert shows_held_out(cell_scene(cell, scene_rng(cell, 0))), cell.name


def test_contrast_scenes_are_contrast_pairs_of_training_cells():
    from delock.suites.tabletop.env import _seed_rng
    from delock.suites.tabletop.generalize import contrast_scene, shows_held_out

    pairs = [(contrast_scene(_seed_rng(s), 0), contrast_scene(_seed_rng(s), 1)) for s in range(200)]
    assert all(a.family == b.family == "contrast" for a, b in pairs)
    colour = [(a, b) for a, b in pairs if a.prompt.startswith("put") and {o.kind for o in a.objects} == {a.objects[0].kind}
              and len(a.objects) == 2 and a.objects[0].colour != a.objects[1].colour]
    assert colour
    for a, b in colour:  # the same two objects where they were; the words name the other one
        assert [(o.kind, o.colour, o.pos) for o in a.objects] == [(o.kind, o.colour, o.pos) for o in b.objects]
        assert a.prompt != b.prompt and a.goal.obj != b.goal.obj
    assert not any(shows_held_out(sc) for pair in pairs for sc in pair)
    mixed = _scenes(400, contrast=0.5)
    assert 0.1 < sum(sc.family == "contrast" for sc in mixed) / len(mixed) < 0.4  # half the broad half


def test_distractor_pairs_name_another_object_of_the_same_crowded_scene():
    from delock.suites.tabletop.env import _seed_rng
    from delock.suites.tabletop.generalize import contrast_scene, name_object
    from delock.suites.tabletop.pretrain import broad_mix
    from delock.suites.tabletop.scene import describe

    only = {"distractors": 1.0}
    # a distractor cell is its own mirror: without the option its two instructions are one scene twice
    for s in range(50):
        assert contrast_scene(_seed_rng(s), 0, only) == contrast_scene(_seed_rng(s), 1, only)
    for s in range(200):
        a, b = (contrast_scene(_seed_rng(s), v, only, distractor_pairs=True) for v in (0, 1))
        assert [(o.kind, o.colour, o.pos) for o in a.objects] == [(o.kind, o.colour, o.pos) for o in b.objects]
        assert (a.goal.obj, b.goal.obj) == (0, 1) and a.prompt != b.prompt and a.fixtures == b.fixtures
        named = b.objects[b.goal.obj]
        assert describe(named.kind, named.colour) in b.prompt and named.label == "target"
        assert [o.label for o in b.objects].count("target") == 1
        # the noun phrase names one object alone
        assert sum(describe(o.kind, o.colour) == describe(named.kind, named.colour) for o in b.objects) == 1
    assert broad_mix("crowded").distractor_pairs and not broad_mix("shapes").distractor_pairs
    with pytest.raises(ValueError, match="distractor scene"):
        name_object(contrast_scene(_seed_rng(0), 0, {"colour": 1.0}), 1)
    crowded = Cell("distractors", "any", "target", "2")
    with pytest.raises(ValueError, match="object 7 of a scene with 3"):
        name_object(cell_scene(crowded, scene_rng(crowded, 0)), 7)


def _contrast_pair(seed: int, weights, **options):
    """A contrast scene under its two variants, checked to share one layout."""
    from delock.suites.tabletop.env import _seed_rng
    from delock.suites.tabletop.generalize import contrast_scene

    a, b = (contrast_scene(_seed_rng(seed), v, weights, **options) for v in (0, 1))
    assert [(o.kind, o.colour, o.pos) for o in a.objects] == [(o.kind, o.colour, o.pos) for o in b.objects]
    return a, b


def test_kind_colour_share_names_the_shared_colour_in_both_variants_of_a_kind_pair():
    from delock.suites.tabletop.env import _seed_rng
    from delock.suites.tabletop.generalize import contrast_scene
    from delock.suites.tabletop.pretrain import BroadMix, broad_mix
    from delock.suites.tabletop.world import KINDS

    only = {"kind": 1.0}
    named = both_colourable = 0
    for s in range(300):
        a, b = _contrast_pair(s, only, kind_colour_share=0.5)
        ga, gb = a.objects[a.goal.obj], b.objects[b.goal.obj]
        assert ga.kind != gb.kind and ga.kind in a.prompt and gb.kind in b.prompt
        says = [g.colour is not None and f"{g.colour} {g.kind}" in sc.prompt for g, sc in ((ga, a), (gb, b))]
        if KINDS[ga.kind].colourable and KINDS[gb.kind].colourable:
            both_colourable += 1
            assert says[0] == says[1]  # one draw for the pair: both name the colour, or neither
            named += says[0]
        bare = contrast_scene(_seed_rng(s), 0, only)  # without the share: the bare kind, as before
        assert bare.prompt.split()[1] == bare.objects[bare.goal.obj].kind.split()[0]
    assert 0.35 < named / both_colourable < 0.65
    assert broad_mix("named_kinds").kind_colour_share == 0.5 and broad_mix("shapes").kind_colour_share == 0.0
    assert broad_mix("named_kinds_low").kind_colour_share == 0.15
    with pytest.raises(ValueError, match="kind_colour_share"):
        BroadMix(kind_colour_share=1.5)


def test_conjunction_scenes_need_both_words_where_the_instructed_kind_has_a_twin():
    from delock.suites.tabletop.env import _seed_rng
    from delock.suites.tabletop.generalize import contrast_scene, shows_held_out
    from delock.suites.tabletop.pretrain import BroadMix, broad_mix
    from delock.suites.tabletop.world import KINDS

    only = {"kind": 1.0}
    conj = twinned = 0
    for s in range(300):
        a, b = _contrast_pair(s, only, conjunction_share=0.5)
        assert not shows_held_out(a)
        if len(a.objects) != 3:
            continue
        conj += 1
        for sc in (a, b):
            goal = sc.objects[sc.goal.obj]
            assert sc.prompt.startswith(f"put {goal.colour + ' ' if goal.colour else ''}{goal.kind} ")
            same_kind = [o for o in sc.objects if o.kind == goal.kind and o is not goal]
            same_colour = [o for o in sc.objects if o.colour == goal.colour and o is not goal]
            # two colourable kinds, one of them twice, in another colour: the pair keeps its one colour
            kinds = [o.kind for o in sc.objects]
            assert len(set(kinds)) == 2 and all(KINDS[k].colourable for k in kinds)
            assert len({o.colour for o in sc.objects}) == 2
            if same_kind:  # neither word alone names the goal: a twin of its kind, one of its colour
                twinned += 1
                assert len(same_kind) == 1 and same_kind[0].colour != goal.colour and len(same_colour) == 1
            else:  # the goal's kind alone names it; the colour word is true of another object too
                assert len(same_colour) == 1 and same_colour[0].kind != goal.kind
        plain = contrast_scene(_seed_rng(s), 0, only)  # without the share: two objects, the bare kind
        assert len(plain.objects) == 2
    # the scripted expert (which makes the demos) solves them
    from delock.suites.tabletop import SuiteConfig
    from delock.suites.tabletop.env import TabletopEnv
    from delock.suites.tabletop.expert import expert_actions

    scenes = [sc for s in range(300) for sc in (contrast_scene(_seed_rng(s), 1, only, conjunction_share=1.0),)
              if len(sc.objects) == 3][:40]
    env = TabletopEnv("pretrain", len(scenes), SuiteConfig())
    env.reset_to(scenes)
    rng, info = np.random.default_rng(0), {}
    while not env.done.all():
        _, _, _, _, info = env.step(expert_actions(env, rng))
    assert len(scenes) == 40 and info["is_success"].mean() > 0.95
    # kind cells of two colourable kinds are 20 of 90 (a food pair gets its plain scene)
    assert 0.05 < conj / 300 < 0.2 and 0.3 < twinned / (2 * conj) < 0.7
    assert broad_mix("conjunctions").conjunction_share == 0.5 and broad_mix("shapes").conjunction_share == 0.0
    with pytest.raises(ValueError, match="conjunction_share"):
        BroadMix(conjunction_share=-0.1)


def test_a_cell_and_its_mirror_draw_the_same_layout():
    for cell in cells():
        if cell.attribute == "distractors":
            continue
        mirror = Cell(cell.attribute, cell.group, cell.other, cell.instructed)
        a, b = cell_scene(cell, scene_rng(cell, 0)), cell_scene(mirror, scene_rng(cell, 0))
        assert a.objects == b.objects and a.fixtures == b.fixtures and a.doors == b.doors, cell.name
        assert a.prompt != b.prompt and a.goal != b.goal, cell.name


def test_the_balanced_mix_spreads_contrast_over_attributes_and_names_kinds_bare():
    from collections import Counter

    from delock.suites.tabletop.env import _seed_rng
    from delock.suites.tabletop.generalize import draw_training_cell
    from delock.suites.tabletop.pretrain import BROAD_MIXES, BroadMix, broad_mix, place_family

    balanced = broad_mix("balanced")
    uniform = Counter(draw_training_cell(_seed_rng(s)).attribute for s in range(2000))
    spread = Counter(draw_training_cell(_seed_rng(s), balanced.contrast_weights).attribute for s in range(2000))
    assert uniform["label"] < 0.06 * 2000 and uniform["colour"] > 0.4 * 2000  # the base draw: by cell count
    for attribute, weight in balanced.contrast_weights.items():
        assert abs(spread[attribute] / 2000 - weight) < 0.03, (attribute, spread)

    def place_stats(mix):
        scenes = [place_family(_seed_rng(s), 0, mix) for s in range(1500)]
        colourable = [o for sc in scenes for o in sc.objects if o.colour is not None
                      and [p.kind for p in sc.objects].count(o.kind) == 1]
        return max(len(sc.objects) for sc in scenes), sum(o.label == o.kind for o in colourable) / len(colourable)

    assert place_stats(BROAD_MIXES["base"]) == (4, pytest.approx(0.3, abs=0.04))
    assert place_stats(balanced) == (5, pytest.approx(0.6, abs=0.04))
    # the base mix draws the scenes earlier generalists were trained on: passing it changes nothing
    assert [sc.prompt for sc in _scenes(300, contrast=0.3)] == [sc.prompt for sc in _scenes(300, contrast=0.3, mix=BROAD_MIXES["base"])]
    with pytest.raises(ValueError, match="unknown pre-training mix"):
        broad_mix("wide")
    with pytest.raises(ValueError, match="contrast_weights"):
        BroadMix(contrast_weights={"size": 1.0})
    with pytest.raises(ValueError, match="unknown pre-training mix"):
        from delock.suites.tabletop.config import SuiteConfig

        SuiteConfig(pretrain_mix="wide")


def _report(rows):
    return {"cells": [{"cell": name, "trials": 30, "successes": ok} for name, ok in rows]}


def test_a_contrast_focus_draws_the_reports_missed_training_cells_by_their_misses(tmp_path):
    from delock.suites.tabletop.config import SuiteConfig
    from delock.suites.tabletop.env import _seed_rng
    from delock.suites.tabletop.generalize import draw_training_cell, focus_weights

    held = next(c.name for c in cells() if c.held_out)
    rows = [("kind:same colour:ball>bowl", 20), ("colour:cup:red>blue", 27), ("colour:mug:red>green", 30), (held, 3)]
    focus = focus_weights(_report(rows))
    # misses weigh; a cell without misses and a held-out cell (never a training cell) get nothing
    assert focus == (("colour:cup:red>blue", 3.0), ("kind:same colour:ball>bowl", 10.0))
    drawn = Counter(draw_training_cell(_seed_rng(s), None, focus, 1.0).name for s in range(2000))
    assert set(drawn) == {n for n, _ in focus}
    assert drawn["kind:same colour:ball>bowl"] / 2000 == pytest.approx(10 / 13, abs=0.03)
    half = Counter(draw_training_cell(_seed_rng(s), None, focus, 0.5).name in dict(focus) for s in range(2000))
    assert half[True] / 2000 == pytest.approx(0.5 + 0.5 * 2 / 330, abs=0.04)
    # no focus: the draws are the ones earlier data were made of (no extra random number)
    assert [draw_training_cell(_seed_rng(s)).name for s in range(200)] == \
           [draw_training_cell(_seed_rng(s), None, (), 0.5).name for s in range(200)]
    # the suite config reads a report from its path; bad reports fail before any data are drawn
    path = tmp_path / "generalize.json"
    path.write_text(json.dumps(_report(rows)))
    assert SuiteConfig(pretrain_contrast=0.5, pretrain_focus=str(path)).pretrain_focus == focus
    with pytest.raises(ValueError, match="nothing to focus on"):
        focus_weights(_report([("colour:mug:red>green", 30), (held, 0)]))
    with pytest.raises(ValueError, match="does not build"):
        focus_weights(_report([("colour:mug:teal>green", 3)]))
    with pytest.raises(ValueError, match="not training cells"):
        SuiteConfig(pretrain_contrast=0.5, pretrain_focus=((held, 1.0),))
    with pytest.raises(ValueError, match="needs contrast scenes"):
        SuiteConfig(pretrain_focus=str(path))
    with pytest.raises(ValueError, match="cannot read"):
        SuiteConfig(pretrain_contrast=0.5, pretrain_focus=str(tmp_path / "missing.json"))


def test_pretrain_refuses_a_focus_it_cannot_use(tmp_path):
    from delock.pretrain import PretrainConfig

    with pytest.raises(ValueError, match="no such file"):
        PretrainConfig(contrast_share=0.5, contrast_focus=tmp_path / "missing.json")
    path = tmp_path / "generalize.json"
    path.write_text(json.dumps(_report([("colour:cup:red>blue", 20)])))
    with pytest.raises(ValueError, match="contrast-share"):
        PretrainConfig(contrast_focus=path)
    with pytest.raises(ValueError, match="apply to the tabletop suite only"):
        PretrainConfig(suite="libero", contrast_focus=path)


def test_a_focus_over_several_reports_sums_their_misses_and_refuses_test_seeds(tmp_path):
    from delock.pretrain import PretrainConfig
    from delock.suites.tabletop.config import SuiteConfig
    from delock.suites.tabletop.generalize import focus_weights

    a = _report([("kind:same colour:ball>bowl", 20), ("colour:cup:red>blue", 27)]) | {"split": "validation"}
    b = _report([("kind:same colour:ball>bowl", 26), ("colour:mug:red>green", 29)]) | {"split": "validation"}
    summed = (("colour:cup:red>blue", 3.0), ("colour:mug:red>green", 1.0), ("kind:same colour:ball>bowl", 14.0))
    assert focus_weights(a, b) == summed
    paths = []
    for name, report in (("a", a), ("b", b)):
        paths.append(tmp_path / f"{name}.json")
        paths[-1].write_text(json.dumps(report))
    assert SuiteConfig(pretrain_contrast=0.5, pretrain_focus=tuple(paths)).pretrain_focus == summed
    assert SuiteConfig(pretrain_contrast=0.5, pretrain_focus=paths[0]).pretrain_focus == focus_weights(a)
    # the CLI's form: several paths; one path from Python is one report
    assert PretrainConfig(contrast_share=0.5, contrast_focus=tuple(paths)).contrast_focus == tuple(paths)
    assert PretrainConfig(contrast_share=0.5, contrast_focus=paths[0]).contrast_focus == (paths[0],)
    with pytest.raises(ValueError, match="no such file"):
        PretrainConfig(contrast_share=0.5, contrast_focus=(paths[0], tmp_path / "missing.json"))
    with pytest.raises(ValueError, match="at least one"):
        PretrainConfig(contrast_share=0.5, contrast_focus=())
    with pytest.raises(ValueError, match="test seeds"):
        focus_weights(a, b | {"split": "test"})
    test_path = tmp_path / "test.json"
    test_path.write_text(json.dumps(b | {"split": "test"}))
    with pytest.raises(ValueError, match="test seeds"):
        SuiteConfig(pretrain_contrast=0.5, pretrain_focus=(paths[0], test_path))


def test_under_the_bar_names_a_reports_misses_and_as_many_perfect_cells():
    from delock.generalize import under_the_bar

    def cell(name, attribute, successes):
        return {"cell": name, "attribute": attribute, "successes": successes, "trials": 30, "rate": successes / 30}

    report = {"bar": 0.85, "cells": [cell("a", "colour", 30), cell("b", "colour", 20), cell("c", "side", 25),
                                     cell("d", "kind", 30), cell("e", "side", 30), cell("f", "kind", 28)]}
    assert under_the_bar(report) == (["b", "c"], ["a", "d"])           # 28/30 is no control
    assert under_the_bar(report, ("colour", "kind")) == (["b"], ["a"])
    assert under_the_bar({"bar": 0.85, "cells": [cell("a", "colour", 30)]}) == ([], [])


def test_lookalike_crowds_hold_a_same_coloured_other_kind_beside_a_target_named_by_both_words():
    from delock.suites.tabletop import SuiteConfig
    from delock.suites.tabletop.env import TabletopEnv, _seed_rng
    from delock.suites.tabletop.expert import expert_actions
    from delock.suites.tabletop.generalize import contrast_scene, lookalike_crowd_scene, shows_held_out
    from delock.suites.tabletop.pretrain import BroadMix, broad_mix

    only = {"distractors": 1.0}
    scenes = []
    for s in range(200):
        sc = contrast_scene(_seed_rng(s), 0, only, lookalike_share=1.0)
        goal = sc.objects[sc.goal.obj]
        assert not shows_held_out(sc) and goal.colour is not None
        assert sc.prompt.startswith(f"put {goal.colour} {goal.kind} ")
        others = [o for o in sc.objects if o is not goal]
        assert 1 <= len(others) <= 4 and len({(o.kind, o.colour) for o in sc.objects}) == len(sc.objects)
        # the colour word is true of another object: only the kind word picks the goal out
        assert any(o.colour == goal.colour and o.kind != goal.kind for o in others)
        scenes.append(sc)
    # at share 0 the crowd is drawn as before: the same scene as the cell's own
    plain = contrast_scene(_seed_rng(3), 0, only)
    assert plain == contrast_scene(_seed_rng(3), 0, only, lookalike_share=0.0)
    def lookalike(sc) -> bool:
        goal = sc.objects[sc.goal.obj]
        return goal.colour is not None and any(o.colour == goal.colour and o.kind != goal.kind for o in sc.objects)

    assert sum(lookalike(contrast_scene(_seed_rng(s), 0, only)) for s in range(200)) < 40
    # the scripted expert (which makes the demos) solves them
    env = TabletopEnv("pretrain", 40, SuiteConfig())
    env.reset_to(scenes[:40])
    rng, info = np.random.default_rng(0), {}
    while not env.done.all():
        _, _, _, _, info = env.step(expert_actions(env, rng))
    assert info["is_success"].mean() > 0.95
    with pytest.raises(ValueError, match="distractor cell"):
        lookalike_crowd_scene(Cell("kind", "plain", "cup", "ball"), _seed_rng(0))
    assert broad_mix("lookalikes").lookalike_share == 1.0 and broad_mix("shapes").lookalike_share == 0.0
    # with distractor pairs the second instruction names the look-alike itself: a contrast pair on one image
    for s in range(20):
        a, b = (contrast_scene(_seed_rng(s), v, only, distractor_pairs=True, lookalike_share=1.0) for v in (0, 1))
        assert [(o.kind, o.colour, o.pos) for o in a.objects] == [(o.kind, o.colour, o.pos) for o in b.objects]
        ga, gb = a.objects[a.goal.obj], b.objects[b.goal.obj]
        assert ga.colour == gb.colour and ga.kind != gb.kind and a.prompt != b.prompt
    assert broad_mix("lookalike_pairs").distractor_pairs and broad_mix("lookalike_pairs").lookalike_share == 1.0
    with pytest.raises(ValueError, match="lookalike_share"):
        BroadMix(lookalike_share=1.2)


def test_lookalike_pairs_sides_draws_twice_the_side_scenes():
    from delock.suites.tabletop.generalize import contrast_scene
    from delock.suites.tabletop.pretrain import broad_mix

    def side_share(name):
        mix = broad_mix(name)
        scenes = [contrast_scene(np.random.default_rng(s), 0, mix.contrast_weights, distractor_pairs=mix.distractor_pairs,
                                 lookalike_share=mix.lookalike_share) for s in range(1500)]
        return np.mean([bool(re.search(r"\b(left|right)\b", s.prompt)) for s in scenes])  # only side cells name a side

    base, sides = side_share("lookalike_pairs"), side_share("lookalike_pairs_sides")
    assert 0.05 < base < 0.11 and 0.12 < sides < 0.20  # 0.08 and 0.16 of the contrast scenes
    assert 0.12 < side_share("lookalike_pairs_labels_sides") < 0.20
    assert 0.12 < side_share("lookalike_pairs_labels_heavy_sides") < 0.20
    assert broad_mix("lookalike_pairs_sides").distractor_pairs and broad_mix("lookalike_pairs_sides").lookalike_share == 1.0


def test_lookalike_pairs_labels_draws_twice_the_door_label_scenes():
    from delock.suites.tabletop.generalize import contrast_scene
    from delock.suites.tabletop.pretrain import broad_mix

    def label_share(name):
        mix = broad_mix(name)
        scenes = [contrast_scene(np.random.default_rng(s), 0, mix.contrast_weights, distractor_pairs=mix.distractor_pairs,
                                 lookalike_share=mix.lookalike_share) for s in range(1500)]
        return np.mean([s.prompt.startswith("open door labeled") for s in scenes])  # only label cells open a labelled door

    base, labels = label_share("lookalike_pairs"), label_share("lookalike_pairs_labels")
    assert 0.11 < base < 0.19 and 0.25 < labels < 0.35  # 0.15 and 0.3 of the contrast scenes
    assert 0.25 < label_share("lookalike_pairs_labels_sides") < 0.35
    assert 0.35 < label_share("lookalike_pairs_labels_heavy") < 0.45
    assert 0.35 < label_share("lookalike_pairs_labels_heavy_sides") < 0.45


def test_held_out_mirrors_add_the_prompt_held_out_mirrors_and_never_name_the_held_out_side():
    from delock.suites.tabletop.env import _seed_rng
    from delock.suites.tabletop.generalize import mirror, shows_held_out, training_cells
    from delock.suites.tabletop.pretrain import broad_mix, pretrain_scene

    strict, wide = {c.name for c in training_cells()}, {c.name for c in training_cells(mirrors=True)}
    added = wide - strict
    assert strict < wide and "side:banana/objects:right>left" in added and "side:bowl/plates:left>right" in added
    assert all(n.split(":")[0] in ("side", "order") for n in added)  # a held-out colour's mirror shows it: never
    assert {mirror(c).name for c in cells() if c.name in added} <= {c.name for c in cells() if c.held_out}

    def two_bananas(sc):
        return sum(o.kind == "banana" for o in sc.objects) == 2 and re.search(r"\b(left|right) banana\b", sc.prompt)

    only_sides = {"side": 1.0}
    from delock.suites.tabletop.generalize import contrast_scene
    for flag in (False, True):
        pairs = [[contrast_scene(_seed_rng(s), v, only_sides, held_out_mirrors=flag) for v in (0, 1)] for s in range(600)]
        bananas = [p for p in pairs if two_bananas(p[0]) or two_bananas(p[1])]
        assert not any(shows_held_out(sc) for p in pairs for sc in p)
        if not flag:  # before: no pre-training showed two bananas under a side word (the test can fail)
            assert not bananas
        else:
            assert bananas and all(a == b and " right banana " in f" {a.prompt} " for a, b in bananas)
    # through the pre-training draw: the mix carries the option, the held-out cell stays out
    mix = broad_mix("lookalike_pairs_labels_sides_mirrors")
    assert mix.held_out_mirrors and not broad_mix("lookalike_pairs_labels_sides").held_out_mirrors
    scenes = [pretrain_scene(_seed_rng(s), 0.0, v, contrast=1.0, hold_out=True, mix=mix) for s in range(1500) for v in (0, 1)]
    assert any(two_bananas(sc) for sc in scenes) and not any(shows_held_out(sc) for sc in scenes)
    # under --hold-out-scenes too (every instruction of a scene checked): the mirror's scenes stay,
    # the same scene under both instructions, named "right" under both
    heavy = broad_mix("lookalike_pairs_labels_heavy_mirrors")
    assert heavy.held_out_mirrors and heavy.contrast_weights == broad_mix("lookalike_pairs_labels_heavy").contrast_weights
    whole = [[pretrain_scene(_seed_rng(s), 0.0, v, contrast=1.0, hold_out=True, mix=heavy, scene_variants=2)
              for v in (0, 1)] for s in range(3000)]
    kept = [p for p in whole if two_bananas(p[0])]
    assert kept and all(a == b and " right banana " in f" {a.prompt} " for a, b in kept)
    assert not any(shows_held_out(sc) for p in whole for sc in p)


def test_hold_out_scenes_leave_no_scene_whose_other_instruction_answers_a_held_out_one(monkeypatch):
    from delock.suites.tabletop.config import SuiteConfig
    from delock.suites.tabletop.env import _seed_rng
    from delock.suites.tabletop.generalize import shows_held_out
    from delock.suites.tabletop.pretrain import pretrain_scene, spatial_object_family

    def two_bananas_under_a_side(sc):
        return sum(o.kind == "banana" for o in sc.objects) == 2 and re.search(r"\b(left|right) banana\b", sc.prompt)

    import delock.suites.tabletop.pretrain as pt

    # the broad draw restricted to the spatial-object family: its scenes of two bananas are the ones
    # whose left-banana instruction is held out
    monkeypatch.setattr(pt, "FAMILIES", {"spatial_object": (spatial_object_family, 1.0)})
    per_variant = [[pretrain_scene(_seed_rng(s), 0.0, v, hold_out=True) for v in (0, 1)] for s in range(1500)]
    whole = [[pretrain_scene(_seed_rng(s), 0.0, v, hold_out=True, scene_variants=2) for v in (0, 1)] for s in range(1500)]
    # before: the banana on the right, the only one of two ever instructed, stayed (the test can fail)
    assert any(two_bananas_under_a_side(sc) for pair in per_variant for sc in pair)
    assert not any(two_bananas_under_a_side(sc) for pair in whole for sc in pair)
    assert not any(shows_held_out(sc) for pair in whole for sc in pair)
    for a, b in whole:  # a scene's two instructions still share its layout
        assert [(o.kind, o.colour, o.pos) for o in a.objects] == [(o.kind, o.colour, o.pos) for o in b.objects]
    # a scene without a held-out instruction is drawn as before, byte for byte (the bananas' tenth
    # of the family's scenes is what changes)
    clean = [(p, w) for p, w in zip(per_variant, whole) if not any(sum(o.kind == "banana" for o in sc.objects) == 2 for sc in p)]
    assert len(clean) > 0.85 * len(whole) and all(p == w for p, w in clean)
    with pytest.raises(ValueError, match="scene_variants"):
        pretrain_scene(_seed_rng(0), 0.5, 0, hold_out=True, scene_variants=-1)
    with pytest.raises(ValueError, match="--hold-out --hold-out-scenes"):
        SuiteConfig(pretrain_hold_out_scenes=True)


def test_a_focus_names_the_held_out_cells_mirrors_only_when_asked_and_never_shows_the_held_out_side(tmp_path):
    from delock.pretrain import PretrainConfig
    from delock.suites.tabletop.config import SuiteConfig
    from delock.suites.tabletop.env import _seed_rng
    from delock.suites.tabletop.generalize import contrast_scene, focus_weights, shows_held_out

    right = "side:banana/objects:right>left"  # a training cell whose mirror (the left banana) is held out
    report = _report([(right, 17), ("colour:cup:red>blue", 27)]) | {"split": "validation"}
    # by default the mirror cell weighs nothing (v7's focus stays as it was made); asked, its misses weigh
    assert focus_weights(report) == (("colour:cup:red>blue", 3.0),)
    assert focus_weights(report, mirrors=True) == (("colour:cup:red>blue", 3.0), (right, 13.0))
    with pytest.raises(ValueError, match="contrast-focus-mirrors"):
        SuiteConfig(pretrain_contrast=0.5, pretrain_focus=((right, 1.0),), pretrain_mix="lookalike_pairs_labels_heavy_mirrors")
    # only with a mix that draws the mirrors: otherwise the focus would name cells the mix never instructs
    with pytest.raises(ValueError, match="held_out_mirrors"):
        SuiteConfig(pretrain_contrast=0.5, pretrain_focus=((right, 1.0),), pretrain_focus_mirrors=True)
    cfg = SuiteConfig(pretrain_contrast=0.5, pretrain_focus=((right, 1.0),), pretrain_focus_mirrors=True,
                      pretrain_mix="lookalike_pairs_labels_heavy_mirrors")
    path = tmp_path / "generalize.json"
    path.write_text(json.dumps(report))
    assert SuiteConfig(pretrain_contrast=0.5, pretrain_focus=str(path), pretrain_focus_mirrors=True,
                       pretrain_mix="lookalike_pairs_labels_heavy_mirrors").pretrain_focus == focus_weights(report, mirrors=True)
    # every focus draw instructs the right banana under both variants: the held-out left never
    pairs = [[contrast_scene(_seed_rng(s), v, None, cfg.pretrain_focus, 1.0, held_out_mirrors=True) for v in (0, 1)]
             for s in range(200)]
    assert all(a == b and " right banana " in f" {a.prompt} " for a, b in pairs)
    assert not any(shows_held_out(sc) for p in pairs for sc in p)
    with pytest.raises(ValueError, match="give --contrast-focus too"):
        PretrainConfig(contrast_share=0.5, contrast_focus_mirrors=True)
    with pytest.raises(ValueError, match="apply to the tabletop suite only"):
        PretrainConfig(suite="libero", contrast_share=0.5, contrast_focus=path, contrast_focus_mirrors=True)
