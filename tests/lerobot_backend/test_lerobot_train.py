"""Recipes on LeRobot policies (LoRA groups, anchor, param groups) and a two-step post-train
through the CLI on an exported embedded dataset, with its merged export loaded by stock LeRobot."""

import dataclasses
import json
import re

import pytest

pytest.importorskip("lerobot", reason="LeRobot is not installed in this venv (make setup-lerobot; make test-lerobot)")

import torch  # noqa: E402
from torch import nn  # noqa: E402

from delock.anchor import optimizer_param_groups  # noqa: E402
from delock.backends.lerobot.families import get_family  # noqa: E402
from delock.lerobot_posttrain import check_recipe  # noqa: E402
from delock.backends.lerobot.testing import tiny_policy  # noqa: E402
from delock.params import param_table  # noqa: E402
from delock.recipes import get_recipe, prepare  # noqa: E402

VISION = "model.paligemma_with_expert.paligemma.model.vision_tower."


def _expected_lora(model: nn.Module, pattern: str, rank: int) -> int:
    return sum(rank * (m.in_features + m.out_features) for n, m in model.named_modules()
               if isinstance(m, nn.Linear) and re.fullmatch(pattern, n))


@pytest.mark.parametrize("kind", ["pi05", "pi0"])
def test_param_table_counts_match_the_model(kind):
    family = get_family(f"lerobot-{kind}")
    plain = tiny_policy(kind)
    n_plain = sum(p.numel() for p in plain.parameters())
    n_vision = sum(p.numel() for n, p in plain.named_parameters() if n.startswith(VISION))
    lora_vlm = _expected_lora(plain, family.vlm_lora, 16)
    lora_expert = _expected_lora(plain, family.expert_lora, 32)
    # attention + FFN: 7 Linear layers per block in each backbone
    assert sum(bool(re.fullmatch(family.expert_lora, n)) for n, _ in plain.named_modules()) == 7 * 2
    policy, anchor = prepare(get_recipe("delock"), tiny_policy(kind), family.groups)
    table, counts = param_table(policy, family.groups, anchor)
    print(table)
    assert counts["vision_tower"]["params"] == counts["vision_tower"]["trainable"] == n_vision
    assert counts["vision_tower"]["anchored"] == anchor.numel == n_vision
    assert counts["vlm"]["lora"] == lora_vlm and counts["action_expert"]["lora"] == lora_expert
    assert counts["vlm"]["trainable"] == lora_vlm  # base VLM weights frozen
    assert counts["projector"]["trainable"] == 0 and counts["projections"]["frozen"] == 0
    assert sum(c["params"] for c in counts.values()) == n_plain + lora_vlm + lora_expert
    # anchored parameters get weight decay 0; the rest of the trainables decay
    groups = {g["name"]: g for g in optimizer_param_groups(policy, anchor=anchor, weight_decay=0.01)}
    assert {id(p) for p in groups["anchored"]["params"]} == {id(p) for p in anchor.params}
    assert groups["anchored"]["weight_decay"] == 0.0 and groups["decay"]["weight_decay"] == 0.01


def test_recipes_freeze_and_anchor_as_described():
    family = get_family("lerobot-pi05")
    frozen, anchor = prepare(get_recipe("frozen_vis"), tiny_policy(), family.groups)
    counts = param_table(frozen, family.groups)[1]
    assert anchor is None and counts["vision_tower"]["trainable"] == 0 and counts["vlm"]["lora"] > 0
    sft, anchor = prepare(get_recipe("sft"), tiny_policy(), family.groups)
    assert anchor is None and all(p.requires_grad for p in sft.parameters())
    with_proj, anchor = prepare(get_recipe("delock_no_cpg"), tiny_policy(), family.groups, anchor_projector=True)
    assert any(".multi_modal_projector." in n for n in anchor.names)


def test_bad_patterns_and_recipes_are_clear_errors():
    family = get_family("lerobot-pi05")
    with pytest.raises(ValueError, match="vision pattern 'model.nothing.\\*' matches no parameter"):
        prepare(get_recipe("delock"), tiny_policy(), dataclasses.replace(family, vision=("model.nothing.*",)).groups)
    with pytest.raises(ValueError, match="not available on the LeRobot backends: RETAIN picks its α"):
        check_recipe(get_recipe("retain"))
    assert check_recipe(get_recipe("delock")).name == "delock"
    with pytest.raises(ValueError, match="unknown LeRobot backend"):
        get_family("lerobot-act")


def test_exported_dataset_is_a_lerobot_dataset(posttrained):
    from delock.backends.lerobot.data import dataset_tasks, open_dataset

    root, demos = posttrained
    ds = open_dataset(root / "ds", chunk_size=4)
    assert len(ds) == demos.num_frames and ds.meta.total_episodes == demos.num_episodes
    assert json.loads((root / "ds" / "meta" / "info.json").read_text())["codebase_version"] == "v3.0"
    assert dataset_tasks(ds) == sorted(set(demos.prompts))
    item = ds[1]
    torch.testing.assert_close(item["action"][0], torch.from_numpy(demos.actions_absolute[1]))
    torch.testing.assert_close(item["observation.state"], torch.from_numpy(demos.state[1]))
    img = torch.from_numpy(demos.images["wrist"][1]).permute(2, 0, 1).float() / 255
    torch.testing.assert_close(item["observation.images.wrist"], img)


def test_two_step_posttrain_logs_penalty_and_drift(posttrained):
    root, demos = posttrained
    rows = [json.loads(x) for x in (root / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2]
    assert rows[0]["anchor_penalty"] == 0.0 < rows[1]["anchor_penalty"]  # θ_v = θ_pre before the first step
    assert all(r["vision_drift"] > 0 and torch.isfinite(torch.tensor(r["loss"])) for r in rows)
    meta = json.loads((root / "run" / "metadata.json").read_text())
    assert meta["recipe"] == "delock" and meta["negative_prompts"] == [demos.prompts[0]]
    assert "vision_tower" in (root / "run" / "param_groups.txt").read_text()


def test_merged_export_loads_in_stock_lerobot_and_cpg_holds(posttrained):
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy
    from safetensors.torch import load_file

    from delock.backends.lerobot.cpg import negative_tokens, predict_action_chunk
    from delock.backends.lerobot.checkpoints import load_processors
    from delock.backends.lerobot.testing import raw_batch, tiny_lerobot
    from delock.guidance import GuidanceConfig

    root, demos = posttrained
    with tiny_lerobot():
        merged = PI05Policy.from_pretrained(root / "run" / "model").eval()
        base = PI05Policy.from_pretrained(root / "ckpt").eval()
    pre, _ = load_processors(merged, str(root / "run" / "model"), tokenizer=str(root / "ckpt" / "tokenizer"))
    # base + saved adapters (+ fully trained params) == the merged export
    torch.manual_seed(0)
    lora, _ = prepare(get_recipe("delock"), base, get_family("lerobot-pi05").groups)
    missing, unexpected = lora.load_state_dict(load_file(root / "run" / "adapters.safetensors"), strict=False)
    assert not unexpected
    lora.eval()
    raw = raw_batch(2, 5, demos.prompts[0], cameras=tuple(demos.images))
    batch = pre(dict(raw))
    noise = torch.randn(2, merged.config.chunk_size, merged.config.max_action_dim, generator=torch.Generator().manual_seed(1))
    stock = merged.predict_action_chunk(batch, noise=noise)
    torch.testing.assert_close(lora.predict_action_chunk(batch, noise=noise), stock, atol=1e-5, rtol=1e-5)
    # CPG on the post-trained policy: w = 1 is stock, w = 0 is the negative (trained) prompt
    novel = "put mug on right plate"
    pos_batch = pre({**raw, "task": [novel] * 2})  # τ⁺ = a novel prompt
    negs = negative_tokens(pre, raw, [demos.prompts[0]])  # τ⁻ = the trained prompt
    g = lambda w: GuidanceConfig(scale=w, negative_prompts=(demos.prompts[0],))  # noqa: E731
    assert torch.equal(predict_action_chunk(merged, pos_batch, g(1.0), negs, noise=noise),
                       merged.predict_action_chunk(pos_batch, noise=noise))
    torch.testing.assert_close(predict_action_chunk(merged, pos_batch, g(0.0), negs, noise=noise), stock,
                               atol=1e-5, rtol=1e-5)  # the stacked 2B batch may round differently
