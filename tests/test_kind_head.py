"""The encoder's kind and colour co-training: object labels from the env, their grid targets, the
heads' losses, the labels through the dataset format, `delock pretrain --kind-weight` and
`--colour-weight`."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from delock.backends.tiny import TinyVLA, TinyVLAConfig
from delock.backends.tiny.model import colour_targets, kind_targets
from delock.data import DemoDataset
from delock.policy import Observation, TrainBatch
from delock.suites.tabletop.env import MAX_OBJECTS, TabletopEnv
from delock.suites.tabletop.scene import Fixture, Goal, Obj, Scene
from delock.suites.tabletop.world import COLOURS, KIND_CLASSES

NAN = float("nan")
WORDS = ("put", "mug", "cup", "on", "plate")


def test_kind_targets_mark_each_kind_in_the_cell_of_its_centre():
    points = torch.tensor([[[0.10, 0.10, 1.0],    # row 0, col 0, kind 1
                            [0.10, 0.40, 1.0],    # the same cell (grid 2): still one 1
                            [0.90, 0.60, 0.0],    # row 1, col 1, kind 0: index 0 of that cell
                            [NAN, NAN, NAN],
                            [0.99, 0.01, 2.0]]])  # row 1, col 0
    t = kind_targets(points, grid=2, kinds=3)
    expected = torch.zeros(1, 4, 3)
    expected[0, 0, 1] = expected[0, 3, 0] = expected[0, 2, 2] = 1.0
    torch.testing.assert_close(t, expected)
    # an absent object writes nothing, even where a seen one has index 0 (cell 0, kind 0)
    first = torch.tensor([[[0.1, 0.1, 0.0], [NAN, NAN, NAN]]])
    assert kind_targets(first, 2, 3)[0, 0, 0] == 1.0 and kind_targets(first, 2, 3).sum() == 1.0
    with pytest.raises(ValueError, match="kind indices"):
        kind_targets(torch.tensor([[[0.5, 0.5, 3.0]]]), 2, 3)


def _scene(objects, ee=(0.0, -0.5)):
    return Scene(tuple(objects), (Fixture("plate", (0.6, 0.6), "plate"),), (), (), ee, "put mug on plate",
                 Goal("place", 0, 0), ("third_person", "wrist"), "test")


def test_object_points_land_on_the_objects_pixels_in_both_cameras():
    scenes = [_scene([Obj("mug", "red", (-0.7, 0.7), "a"), Obj("carrot", None, (0.4, -0.4), "b")], ee=(0.7, -0.8)),
              _scene([Obj("ball", "blue", (0.05, -0.45), "a")], ee=(0.0, -0.5))]
    env = TabletopEnv("pretrain", 2)
    obs = env.reset_to(scenes)
    points = env.object_points()
    assert set(points) == set(obs["images"])
    for cam, p in points.items():
        assert p.shape == (2, MAX_OBJECTS, 4) and p.dtype == np.float32
        assert np.isnan(p[1, 1:]).all() and np.isnan(p[0, 2:]).all()  # no object there
        table = obs["images"][cam][1, 0, 0] if cam == "third_person" else None
        for i in range(2):
            for q in p[i][~np.isnan(p[i, :, 0])]:
                pixel = obs["images"][cam][i, int(q[0] * 64), int(q[1] * 64)]
                if table is not None:
                    assert np.abs(pixel.astype(int) - table).sum() > 30, (cam, i, q)
    tp = points["third_person"]
    assert [KIND_CLASSES[int(k)] for k in tp[0, :2, 2]] == ["mug", "carrot"]
    assert tp[0, 0, 3] == COLOURS.index("red") and tp[0, 1, 3] == -1 and tp[1, 0, 3] == COLOURS.index("blue")
    np.testing.assert_allclose(tp[0, 0, :2], [(1 - 0.7) / 2, (1 - 0.7) / 2], atol=1 / 64)  # row from +y down
    # the wrist camera sees the ball under the end-effector, not the far-away mug
    wrist = points["wrist"]
    assert not np.isnan(wrist[1, 0, 0]) and np.isnan(wrist[0, 0, 0])


def _labelled_batch(cfg: TinyVLAConfig, kinds_at: dict[str, list[tuple[float, float, int]]], rows: int = 2):
    g = torch.Generator().manual_seed(0)
    s = cfg.image_size
    images = {c: torch.randint(0, 256, (rows, s, s, 3), generator=g, dtype=torch.uint8) for c in cfg.cameras}
    objects = {}
    for c in cfg.cameras:
        o = torch.full((rows, 3, 3), NAN)
        for k, q in enumerate(kinds_at.get(c, [])):
            o[:, k] = torch.tensor(q, dtype=torch.float32)
        objects[c] = o
    return TrainBatch(Observation(images, torch.randn(rows, cfg.state_dim, generator=g)), ("put mug on plate",) * rows,
                      torch.randn(rows, cfg.horizon, cfg.action_dim, generator=g), objects=objects)


def test_kind_loss_is_the_heads_cross_entropy_and_trains_the_encoder_only():
    torch.manual_seed(0)
    cfg = TinyVLAConfig.preset("debug", words=WORDS, object_kinds=3, grounding_dim=0)
    m = TinyVLA(cfg)
    batch = _labelled_batch(cfg, {"third_person": [(0.1, 0.1, 1)], "wrist": [(0.8, 0.8, 2), (0.8, 0.2, 0)]})
    out = m(batch, torch.Generator().manual_seed(0), heads=("kinds",))
    assert set(out) == {"flow", "kinds"} and out["kinds"].shape == (2,)
    torch.testing.assert_close(out["flow"], m(batch, torch.Generator().manual_seed(0)))  # the same flow loss
    feats = m.encode_images(batch.obs)
    logits = m.vision.kind_head(feats.tokens).view(2, 2, cfg.grid ** 2, 3)
    targets = torch.stack([kind_targets(batch.objects[c], cfg.grid, 3) for c in cfg.cameras], 1)
    manual = torch.nn.functional.binary_cross_entropy_with_logits(logits, targets, reduction="none").sum(-1).mean((1, 2))
    torch.testing.assert_close(out["kinds"], manual)
    assert targets[:, 0].sum() == 2 and targets[:, 1].sum() == 4  # one kind in camera 0, two in camera 1, 2 rows
    out["kinds"].sum().backward()
    assert m.vision.stem[0].weight.grad.abs().sum() > 0 and m.vision.kind_head.weight.grad.abs().sum() > 0
    assert m.prefix.blocks[0].attn.q_proj.weight.grad is None and m.expert.action_out.weight.grad is None
    # a few steps on the head's loss alone lower it: the encoder can be taught where which kind is
    opt = torch.optim.Adam(m.parameters(), 1e-2)
    first = None
    for _ in range(30):
        opt.zero_grad()
        loss = m(batch, heads=("kinds",))["kinds"].mean()
        first = loss.item() if first is None else first
        loss.backward()
        opt.step()
    assert loss.item() < 0.3 * first


def test_kind_loss_bad_input_is_a_clear_error():
    plain = TinyVLA(TinyVLAConfig.preset("debug", words=WORDS))
    cfg = TinyVLAConfig.preset("debug", words=WORDS, object_kinds=3)
    batch = _labelled_batch(cfg, {"third_person": [(0.1, 0.1, 1)]})
    with pytest.raises(ValueError, match="no kind head"):
        plain(batch, heads=("kinds",))
    m = TinyVLA(cfg)
    with pytest.raises(ValueError, match="no object labels \\(data"):
        m(TrainBatch(batch.obs, batch.prompts, batch.actions), heads=("kinds",))
    with pytest.raises(ValueError, match="cameras \\['wrist'\\]"):
        m(TrainBatch(batch.obs, batch.prompts, batch.actions, objects={"third_person": batch.objects["third_person"]}),
          heads=("kinds",))
    with pytest.raises(ValueError, match="unknown co-training heads"):
        m(batch, heads=("depth",))
    with pytest.raises(ValueError, match="kind indices"):
        bad = dict(batch.objects, wrist=torch.tensor([[[0.5, 0.5, 7.0]]] * 2))
        m(TrainBatch(batch.obs, batch.prompts, batch.actions, objects=bad), heads=("kinds",))
    with pytest.raises(ValueError, match="object_kinds"):
        TinyVLAConfig.preset("debug", object_kinds=-1)


def test_tabletop_demos_carry_object_labels_through_save_and_load(tmp_path):
    from delock.suites.tabletop.demos import generate_demos

    data = generate_demos("pretrain", 6, seed=3)
    assert data.meta["object_kinds"] == list(KIND_CLASSES) and data.meta["object_colours"] == list(COLOURS)
    assert set(data.objects) == set(data.images)
    for cam, o in data.objects.items():
        assert o.shape == (data.num_frames, MAX_OBJECTS, 4)
        assert (~np.isnan(o[:, 0, 0])).mean() > 0.5  # the first object is mostly in view
    back = DemoDataset.load(data.save(tmp_path / "d"))
    for cam in data.objects:
        np.testing.assert_array_equal(back.objects[cam], data.objects[cam])
    batch = back.sample_batch(np.random.default_rng(0), 5)
    assert batch["objects"]["wrist"].shape == (5, MAX_OBJECTS, 4)
    kwargs = dict(images=data.images, image_masks=data.image_masks, state=data.state, actions_delta=data.actions_delta,
                  actions_absolute=data.actions_absolute, episode_index=data.episode_index,
                  frame_index=data.frame_index, episodes=data.episodes)
    with pytest.raises(ValueError, match="object_kinds"):
        DemoDataset(**kwargs, objects=data.objects, meta={})
    with pytest.raises(ValueError, match="objects are given for cameras"):
        DemoDataset(**kwargs, objects={"wrist": data.objects["wrist"]}, meta=data.meta)
    with pytest.raises(ValueError, match="object_colours"):
        DemoDataset(**kwargs, objects=data.objects, meta={"object_kinds": data.meta["object_kinds"]})
    # labels of datasets made before the colour column (3 columns) still load, without colours
    three = {c: o[..., :3] for c, o in data.objects.items()}
    DemoDataset(**kwargs, objects=three, meta={"object_kinds": data.meta["object_kinds"]})
    with pytest.raises(ValueError, match="columns"):
        DemoDataset(**kwargs, objects={c: o[..., :2] for c, o in data.objects.items()}, meta=data.meta)


def test_pretrain_kind_weight_builds_the_head_and_continues_a_checkpoint_without_one(tmp_path):
    from delock.cli import main
    from delock.pretrain import PretrainConfig

    common = ["pretrain", "--episodes", "4", "--batch-size", "4", "--warmup-steps", "1", "--size", "debug"]
    main([*common, "--steps", "2", "--out", str(tmp_path / "plain")])
    assert TinyVLA.from_pretrained(tmp_path / "plain" / "model").cfg.object_kinds == 0
    main([*common, "--steps", "3", "--kind-weight", "1", "--init", str(tmp_path / "plain" / "model"),
          "--out", str(tmp_path / "k")])
    before = TinyVLA.from_pretrained(tmp_path / "plain" / "model")
    model = TinyVLA.from_pretrained(tmp_path / "k" / "model")
    assert model.cfg.object_kinds == len(KIND_CLASSES) and hasattr(model.vision, "kind_head")
    assert not torch.equal(model.vision.stem[0].weight, before.vision.stem[0].weight)  # it trained from there
    rows = [json.loads(line) for line in (tmp_path / "k" / "metrics.jsonl").read_text().splitlines()]
    assert rows and all(r["kinds_loss"] > 0 and r["grounding_loss"] >= 0 for r in rows)
    assert json.loads((tmp_path / "k" / "model" / "metadata.json").read_text())["pretrain"]["kind_weight"] == 1.0
    with pytest.raises(ValueError, match="kind_weight"):
        PretrainConfig(kind_weight=-1.0)


@pytest.mark.parametrize("recipe", ["delock", "frozen_vis", "sft"])
def test_a_generalist_with_a_kind_head_post_trains_and_evaluates(tmp_path, recipe):
    """The head is part of θ_v (anchored, frozen or trained with it) but no loss of post-training
    reaches it: it comes out as it went in."""
    from delock.cli import main
    from delock.pretrain import vocabulary

    torch.manual_seed(0)
    base = TinyVLA(TinyVLAConfig.preset("debug", words=vocabulary([]), object_kinds=len(KIND_CLASSES)))
    base.save_pretrained(tmp_path / "gen", metadata={"kind": "generalist", "action_repr": "absolute"})
    main(["posttrain", "--task", "T6", "--recipe", recipe, "--base", str(tmp_path / "gen"), "--demos", "2",
          "--steps", "2", "--out", str(tmp_path / "run")])
    run = TinyVLA.from_pretrained(tmp_path / "run" / "model")
    torch.testing.assert_close(run.vision.kind_head.weight, base.vision.kind_head.weight)
    main(["eval", "--run", str(tmp_path / "run"), "--trials", "1", "--split", "validation"])


def test_colour_targets_mark_each_colour_and_skip_an_object_without_one():
    points = torch.tensor([[[0.10, 0.10, 1.0, 2.0],    # row 0, col 0: colour 2
                            [0.10, 0.40, 4.0, 2.0],    # the same cell, the same colour on another kind: one 1
                            [0.90, 0.60, 0.0, -1.0],   # a food: no colour
                            [NAN, NAN, NAN, NAN],
                            [0.99, 0.01, 2.0, 0.0]]])  # row 1, col 0: colour 0
    t = colour_targets(points, grid=2, colours=3)
    expected = torch.zeros(1, 4, 3)
    expected[0, 0, 2] = expected[0, 2, 0] = 1.0
    torch.testing.assert_close(t, expected)
    # the kind targets read column 2 of the same points
    assert kind_targets(points, 2, 5)[0, 0, 1] == 1.0 and kind_targets(points, 2, 5)[0, 0, 4] == 1.0
    with pytest.raises(ValueError, match="colour indices"):
        colour_targets(torch.tensor([[[0.5, 0.5, 0.0, 3.0]]]), 2, 3)
    with pytest.raises(ValueError, match="colour column"):
        colour_targets(points[..., :3], 2, 3)


def _coloured_batch(cfg: TinyVLAConfig, rows: int = 2):
    batch = _labelled_batch(cfg, {"third_person": [(0.1, 0.1, 1)], "wrist": [(0.8, 0.8, 2), (0.8, 0.2, 0)]}, rows)
    colour = {"third_person": [1.0, NAN, NAN], "wrist": [0.0, -1.0, NAN]}
    objects = {c: torch.cat([o, torch.tensor(colour[c]).expand(rows, 3)[..., None]], -1) for c, o in batch.objects.items()}
    return TrainBatch(batch.obs, batch.prompts, batch.actions, objects=objects)


def test_colour_loss_is_the_colour_heads_cross_entropy_beside_the_kind_heads():
    torch.manual_seed(0)
    cfg = TinyVLAConfig.preset("debug", words=WORDS, object_kinds=3, object_colours=2)
    m = TinyVLA(cfg)
    batch = _coloured_batch(cfg)
    out = m(batch, torch.Generator().manual_seed(0), heads=("kinds", "colours"))
    assert set(out) == {"flow", "kinds", "colours"} and out["colours"].shape == (2,)
    feats = m.encode_images(batch.obs)
    logits = m.vision.colour_head(feats.tokens).view(2, 2, cfg.grid ** 2, 2)
    targets = torch.stack([colour_targets(batch.objects[c], cfg.grid, 2) for c in cfg.cameras], 1)
    assert targets[:, 0].sum() == 2 and targets[:, 1].sum() == 2  # the food (-1) marks nothing
    manual = torch.nn.functional.binary_cross_entropy_with_logits(logits, targets, reduction="none").sum(-1).mean((1, 2))
    torch.testing.assert_close(out["colours"], manual)
    out["colours"].sum().backward()
    assert m.vision.colour_head.weight.grad.abs().sum() > 0 and m.vision.kind_head.weight.grad is None
    with pytest.raises(ValueError, match="no colour head"):
        TinyVLA(TinyVLAConfig.preset("debug", words=WORDS, object_kinds=3))(batch, heads=("colours",))
    three = {c: o[..., :3] for c, o in batch.objects.items()}
    with pytest.raises(ValueError, match="no colour labels"):
        m(TrainBatch(batch.obs, batch.prompts, batch.actions, objects=three), heads=("colours",))
    with pytest.raises(ValueError, match="object_colours"):
        TinyVLAConfig.preset("debug", object_colours=-1)


def test_pretrain_colour_weight_adds_a_fresh_colour_head_to_a_checkpoint_with_a_kind_head(tmp_path):
    from delock.cli import main
    from delock.pretrain import PretrainConfig

    common = ["pretrain", "--episodes", "4", "--batch-size", "4", "--warmup-steps", "1", "--size", "debug",
              "--kind-weight", "1"]
    main([*common, "--steps", "2", "--out", str(tmp_path / "k")])
    main([*common, "--steps", "2", "--colour-weight", "1", "--init", str(tmp_path / "k" / "model"),
          "--out", str(tmp_path / "kc")])
    before = TinyVLA.from_pretrained(tmp_path / "k" / "model")
    model = TinyVLA.from_pretrained(tmp_path / "kc" / "model")
    assert model.cfg.object_colours == len(COLOURS) and model.cfg.object_kinds == len(KIND_CLASSES)
    assert not torch.equal(model.vision.kind_head.weight, before.vision.kind_head.weight)  # kept and trained on
    rows = [json.loads(line) for line in (tmp_path / "kc" / "metrics.jsonl").read_text().splitlines()]
    assert rows and all(r["colours_loss"] > 0 and r["kinds_loss"] > 0 for r in rows)
    with pytest.raises(ValueError, match="colour_weight"):
        PretrainConfig(colour_weight=-1.0)
    with pytest.raises(ValueError, match="--colour-weight"):
        PretrainConfig(suite="libero", colour_weight=1.0)


def test_word_cell_loss_grounds_each_kind_and_colour_word_in_its_own_cells():
    from delock.backends.tiny.model import word_classes

    torch.manual_seed(0)
    words = ("put", "red", "blue", "mug", "cup", "on", "plate")
    cfg = TinyVLAConfig.preset("debug", words=words, kind_words=("mug", "cup", "block"), colour_words=("red", "blue"))
    m = TinyVLA(cfg)
    table = word_classes(m.tokenizer, cfg.kind_words, cfg.colour_words)
    assert [int(table[m.tokenizer.index[w]]) for w in ("mug", "cup", "red", "blue", "put")] == [0, 1, 3, 4, -1]
    batch = _coloured_batch(cfg)  # third person: kind 1 (cup), colour 1 (blue) in cell 0; wrist: kinds 2, 0
    batch = TrainBatch(batch.obs, ("put blue cup on plate", "put plate"), batch.actions, objects=batch.objects)
    out = m(batch, torch.Generator().manual_seed(0), heads=("words",))
    assert set(out) == {"flow", "words"} and out["words"].shape == (2,)
    assert out["words"][1] == 0  # "put plate" names no kind and no colour
    # by hand: the prompt's "blue" and "cup" tokens against every image token of the prefix output
    feats = m.encode_images(batch.obs)
    tokens, _, _ = m.prefix_tokens(feats, batch.prompts, batch.obs.state)
    logits = m.word_cell_logits(tokens)[0]
    n = cfg.grid ** 2
    ids = m.tokenizer(["put blue cup on plate"])[0][0]
    pos = {w: int((ids == m.tokenizer.index[w]).nonzero()) for w in ("blue", "cup")}
    cup = torch.cat([kind_targets(batch.objects[c][:1], cfg.grid, 3)[0, :, 1] for c in cfg.cameras])
    blue = torch.cat([colour_targets(batch.objects[c][:1], cfg.grid, 2)[0, :, 1] for c in cfg.cameras])
    assert cup.sum() == 1 and cup[0] == 1 and blue.sum() == 1 and blue[0] == 1
    bce = torch.nn.functional.binary_cross_entropy_with_logits
    manual = (bce(logits[pos["blue"]], blue) + bce(logits[pos["cup"]], cup)) / 2
    torch.testing.assert_close(out["words"][0], manual)
    assert logits.shape == (cfg.max_prompt_len, 2 * n)
    out["words"][0].backward()
    assert m.prefix.word_cell_head.weight.grad.abs().sum() > 0 and m.prefix.blocks[0].attn.q_proj.weight.grad.abs().sum() > 0
    assert m.vision.stem[0].weight.grad.abs().sum() > 0 and m.expert.action_out.weight.grad is None
    with pytest.raises(ValueError, match="no word-cell head"):
        TinyVLA(TinyVLAConfig.preset("debug", words=words))(batch, heads=("words",))
    three = {c: o[..., :3] for c, o in batch.objects.items()}
    with pytest.raises(ValueError, match="colour labels"):
        m(TrainBatch(batch.obs, batch.prompts, batch.actions, objects=three), heads=("words",))
    with pytest.raises(ValueError, match="name no word"):
        TinyVLAConfig.preset("debug", words=("put",), kind_words=("mug",))


def test_pretrain_word_weight_adds_the_word_cell_head_from_the_demos_label_classes(tmp_path):
    from delock.cli import main
    from delock.pretrain import PretrainConfig

    common = ["pretrain", "--episodes", "4", "--batch-size", "4", "--warmup-steps", "1", "--size", "debug"]
    main([*common, "--steps", "2", "--out", str(tmp_path / "plain")])
    main([*common, "--steps", "2", "--word-weight", "1", "--init", str(tmp_path / "plain" / "model"),
          "--out", str(tmp_path / "w")])
    model = TinyVLA.from_pretrained(tmp_path / "w" / "model")
    assert model.cfg.kind_words == KIND_CLASSES and model.cfg.colour_words == COLOURS
    assert hasattr(model.prefix, "word_cell_head")
    rows = [json.loads(line) for line in (tmp_path / "w" / "metrics.jsonl").read_text().splitlines()]
    assert rows and all(r["words_loss"] > 0 for r in rows)
    with pytest.raises(ValueError, match="word_weight"):
        PretrainConfig(word_weight=-1.0)


def test_word_gate_marks_each_image_token_with_its_noun_phrases_product_of_word_matches():
    from delock.backends.tiny.model import WordGate

    gate = WordGate(4)
    torch.nn.init.normal_(gate.phrase_embed)
    # "put red ball on blue plate": classes red 5, ball 2, blue 6; "plate" and the rest name none
    classes = torch.tensor([[-1, 5, 2, -1, 6, -1, -1]])
    mask = torch.tensor([[True] * 6 + [False]])
    logits = torch.randn(1, 7, 3)
    out = gate.marks(logits, classes, mask)
    s = torch.sigmoid(logits[0])
    manual = (s[1] * s[2])[:, None] * gate.phrase_embed[0] + s[4][:, None] * gate.phrase_embed[1]
    torch.testing.assert_close(out[0], manual)
    # a prompt that names no kind and no colour marks nothing; a masked token is no phrase
    assert gate.marks(logits, torch.full((1, 7), -1), mask).abs().sum() == 0
    torch.testing.assert_close(gate.marks(logits, torch.tensor([[-1, 5, 2, -1, -1, -1, 6]]), mask)[0],
                               (s[1] * s[2])[:, None] * gate.phrase_embed[0])


def test_word_gate_starts_as_no_gate_and_its_word_loss_trains_out_of_context_word_matches():
    from delock.pretrain import with_fresh_heads

    torch.manual_seed(0)
    words = ("put", "red", "blue", "mug", "cup", "on", "plate")
    cfg = TinyVLAConfig.preset("debug", words=words, kind_words=("mug", "cup", "block"), colour_words=("red", "blue"))
    plain = TinyVLA(cfg)
    gated = with_fresh_heads(plain, dataclasses.replace(cfg, word_gate=True))
    assert hasattr(gated.prefix, "word_gate") and not hasattr(gated.prefix, "word_cell_head")
    batch = _coloured_batch(cfg)
    batch = TrainBatch(batch.obs, ("put blue cup on plate", "put plate"), batch.actions, objects=batch.objects)
    torch.testing.assert_close(plain(batch, torch.Generator().manual_seed(0)), gated(batch, torch.Generator().manual_seed(0)))
    out = gated(batch, torch.Generator().manual_seed(0), heads=("words",))
    feats = gated.encode_images(batch.obs)
    logits = gated.gate_logits(feats, gated.tokenizer(batch.prompts)[0])
    torch.testing.assert_close(out["words"], gated.word_cell_loss(logits, feats.mask, batch.prompts, batch.objects))
    # out of context: a word's match does not depend on the words around it
    other = gated.gate_logits(feats, gated.tokenizer(["put blue mug on plate"] * 2)[0])
    torch.testing.assert_close(logits[0, 1], other[0, 1])  # "blue" in both
    out["words"][0].backward()
    assert gated.prefix.word_gate.query.weight.grad.abs().sum() > 0 and gated.vision.stem[0].weight.grad.abs().sum() > 0
    assert gated.prefix.blocks[0].attn.q_proj.weight.grad is None  # the word loss reads no prefix block
    # once its vectors leave zero the gate changes what the prefix sees
    with torch.no_grad():  # (not a constant vector: every LayerNorm would take it out again)
        gated.prefix.word_gate.phrase_embed.normal_()
    assert not torch.allclose(plain(batch, torch.Generator().manual_seed(0)), gated(batch, torch.Generator().manual_seed(0)))
    with pytest.raises(ValueError, match="word_gate"):
        TinyVLAConfig.preset("debug", words=words, word_gate=True)


def test_pretrain_word_gate_needs_the_word_loss_and_adds_a_fresh_gate_to_a_checkpoint(tmp_path):
    from delock.cli import main
    from delock.pretrain import PretrainConfig

    with pytest.raises(ValueError, match="word_gate"):
        PretrainConfig(word_gate=True)
    common = ["pretrain", "--episodes", "4", "--batch-size", "4", "--warmup-steps", "1", "--size", "debug"]
    main([*common, "--steps", "2", "--out", str(tmp_path / "plain")])
    main([*common, "--steps", "2", "--word-weight", "1", "--word-gate", "--init", str(tmp_path / "plain" / "model"),
          "--out", str(tmp_path / "g")])
    model = TinyVLA.from_pretrained(tmp_path / "g" / "model")
    assert model.cfg.word_gate and model.cfg.kind_words and hasattr(model.prefix, "word_gate")
    rows = [json.loads(line) for line in (tmp_path / "g" / "metrics.jsonl").read_text().splitlines()]
    assert rows and all(r["words_loss"] > 0 for r in rows)


def test_gray_kind_loss_is_the_kind_loss_on_luminance_copies_that_carry_no_hue():
    from delock.backends.tiny.model import grayscale
    from delock.pretrain import PretrainConfig

    torch.manual_seed(0)
    cfg = TinyVLAConfig.preset("debug", words=WORDS, object_kinds=3)
    m = TinyVLA(cfg)
    batch = _labelled_batch(cfg, {"third_person": [(0.1, 0.1, 1)], "wrist": [(0.8, 0.8, 2)]})
    gray = grayscale(batch.obs)
    px = batch.obs.images["wrist"][0, 0, 0].float()
    assert gray.images["wrist"].dtype == torch.uint8 and gray.images["wrist"].shape == batch.obs.images["wrist"].shape
    assert (gray.images["wrist"][..., 0] == gray.images["wrist"][..., 2]).all()  # no hue left
    assert int(gray.images["wrist"][0, 0, 0, 0]) == round(float(px @ torch.tensor([0.299, 0.587, 0.114])))
    # a pure red and a pure green of the same luminance are one gray
    same = torch.tensor([[[[255, 0, 0]], [[0, 130, 0]]]], dtype=torch.uint8)
    g = grayscale(Observation({"c": same}, torch.zeros(1, 3))).images["c"]
    assert abs(int(g[0, 0, 0, 0]) - int(g[0, 1, 0, 0])) <= 1
    out = m(batch, torch.Generator().manual_seed(0), heads=("kinds", "gray_kinds"))
    torch.testing.assert_close(out["gray_kinds"], m.kind_loss(m.encode_images(gray), batch.objects))
    assert not torch.allclose(out["gray_kinds"], out["kinds"])
    with pytest.raises(ValueError, match="gray_kind_weight"):
        PretrainConfig(gray_kind_weight=1.0)  # needs the kind head
    with pytest.raises(ValueError, match="gray_kind_weight"):
        PretrainConfig(kind_weight=1.0, gray_kind_weight=-1.0)


def test_pretrain_gray_kind_weight_logs_its_loss(tmp_path):
    from delock.cli import main

    main(["pretrain", "--episodes", "4", "--batch-size", "4", "--warmup-steps", "1", "--size", "debug", "--steps", "2",
          "--kind-weight", "1", "--gray-kind-weight", "2", "--gray-share", "0.5", "--out", str(tmp_path / "g")])
    rows = [json.loads(line) for line in (tmp_path / "g" / "metrics.jsonl").read_text().splitlines()]
    assert rows and all(r["gray_kinds_loss"] > 0 for r in rows)
    recorded = json.loads((tmp_path / "g" / "model" / "metadata.json").read_text())["pretrain"]
    assert recorded["gray_kind_weight"] == 2.0 and recorded["gray_share"] == 0.5


def test_gray_share_takes_the_gray_kind_loss_on_a_random_subset_of_rows_and_leaves_the_flow_loss_alone():
    from delock.pretrain import PretrainConfig, co_trained_loss

    torch.manual_seed(0)
    cfg = TinyVLAConfig.preset("debug", words=WORDS, object_kinds=3)
    m = TinyVLA(cfg)
    batch = _labelled_batch(cfg, {"third_person": [(0.1, 0.1, 1)], "wrist": [(0.8, 0.8, 2)]}, rows=8)
    full = m(batch, torch.Generator().manual_seed(0), heads=("kinds", "gray_kinds"))
    part = m(batch, torch.Generator().manual_seed(0), heads=("kinds", "gray_kinds"), gray_share=0.25)
    assert full["gray_kinds"].shape == (8,) and part["gray_kinds"].shape == (2,)
    torch.testing.assert_close(part["flow"], full["flow"])  # the rows are drawn after the flow noise
    # each row's gray loss is that row's, whichever rows were drawn (the images differ row by row)
    drawn = [int((full["gray_kinds"] - v).abs().argmin()) for v in part["gray_kinds"]]
    assert len(set(drawn)) == 2
    torch.testing.assert_close(part["gray_kinds"], full["gray_kinds"][drawn])
    tiny = m(batch, torch.Generator().manual_seed(0), heads=("gray_kinds",), gray_share=0.01)
    assert tiny["gray_kinds"].shape == (1,)  # at least one row
    for bad in (0.0, 1.5):
        with pytest.raises(ValueError, match="gray_share"):
            m(batch, None, heads=("gray_kinds",), gray_share=bad)
        with pytest.raises(ValueError, match="gray_share"):
            co_trained_loss({"kinds": 1.0, "gray_kinds": 1.0}, gray_share=bad)
        with pytest.raises(ValueError, match="gray_share"):
            PretrainConfig(kind_weight=1.0, gray_kind_weight=1.0, gray_share=bad)
    with pytest.raises(ValueError, match="gray_share needs"):
        PretrainConfig(kind_weight=1.0, gray_share=0.5)  # a share of a loss that is not there



def test_observation_rows_keeps_each_rows_images_state_and_camera_masks():
    obs = Observation({"c": torch.arange(3, dtype=torch.uint8).view(3, 1, 1, 1).expand(3, 4, 4, 3)},
                      torch.arange(3.0)[:, None].expand(3, 2), {"c": torch.tensor([True, False, True])})
    picked = obs.rows(torch.tensor([2, 1]))
    assert picked.batch_size == 2 and picked.images["c"][:, 0, 0, 0].tolist() == [2, 1]
    assert picked.state[:, 0].tolist() == [2.0, 1.0] and picked.image_masks["c"].tolist() == [True, False]
    assert Observation(obs.images, obs.state).rows(torch.tensor([0])).image_masks is None


def test_cell_flattened_copies_keep_each_cells_mean_colour_and_drop_the_shapes_within_it():
    from delock.backends.tiny.model import cell_flattened

    img = torch.zeros(1, 4, 4, 3, dtype=torch.uint8)
    img[0, 0, 0] = torch.tensor([200, 40, 0], dtype=torch.uint8)  # one bright pixel in the top-left 2 × 2 block
    img[0, 2:, 2:] = torch.tensor([10, 20, 30], dtype=torch.uint8)  # a uniform bottom-right block
    flat = cell_flattened(Observation({"c": img}, torch.zeros(1, 3)), 2).images["c"]
    assert flat.dtype == torch.uint8 and flat.shape == img.shape
    assert flat[0, :2, :2].reshape(-1, 3).tolist() == [[50, 10, 0]] * 4  # the block's mean, everywhere in it
    assert flat[0, 2:, 2:].reshape(-1, 3).tolist() == [[10, 20, 30]] * 4  # a uniform block is unchanged
    assert flat[0, :2, 2:].eq(0).all()
    # two shapes of one colour in one cell, of the same area, give the same copy
    a, b = torch.zeros(1, 4, 4, 3, dtype=torch.uint8), torch.zeros(1, 4, 4, 3, dtype=torch.uint8)
    a[0, 0, :2], b[0, :2, 0] = 90, 90
    fa, fb = (cell_flattened(Observation({"c": x}, torch.zeros(1, 3)), 2).images["c"] for x in (a, b))
    assert torch.equal(fa, fb)
    with pytest.raises(ValueError, match="does not split"):
        cell_flattened(Observation({"c": torch.zeros(1, 5, 5, 3, dtype=torch.uint8)}, torch.zeros(1, 3)), 2)


def test_flat_colour_loss_is_the_colour_loss_on_flattened_copies_of_a_share_of_the_rows(tmp_path):
    from delock.backends.tiny.model import cell_flattened
    from delock.cli import main
    from delock.pretrain import PretrainConfig

    torch.manual_seed(0)
    cfg = TinyVLAConfig.preset("debug", words=WORDS, object_kinds=3, object_colours=2)
    m = TinyVLA(cfg)
    batch = _coloured_batch(cfg, rows=8)
    out = m(batch, torch.Generator().manual_seed(0), heads=("colours", "flat_colours"))
    flat = cell_flattened(batch.obs, cfg.vision_grid)
    torch.testing.assert_close(out["flat_colours"], m.colour_loss(m.encode_images(flat), batch.objects))
    assert not torch.allclose(out["flat_colours"], out["colours"])
    part = m(batch, torch.Generator().manual_seed(0), heads=("colours", "flat_colours"), flat_share=0.25)
    assert part["flat_colours"].shape == (2,)
    torch.testing.assert_close(part["flow"], out["flow"])
    with pytest.raises(ValueError, match="no colour head"):
        TinyVLA(TinyVLAConfig.preset("debug", words=WORDS, object_kinds=3))(batch, heads=("flat_colours",))
    with pytest.raises(ValueError, match="flat_share"):
        m(batch, None, heads=("flat_colours",), flat_share=0.0)
    with pytest.raises(ValueError, match="flat_colour_weight needs"):
        PretrainConfig(flat_colour_weight=1.0)
    with pytest.raises(ValueError, match="flat_share needs"):
        PretrainConfig(colour_weight=1.0, flat_share=0.5)
    main(["pretrain", "--episodes", "4", "--batch-size", "4", "--warmup-steps", "1", "--size", "debug", "--steps", "2",
          "--kind-weight", "1", "--colour-weight", "1", "--flat-colour-weight", "1", "--flat-share", "0.5",
          "--out", str(tmp_path / "f")])
    rows = [json.loads(line) for line in (tmp_path / "f" / "metrics.jsonl").read_text().splitlines()]
    assert rows and all(r["flat_colours_loss"] > 0 for r in rows)
    recorded = json.loads((tmp_path / "f" / "model" / "metadata.json").read_text())["pretrain"]
    assert recorded["flat_colour_weight"] == 1.0 and recorded["flat_share"] == 0.5


def test_flat_word_loss_trains_the_gates_colour_words_alone_on_the_flattened_copies(tmp_path):
    from delock.backends.tiny.model import cell_flattened
    from delock.cli import main
    from delock.pretrain import PretrainConfig

    torch.manual_seed(0)
    words = ("put", "red", "blue", "mug", "cup", "on", "plate")
    cfg = TinyVLAConfig.preset("debug", words=words, object_kinds=3, object_colours=2, word_gate=True,
                               kind_words=("mug", "cup", "block"), colour_words=("red", "blue"))
    m = TinyVLA(cfg)
    base = _coloured_batch(cfg, rows=4)
    prompts = ("put blue cup on plate", "put cup on plate", "put red mug on plate", "put blue cup on plate")
    batch = TrainBatch(base.obs, prompts, base.actions, objects=base.objects)
    out = m(batch, torch.Generator().manual_seed(0), heads=("flat_words",))
    flat = m.encode_images(cell_flattened(batch.obs, cfg.vision_grid))
    ids = m.tokenizer(list(prompts))[0]
    logits = m.gate_logits(flat, ids)
    # closed form for row 0: the BCE of the "blue" token's matches against where blue stands, the kind word not counted
    blue = torch.cat([colour_targets(batch.objects[c], cfg.grid, 2)[0, :, 1] for c in cfg.cameras])
    at = ids[0].tolist().index(m.tokenizer.index["blue"])
    seen = flat.mask[0].float()
    bce = torch.nn.functional.binary_cross_entropy_with_logits(logits[0, at], blue, reduction="none")
    torch.testing.assert_close(out["flat_words"][0], (bce * seen).sum() / seen.sum())
    assert out["flat_words"][1] == 0  # a prompt without a colour word
    full = m.word_cell_loss(logits, flat.mask, prompts, batch.objects)
    assert not torch.allclose(out["flat_words"][0], full[0])  # the kind word counts there, not here
    # one draw of rows and one encoder pass for both flattened losses: the colour loss is the one without it
    both = m(batch, torch.Generator().manual_seed(0), heads=("colours", "flat_colours", "flat_words"), flat_share=0.5)
    alone = m(batch, torch.Generator().manual_seed(0), heads=("colours", "flat_colours"), flat_share=0.5)
    torch.testing.assert_close(both["flat_colours"], alone["flat_colours"])
    assert both["flat_words"].shape == (2,)
    with pytest.raises(ValueError, match="flat_words needs the word gate"):
        TinyVLA(dataclasses.replace(cfg, word_gate=False))(batch, heads=("flat_words",))
    with pytest.raises(ValueError, match="flat_word_weight needs --word-gate"):
        PretrainConfig(flat_word_weight=1.0)
    with pytest.raises(ValueError, match="flat_word_weight must be"):
        PretrainConfig(word_weight=1.0, word_gate=True, flat_word_weight=-1.0)
    PretrainConfig(word_weight=1.0, word_gate=True, flat_word_weight=1.0, flat_share=0.5)  # its share, no colour loss
    main(["pretrain", "--episodes", "4", "--batch-size", "4", "--warmup-steps", "1", "--size", "debug", "--steps", "2",
          "--word-weight", "1", "--word-gate", "--flat-word-weight", "2", "--flat-share", "0.5", "--out", str(tmp_path / "w")])
    rows = [json.loads(line) for line in (tmp_path / "w" / "metrics.jsonl").read_text().splitlines()]
    assert rows and all("flat_words_loss" in r for r in rows)
    recorded = json.loads((tmp_path / "w" / "model" / "metadata.json").read_text())["pretrain"]
    assert recorded["flat_word_weight"] == 2.0 and recorded["flat_share"] == 0.5


def test_cell_colour_adds_each_cells_mean_colour_through_its_own_mlp_and_starts_as_nothing(tmp_path):
    from delock.backends.tiny.model import cell_means
    from delock.cli import main
    from delock.pretrain import with_fresh_heads

    torch.manual_seed(0)
    cfg = TinyVLAConfig.preset("debug", words=WORDS, object_kinds=3)
    assert cfg.token_merge == 1
    plain = TinyVLA(cfg)
    coloured = with_fresh_heads(plain, dataclasses.replace(cfg, cell_colour=True))
    batch = _labelled_batch(cfg, {"third_person": [(0.1, 0.1, 1)], "wrist": [(0.8, 0.8, 2)]})
    torch.testing.assert_close(coloured.encode_images(batch.obs).tokens, plain.encode_images(batch.obs).tokens)
    torch.nn.init.normal_(coloured.vision.cell_colour[2].weight)
    # two images whose cells have the same mean colours, their shapes within a cell different: the
    # added term is the same, and it is the MLP of the cell means
    k = cfg.image_size // cfg.vision_grid
    a = torch.zeros(1, cfg.image_size, cfg.image_size, 3, dtype=torch.uint8)
    b = a.clone()
    a[0, :k // 2, :k, 1] = 200  # the top half of the first cell green
    b[0, :k, :k // 2, 1] = 200  # its left half green
    added = []
    for img in (a, b):
        obs = Observation({c: img for c in cfg.cameras}, torch.zeros(1, cfg.state_dim))
        added.append(coloured.encode_images(obs).tokens - plain.encode_images(obs).tokens)
    torch.testing.assert_close(added[0], added[1])
    pixels = a.permute(0, 3, 1, 2).float() / 127.5 - 1.0
    means = cell_means(pixels, cfg.vision_grid)
    assert means.shape == (1, cfg.vision_grid ** 2, 3)
    torch.testing.assert_close(means[0, 0], torch.tensor([-1.0, 200 / 127.5 / 2 - 0.5 - 0.5, -1.0]))
    torch.testing.assert_close(added[0][0, :cfg.vision_grid ** 2], coloured.vision.cell_colour(means)[0])
    main(["pretrain", "--episodes", "4", "--batch-size", "4", "--warmup-steps", "1", "--size", "debug", "--steps", "2",
          "--cell-colour", "--out", str(tmp_path / "c")])
    model = TinyVLA.from_pretrained(tmp_path / "c" / "model")
    assert model.cfg.cell_colour and hasattr(model.vision, "cell_colour")


def test_colour_key_matches_a_colour_word_on_its_cells_pixels_alone_whatever_their_shape(tmp_path):
    from delock.backends.tiny.model import ColourKey
    from delock.cli import main
    from delock.pretrain import PretrainConfig, with_fresh_heads

    torch.manual_seed(0)
    words = ("put", "green", "red", "ball", "cup", "on", "plate")
    cfg = TinyVLAConfig.preset("debug", words=words, kind_words=("ball", "cup"), colour_words=("green", "red"),
                               word_gate=True)
    gated = TinyVLA(cfg)
    keyed = with_fresh_heads(gated, dataclasses.replace(cfg, colour_key=True))
    assert isinstance(keyed.prefix.word_gate.colour_key, ColourKey)
    g, s = cfg.grid, cfg.image_size
    k = s // g
    # a random image, and the same with the first cell's 2 × 2 blocks of pixels (the key's units)
    # shuffled: another shape of the same colours
    a = torch.randint(0, 256, (1, s, s, 3), generator=torch.Generator().manual_seed(1), dtype=torch.uint8)
    b = a.clone()
    assert k % 2 == 0
    blocks = a[0, :k, :k].reshape(k // 2, 2, k // 2, 2, 3).permute(0, 2, 1, 3, 4).reshape(-1, 2, 2, 3)
    order = torch.tensor([3, 0, 2, 1]) if len(blocks) == 4 else torch.randperm(len(blocks))
    b[0, :k, :k] = blocks[order].reshape(k // 2, k // 2, 2, 2, 3).permute(0, 2, 1, 3, 4).reshape(k, k, 3)
    assert not torch.equal(a, b)
    ids = keyed.tokenizer(["put green ball on plate"])[0]
    logits = []
    for img in (a, b):
        obs = Observation({c: img for c in cfg.cameras}, torch.zeros(1, cfg.state_dim))
        logits.append(keyed.gate_logits(keyed.encode_images(obs), ids))
    green, ball = ids[0].tolist().index(keyed.tokenizer.index["green"]), ids[0].tolist().index(keyed.tokenizer.index["ball"])
    # the colour word's match: the same on both shapes, in every cell and camera; the kind word's: the encoder's, not
    torch.testing.assert_close(logits[0][0, green], logits[1][0, green])
    assert not torch.allclose(logits[0][0, ball], logits[1][0, ball])
    # closed form: the read-out of the pixel MLP averaged over the cell
    pixels = a.permute(0, 3, 1, 2).float() / 127.5 - 1.0
    key = keyed.prefix.word_gate.colour_key
    blocks = torch.nn.functional.avg_pool2d(pixels, 2)  # each 2 × 2 block's mean colour
    per_block = key.read(key.pixel(blocks.permute(0, 2, 3, 1)))[0, :k // 2, :k // 2, 0]  # "green", the first colour word
    torch.testing.assert_close(logits[0][0, green, 0], per_block.max())
    # a kind word's row is the gate's query against the encoder's tokens, as without the key
    feats = keyed.encode_images(Observation({c: a for c in cfg.cameras}, torch.zeros(1, cfg.state_dim)))
    torch.testing.assert_close(logits[0][0, ball], gated.gate_logits(gated.encode_images(
        Observation({c: a for c in cfg.cameras}, torch.zeros(1, cfg.state_dim))), ids)[0, ball])
    # CFG's stacked features carry the key's logits; the word loss trains the key
    assert keyed.stack_features(feats, 3).colour_logits.shape == (3, len(cfg.cameras) * g * g, 2)
    batch = TrainBatch(Observation({c: a.expand(2, -1, -1, -1) for c in cfg.cameras}, torch.zeros(2, cfg.state_dim)),
                       ("put green ball on plate",) * 2, torch.randn(2, cfg.horizon, cfg.action_dim),
                       objects={c: torch.tensor([[[0.1, 0.1, 0.0, 0.0]]]).expand(2, -1, -1) for c in cfg.cameras})
    out = keyed(batch, torch.Generator().manual_seed(0), heads=("words",))["words"]
    # the colour word's cross-entropy on the cells that hold an object (here one per camera), the kind word's on all
    bce = torch.nn.functional.binary_cross_entropy_with_logits
    occupied = torch.zeros(len(cfg.cameras) * g * g)
    occupied[[0, g * g]] = 1.0
    row = keyed.gate_logits(keyed.encode_images(batch.obs), keyed.tokenizer(batch.prompts)[0])[0]
    colour_loss = bce(row[green, occupied > 0], torch.ones(2))  # both green and a ball (label kind 0, colour 0)
    kind_loss = bce(row[ball], occupied)
    torch.testing.assert_close(out[0], (colour_loss + kind_loss) / 2)
    out.sum().backward()
    assert key.read.weight.grad.abs().sum() > 0 and key.pixel[0].weight.grad.abs().sum() > 0
    # refusals: no gate, no colour words; a key that would not split the image
    with pytest.raises(ValueError, match="colour_key"):
        dataclasses.replace(cfg, word_gate=False, colour_key=True)
    with pytest.raises(ValueError, match="colour_key"):
        dataclasses.replace(cfg, colour_words=(), colour_key=True)
    with pytest.raises(ValueError, match="colour_key"):
        PretrainConfig(word_weight=1.0, colour_key=True)
    with pytest.raises(ValueError, match="split"):
        key(pixels[..., :s - 1, :s - 1], g)
    # the CLI: a gated checkpoint continued with the key gets a fresh one, the rest of the gate kept
    common = ["pretrain", "--episodes", "4", "--batch-size", "4", "--warmup-steps", "1", "--size", "debug", "--steps", "2"]
    main([*common, "--word-weight", "1", "--word-gate", "--out", str(tmp_path / "g")])
    main([*common, "--word-weight", "1", "--word-gate", "--colour-key", "--init", str(tmp_path / "g" / "model"),
          "--out", str(tmp_path / "k")])
    before, after = TinyVLA.from_pretrained(tmp_path / "g" / "model"), TinyVLA.from_pretrained(tmp_path / "k" / "model")
    assert after.cfg.colour_key and hasattr(after.prefix.word_gate, "colour_key") and not before.cfg.colour_key
    recorded = json.loads((tmp_path / "k" / "model" / "metadata.json").read_text())["pretrain"]
    assert recorded["colour_key"] is True


def test_colours_by_gate_lets_a_colour_word_reach_the_prefix_through_the_gates_marks_only(tmp_path):
    from delock.cli import main
    from delock.pretrain import PretrainConfig

    torch.manual_seed(0)
    words = ("put", "green", "red", "ball", "cup", "on", "plate")
    cfg = TinyVLAConfig.preset("debug", words=words, kind_words=("ball", "cup"), colour_words=("green", "red"),
                               word_gate=True, colour_key=True)
    s = cfg.image_size
    obs = Observation({c: torch.randint(0, 256, (1, s, s, 3), dtype=torch.uint8) for c in cfg.cameras}, torch.zeros(1, 3))

    def prefix(model, prompt):
        return model.prefix_tokens(model.encode_images(obs), [prompt], obs.state)[0]

    hidden = TinyVLA(dataclasses.replace(cfg, colours_by_gate=True))
    shown = TinyVLA(cfg)
    shown.load_state_dict({k: v for k, v in hidden.state_dict().items() if "a_colour" not in k})
    # a fresh gate marks nothing: with the colours hidden, "green" and "red" give the prefix the same input
    torch.testing.assert_close(prefix(hidden, "put green ball on plate"), prefix(hidden, "put red ball on plate"))
    assert not torch.allclose(prefix(shown, "put green ball on plate"), prefix(shown, "put red ball on plate"))
    # a kind word still reaches it as a word
    assert not torch.allclose(prefix(hidden, "put green ball on plate"), prefix(hidden, "put green cup on plate"))
    # once the gate marks, the colour word counts, through the marks
    with torch.no_grad():
        hidden.prefix.word_gate.phrase_embed.normal_()
    assert not torch.allclose(prefix(hidden, "put green ball on plate"), prefix(hidden, "put red ball on plate"))
    with pytest.raises(ValueError, match="colours_by_gate"):
        dataclasses.replace(cfg, word_gate=False, colour_key=False, colours_by_gate=True)
    with pytest.raises(ValueError, match="colours_by_gate"):
        PretrainConfig(word_weight=1.0, colours_by_gate=True)
    main(["pretrain", "--episodes", "4", "--batch-size", "4", "--warmup-steps", "1", "--size", "debug", "--steps", "2",
          "--word-weight", "1", "--word-gate", "--colour-key", "--colours-by-gate", "--out", str(tmp_path / "h")])
    model = TinyVLA.from_pretrained(tmp_path / "h" / "model")
    assert model.cfg.colours_by_gate and hasattr(model.prefix.word_gate, "a_colour")


def test_colour_reference_gives_the_key_each_images_mean_colour_and_no_shape(tmp_path):
    from delock.cli import main
    from delock.pretrain import PretrainConfig

    torch.manual_seed(0)
    words = ("put", "green", "red", "ball", "cup", "on", "plate")
    cfg = TinyVLAConfig.preset("debug", words=words, kind_words=("ball", "cup"), colour_words=("green", "red"),
                               word_gate=True, colour_key=True, colour_reference=True)
    key = TinyVLA(cfg).prefix.word_gate.colour_key
    g, s = cfg.grid, cfg.image_size
    a = torch.rand(1, 3, s, s) * 2 - 1
    # the same first cell under another light elsewhere: its logits move, though its own pixels did not
    b = a.clone()
    b[..., s // 2:, :] = (b[..., s // 2:, :] * 0.5 + 0.3).clamp(-1, 1)
    assert not torch.allclose(key(a, g)[0, 0], key(b, g)[0, 0])
    # closed form: the largest over the cell's 2 × 2 blocks of the MLP of (block colour, image mean colour)
    blocks = torch.nn.functional.avg_pool2d(a, 2).permute(0, 2, 3, 1)
    k = s // g // 2
    x = torch.cat([blocks, a.mean((2, 3))[:, None, None, :].expand_as(blocks)], -1)
    torch.testing.assert_close(key(a, g)[0, 0], key.read(key.pixel(x))[0, :k, :k].amax((0, 1)))
    # shuffling the image's 2 × 2 blocks keeps the mean: a cell's logits see no shape
    c = a.clone()
    c[..., :2, :2], c[..., 2:4, :2] = a[..., 2:4, :2], a[..., :2, :2]
    torch.testing.assert_close(key(a, g)[0, 0], key(c, g)[0, 0])
    with pytest.raises(ValueError, match="colour_reference"):
        dataclasses.replace(cfg, colour_key=False, colours_by_gate=False, colour_reference=True)
    with pytest.raises(ValueError, match="colour_reference"):
        PretrainConfig(word_weight=1.0, word_gate=True, colour_reference=True)
    main(["pretrain", "--episodes", "4", "--batch-size", "4", "--warmup-steps", "1", "--size", "debug", "--steps", "2",
          "--word-weight", "1", "--word-gate", "--colour-key", "--colour-reference", "--out", str(tmp_path / "r")])
    model = TinyVLA.from_pretrained(tmp_path / "r" / "model")
    assert model.cfg.colour_reference and model.prefix.word_gate.colour_key.pixel[0].in_features == 6


def test_key_colour_loss_gives_every_colour_every_coloured_cell_and_leaves_foods_out(tmp_path):
    from delock.backends.tiny.model import ImageFeatures
    from delock.cli import main
    from delock.pretrain import PretrainConfig

    torch.manual_seed(0)
    words = ("put", "green", "red", "ball", "cup", "carrot", "on", "plate")
    cfg = TinyVLAConfig.preset("debug", words=words, kind_words=("ball", "cup", "carrot"), colour_words=("green", "red"),
                               word_gate=True, colour_key=True)
    model = TinyVLA(cfg)
    g, n = cfg.grid, len(cfg.cameras) * cfg.grid ** 2
    logits = torch.randn(2, n, 2)
    features = ImageFeatures(torch.zeros(2, n, cfg.width), torch.ones(2, n, dtype=torch.bool), logits)
    # sample 0: a red cup in cell 0, a carrot (no colour) in the last cell; sample 1: a carrot only
    pts = torch.tensor([[[0.1, 0.1, 1.0, 1.0], [0.9, 0.9, 2.0, -1.0]],
                        [[0.9, 0.9, 2.0, -1.0], [NAN, NAN, NAN, NAN]]])
    objects = {c: pts for c in cfg.cameras}
    loss = model.key_colour_loss(features, objects)
    # closed form: per camera the red cup's cell alone, both colours summed (red 1, green 0), mean over the two cameras' cells
    bce = torch.nn.functional.binary_cross_entropy_with_logits
    cells = [0, g * g]
    expected = torch.stack([bce(logits[0, i], torch.tensor([0.0, 1.0]), reduction="sum") for i in cells]).mean()
    torch.testing.assert_close(loss[0], expected)
    assert loss[1] == 0.0  # a food's cell is left out: nothing to learn from a carrot's colour
    # why it exists: a prompt naming green gives the key's "red" read-out no gradient through the word loss,
    # and one through this loss
    s = cfg.image_size
    img = torch.randint(0, 256, (2, s, s, 3), generator=torch.Generator().manual_seed(1), dtype=torch.uint8)
    batch = TrainBatch(Observation({c: img for c in cfg.cameras}, torch.zeros(2, cfg.state_dim)),
                       ("put green ball on plate",) * 2, torch.randn(2, cfg.horizon, cfg.action_dim), objects=objects)
    read = model.prefix.word_gate.colour_key.read
    for head, red_moves in (("words", False), ("key_colours", True)):
        model.zero_grad()
        model(batch, torch.Generator().manual_seed(0), heads=(head,))[head].sum().backward()
        assert (read.weight.grad[1].abs().sum() > 0) == red_moves
    # refusals: no key
    plain = TinyVLA(dataclasses.replace(cfg, colour_key=False))
    with pytest.raises(ValueError, match="key_colours needs the colour key"):
        plain(batch, heads=("key_colours",))
    with pytest.raises(ValueError, match="key_colour_weight needs --colour-key"):
        PretrainConfig(word_weight=1.0, word_gate=True, key_colour_weight=1.0)
    with pytest.raises(ValueError, match="key_colour_weight must be >= 0"):
        PretrainConfig(word_weight=1.0, word_gate=True, colour_key=True, key_colour_weight=-1.0)
    # the CLI trains it and logs it
    main(["pretrain", "--episodes", "4", "--batch-size", "4", "--warmup-steps", "1", "--size", "debug", "--steps", "2",
          "--word-weight", "1", "--word-gate", "--colour-key", "--key-colour-weight", "1", "--out", str(tmp_path / "k")])
    logged = [json.loads(line) for line in (tmp_path / "k" / "metrics.jsonl").read_text().splitlines()]
    assert logged and all("key_colours_loss" in row for row in logged)


def test_colour_key_gain_scales_the_keys_inputs(tmp_path):
    from delock.backends.tiny.model import ColourKey
    from delock.cli import main
    from delock.pretrain import PretrainConfig

    torch.manual_seed(0)
    plain, gained = ColourKey(3), ColourKey(3, gain=8.0)
    gained.load_state_dict(plain.state_dict())
    pixels = torch.rand(2, 3, 16, 16) * 2 - 1
    # closed form: a gain of 8 is the unit-gain key with its first layer's weights times 8
    with torch.no_grad():
        plain.pixel[0].weight.mul_(8.0)
    torch.testing.assert_close(gained(pixels, 4), plain(pixels, 4))
    with pytest.raises(ValueError, match="gain must be > 0"):
        ColourKey(3, gain=0.0)
    words = ("put", "green", "red", "ball", "cup", "on", "plate")
    cfg = TinyVLAConfig.preset("debug", words=words, kind_words=("ball", "cup"), colour_words=("green", "red"),
                               word_gate=True, colour_key=True, colour_key_gain=8.0)
    assert TinyVLA(cfg).prefix.word_gate.colour_key.gain == 8.0
    with pytest.raises(ValueError, match="colour_key_gain needs colour_key"):
        dataclasses.replace(cfg, colour_key=False, colour_key_gain=8.0)
    with pytest.raises(ValueError, match="colour_key_gain must be > 0"):
        dataclasses.replace(cfg, colour_key_gain=-1.0)
    with pytest.raises(ValueError, match="colour_key_gain needs --colour-key"):
        PretrainConfig(word_weight=1.0, word_gate=True, colour_key_gain=8.0)
    # a keyed checkpoint continued at another gain gets a fresh key (its logits would mean something else), the rest kept
    common = ["pretrain", "--episodes", "4", "--batch-size", "4", "--warmup-steps", "1", "--size", "debug", "--steps", "2",
              "--word-weight", "1", "--word-gate", "--colour-key"]
    main([*common, "--out", str(tmp_path / "a")])
    main([*common, "--colour-key-gain", "8", "--init", str(tmp_path / "a" / "model"), "--out", str(tmp_path / "b")])
    after = TinyVLA.from_pretrained(tmp_path / "b" / "model")
    assert after.cfg.colour_key_gain == 8.0 and after.prefix.word_gate.colour_key.gain == 8.0
