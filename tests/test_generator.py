"""The LSTM generator: every sampled tree obeys the constraints, and log-probabilities
recomputed under the stored masks match the sampling distribution."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from iil_studio.discovery.generator import GeneratorBank
from iil_studio.discovery.library import TokenLibrary
from iil_studio.discovery.policy_gradient import PolicyGradient
from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.operators import INVERSE_PAIRS, OPERATORS
from iil_studio.symbolic.tree import Const, Op, Ref, Tree, Var


def _const_only_subtree(tree: Tree) -> bool:
    """An operator whose subtree has constants and no input or reference (or a constant tree)."""
    if isinstance(tree.tokens[0], Const):
        return True
    for i, tok in enumerate(tree.tokens):
        sub = tree.tokens[i : tree.subtree_end(i)]
        if isinstance(tok, Op) and all(isinstance(t, (Op, Const)) for t in sub):
            return True
    return False


@pytest.mark.parametrize("kind", ["flat", "hi", "lo"])
def test_samples_obey_constraints(kind):
    torch.manual_seed(0)
    if kind == "flat":
        lib, k = TokenLibrary.build(6, max_length=20, min_length=3), 1
    elif kind == "hi":
        lib, k = TokenLibrary.build(6, constants=(), n_refs=3, max_length=40), 1
    else:
        lib, k = TokenLibrary.build(6, max_length=15, logic=False), 4
    bank = GeneratorBank(lib, k)
    batch = bank.sample(300, np.random.default_rng(1))
    trees = [t for row in batch.trees(lib) for t in row]
    assert len(trees) == 300 * k
    for t in trees:
        assert lib.min_length <= len(t) <= lib.max_length
        assert not _const_only_subtree(t), t.prefix()
        for i, tok in enumerate(t.tokens):
            p = t.parent(i)
            if p >= 0 and isinstance(tok, Op):
                assert (t.tokens[p].name, tok.name) not in INVERSE_PAIRS, t.prefix()
        if kind == "lo":
            assert not any(isinstance(tok, Op) and OPERATORS[tok.name].is_logic for tok in t.tokens)
            assert not t.refs()
        if kind == "hi":
            assert not any(isinstance(tok, Const) for tok in t.tokens)
    if kind == "hi":
        assert any(t.refs() for t in trees)
    assert len({t.prefix() for t in trees}) > 100


def test_log_prob_recomputed_under_stored_masks():
    lib = TokenLibrary.build(4, max_length=12)
    bank = GeneratorBank(lib, 2)
    with torch.no_grad():
        for p in bank.parameters():
            p.normal_(0, 0.5)  # a non-uniform generator, so the check means something
    batch = bank.sample(50, np.random.default_rng(0))
    logp, entropy = bank.log_prob(batch)
    assert torch.isfinite(logp).all() and (logp <= 0).all() and (entropy >= 0).all()
    again = bank.teacher_batch(batch.trees(lib))
    np.testing.assert_array_equal(again.masks, batch.masks)
    torch.testing.assert_close(bank.log_prob(again)[0], logp)


def test_empirical_frequencies_match_probabilities():
    # With few possible trees, sampling frequencies must match exp(log_prob).
    lib = TokenLibrary((Op("neg"), Var(0), Var(1)), max_length=2)
    bank = GeneratorBank(lib, 1)
    with torch.no_grad():
        bank.b_out.copy_(torch.tensor([[[1.0, 0.0, -1.0]]]) * 5)
    batch = bank.sample(20000, np.random.default_rng(0))
    trees = [t.prefix() for t in batch.trees(lib)[0]]
    logp = bank.log_prob(batch)[0].detach()
    for key in set(trees):
        i = trees.index(key)
        assert abs(trees.count(key) / len(trees) - float(logp[0, i].exp())) < 0.02


def test_risk_seeking_update_raises_probability_of_the_best():
    lib = TokenLibrary.build(3, max_length=8)
    bank = GeneratorBank(lib, 1)
    pg = PolicyGradient(bank, "risk_seeking", lr=1e-2)
    target = Tree.from_prefix("sin s1")
    fixed = bank.teacher_batch([[target]])
    before = float(bank.log_prob(fixed)[0].detach())
    rng = np.random.default_rng(0)
    for _ in range(30):
        batch = bank.sample(64, rng)
        r = np.array([[1.0 if t == target else 0.1 * ("s1" in t.prefix()) for t in batch.trees(lib)[0]]])
        pg.step(batch, r)
    assert float(bank.log_prob(fixed)[0].detach()) > before + 1.0


def test_teacher_batch_rejects_foreign_tokens():
    lib = TokenLibrary.build(2, max_length=8)
    bank = GeneratorBank(lib, 1)
    with pytest.raises(RewardError, match="not in this generator's library"):
        bank.teacher_batch([[Tree((Op("sin"), Ref(1)))]])


def test_risk_seeking_elite_holds_distinct_trees_only():
    lib = TokenLibrary.build(2, ("add", "mul"), (1.0,), 0, 8, 1)
    bank = GeneratorBank(lib, 2)
    pg = PolicyGradient(bank, "risk_seeking", epsilon=0.05)
    # Generator 0 collapsed: tree A (R 0.9) 59 times and tree B (R 0.1) once, two distinct
    # trees where keep = ceil(0.05 * 60) = 3. Generator 1's 60 trees are all distinct.
    r = np.array([[0.9] * 59 + [0.1], [i / 60 for i in range(60)]])
    first = np.zeros((2, 60), dtype=bool)
    first[0, [0, 59]] = True
    first[1] = True
    rows, base = pg.select(r, first)
    assert rows.tolist() == [[0, 59, -1], [59, 58, 57]]
    assert base.tolist() == [0.1, 57 / 60]  # the best tree A gets +0.8, not 0
    batch = bank.sample(60, np.random.default_rng(0))
    replay = bank.teacher_batch([[Tree.from_prefix("s0")], [Tree.from_prefix("s1")]])
    # The update trains on the two elites (5 trees) and the replay, the padding left out.
    logp, entropy = bank.log_prob(batch.select(np.where(rows >= 0, rows, 0)))
    replay_logp, replay_entropy = bank.log_prob(replay)
    adv = np.take_along_axis(r, np.where(rows >= 0, rows, 0), axis=1) - base[:, None]
    real = torch.from_numpy(rows >= 0)
    total = (torch.from_numpy(adv.astype(np.float32)) * logp)[real].sum() + (torch.tensor([[0.4], [-0.45]]) * replay_logp).sum()
    expected = -total / 7 - 3e-4 * torch.cat([entropy[real], replay_entropy.reshape(-1)]).mean()
    stats = pg.step(batch, r, first, replay, np.array([[0.5], [0.5]]))
    assert stats.baseline == [0.1, 57 / 60]
    assert stats.loss == pytest.approx(float(expected.detach()), rel=1e-5)
