"""LoRA through peft: which weights train, per-group ranks, and an exact merged export."""

import pytest
import torch
from peft import LoraConfig, inject_adapter_in_model
from peft.utils.other import get_pattern_key
from torch import nn

from delock.anchor import DriftAnchor
from delock.params import param_table
from delock.lora import (
    LoraGroup,
    LoraSetup,
    apply_lora,
    build_lora_config,
    lora_state_dict,
    lora_targets,
    merge_lora,
    paper_lora_setup,
)

torch.set_num_threads(1)

D = 8
VLM = r"prefix\.blocks\.\d+\.(attn\.(q|k|v|o)|mlp\.(up|down))"
EXPERT = r"expert\.blocks\.\d+\.(attn\.(q|k|v|o)|mlp\.(up|down))"


class Attention(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.q, self.k, self.v, self.o = (nn.Linear(D, D) for _ in range(4))

    def forward(self, x):
        w = torch.softmax(self.q(x) @ self.k(x).transpose(-1, -2) / D**0.5, dim=-1)
        return self.o(w @ self.v(x))


class Block(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(D)
        self.attn = Attention()
        self.mlp = nn.ModuleDict({"up": nn.Linear(D, 2 * D), "down": nn.Linear(2 * D, D)})

    def forward(self, x):
        x = x + self.attn(self.norm(x))
        return x + self.mlp["down"](torch.nn.functional.gelu(self.mlp["up"](x)))


class Stack(nn.Module):
    def __init__(self, n: int = 2) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(Block() for _ in range(n))

    def forward(self, x):
        for b in self.blocks:
            x = b(x)
        return x


class ToyVLA(nn.Module):
    """vision (fully trained under DeLock) → prefix (the "VLM") → expert, each with attention + FFN."""

    def __init__(self) -> None:
        super().__init__()
        self.vision = nn.ModuleDict({"patch": nn.Linear(12, D), "stack": Stack(1)})
        self.prefix = Stack(2)
        self.expert = Stack(2)

    def forward(self, x):
        h = self.vision["stack"](self.vision["patch"](x))
        return self.expert(self.prefix(h))

    def ping(self) -> str:  # a method of the model's own class, which injection must keep
        return "toy"


def toy(seed: int = 0) -> ToyVLA:
    torch.manual_seed(seed)
    return ToyVLA()


def setup(**kw) -> LoraSetup:
    kw.setdefault("trainable", ("vision.*",))
    return LoraSetup(groups={"vlm": LoraGroup(VLM, 4, 8.0), "action_expert": LoraGroup(EXPERT, 2, 6.0)}, **kw)


def lora_layers(model):
    return {n: m for n, m in model.named_modules() if hasattr(m, "lora_A") and isinstance(m.r, dict)}


def randomize_b(model, seed: int = 3) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for n, p in model.named_parameters():
            if ".lora_B." in n:
                p.copy_(0.2 * torch.randn(p.shape, generator=g))


def test_only_lora_and_trainable_patterns_require_grad():
    model = apply_lora(toy(), setup())
    assert isinstance(model, ToyVLA) and model.ping() == "toy"
    for name, p in model.named_parameters():
        expected = ".lora_" in name or name.startswith("vision.")
        assert p.requires_grad == expected, name
    names = [n for n, _ in model.named_parameters()]
    assert "prefix.blocks.0.attn.q.base_layer.weight" in names
    assert "prefix.blocks.0.attn.q.lora_A.default.weight" in names
    assert "prefix.blocks.0.norm.weight" in names  # not a target: unchanged name, frozen
    assert not any("vision" in n and "lora" in n for n in names)


def test_ranks_and_scaling_per_group():
    model = apply_lora(toy(), setup())
    layers = lora_layers(model)
    targets = lora_targets(toy(), setup())
    assert set(layers) == set(targets["vlm"]) | set(targets["action_expert"])
    assert len(targets["vlm"]) == len(targets["action_expert"]) == 2 * 6
    for group, rank, alpha in [("vlm", 4, 8.0), ("action_expert", 2, 6.0)]:
        for name in targets[group]:
            layer = layers[name]
            assert layer.r["default"] == rank, name
            assert layer.scaling["default"] == pytest.approx(alpha / rank), name
            assert layer.lora_A["default"].weight.shape[0] == rank
            assert layer.lora_B["default"].weight.shape[1] == rank


def test_config_keys_resolve_to_their_own_group():
    # "blocks.0.attn.q" (vlm) is a dotted suffix of "expert.blocks.0.attn.q" (expert). peft resolves
    # rank_pattern keys with re.match(rf"(.*\.)?({key})$", name), so an unanchored key claims both.
    groups = {"vlm": LoraGroup(r"blocks\.\d+\.attn\.q", 4, 4.0), "expert": LoraGroup(r"expert\.blocks\.\d+\.attn\.q", 2, 2.0)}

    class Nested(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.blocks = Stack(1).blocks
            self.expert = Stack(1)

    cfg = build_lora_config(LoraSetup(groups))
    assert isinstance(cfg, LoraConfig)
    assert get_pattern_key(list(cfg.rank_pattern), "expert.blocks.0.attn.q") == next(k for k in cfg.rank_pattern if "expert" in k)
    assert cfg.rank_pattern[get_pattern_key(list(cfg.rank_pattern), "blocks.0.attn.q")] == 4
    model = apply_lora(Nested(), LoraSetup(groups))
    layers = lora_layers(model)
    assert layers["blocks.0.attn.q"].r["default"] == 4
    assert layers["expert.blocks.0.attn.q"].r["default"] == 2
    # The same keys without the anchor give the expert the VLM's rank: what the anchor prevents.
    naive = LoraConfig(target_modules=cfg.target_modules, r=1, lora_alpha=1,
                       rank_pattern={g.pattern: g.rank for g in groups.values()})
    raw = lora_layers(inject_adapter_in_model(naive, Nested()))
    assert raw["expert.blocks.0.attn.q"].r["default"] == 4


def test_merged_weights_equal_w_plus_scaled_ba():
    model = apply_lora(toy(), setup())
    randomize_b(model)
    merged = merge_lora(model)
    plain_keys = list(toy().state_dict())
    assert list(merged) == plain_keys
    for name, layer in lora_layers(model).items():
        a = layer.lora_A["default"].weight
        b = layer.lora_B["default"].weight
        w0 = layer.base_layer.weight
        torch.testing.assert_close(merged[f"{name}.weight"], w0 + layer.scaling["default"] * (b @ a), rtol=0, atol=1e-6)
        assert torch.equal(merged[f"{name}.bias"], layer.base_layer.bias)
        assert not torch.equal(merged[f"{name}.weight"], w0)
    assert torch.equal(merged["vision.patch.weight"], model.vision["patch"].weight)


def test_merged_export_loads_into_fresh_model_and_matches_lora_output():
    model = apply_lora(toy(), setup())
    randomize_b(model)
    x = torch.randn(3, 5, 12)
    fresh = toy(seed=7)
    fresh.load_state_dict(merge_lora(model), strict=True)
    with torch.no_grad():
        ref = model(x)
        torch.testing.assert_close(fresh(x), ref, rtol=1e-5, atol=1e-5 * ref.abs().max().item())
        assert not torch.allclose(toy()(x), model(x), atol=1e-3)  # the adapters do change the output


def test_lora_state_dict_holds_adapters_only_and_round_trips():
    model = apply_lora(toy(), setup())
    randomize_b(model)
    adapters = lora_state_dict(model)
    assert adapters and all(".lora_A." in k or ".lora_B." in k for k in adapters)
    other = apply_lora(toy(), setup())
    missing, unexpected = other.load_state_dict(adapters, strict=False)
    assert not unexpected and not any(".lora_" in k for k in missing)
    for k, v in lora_state_dict(other).items():
        assert torch.equal(v, adapters[k])


def test_paper_preset():
    s = paper_lora_setup(VLM, EXPERT, trainable=("vision.*",))
    assert (s.groups["vlm"].rank, s.groups["vlm"].alpha) == (16, 16.0)
    assert (s.groups["action_expert"].rank, s.groups["action_expert"].alpha) == (32, 32.0)
    model = apply_lora(toy(), s)
    ranks = {n: layer.r["default"] for n, layer in lora_layers(model).items()}
    assert ranks["prefix.blocks.1.mlp.down"] == 16 and ranks["expert.blocks.0.attn.o"] == 32


def test_param_group_table_has_a_lora_column():
    model = apply_lora(toy(), setup())
    anchor = DriftAnchor(model, include="vision.*")
    table, _ = param_table(model, anchor=anchor)
    header = table.splitlines()[0].split()
    assert header[-1] == "lora"
    rows = {line.split()[0]: line.split() for line in table.splitlines()[2:] if line[0] != "-"}
    n_lora_prefix = sum(p.numel() for n, p in model.named_parameters() if n.startswith("prefix.") and ".lora_" in n)
    assert rows["prefix"][-1] == f"{n_lora_prefix:,}" and rows["vision"][-1] == "0"
    assert rows["prefix"][3] == f"{n_lora_prefix:,}"  # trainable = adapters only


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"pattern": VLM, "rank": 0, "alpha": 1.0}, "rank"),
        ({"pattern": VLM, "rank": 2.0, "alpha": 1.0}, "rank"),
        ({"pattern": VLM, "rank": 2, "alpha": 0.0}, "alpha"),
        ({"pattern": VLM, "rank": 2, "alpha": float("nan")}, "alpha"),
        ({"pattern": "(", "rank": 2, "alpha": 1.0}, "regex"),
    ],
)
def test_group_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        LoraGroup(**kwargs)


def test_setup_validation():
    g = LoraGroup(VLM, 2, 2.0)
    with pytest.raises(ValueError, match="at least one group"):
        LoraSetup(groups={})
    with pytest.raises(TypeError, match="one string"):
        LoraSetup(groups={"vlm": g}, trainable="vision.*")
    with pytest.raises(ValueError, match="dropout"):
        LoraSetup(groups={"vlm": g}, dropout=1.0)


def test_target_errors_name_the_modules():
    with pytest.raises(ValueError, match="matches no Linear") as err:
        apply_lora(toy(), LoraSetup(groups={"vlm": LoraGroup(r"language_model\..*", 2, 2.0)}))
    assert "prefix.blocks.0.attn.q" in str(err.value)
    with pytest.raises(ValueError, match="non-Linear"):
        apply_lora(toy(), LoraSetup(groups={"vlm": LoraGroup(r"prefix\.blocks\.\d+\.attn", 2, 2.0)}))
    overlapping = {"a": LoraGroup(VLM, 2, 2.0), "b": LoraGroup(r"prefix\.blocks\.0\.attn\.q", 2, 2.0)}
    with pytest.raises(ValueError, match="both match module 'prefix.blocks.0.attn.q'"):
        apply_lora(toy(), LoraSetup(groups=overlapping))
    with pytest.raises(ValueError, match="matches no parameter"):
        apply_lora(toy(), setup(trainable=("vision_tower.*",)))
    with pytest.raises(ValueError, match="LoRA-adapted"):
        apply_lora(toy(), setup(trainable=("prefix.*",)))
    twice = apply_lora(toy(), setup())
    with pytest.raises(ValueError, match="already has LoRA"):
        apply_lora(twice, setup())


def test_failed_validation_leaves_model_untouched():
    model = toy()
    before = [n for n, _ in model.named_parameters()]
    with pytest.raises(ValueError):
        apply_lora(model, setup(trainable=("nothing.*",)))
    assert [n for n, _ in model.named_parameters()] == before
