"""The reward editor of one open page, and the checks an edit passes before it is applied.

Every browser page (viser client) has its own editor: its own node selection, Constant and
Expression boxes, pending edit and its records, preview, Apply/Discard, locks and name, so
two people editing at once never stack onto, apply or discard each other's edit. The rest
of the page (status, charts, the tree of the version in force, the versions table, the
rollout) is shared; :class:`~iil_studio.studio.app.Studio` owns it.

* :class:`EditState` is what one page is editing, without any widget: the pending edit,
  its records, the locked constants, the page's name. Python callers (tests, benchmarks)
  drive the Studio through one that no page shows (:meth:`Studio.edit_state`).
* :class:`EditorPage` is one page's Edit tab, built in ``client.gui`` inside the shared
  tab (viser nests a client's elements in a server container for that client only).
* :func:`check_values` finds what the evaluator would hide: parts made of constants only
  whose value overflows float64 (Apply refuses them), values that are not finite on the
  cost dataset (the evaluator replaces them by 0), constants beyond float32's range (the
  refit search computes in float32), and ``exp`` capped at ``e**80``.
* :func:`held_locks` keeps a lock only while its path holds the constant that was locked.
"""

from __future__ import annotations

import html
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import plotly.graph_objects as go
import viser

from iil_studio.discovery.training_signal import fit_metrics
from iil_studio.studio.tree_view import NodeEntry, node_list, render_tree_svg
from iil_studio.symbolic import edits
from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.evaluate import evaluate, sanitise_inputs
from iil_studio.symbolic.operators import EXP_MAX, OPERATORS, SANITISE_VALUE
from iil_studio.symbolic.text import to_infix
from iil_studio.symbolic.tree import (
    Const,
    HierarchicalReward,
    InputSpace,
    Path,
    Ref,
    Reward,
    Tree,
    Var,
    format_path,
)

if TYPE_CHECKING:
    from iil_studio.studio.app import Studio
    from iil_studio.training.loop import NewRewardVersion

__all__ = ["EditState", "EditorPage", "ValueCheck", "changed_at", "check_values", "error_html", "held_locks",
           "notice_html", "parse_constant", "plot_figure", "refusal"]

#: The largest float32; the refit search evaluates trees in float32, where beyond it is inf.
FLOAT32_MAX = float(np.finfo(np.float32).max)
#: How many problems of each kind the page lists (a tree can repeat one a hundred times).
_SHOWN = 4


def error_html(message: str, text: str = "", position: int | None = None) -> str:
    """An inline error: the message, and the text with a caret under ``position``."""
    out = f'<div class="iil-error"><b>Error:</b> {html.escape(message)}'
    if text and position is not None and 0 <= position <= len(text):
        caret = " " * position + "^"
        out += (f'<pre data-testid="error-position">{html.escape(text)}\n'
                f"{caret}</pre>")
    return out + "</div>"


def notice_html(message: str, testid: str = "editor-notice") -> str:
    """A notice that is not an error (something changed under the page's edit)."""
    return f'<div data-testid="{testid}" class="iil-notice">{html.escape(message)}</div>'


def parse_constant(text: str) -> float:
    """The number typed in the Constant box; a clear error for anything else."""
    try:
        value = float(str(text).strip())
    except ValueError:
        raise RewardError(f"{str(text)[:40]!r} is not a number (write e.g. 0.5, -2 or 1e-4)") from None
    if not math.isfinite(value):
        raise RewardError(f"a constant must be a finite number, got {str(text)[:40]!r}")
    return value


# -- locks -------------------------------------------------------------------------------------


def _under(key: str, touched: str) -> bool:
    target, _, path = key.partition("/")
    t_target, _, t_path = touched.partition("/")
    return target == t_target and (path == t_path or path.startswith(t_path + "."))


def changed_at(before: Tree, after: Tree) -> Path | None:
    """The path of the smallest subtree outside which ``before`` and ``after`` agree
    (``None``: they are equal). A pruned branch changes its parent, which now holds the
    sibling, so this can be above the node the edit was made at."""
    if before == after:
        return None
    path: Path = ()
    while True:
        tok = before.node(path)
        if tok != after.node(path):
            return path
        differ = [i for i in range(tok.arity) if before.subtree((*path, i)) != after.subtree((*path, i))]
        if len(differ) != 1:
            return path
        path = (*path, differ[0])


def held_locks(locks: dict[str, float], reward: Reward, touched: Sequence[str] = ()
               ) -> tuple[dict[str, float], list[str]]:
    """The locks that still hold on ``reward``, and those that do not.

    A lock is kept on the constant it was made on, not on its path: a path can come to
    hold another constant (a replaced or pruned subtree, a refit's different tree), which
    the person never locked. A lock is dropped where ``reward`` has no constant of the
    locked value at its path, and at or under each of ``touched`` (the ``"target/path"``
    nodes an edit changed), where whatever stands now was made by the edit, not locked.

    :param locks: ``{"target/path": locked value}``.
    :param reward: the reward the locks are to hold on.
    :param touched: the nodes an edit changed (none: a new version).
    :return: (kept locks, dropped keys in sorted order).
    """
    kept: dict[str, float] = {}
    dropped: list[str] = []
    for key, value in sorted(locks.items()):
        if not any(_under(key, t) for t in touched) and edits.constant_at(reward, key) == value:
            kept[key] = value
        else:
            dropped.append(key)
    return kept, dropped


# -- values the evaluator would hide --------------------------------------------------------------


@dataclass(frozen=True)
class ValueCheck:
    """What :func:`check_values` found.

    :param overflows: parts made of constants only whose value overflows float64. Such a
        part has one value, the evaluator's replacement, whatever the inputs: the tree
        can only produce clipped values, so Apply refuses it.
    :param warnings: values the evaluator replaces or caps on the cost dataset, and
        constants the float32 refit search cannot hold.
    """

    overflows: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()


def _listed(items: list[str]) -> tuple[str, ...]:
    unique = list(dict.fromkeys(items))
    if len(unique) > _SHOWN:
        return (*unique[:_SHOWN], f"and {len(unique) - _SHOWN} more like these")
    return tuple(unique)


class _Sweep:
    """One pass over a reward's trees, float64 and unsanitised, noting each node whose raw
    value the evaluator would replace (a non-finite value) or cap (``exp``)."""

    def __init__(self, X: np.ndarray, inputs: InputSpace | None) -> None:
        self.X = X
        self.inputs = inputs
        self.overflows: list[str] = []
        self.warnings: list[str] = []

    def _where(self, tree: Tree, target: str, i: int) -> str:
        text = to_infix(tree.subtree(tree.paths[i]), self.inputs)
        text = text if len(text) <= 60 else text[:57] + "..."
        return f"`{text}` ({target} {format_path(tree.paths[i])})"

    def tree(self, tree: Tree, target: str, refs: list[np.ndarray]) -> np.ndarray:
        """The sanitised values of ``tree`` (as the evaluator computes them), noting problems."""
        n = self.X.shape[0]
        # A reverse pre-order sweep: children are popped before their parent is computed.
        # Each entry: the sanitised values, whether made of constants only, and whether a
        # float64 problem was noted in it (only the innermost is named: its parents follow).
        stack: list[tuple[np.ndarray, bool, bool]] = []
        for i in range(len(tree) - 1, -1, -1):
            tok = tree.tokens[i]
            if isinstance(tok, Const):
                if abs(tok.value) > FLOAT32_MAX:
                    self.warnings.append(f"the constant {tok.value:g} ({target} {format_path(tree.paths[i])}) is "
                                         "beyond float32's range (±3.4e38): the refit search computes in float32 "
                                         "and counts it as 0")
                stack.append((np.full(n, tok.value), True, False))
                continue
            if isinstance(tok, Var):
                stack.append((self.X[:, tok.index], False, False))
                continue
            if isinstance(tok, Ref):
                stack.append((refs[tok.k - 1], False, False))
                continue
            op = OPERATORS[tok.name]
            args = [stack.pop() for _ in range(op.arity)]
            values = [a for a, _, _ in args]
            constant = all(c for _, c, _ in args)
            noted = any(t for _, _, t in args)
            with np.errstate(all="ignore"):
                raw = np.asarray(op.reference(*values), dtype=np.float64)
                # exp's definition caps its argument at EXP_MAX, which hides an overflow.
                uncapped = np.exp(values[0]) if tok.name == "exp" else raw
            bad = ~np.isfinite(raw)
            if not noted and constant:
                noted = self._constant_part(tree, target, i, float(raw[0]), float(uncapped[0]), values)
            elif not noted and bad.any():
                noted = True
                self.warnings.append(f"{self._where(tree, target, i)} is not finite (an overflow or NaN) on "
                                     f"{int(bad.sum())} of {n} transitions of the cost dataset; the evaluator "
                                     f"replaces those values by {SANITISE_VALUE:g}")
            stack.append((np.where(bad, SANITISE_VALUE, raw), constant, noted))
        return stack[0][0]

    def _constant_part(self, tree: Tree, target: str, i: int, value: float, exact: float,
                       values: list[np.ndarray]) -> bool:
        """Note what is wrong with the value of a part made of constants only; whether
        float64 hid something (an overflow, or exp's cap)."""
        if not math.isfinite(value) or not math.isfinite(exact):
            used = value if math.isfinite(value) else SANITISE_VALUE
            self.overflows.append(f"{self._where(tree, target, i)} is made of constants only and overflows "
                                  f"float64 (its value is {exact!r}); the evaluator uses {used:g} instead, "
                                  "whatever the inputs")
        elif value != exact:
            self.warnings.append(f"{self._where(tree, target, i)} is exp of {float(values[0][0]):g}, which exp "
                                 f"caps at e**{EXP_MAX:g} ≈ {value:.3g}")
        else:
            if abs(value) > FLOAT32_MAX and all(abs(float(v[0])) <= FLOAT32_MAX for v in values):
                self.warnings.append(f"{self._where(tree, target, i)} is {value:g}, beyond float32's range "
                                     "(±3.4e38): the refit search computes in float32 and counts it as 0")
            return False
        return True


def check_values(reward: Reward, X: np.ndarray | None = None, inputs: InputSpace | None = None) -> ValueCheck:
    """What the evaluator would silently replace or cap in ``reward``'s values.

    The evaluator replaces every non-finite value by 0 and ``exp`` caps its argument, so
    a tree that overflows still evaluates "fine": this sweep, in float64 without those
    rules, names each node where they act.

    :param reward: the reward to check.
    :param X: the cost dataset's samples (N, q); ``None``: only the parts made of
        constants are checked (they do not depend on the inputs).
    :param inputs: input names for the messages.
    :return: the overflows (Apply refuses them) and the warnings, each naming the part of
        the tree and the problem.
    """
    trees = [(str(t), edits.get_tree(reward, t)) for t in edits.targets(reward)]
    width = max((max(tree.variables(), default=-1) for _, tree in trees), default=-1) + 1
    if X is None:
        X = np.zeros((1, max(width, inputs.size if inputs is not None else 0)))
    sweep = _Sweep(sanitise_inputs(np.asarray(X, dtype=np.float64)), inputs)
    if isinstance(reward, HierarchicalReward):
        # The HI tree reads its LO trees' values, so they are computed first.
        refs = [sweep.tree(tree, name, []) for name, tree in trees[1:]]
        sweep.tree(trees[0][1], trees[0][0], refs)
    else:
        sweep.tree(trees[0][1], trees[0][0], [])
    return ValueCheck(_listed(sweep.overflows), _listed(sweep.warnings))


def refusal(check: ValueCheck) -> str:
    """Why Apply refuses a tree (``""``: it does not)."""
    if not check.overflows:
        return ""
    return ("Apply is refused: " + "; ".join(check.overflows)
            + ". As it is, that part can only give a clipped value: change it (e.g. a smaller constant).")


# -- one page's edit -------------------------------------------------------------------------------


@dataclass
class EditState:
    """What one page is editing.

    :param pending: the edit previewed but not applied (``None``: none).
    :param records: the edit records that made ``pending``, oldest first.
    :param locks: the constants to keep in refits, ``{"target/path": value}``.
    :param author: the page's name, stored with what it applies.
    :param applied: what this page's last Apply sent, until its version arrives (so the
        page does not call its own version news).
    """

    pending: Reward | None = None
    records: list[dict[str, Any]] = field(default_factory=list)
    locks: dict[str, float] = field(default_factory=dict)
    author: str = ""
    applied: Reward | None = None

    def base(self, in_force: Reward | None) -> Reward | None:
        """The reward the next edit is made on: the pending one, else the one in force."""
        return self.pending if self.pending is not None else in_force

    def take(self, before: Reward, result: edits.EditResult) -> list[str]:
        """Make ``result``, an edit of ``before``, the pending edit; returns the locks it
        dropped: those at or under the node it was made at or the subtree it changed. A
        locked constant given a new value stays locked, at that value: the person changed
        the very constant they had locked."""
        target, path = result.record.target, result.record.path
        key = f"{target}/{path}"
        relock = result.record.kind == "set_constant" and key in self.locks
        touched = [key]
        changed = changed_at(edits.get_tree(before, target), edits.get_tree(result.reward, target))
        if changed is not None:
            touched.append(f"{target}/{format_path(changed)}")
        self.pending = result.reward
        self.records.append(result.record.to_dict())
        self.locks, dropped = held_locks(self.locks, result.reward, touched)
        if relock:
            self.set_lock(key, result.reward, True)
            dropped.remove(key)
        return dropped

    def set_lock(self, key: str, reward: Reward, on: bool) -> None:
        """Lock (or unlock) the constant at ``key`` of ``reward`` at its present value."""
        value = edits.constant_at(reward, key)
        if on and value is not None:
            self.locks[key] = value
        else:
            self.locks.pop(key, None)

    def sent_locks(self) -> tuple[str, ...]:
        """The lock keys an Apply of the pending edit sends."""
        if self.pending is None:
            return ()
        return tuple(held_locks(self.locks, self.pending)[0])

    def discard(self) -> None:
        """Drop the pending edit."""
        self.pending, self.records = None, []

    def new_version(self, reward: Reward) -> tuple[bool, bool, list[str]]:
        """A new version is in force: the pending edit, made on the tree before, goes, and
        the locks that no longer hold.

        :return: (whether the version is this page's own Apply, whether a pending edit of
            someone else's version was discarded, the locks dropped).
        """
        ours = self.applied is not None and reward == self.applied
        discarded = self.pending is not None and not ours
        self.applied = None
        self.discard()
        self.locks, dropped = held_locks(self.locks, reward)
        return ours, discarded, dropped


# -- one page's Edit tab ----------------------------------------------------------------------------


def plot_figure(title: str, height: int = 260) -> go.Figure:
    """An empty plotly figure in the page's style."""
    fig = go.Figure()
    fig.update_layout(title=dict(text=title, font=dict(size=13)), height=height, margin=dict(l=40, r=10, t=36, b=30),
                      legend=dict(orientation="h", y=-0.25), template="plotly_white")
    return fig


class EditorPage:
    """The Edit tab of one open page, in that page's ``client.gui``.

    Build it inside the shared Edit tab's ``with`` block (viser then shows these elements
    in that tab, to this client only). Every handler takes the Studio's lock.

    :param studio: the Studio (the version in force, the dataset, the training process).
    :param client: the page.
    """

    def __init__(self, studio: Studio, client: viser.ClientHandle) -> None:
        self.studio = studio
        self.client_id = int(client.client_id)
        reward = studio.reward
        # A new page starts from the locks in force, so that its first Apply does not
        # silently unlock what someone else locked.
        self.state = EditState()
        if reward is not None and studio.versions:
            seeded = {k: v for k in studio.versions[-1].locked if (v := edits.constant_at(reward, k)) is not None}
            self.state.locks = seeded
        self._entries: list[NodeEntry] = []
        gui = client.gui
        self.h_author = gui.add_text("Your name", "", hint="stored with every edit you apply")
        self.h_node = gui.add_dropdown("Node", ["(no tree yet)"])
        self.h_node_info = gui.add_markdown("")
        # A text box, not a number input: viser's rounds to its step and mangles 1e-4.
        self.h_const = gui.add_text("Constant", "0.0", hint="a finite number, e.g. 0.5, -2, 1e-4")
        self.h_set_const = gui.add_button("Set constant")
        self.h_lock = gui.add_checkbox("Lock this constant in refits", False)
        self.h_op = gui.add_dropdown("Operator", ["-"])
        self.h_set_op = gui.add_button("Change operator")
        self.h_expr = gui.add_text("Expression", "", hint="a subtree in infix, e.g. greater_than(torso_height, 1.2)")
        self.h_replace = gui.add_button("Replace subtree")
        self.h_prune = gui.add_button("Prune branch")
        self.h_wrap_op = gui.add_dropdown("Add branch with", [n for n, o in OPERATORS.items() if o.arity == 2],
                                          initial_value="add")
        self.h_wrap_expr = gui.add_text("New branch", "", hint="the other argument, e.g. 0.1 * forward_velocity")
        self.h_wrap = gui.add_button("Add branch")
        self.h_error = gui.add_html("")
        self.h_warning = gui.add_html("")
        self.h_preview = gui.add_html("")
        # The preview's charts are made at the page's first preview: its first plotly element
        # sends plotly.min.js (4.6 MB) to the page, which a page that never edits need not load.
        self._gui = gui
        self.h_scatter: viser.GuiPlotlyHandle | None = None
        self.h_hist: viser.GuiPlotlyHandle | None = None
        self.h_apply = gui.add_button("Apply", color="green", disabled=True)
        self.h_discard = gui.add_button("Discard", disabled=True)
        self.h_undo = gui.add_button("Undo", icon=viser.Icon.ARROW_BACK_UP)
        self.h_redo = gui.add_button("Redo", icon=viser.Icon.ARROW_FORWARD_UP, disabled=True)
        # This page's tree: its pending edit, else the version in force, with its selection.
        self.h_tree = gui.add_html("")
        self.h_author.on_update(self._on_author)
        self.h_node.on_update(lambda _: self.on_select())
        self.h_set_const.on_click(lambda _: self.edit("set_constant"))
        self.h_set_op.on_click(lambda _: self.edit("change_operator"))
        self.h_replace.on_click(lambda _: self.edit("replace_subtree"))
        self.h_prune.on_click(lambda _: self.edit("prune"))
        self.h_wrap.on_click(lambda _: self.edit("wrap"))
        self.h_lock.on_update(self._on_lock)
        self.h_apply.on_click(lambda _: self.apply())
        self.h_discard.on_click(lambda _: self.discard())
        self.h_undo.on_click(lambda _: studio.undo(self.client_id))
        self.h_redo.on_click(lambda _: studio.redo(self.client_id))

    # -- state shown ----------------------------------------------------------------------

    def refresh(self) -> None:
        """Redraw the whole editor from its state and the version in force."""
        with self.studio.lock:
            self.refresh_nodes()
            self.preview()
            self.refresh_history()

    def refresh_history(self) -> None:
        """Undo and Redo enabled where there is something to go back or forward to."""
        self.h_undo.disabled = not self.studio.undo_stack
        self.h_redo.disabled = not self.studio.redo_stack

    def refresh_nodes(self, keep: str | None = None) -> None:
        """The node list of the tree this page edits, keeping the selection where it can.

        :param keep: the key of the node to select if the tree still has one there (after
            this page's own edit of it, whose option text shows the new value).
        """
        reward = self.state.base(self.studio.reward)
        if reward is None:
            return
        old = self.h_node.value
        self._entries = node_list(reward, self.studio.inputs)
        options = [e.option for e in self._entries]
        kept = next((e.option for e in self._entries if e.key == keep), None) if keep else None
        self.h_node.options = options
        self.h_node.value = kept or (old if old in options else options[0])
        self.on_select()

    def selected(self) -> NodeEntry | None:
        """The node selected on this page (``None``: none)."""
        options = [e.option for e in self._entries]
        try:
            return self._entries[options.index(self.h_node.value)]
        except ValueError:
            return None

    def on_select(self) -> None:
        """Show the selected node's details and the controls that apply to it."""
        with self.studio.lock:
            entry = self.selected()
            reward = self.state.base(self.studio.reward)
            if entry is None or reward is None:
                return
            self.h_node_info.content = f"`{entry.target} {entry.path}` · {entry.kind} · **{html.escape(entry.label)}**"
            is_const = entry.kind == "const"
            self.h_const.visible = self.h_set_const.visible = self.h_lock.visible = is_const
            if is_const:
                value = edits.constant_at(reward, entry.key)
                self.h_const.value = repr(value)
                self.h_lock.value = entry.key in self.state.locks
            ops = []
            if entry.kind == "op":
                try:
                    ops = edits.compatible_operators(reward, entry.target, entry.path)
                except RewardError:
                    ops = []
            self.h_op.visible = self.h_set_op.visible = bool(ops)
            if ops:
                self.h_op.options = ops
                self.h_op.value = ops[0]
            self.studio.mark_page(self.client_id)

    def draw_tree(self) -> None:
        """Draw this page's tree (called on the Studio's drawing thread)."""
        studio = self.studio
        reward = self.state.base(studio.reward)
        if reward is None:
            self.h_tree.content = ""
            return
        sel = self.selected()
        title = (f"your pending edit of version {studio.version}" if self.state.pending is not None
                 else f"version {studio.version} (select a node to edit it)")
        svg = render_tree_svg(reward, studio.inputs, selected=(sel.target, sel.path) if sel else None, title=title)
        self.h_tree.content = f'<div data-testid="editor-tree" class="iil-tree-box">{svg}</div>'

    # -- handlers ------------------------------------------------------------------------

    def _on_author(self, _: Any) -> None:
        self.state.author = str(self.h_author.value).strip()

    def _on_lock(self, event: Any) -> None:
        # Assigning the box's value (when a node is selected) runs this too, with no client.
        if getattr(event, "client_id", None) is None:
            return
        with self.studio.lock:
            entry = self.selected()
            reward = self.state.base(self.studio.reward)
            if entry is not None and entry.kind == "const" and reward is not None:
                self.state.set_lock(entry.key, reward, bool(self.h_lock.value))

    def show_error(self, message: str) -> None:
        """Show an error on this page's editor."""
        self.h_error.content = error_html(message)

    def edit(self, kind: str) -> None:
        """Make an edit of the selected node into this page's pending reward and preview it."""
        studio = self.studio
        with studio.lock:
            entry = self.selected()
            base = self.state.base(studio.reward)
            if base is None:
                self.show_error("there is no reward tree to edit yet")
                return
            if entry is None:
                self.show_error("select a node first")
                return
            author, inputs = self.state.author, studio.inputs
            text = ""
            try:
                if kind == "set_constant":
                    result = edits.set_constant(base, entry.target, entry.path, parse_constant(self.h_const.value),
                                                inputs=inputs, author=author)
                elif kind == "change_operator":
                    result = edits.change_operator(base, entry.target, entry.path, self.h_op.value,
                                                   inputs=inputs, author=author)
                elif kind == "replace_subtree":
                    text = self.h_expr.value
                    result = edits.replace_subtree(base, entry.target, entry.path, text, inputs=inputs,
                                                   author=author)
                elif kind == "prune":
                    result = edits.prune(base, entry.target, entry.path, inputs=inputs, author=author)
                else:
                    text = self.h_wrap_expr.value
                    result = edits.wrap(base, entry.target, entry.path, self.h_wrap_op.value, [text],
                                        inputs=inputs, author=author)
            except (RewardError, ValueError) as exc:
                position = getattr(exc, "position", None)
                message = getattr(exc, "message", None) or str(exc)
                self.h_error.content = error_html(message, text, position)
                return
            dropped = self.state.take(base, result)
            self.h_error.content = (notice_html(f"lock dropped on {', '.join(dropped)}: the edit changed what stood "
                                                "there; lock the new constant again to keep it in refits")
                                    if dropped else "")
            self.preview()
            self.refresh_nodes(keep=entry.key)

    def preview(self) -> None:
        """R, disagreement, learned vs expert cost and value distributions, before and
        after; what the evaluator would hide in the edited tree's values."""
        studio = self.studio
        pending, current = self.state.pending, studio.reward
        self.h_discard.disabled = pending is None
        if pending is None or current is None:
            self.h_apply.disabled = True
            self.h_preview.content = self.h_warning.content = ""
            if self.h_scatter is not None and self.h_hist is not None:
                self.h_scatter.visible = self.h_hist.visible = False
            return
        studio.load_dataset()
        dataset = studio.dataset
        check = check_values(pending, None if dataset is None else dataset[0], studio.inputs)
        refused = refusal(check)
        self.h_apply.disabled = bool(refused)
        warning = error_html(refused) if refused else ""
        if check.warnings:
            items = "".join(f"<li>{html.escape(w)}</li>" for w in check.warnings)
            warning += (f'<div class="iil-warning"><b>Warning:</b> what the evaluator would clip or replace in '
                        f"the edited tree:<ul>{items}</ul></div>")
        self.h_warning.content = f'<div data-testid="value-warning">{warning}</div>' if warning else ""
        if dataset is None:
            self.h_preview.content = "<p>No cost dataset yet to preview on.</p>"
            return
        X, cost = dataset
        before, after = evaluate(current, X), evaluate(pending, X)
        mb, ma = fit_metrics(before, cost), fit_metrics(after, cost)
        self.h_preview.content = (
            '<table data-testid="preview" class="iil-table"><tr><th></th><th>now</th><th>edited</th></tr>'
            f"<tr><td>R</td><td>{mb.r:.4f}</td><td><b>{ma.r:.4f}</b></td></tr>"
            f"<tr><td>RMSE</td><td>{mb.rmse:.4g}</td><td><b>{ma.rmse:.4g}</b></td></tr>"
            f"<tr><td>disagreement</td><td>{mb.disagreement:.1%}</td><td><b>{ma.disagreement:.1%}</b></td></tr>"
            f"</table><div class='iil-small'>on {len(cost)} transitions of the cost dataset</div>"
        )
        idx = np.random.default_rng(0).permutation(len(cost))[:1500]
        sc = plot_figure("Learned vs expert cost")
        for name, values in (("now", before), ("edited", after)):
            sc.add_trace(go.Scattergl(x=cost[idx], y=values[idx], mode="markers", name=name,
                                      marker=dict(size=3, opacity=0.5)))
        sc.update_xaxes(title_text="expert cost c")
        sc.update_yaxes(title_text="tree value x(s, a)")
        hist = plot_figure("Reward values")
        hist.add_trace(go.Histogram(x=before, name="now", opacity=0.6, nbinsx=40))
        hist.add_trace(go.Histogram(x=after, name="edited", opacity=0.6, nbinsx=40))
        hist.update_layout(barmode="overlay")
        if self.h_scatter is None or self.h_hist is None:
            # Under the preview table, before Apply: viser orders elements by number, and
            # the elements made at connection took consecutive whole numbers.
            order = float(self.h_preview.order)
            with self.studio.edit_tab:  # the Studio's lock is held: no other page is inside it
                self.h_scatter = self._gui.add_plotly(sc, aspect=1.2, order=order + 0.3)
                self.h_hist = self._gui.add_plotly(hist, aspect=1.6, order=order + 0.6)
            return
        self.h_scatter.figure = sc
        self.h_hist.figure = hist
        self.h_scatter.visible = self.h_hist.visible = True

    def apply(self) -> None:
        """The Apply button: send this page's pending edit under this page's name."""
        try:
            self.studio.apply(self.client_id)
        except RewardError as exc:
            self.show_error(getattr(exc, "message", None) or str(exc))

    def discard(self) -> None:
        """The Discard button: drop this page's pending edit (no other page's)."""
        with self.studio.lock:
            self.state.discard()
            self.h_error.content = ""
            self.preview()
            self.refresh_nodes()

    def on_version(self, event: NewRewardVersion, had_version: bool) -> None:
        """A new version is in force: drop this page's pending edit and the locks that no
        longer hold, and say so on this page (its own Apply's version is no news)."""
        selected = self.h_node.value
        ours, discarded, dropped = self.state.new_version(event.reward)
        messages = []
        if discarded:
            # Training moved on under the edit: it cannot be applied to a tree it was not made on.
            messages.append(error_html(
                f"training installed version {event.version} ({event.source}) while your edit was pending; "
                "the edit was discarded, since it was made on the tree before: make it again on this one"))
        self.refresh()
        if had_version and not ours and selected not in self.h_node.options and not discarded:
            messages.append(error_html(
                f"the node you had selected ({selected}) is not in version {event.version}; select a node again"))
        if dropped:
            messages.append(notice_html(
                f"version {event.version} ({event.source}) does not hold the constant you locked at "
                f"{', '.join(dropped)}; that lock was dropped"))
        if messages:
            self.h_error.content = "".join(messages)
