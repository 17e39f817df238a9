"""The vision anchor: exact penalty/gradient, the decoupled step, selection and optimizer groups."""

import math

import pytest
import torch
from torch import nn

from delock.anchor import DriftAnchor, optimizer_param_groups
from delock.params import param_table, select_names

torch.set_num_threads(1)


class Block(nn.Module):
    """Attention-like projections plus an FFN, the layout LoRA and the anchor select from."""

    def __init__(self, d: int = 8) -> None:
        super().__init__()
        self.q, self.k, self.v, self.o = (nn.Linear(d, d) for _ in range(4))
        self.up, self.down = nn.Linear(d, 2 * d), nn.Linear(2 * d, d)
        self.norm = nn.LayerNorm(d)


class Toy(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.vision = nn.ModuleDict({"patch": nn.Linear(12, 8), "block": Block()})
        self.prefix = Block()
        self.expert = Block()


@pytest.fixture
def model() -> Toy:
    torch.manual_seed(0)
    return Toy()


def perturb(params, scale: float = 0.1, seed: int = 1) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in params:
            p.add_(scale * torch.randn(p.shape, generator=g).to(p.dtype))


def test_selects_by_glob_and_counts(model):
    anchor = DriftAnchor(model, include=["vision.*"])
    expected = [n for n, _ in model.named_parameters() if n.startswith("vision.")]
    assert list(anchor.names) == expected
    assert anchor.numel == sum(p.numel() for n, p in model.named_parameters() if n.startswith("vision."))


def test_exclude_and_regex(model):
    anchor = DriftAnchor(model, include="vision.*", exclude=["*.bias", "vision.block.norm.*"])
    assert anchor.names and all(not n.endswith(".bias") and ".norm." not in n for n in anchor.names)
    assert "vision.patch.weight" in anchor.names
    rx = DriftAnchor(model, include=r"re:(vision|prefix)\.(patch|q)\.weight")
    assert rx.names == ("vision.patch.weight", "prefix.q.weight")
    # A regex must match the whole name, as a glob does.
    assert select_names(["vision.patch.weight"], ["re:vision"]) == []


def test_no_match_raises_and_lists_names(model):
    with pytest.raises(ValueError, match="no parameter matches") as err:
        DriftAnchor(model, include=["vision_tower.*"])
    assert "vision.patch.weight" in str(err.value)
    with pytest.raises(ValueError, match="no parameter matches"):
        DriftAnchor(model, include="vision.*", exclude="vision.*")
    with pytest.raises(ValueError, match="weight"):
        DriftAnchor(model, include="vision.*", weight=-1.0)
    with pytest.raises(ValueError, match="weight"):
        DriftAnchor(model, include="vision.*", weight=math.nan)


def test_penalty_zero_at_snapshot(model):
    anchor = DriftAnchor(model, include="vision.*", weight=3.0)
    pen = anchor.penalty()
    assert pen.dtype == torch.float32 and pen.item() == 0.0
    pen.backward()
    assert all(torch.count_nonzero(p.grad) == 0 for p in anchor.params)


def test_penalty_value_and_exact_gradient(model):
    weight = 0.3
    anchor = DriftAnchor(model, include="vision.*", weight=weight)
    perturb(anchor.params)
    expected = weight * sum(((p.detach().double() - s.double()) ** 2).sum() for p, s in zip(anchor.params, anchor.snapshots))
    pen = anchor.penalty()
    assert pen.item() == pytest.approx(expected.item(), rel=1e-6)
    pen.backward()
    for p, s in zip(anchor.params, anchor.snapshots):
        assert torch.equal(p.grad, 2 * weight * (p.detach() - s))
    others = [p for n, p in model.named_parameters() if n not in anchor.names]
    assert all(p.grad is None for p in others)


def test_penalty_gradient_adds_to_task_gradient(model):
    anchor = DriftAnchor(model, include="vision.*", weight=2.0)
    perturb(anchor.params)
    x = torch.randn(4, 12)

    def task(m):
        return m.vision["block"].q(m.vision["patch"](x)).square().mean()

    (task(model) + anchor.penalty()).backward()
    got = [p.grad.clone() for p in anchor.params]
    model.zero_grad()
    reference = task(model) + 2.0 * sum((p - s).pow(2).sum() for p, s in zip(anchor.params, anchor.snapshots))
    reference.backward()
    for g, p in zip(got, anchor.params):
        torch.testing.assert_close(g, p.grad, rtol=1e-6, atol=1e-7)


def test_retained_graph_second_backward_is_refused(model):
    anchor = DriftAnchor(model, include="vision.*")
    perturb(anchor.params)
    pen = anchor.penalty()
    pen.backward(retain_graph=True)
    with pytest.raises(RuntimeError, match="backward ran twice"):
        pen.backward()


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_low_precision_params_compare_in_fp32(model, dtype):
    model.vision.to(dtype)
    anchor = DriftAnchor(model, include="vision.*")
    assert all(s.dtype == torch.float32 for s in anchor.snapshots)
    assert anchor.penalty().item() == 0.0
    perturb(anchor.params, scale=0.05)
    expected = sum(((p.detach().float() - s) ** 2).sum() for p, s in zip(anchor.params, anchor.snapshots))
    pen = anchor.penalty()
    assert pen.dtype == torch.float32
    assert pen.item() == pytest.approx(expected.item(), rel=1e-5)
    pen.backward()
    for p, s in zip(anchor.params, anchor.snapshots):
        assert p.grad.dtype == dtype
        torch.testing.assert_close(p.grad, (2 * (p.detach().float() - s)).to(dtype))


def test_snapshot_survives_in_place_updates(model):
    anchor = DriftAnchor(model, include="vision.*")
    before = [s.clone() for s in anchor.snapshots]
    with torch.no_grad():
        model.vision["patch"].weight.data.add_(1.0)
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    model.vision["patch"](torch.randn(2, 12)).sum().backward()
    opt.step()
    for s, b in zip(anchor.snapshots, before):
        assert torch.equal(s, b)
    w = model.vision["patch"].weight
    i = anchor.names.index("vision.patch.weight")
    assert anchor.stats()["total"]["drift_sq"] == pytest.approx(sum(((p - s) ** 2).sum().item() for p, s in zip(anchor.params, before)), rel=1e-6)
    assert (w.detach() - anchor.snapshots[i]).abs().min() > 0.5


def test_decoupled_step_shrinks_drift_exactly(model):
    anchor = DriftAnchor(model, include="vision.*")
    perturb(anchor.params)
    drift_before = [p.detach() - s for p, s in zip(anchor.params, anchor.snapshots)]
    d0 = anchor.stats()["total"]["drift"]
    lr, strength = 0.05, 4.0
    anchor.decoupled_step(lr, strength)
    for p, s, d in zip(anchor.params, anchor.snapshots, drift_before):
        torch.testing.assert_close(p.detach() - s, (1 - lr * strength) * d, rtol=1e-5, atol=1e-7)
    assert anchor.stats()["total"]["drift"] == pytest.approx((1 - lr * strength) * d0, rel=1e-5)
    anchor.decoupled_step(1.0, 1.0)  # lr·strength = 1 lands on θ_pre
    assert anchor.stats()["total"]["drift"] == 0.0
    with pytest.raises(ValueError, match="lr·strength"):
        anchor.decoupled_step(0.5, 3.0)


def test_decoupled_step_bf16(model):
    model.vision.to(torch.bfloat16)
    anchor = DriftAnchor(model, include="vision.*")
    perturb(anchor.params)
    d0 = anchor.stats()["total"]["drift"]
    anchor.decoupled_step(0.1, 5.0)
    assert all(p.dtype == torch.bfloat16 for p in anchor.params)
    assert anchor.stats()["total"]["drift"] == pytest.approx(0.5 * d0, rel=1e-2)


def test_stats_total_relative_and_per_group(model):
    anchor = DriftAnchor(model, include=["vision.*", "expert.q.*"])
    perturb(anchor.params)
    st = anchor.stats()
    diff = {n: p.detach() - s for n, p, s in zip(anchor.names, anchor.params, anchor.snapshots)}
    ref = {n: s for n, s in zip(anchor.names, anchor.snapshots)}
    assert set(st["groups"]) == {"vision", "expert"}
    for entry, prefix in [(st["total"], ""), (st["groups"]["vision"], "vision."), (st["groups"]["expert"], "expert.")]:
        d2 = sum(d.double().square().sum().item() for n, d in diff.items() if n.startswith(prefix))
        r2 = sum(r.double().square().sum().item() for n, r in ref.items() if n.startswith(prefix))
        assert entry["drift_sq"] == pytest.approx(d2, rel=1e-5)
        assert entry["drift"] == pytest.approx(math.sqrt(d2), rel=1e-5)
        assert entry["relative"] == pytest.approx(math.sqrt(d2 / r2), rel=1e-5)


def test_state_dict_round_trip(model):
    anchor = DriftAnchor(model, include="vision.*")
    saved = {k: v.clone() for k, v in anchor.state_dict().items()}
    perturb(anchor.params)
    resumed = DriftAnchor(model, include="vision.*")  # built from drifted weights, as after a resume
    assert resumed.stats()["total"]["drift"] == 0.0
    resumed.load_state_dict(saved)
    assert resumed.stats()["total"]["drift"] == pytest.approx(anchor.stats()["total"]["drift"], rel=1e-6)
    with pytest.raises(ValueError, match="missing"):
        resumed.load_state_dict({})


def test_optimizer_groups_zero_decay_on_anchored(model):
    for p in model.prefix.parameters():
        p.requires_grad_(False)
    anchor = DriftAnchor(model, include="vision.*")
    groups = optimizer_param_groups(model, anchor, weight_decay=0.1, lr=1e-3)
    by_name = {g["name"]: g for g in groups}
    assert by_name["anchored"]["weight_decay"] == 0.0
    assert {id(p) for p in by_name["anchored"]["params"]} == {id(p) for p in anchor.params}
    assert by_name["decay"]["weight_decay"] == 0.1 and all(p.dim() >= 2 for p in by_name["decay"]["params"])
    assert by_name["no_decay"]["weight_decay"] == 0.0
    assert all(g["lr"] == 1e-3 for g in groups)
    grouped = [p for g in groups for p in g["params"]]
    trainable = [p for p in model.parameters() if p.requires_grad]
    assert len(grouped) == len(trainable) and {id(p) for p in grouped} == {id(p) for p in trainable}
    # The groups drive a real AdamW: anchored weights are not decayed toward 0.
    opt = torch.optim.AdamW(groups)
    before = model.vision["patch"].weight.detach().clone()
    opt.step()  # no gradients: only decay could move a parameter
    assert torch.equal(model.vision["patch"].weight, before)


def test_optimizer_groups_without_anchor_and_all_frozen(model):
    groups = optimizer_param_groups(model, weight_decay=0.0, no_decay_1d=False)
    assert [g["name"] for g in groups] == ["decay"] and "lr" not in groups[0]
    model.requires_grad_(False)
    with pytest.raises(ValueError, match="no trainable"):
        optimizer_param_groups(model)


def test_param_group_table(model):
    for p in model.prefix.parameters():
        p.requires_grad_(False)
    anchor = DriftAnchor(model, include="vision.*")
    table, counts = param_table(model, anchor=anchor)  # no groups: a row per top-level name
    lines = {line.split()[0]: line.split() for line in table.splitlines() if line and line[0] != "-"}
    assert lines["part"] == ["part", "tensors", "params", "trainable", "frozen", "anchored", "lora"]
    n_prefix = sum(p.numel() for p in model.prefix.parameters())
    n_vision = sum(p.numel() for p in model.vision.parameters())
    assert lines["prefix"][1:] == [str(len(list(model.prefix.parameters()))), f"{n_prefix:,}", "0", f"{n_prefix:,}", "0",
                                   "0"]
    assert counts["vision"]["anchored"] == n_vision
    assert lines["vision"][5] == f"{n_vision:,}"
    assert lines["total"][2] == f"{sum(p.numel() for p in model.parameters()):,}"


def test_fp64_params_keep_an_fp64_snapshot(model):
    model.vision.double()
    anchor = DriftAnchor(model, include="vision.*", weight=0.5)
    assert all(s.dtype == torch.float64 for s in anchor.snapshots)
    perturb(anchor.params)
    anchor.penalty().backward()
    for p, s in zip(anchor.params, anchor.snapshots):
        assert p.grad.dtype == torch.float64 and torch.equal(p.grad, 2 * 0.5 * (p.detach() - s))
    anchor.decoupled_step(0.5, 1.0)
    assert all(p.dtype == torch.float64 for p in anchor.params)



@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a second device (CUDA)")
def test_the_reference_follows_a_model_moved_after_the_anchor_was_built(model):
    # accelerate moves each rank's model to its own device after the anchor exists (LeRobot's
    # plugin snapshots at get_optim_params, before accelerator.prepare); θ_pre must follow it.
    anchor = DriftAnchor(model, include="vision.*")
    perturb(anchor.params)
    expected = anchor.penalty().item()
    model.cuda()  # the parameters stay the same objects, their data moves
    penalty = anchor.penalty()  # before: θ − θ_pre across two devices
    assert penalty.device.type == "cuda" and all(s.device.type == "cuda" for s in anchor.snapshots)
    assert penalty.item() == pytest.approx(expected, rel=1e-5)
