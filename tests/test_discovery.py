"""discover(): finds planted trees, is reproducible, stops, resumes and warm-starts."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from iil_studio.discovery import CostDataset, DiscoveryConfig, discover
from iil_studio.discovery.estimator import SymbolicRewardRegressor
from iil_studio.discovery.hall_of_fame import HallOfFame
from iil_studio.discovery.search import Discovery, DiscoveryError, decompose
from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.evaluate import evaluate_naive
from iil_studio.symbolic.text import parse
from iil_studio.symbolic.tree import HierarchicalReward, InputSpace, Tree, as_tree

OPS = ("add", "sub", "mul", "sin", "n2", "greater_than", "if_then_else", "abs")


def planted(expr: str, n: int = 3000, q: int = 4, seed: int = 0) -> CostDataset:
    X = np.random.default_rng(seed).normal(size=(n, q))
    names = InputSpace(("height", "speed", "angle", "torque")[:q])
    return CostDataset(X, evaluate_naive(parse(expr, names), X), names)


def small(mode: str, **kw) -> DiscoveryConfig:
    base = dict(mode=mode, operators=OPS, batch_size=128, budget_seconds=30, max_length=12, lo_max_length=8,
                n_lo=2, max_samples=2000)
    base.update(kw)
    return DiscoveryConfig(**base)


@pytest.mark.parametrize("mode", ["flat", "hierarchical"])
def test_recovers_a_planted_tree(mode):
    ds = planted("speed * height")
    res = discover(ds, small(mode, max_iterations=150))
    assert res.metrics["holdout"].r > 0.999, res.best
    assert res.stopped == "found"
    assert res.history and res.history[-1]["best_r"] == pytest.approx(res.metrics["train"].r, abs=1e-3)


def test_seeded_runs_are_reproducible():
    ds = planted("sin(speed) + height")
    a = discover(ds, small("flat", max_iterations=5, seed=3))
    b = discover(ds, small("flat", max_iterations=5, seed=3))
    assert [h["best_r"] for h in a.history] == [h["best_r"] for h in b.history]
    assert as_tree(a.best) == as_tree(b.best)


def test_search_leaves_torchs_global_random_stream_alone(tmp_path):
    # The agent samples its actions from torch's global stream: a refit must not reset it.
    ds = planted("sin(speed) + height")
    torch.manual_seed(123)
    expected = torch.rand(4)
    torch.manual_seed(123)
    res = discover(ds, small("hierarchical", max_iterations=2, seed=3))
    res.discovery.save_state(tmp_path / "s.pt")
    Discovery.load_state(tmp_path / "s.pt", ds)
    assert torch.equal(torch.rand(4), expected)
    # and the search's own stream still makes seeded searches start alike
    torch.manual_seed(7)
    again = discover(ds, small("hierarchical", max_iterations=2, seed=3))
    assert [h["best_r"] for h in again.history] == [h["best_r"] for h in res.history]
    assert all(torch.equal(a, b) for a, b in zip(res.discovery.lo.bank.state_dict().values(),
                                                  again.discovery.lo.bank.state_dict().values()))


def test_callback_stops_and_state_resumes(tmp_path):
    ds = planted("sin(speed) + n2(angle)")
    seen = []

    def cb(p):
        seen.append(p.iteration)
        return p.iteration < 3

    res = discover(ds, small("hierarchical", stop_r=2.0), cb)
    assert res.stopped == "callback" and res.iterations == 3 and seen == [1, 2, 3]
    res.discovery.save_state(tmp_path / "s.pt")
    more = discover(ds, small("hierarchical", max_iterations=2, stop_r=2.0), resume=tmp_path / "s.pt")
    assert more.iterations == 5
    assert more.history[:3] == res.history
    assert more.discovery.best_r >= res.discovery.best_r


def test_resume_is_equivalent_to_running_on(tmp_path):
    ds = planted("sin(speed) + n2(angle)")
    straight = discover(ds, small("flat", max_iterations=6, seed=1, stop_r=2.0))
    first = discover(ds, small("flat", max_iterations=3, seed=1, stop_r=2.0))
    first.discovery.save_state(tmp_path / "s.pt")
    resumed = discover(ds, small("flat", max_iterations=3, stop_r=2.0), resume=tmp_path / "s.pt")
    assert [h["best_r"] for h in resumed.history] == [h["best_r"] for h in straight.history]


def test_bad_state_file(tmp_path):
    ds = planted("speed")
    (tmp_path / "bad.pt").write_bytes(b"garbage")
    with pytest.raises(DiscoveryError, match="not a readable discovery state"):
        Discovery.load_state(tmp_path / "bad.pt", ds)


def test_resume_a_warm_start_with_more_lo_trees_than_n_lo(tmp_path):
    ds = planted("speed * height + angle", n=500)
    cfg = small("hierarchical", n_lo=2, operators=("add", "mul", "sub"), warm_start_steps=5, neighbourhood=0,
                mutations=0, max_samples=500)
    warm = HierarchicalReward(Tree.from_prefix("add x1 add x2 x3"), (
        Tree.from_prefix("mul s0 s1"), Tree.from_prefix("add s2 s2"), Tree.from_prefix("sub s0 s1")))
    search = Discovery(ds, cfg, warm_start=warm)
    search.run(max_iterations=1)
    assert search.lo.bank.k == 3
    search.save_state(tmp_path / "s.pt")
    resumed = Discovery.load_state(tmp_path / "s.pt", ds, same_data=True)
    assert resumed.lo.bank.k == 3 and resumed.best_r == search.best_r
    assert all(torch.equal(a, b) for a, b in zip(search.lo.bank.state_dict().values(),
                                                  resumed.lo.bank.state_dict().values()))
    assert resumed.run(max_iterations=1) == "iterations"
    # A state written before the count was saved still loads.
    state = torch.load(tmp_path / "s.pt", weights_only=True)
    del state["levels"]["lo"]["generators"]
    torch.save(state, tmp_path / "old.pt")
    assert Discovery.load_state(tmp_path / "old.pt", ds).lo.bank.k == 3
    state["levels"]["lo"]["generators"] = 2
    torch.save(state, tmp_path / "bad.pt")
    with pytest.raises(DiscoveryError, match="records 2 generators but holds the replay memory of 3"):
        Discovery.load_state(tmp_path / "bad.pt", ds)
    state["levels"]["lo"]["memory"] = state["levels"]["lo"]["memory"][:2]
    torch.save(state, tmp_path / "bad.pt")
    with pytest.raises(DiscoveryError, match="saved generator weights do not fit 2 generators"):
        Discovery.load_state(tmp_path / "bad.pt", ds)


def test_warm_start_from_a_persons_tree():
    ds = planted("if_then_else(speed, 0.5, greater_than(height, 1.0))")
    person = parse("if_then_else(speed, 0.5, greater_than(height, 1.2))", ds.inputs)
    search = Discovery(ds, small("flat", warm_start_steps=50), warm_start=person)
    assert as_tree(search.best) == person
    # The generator was fitted to produce the person's tree: it now has real probability.
    batch = search.flat.bank.teacher_batch([[person]])
    assert float(search.flat.bank.log_prob(batch)[0].detach()) > -15
    res = discover(ds, small("flat", max_iterations=40), warm_start=person)
    assert res.discovery.best_r >= search.best_r


def test_decompose_flat_into_hierarchical():
    t = Tree.from_prefix("if_then_else add s0 mul 0.5 s1 0.5 greater_than s2 1.0")
    h = decompose(t, 3, 15)
    assert isinstance(h, HierarchicalReward)
    assert h.flatten() == t
    assert h.lo[0] == Tree.from_prefix("add s0 mul 0.5 s1")


@pytest.mark.parametrize("mode", ["flat", "hierarchical"])
def test_trees_read_only_the_first_n_inputs(mode, tmp_path):
    # The cost hangs on the last input (an action, say), which the restricted trees may not read.
    ds = planted("sin(speed) + 2 * torque")

    def leaves(search: Discovery) -> set[int]:
        trees = [as_tree(e.reward) for e in search.hof.entries()] + [as_tree(search.best)]
        return set().union(*(t.variables() for t in trees))

    free = discover(ds, small(mode, max_iterations=5, seed=1))
    assert 3 in leaves(free.discovery)  # the control: left free, the search reads it
    res = discover(ds, small(mode, max_iterations=5, seed=1, n_inputs=3))
    assert leaves(res.discovery) and max(leaves(res.discovery)) < 3
    res.discovery.save_state(tmp_path / "s.pt")
    more = discover(ds, small(mode, max_iterations=3, seed=1, n_inputs=3), resume=tmp_path / "s.pt")
    assert max(leaves(more.discovery)) < 3
    # A person's tree may read the other inputs: it joins the libraries as a warm start.
    person = parse("sin(speed) + 2 * torque", ds.inputs)
    warm = Discovery(ds, small(mode, n_inputs=3, warm_start_steps=20), warm_start=person)
    assert as_tree(warm.best) == person and warm.best_r > 0.99


def test_bad_config():
    with pytest.raises(DiscoveryError, match="unknown operator"):
        DiscoveryConfig(operators=("add", "frobnicate"))
    with pytest.raises(DiscoveryError, match="mode"):
        DiscoveryConfig(mode="deep")
    with pytest.raises(DiscoveryError, match="n_inputs must be a positive integer or None, got 0"):
        DiscoveryConfig(n_inputs=0)
    with pytest.raises(DiscoveryError, match="n_inputs is 9, but the data has 4 inputs"):
        Discovery(planted("speed"), small("flat", n_inputs=9))
    for name, value in (("temperature", 0.0), ("temperature", -1.0), ("temperature", float("inf")),
                        ("tanh_constant", float("nan")), ("tanh_constant", 0.0)):
        with pytest.raises(DiscoveryError, match=f"{name} must be positive and finite, got {value}"):
            DiscoveryConfig(**{name: value})
    for value in (0.0, -1.0, 7.0, float("nan")):
        with pytest.raises(DiscoveryError, match=rf"epsilon \(the risk-seeking quantile\) must lie in \(0, 1\], got {value}"):
            DiscoveryConfig(epsilon=value)
    assert DiscoveryConfig(epsilon=1.0).epsilon == 1.0
    with pytest.raises(DiscoveryError, match="hall_of_fame_size must be at least 1, got 0"):
        DiscoveryConfig(hall_of_fame_size=0)
    with pytest.raises(ValueError, match="at least one reward, got size 0"):
        HallOfFame(0)


def test_constant_refinement_fits_a_smooth_constant():
    from iil_studio.discovery.constants import constants_of, refine

    ds = planted("speed * 0.7 + sin(height)")
    start = parse("speed * 0.5 + sin(height)", ds.inputs)
    fitted = refine(start, ds.X[:1000], ds.cost[:1000])
    assert constants_of(fitted) == pytest.approx([0.7], abs=1e-6)
    h = decompose(parse("speed * 0.5 + n2(height * 0.5)", ds.inputs), 2, 15)
    assert constants_of(h).size == 2 and isinstance(refine(h, ds.X[:500], ds.cost[:500]), HierarchicalReward)


def test_an_unfitted_regressor_says_so():
    model = SymbolicRewardRegressor(mode="flat")
    for use in (lambda: model.predict(np.zeros((3, 2))), lambda: model.reward_, model.latex):
        with pytest.raises(RewardError, match=r"not fitted yet; call fit\(X, y\) first"):
            use()
