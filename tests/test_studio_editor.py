"""The Studio's editor without a browser: locks that follow their constant, the checks that
name values the evaluator would clip, and the per-page edit state driven from Python.

The browser test of two pages editing at once is in ``test_studio.py``.
"""

from __future__ import annotations

import socket

import numpy as np
import pytest

from iil_studio.studio.editor import EditState, changed_at, check_values, held_locks, refusal
from iil_studio.symbolic import edits
from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.text import parse
from iil_studio.symbolic.tree import HierarchicalReward, Tree
from iil_studio.tasks import task_inputs

PENDULUM = "InvertedPendulum-v5"
INPUTS = task_inputs(PENDULUM)
T = Tree.from_prefix
#: x1 = 10 * pole_angle, x2 = 0.5 + cart_position (the audit's lo:3 root.0.0 is a 10 too).
HIER = HierarchicalReward(T("add x1 x2"), (T("mul 10.0 s1"), T("add 0.5 s0")), n_inputs=INPUTS.size)


def _locked(reward, *keys: str) -> EditState:
    state = EditState()
    for key in keys:
        state.set_lock(key, reward, True)
    assert sorted(state.locks) == sorted(keys)
    return state


# -- locks follow the constant, not its path ------------------------------------------------------


def test_a_replaced_subtree_does_not_inherit_the_lock_of_its_path():
    state = _locked(HIER, "lo:1/root.0", "lo:2/root.0")
    # The audit's case: another constant now stands at the locked path.
    result = edits.replace_subtree(HIER, "lo:1", "root", "0.777 * pole_angle", inputs=INPUTS)
    assert edits.get_tree(result.reward, "lo:1").subtree((0,)) == T("0.777")
    assert state.take(HIER, result) == ["lo:1/root.0"]
    assert state.sent_locks() == ("lo:2/root.0",)  # the lock elsewhere stays


def test_an_edit_drops_the_locks_at_and_under_its_node_even_with_the_same_value():
    state = _locked(HIER, "lo:1/root.0", "lo:2/root.0")
    result = edits.replace_subtree(HIER, "lo:1", "root", "10 * cart_velocity", inputs=INPUTS)
    assert state.take(HIER, result) == ["lo:1/root.0"]
    # A locked constant given a new value stays locked at it; one replaced by a subtree does not.
    state = _locked(HIER, "lo:2/root.0")
    assert state.take(HIER, edits.set_constant(HIER, "lo:2", "root.0", 0.75)) == []
    assert state.locks == {"lo:2/root.0": 0.75} and state.sent_locks() == ("lo:2/root.0",)
    assert state.take(state.pending, edits.replace_subtree(state.pending, "lo:2", "root.0", "0.75",
                                                           inputs=INPUTS)) == ["lo:2/root.0"]
    assert state.sent_locks() == ()


def test_prune_drops_the_locks_of_the_branch_moved_up():
    flat = T("add mul 0.5 s0 mul 0.5 s1")
    state = _locked(flat, "tree/root.1.0")
    result = edits.prune(flat, "tree", "root.0")  # root becomes mul 0.5 s1: the lock's path is gone
    assert changed_at(flat, result.reward) == ()
    assert state.take(flat, result) == ["tree/root.1.0"] and state.locks == {}


def test_changed_at_is_the_smallest_differing_subtree():
    assert changed_at(T("add s0 mul 2.0 s1"), T("add s0 mul 3.0 s1")) == (1, 0)
    assert changed_at(T("add s0 s1"), T("sub s0 s1")) == ()
    assert changed_at(T("add s0 s1"), T("add s0 s1")) is None


def test_a_new_version_keeps_a_lock_only_where_the_same_constant_stands():
    state = _locked(HIER, "lo:1/root.0", "lo:2/root.0")
    refit = HierarchicalReward(T("add x1 x2"), (T("mul 10.0 s2"), T("add 0.25 s0")), n_inputs=INPUTS.size)
    ours, discarded, dropped = state.new_version(refit)
    assert (ours, discarded, dropped) == (False, False, ["lo:2/root.0"])
    assert state.locks == {"lo:1/root.0": 10.0}
    gone = HierarchicalReward(T("add x1 x2"), (T("mul s1 10.0"), T("s0")), n_inputs=INPUTS.size)
    assert state.new_version(gone)[2] == ["lo:1/root.0"] and state.locks == {}


def test_a_new_version_discards_the_pending_edit_unless_it_is_the_pages_own():
    state = EditState()
    state.take(HIER, edits.set_constant(HIER, "lo:2", "root.0", 0.75))
    assert state.new_version(HIER)[:2] == (False, True) and state.pending is None and state.records == []
    state.take(HIER, edits.set_constant(HIER, "lo:2", "root.0", 0.75))
    state.applied = state.pending
    assert state.new_version(state.pending)[:2] == (True, False) and state.applied is None


def test_held_locks_drops_a_path_that_holds_no_constant():
    kept, dropped = held_locks({"tree/root.0": 0.5, "tree/root.9": 1.0, "nonsense": 2.0}, T("add s0 0.5"))
    assert kept == {} and dropped == ["nonsense", "tree/root.0", "tree/root.9"]


# -- values the evaluator would clip -------------------------------------------------------------


def test_a_constant_part_that_overflows_float64_is_named_and_refused():
    check = check_values(parse("1e300 * 1e300 * pole_angle", INPUTS), None, INPUTS)
    assert len(check.overflows) == 1 and "`1e+300 * 1e+300` (tree root.0)" in check.overflows[0]
    assert "overflows float64" in check.overflows[0]
    assert refusal(check).startswith("Apply is refused: `1e+300 * 1e+300`")
    # exp's cap at e**80 hides the overflow from the values: only the innermost part is named.
    check = check_values(parse("exp(exp(exp(1e300)))", INPUTS), None, INPUTS)
    assert len(check.overflows) == 1 and check.overflows[0].startswith("`exp(1e+300)` (tree root.0.0)")
    lo = HierarchicalReward(T("add x1 x2"), (T("mul 10.0 s1"), T("mul mul 1e200 1e200 s0")), n_inputs=INPUTS.size)
    assert "(lo:2 root.0)" in check_values(lo, None, INPUTS).overflows[0]


def test_values_clipped_on_the_dataset_and_float32_constants_are_warned_about():
    X = np.zeros((50, INPUTS.size))
    X[:10, INPUTS.index("pole_angle")] = 5.0  # 1e308 * 5 overflows on these 10 transitions
    check = check_values(parse("1e308 * pole_angle", INPUTS), X, INPUTS)
    assert check.overflows == ()
    text = " | ".join(check.warnings)
    assert "beyond float32's range" in text and "1e+308" in text
    assert "is not finite (an overflow or NaN) on 10 of 50 transitions" in text
    assert "caps at e**80" in check_values(parse("exp(100) + pole_angle", INPUTS), X, INPUTS).warnings[0]


def test_an_ordinary_tree_passes_clean():
    X = np.random.default_rng(0).normal(size=(200, INPUTS.size))
    for reward in (HIER, parse("exp(3 * pole_angle) / cart_position", INPUTS)):
        check = check_values(reward, X, INPUTS)
        assert check.overflows == () and check.warnings == () and refusal(check) == ""


# -- the Studio driven from Python ------------------------------------------------------------------


@pytest.fixture()
def studio(tmp_path):
    from iil_studio.studio.app import Studio
    from iil_studio.training.loop import TrainConfig
    from iil_studio.training.session import Session

    session = Session.create("edit", TrainConfig(env=PENDULUM, method="iil-re").to_dict(), tmp_path)
    session.save_reward_version(1, HIER, INPUTS, "discovery", step=0, locked=["lo:1/root.0"])
    rng = np.random.default_rng(0)
    session.save_cost_dataset(rng.normal(size=(64, INPUTS.size)), rng.normal(size=64), 1)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    app = Studio(session, None, port=port)
    yield app
    app.close()


def test_studio_refuses_to_apply_an_overflowing_tree_and_stores_nothing(studio):
    assert studio.versions[-1].locked == ("lo:1/root.0",)
    edit = studio.edit_state()
    edit.pending = parse("1e300 * 1e300 * pole_angle", INPUTS)
    with pytest.raises(RewardError, match=r"Apply is refused: `1e\+300 \* 1e\+300` \(tree root\.0\)"):
        studio.apply()
    edit.pending = parse("0.5 * pole_angle", INPUTS)
    assert studio.apply() is False  # no training process: said under the training controls
    assert "training is not running" in studio.h_alert.content
    assert [v.version for v in studio.session.reward_versions()] == [1]
    with pytest.raises(RewardError, match="no open page has client id 12345"):
        studio.edit_state(12345)


def test_studio_new_version_drops_the_python_edit_and_its_stale_locks(studio):
    from iil_studio.training.loop import NewRewardVersion

    edit = studio.edit_state()
    edit.set_lock("lo:2/root.0", HIER, True)
    edit.take(HIER, edits.set_constant(HIER, "lo:1", "root.0", 2.0))
    refit = HierarchicalReward(T("add x1 x2"), (T("mul 10.0 s1"), T("add 0.25 s0")), n_inputs=INPUTS.size)
    studio.handle(NewRewardVersion(2, 10, refit, "", "refit", 1, "", {}, metadata={"locked": ["lo:1/root.0"]}))
    assert studio.version == 2 and studio.versions[-1].locked == ("lo:1/root.0",)
    assert edit.pending is None and edit.locks == {}
    studio.discard()  # nothing pending: a no-op, not an error
