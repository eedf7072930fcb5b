"""The reward drawn as a tree: an SVG string for the Studio, and the list of its nodes.

:func:`render_tree_svg` draws a :class:`~iil_studio.symbolic.tree.Tree` or a
:class:`~iil_studio.symbolic.tree.HierarchicalReward` top-down, one rounded box per node
(operator name, input name, compact constant or LO reference) and an edge from every
parent to each of its children. It is static SVG: no script, every text XML-escaped.

**Addressing.** Every node element is a ``<g class="iil-node ...">`` carrying
``data-target`` and ``data-path`` in the scheme of :mod:`iil_studio.symbolic.edits`:
the target is ``"tree"`` (a flat reward), ``"hi"`` or ``"lo:k"``; the path is
:func:`~iil_studio.symbolic.tree.format_path` text such as ``"root.1.0"``. A UI maps a
click (or a choice in the :func:`node_list` dropdown) straight to an edit. Only node
elements carry ``data-path``; the edge into a node carries the node's path as
``data-edge``. A node's ``<title>`` child is its tooltip (label, meaning, value, target
and path).

**Keys.** ``values`` and ``selected`` accept a node as a path tuple ``(1, 0)``, path text
``"root.1.0"``, a pair ``("lo:2", (0,))`` / ``("lo:2", "root.0")`` or key text
``"lo:2/root.0"`` (:func:`format_key`). A bare path means the ``"tree"`` target of a flat
reward and the ``"hi"`` target of a hierarchical one. Keys of nodes that the drawing does
not have are ignored, so a UI may pass values computed before an edit.

**Colour scale.** With ``values``, a node's box is filled on a diverging, colour-blind-safe
scale symmetric around 0: blue ``#2166ac`` at ``-scale``, near-white ``#f7f7f7`` at 0,
orange ``#e66101`` at ``+scale``, linear in between (in sRGB) and clipped beyond ±scale.
``scale`` is given, or else the 95th percentile of ``|value|`` over the drawn nodes (a
robust maximum: one huge node does not wash out the rest), falling back to the largest
``|value|`` and then to 1. The label turns white where that reads better on the fill. A
legend under the drawing shows the scale.

**Branches.** ``if_then_else(a, b, c)`` is ``a`` where ``c > 0`` and ``b`` elsewhere; its
edges are labelled *then*, *else* and *if*. With a value for the condition ``c`` (a frame's
value; a mean over a dataset is only > 0 or not), the taken branch's edge is drawn bold
(``iil-taken``) and the other branch, edge and subtree, is dashed and dimmed
(``iil-untaken``, ``iil-dim``). For ``and``/``or`` with values for the node and both
children, the one child that decided the result (the false one of a false ``and``, the
true one of a true ``or``) gets the bold edge and the other a dashed one; nothing is
dimmed, since both were evaluated.

**Hierarchical rewards.** The HI tree is drawn in a titled frame on top and every LO tree
in its own titled frame below, each LO tree with an accent colour. A ``Ref`` node ``x_k``
in the HI tree is labelled ``x_k`` (and the LO tree's name, given ``lo_names``), outlined in
the accent colour of LO tree ``k``, carries ``data-ref="lo:k"`` and is joined to that
frame by a dotted link.

**Styles.** The look that matters (fills, strokes, opacity, fonts) is written as
presentation attributes, since ``viser``'s ``add_html`` may not load a stylesheet; the
classes are styled further by ``web_assets/tree.css`` (:func:`tree_css`), which
:func:`render_tree_svg` embeds in a ``<style>`` element unless ``embed_css=False``.
"""

from __future__ import annotations

import functools
import html
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal, Union

import numpy as np

from iil_studio.symbolic.edits import Target
from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.evaluate import node_values_naive
from iil_studio.symbolic.operators import OPERATORS
from iil_studio.symbolic.tree import (
    Const,
    HierarchicalReward,
    InputSpace,
    Op,
    Path,
    Ref,
    Reward,
    Token,
    Tree,
    Var,
    format_path,
    parse_path,
)

__all__ = [
    "NodeEntry",
    "NodeKey",
    "ValueKey",
    "format_key",
    "node_list",
    "node_values",
    "render_tree_svg",
    "robust_scale",
    "tree_css",
    "value_colour",
]

#: A node of a reward: (target text, path), e.g. ``("lo:2", (0, 1))``.
NodeKey = tuple[str, Path]
#: The forms a caller may name a node in; see the module docstring.
ValueKey = Union[Path, str, tuple[str, Union[Path, str]]]
NodeKind = Literal["op", "var", "const", "ref"]

# -- geometry (px); 12 px monospace is about 7.2 px a character, 10 px about 6.0 -----------------
_CHAR_W = 7.3
_VALUE_CHAR_W = 6.1
_PAD_X = 8.0
_MIN_W = 30.0
_BOX_H = 22.0
_BOX_H_VALUE = 36.0
_H_GAP = 10.0
_V_GAP = 30.0
_PANEL_PAD = 12.0
_TITLE_H = 22.0
_PANEL_GAP = 18.0
_LEGEND_H = 34.0
_LEGEND_W = 9 * 18.0 + 10.0 + 62.0  # swatches, gap, "node value"
_MAX_LABEL = 18

# -- colours -------------------------------------------------------------------------------
_NEG = (0x21, 0x66, 0xAC)
_MID = (0xF7, 0xF7, 0xF7)
_POS = (0xE6, 0x61, 0x01)
_STROKE = {"op": "#4d4d4d", "var": "#1a1a1a", "const": "#8c8c8c", "ref": "#4d4d4d"}
_RX = {"op": 6.0, "var": 11.0, "const": 2.0, "ref": 6.0}
_EDGE = "#8c8c8c"
_EDGE_TAKEN = "#1a1a1a"
# Accents of LO trees: colour-blind-safe hues (Paul Tol / Okabe-Ito) that are neither the
# blue nor the orange of the value scale.
_ACCENTS = ("#009e73", "#cc79a7", "#882255", "#999933", "#44aa99", "#aa4499", "#117733")
_FONT = 'ui-monospace, SFMono-Regular, Menlo, Consolas, "DejaVu Sans Mono", monospace'



def _esc(text: str) -> str:
    # One escaper for text and attribute values: quotes too, so every string is safe in both.
    return html.escape(text, quote=True)


def _compact(v: float, digits: int) -> str:
    """``v`` in at most ``digits`` significant digits, exponent without padding (1e3, 2.5e-4)."""
    text = f"{v:.{digits}g}"
    if "e" in text:
        mant, exp = text.split("e")
        text = f"{mant}e{int(exp)}"
    return text


def _const_text(v: float) -> str:
    if v == int(v) and abs(v) < 1e6:
        return str(int(v))
    return _compact(v, 4)


def value_colour(value: float, scale: float) -> str:
    """The fill of a node of value ``value`` on the diverging scale (see the module docstring).

    :param value: the node's value.
    :param scale: the magnitude drawn at full colour (> 0).
    :return: ``#rrggbb``.
    """
    t = max(-1.0, min(1.0, value / scale)) if scale > 0 else 0.0
    # 255 steps a side are finer than 8-bit colour can show, and make the colours cacheable.
    return _scale_colour(round(t * 255))


@functools.lru_cache(maxsize=512)
def _scale_colour(step: int) -> str:
    end = _POS if step >= 0 else _NEG
    a = abs(step) / 255.0
    r, g, b = (round(m + (e - m) * a) for m, e in zip(_MID, end))
    return f"#{r:02x}{g:02x}{b:02x}"


@functools.lru_cache(maxsize=4096)
def _text_colour(fill: str) -> str:
    # Black or white, whichever contrasts more with the fill (WCAG relative luminance).
    def lin(c: int) -> float:
        s = c / 255.0
        return s / 12.92 if s <= 0.04045 else ((s + 0.055) / 1.055) ** 2.4

    r, g, b = (int(fill[i : i + 2], 16) for i in (1, 3, 5))
    lum = 0.2126 * lin(r) + 0.7152 * lin(g) + 0.0722 * lin(b)
    return "#111111" if (lum + 0.05) / 0.05 >= 1.05 / (lum + 0.05) else "#ffffff"


def robust_scale(values: Sequence[float]) -> float:
    """The default colour scale: 95th percentile of ``|values|``, else the largest, else 1.

    :param values: node values (non-finite ones are ignored).
    :return: a positive magnitude.
    """
    a = np.abs(np.asarray([v for v in values if math.isfinite(v)], dtype=np.float64))
    if a.size == 0:
        return 1.0
    for s in (float(np.percentile(a, 95)), float(a.max())):
        if s > 0:
            return s
    return 1.0


@functools.lru_cache(maxsize=1)
def tree_css() -> str:
    """The stylesheet of the drawing's classes, ``web_assets/tree.css`` (installed as
    ``iil_studio.web_assets``).

    :return: the CSS text.
    """
    from iil_studio.web_assets import asset_text

    return asset_text("tree.css")


def _css_or_empty() -> str:
    # Rendering must not fail over a missing stylesheet: the presentation attributes carry
    # the essential look on their own.
    try:
        return tree_css()
    except FileNotFoundError:
        return ""


# -- keys ----------------------------------------------------------------------------------


def format_key(target: Target | str, path: Path | str) -> str:
    """Key text of a node, ``"lo:2/root.0"``: one string for a dropdown value or a URL.

    :param target: ``"tree"``, ``"hi"``, ``"lo:k"`` or a :class:`~iil_studio.symbolic.edits.Target`.
    :param path: a path tuple or its text.
    :return: ``"<target>/<path text>"``.
    """
    p = parse_path(path) if isinstance(path, str) else tuple(path)
    return f"{Target.coerce(target)}/{format_path(p)}"


def _coerce_key(key: object, default_target: str) -> NodeKey:
    # Fast path for the form node_values returns, checked cheaply: a frame of a large
    # reward has a hundred keys and the drawing must stay within a few milliseconds.
    if type(key) is tuple and len(key) == 2 and type(key[0]) is str and type(key[1]) is tuple:
        t, p = key
        if (t in ("tree", "hi") or (t[:3] == "lo:" and t[3:].isdigit())) and all(type(i) is int for i in p):
            return t, p
    if isinstance(key, str):
        if "/" in key:
            t, _, p = key.partition("/")
            return str(Target.parse(t)), parse_path(p)
        return default_target, parse_path(key)
    if isinstance(key, NodeEntry):
        return key.target, parse_path(key.path)
    if isinstance(key, tuple):
        if key and isinstance(key[0], (str, Target)):
            if len(key) != 2:
                raise RewardError(f"a node key is (target, path), got {key!r}")
            t, p = key
            return str(Target.coerce(t)), parse_path(p) if isinstance(p, str) else tuple(int(i) for i in p)
        if all(isinstance(i, (int, np.integer)) and not isinstance(i, bool) for i in key):
            return default_target, tuple(int(i) for i in key)
    raise RewardError(f"cannot read {key!r} as a node: use a path (1, 0), 'root.1.0', ('hi', path) or 'hi/root.1.0'")


# -- labels and node lists -------------------------------------------------------------------


def _names(inputs: InputSpace | Sequence[str] | None) -> tuple[str, ...]:
    if inputs is None:
        return ()
    if isinstance(inputs, InputSpace):
        return inputs.names
    return tuple(str(n) for n in inputs)


def _kind(tok: Token) -> NodeKind:
    if isinstance(tok, Op):
        return "op"
    if isinstance(tok, Var):
        return "var"
    if isinstance(tok, Const):
        return "const"
    return "ref"


def _label(tok: Token, names: tuple[str, ...], lo_names: Sequence[str]) -> str:
    if isinstance(tok, Op):
        return tok.name
    if isinstance(tok, Var):
        return names[tok.index] if tok.index < len(names) else f"s{tok.index}"
    if isinstance(tok, Const):
        return _const_text(tok.value)
    if tok.k <= len(lo_names) and lo_names[tok.k - 1]:
        return f"x{tok.k}: {lo_names[tok.k - 1]}"
    return f"x{tok.k}"


def _meaning(tok: Token) -> str:
    if isinstance(tok, Op):
        return f"{tok.name}: {OPERATORS[tok.name].doc}"
    if isinstance(tok, Var):
        return f"input s{tok.index}"
    if isinstance(tok, Const):
        return f"constant {tok.value!r}"
    return f"LO tree x{tok.k}"


def _trees(reward: Reward) -> list[tuple[str, Tree]]:
    if isinstance(reward, HierarchicalReward):
        return [("hi", reward.hi), *((f"lo:{k}", lo) for k, lo in enumerate(reward.lo, start=1))]
    if isinstance(reward, Tree):
        return [("tree", reward)]
    raise RewardError(f"a reward is a Tree or a HierarchicalReward, got {type(reward).__name__}")


@dataclass(frozen=True)
class NodeEntry:
    """One node of a reward, for a dropdown beside the drawing.

    :param target: ``"tree"``, ``"hi"`` or ``"lo:k"`` (the :mod:`~iil_studio.symbolic.edits` target).
    :param path: the node's path text, ``"root.1.0"``.
    :param label: the label drawn in the node's box (untruncated).
    :param depth: depth in its own tree (each tree's root has depth 0).
    :param kind: ``"op"``, ``"var"``, ``"const"`` or ``"ref"``.
    """

    target: str
    path: str
    label: str
    depth: int
    kind: NodeKind

    @property
    def key(self) -> str:
        """The node's key text, ``"hi/root.1"`` (:func:`format_key`)."""
        return f"{self.target}/{self.path}"

    @property
    def option(self) -> str:
        """A dropdown line: target, the label indented by depth, then the path."""
        return f"{self.target:<5} {'  ' * self.depth}{self.label}  ({self.path})"


def node_list(
    reward: Reward, inputs: InputSpace | Sequence[str] | None = None, *, lo_names: Sequence[str] = ()
) -> list[NodeEntry]:
    """Every node of ``reward`` in drawing order: the tree (or HI tree) in pre-order, then
    each LO tree in pre-order.

    :param reward: a tree or a hierarchical reward.
    :param inputs: input names (an :class:`InputSpace` or a sequence of names); ``s_j``
        without.
    :param lo_names: optional names of the LO trees, used in the labels of ``x_k``.
    :return: one :class:`NodeEntry` per node, the same nodes and paths as the drawing.
    """
    names = _names(inputs)
    out: list[NodeEntry] = []
    for target, tree in _trees(reward):
        for i, (path, tok) in enumerate(tree.walk()):
            out.append(NodeEntry(target, format_path(path), _label(tok, names, lo_names), tree.depth(i), _kind(tok)))
    return out


def node_values(reward: Reward, X: np.ndarray) -> dict[NodeKey, float]:
    """Every node's value at one frame, or its mean over samples, keyed for :func:`render_tree_svg`.

    :param reward: a tree or a hierarchical reward.
    :param X: one sample (q,) or samples (N, q) (reference float64 semantics).
    :return: ``{(target, path): value}`` for every node of every tree; with N samples the
        mean over them (so a logic node gives the share of samples where it is true).
    """
    x = np.asarray(X, dtype=np.float64)
    if x.ndim == 1:
        x = x[None, :]
    if x.ndim != 2 or x.shape[0] == 0:
        raise RewardError(f"node values need one sample (q,) or samples (N, q), got shape {np.shape(X)}")
    out: dict[NodeKey, float] = {}
    if isinstance(reward, HierarchicalReward):
        flat = node_values_naive(reward.flatten(), x).mean(axis=1)
        pos = 0
        # A HI token sits in the flattened tree after every earlier x_k expanded into its LO tree.
        for path, tok in reward.hi.walk():
            out[("hi", path)] = float(flat[pos])
            pos += len(reward.lo[tok.k - 1]) if isinstance(tok, Ref) else 1
        for k, lo in enumerate(reward.lo, start=1):
            lv = node_values_naive(lo, x).mean(axis=1)
            out.update(((f"lo:{k}", p), float(v)) for p, v in zip(lo.paths, lv))
        return out
    for target, tree in _trees(reward):
        tv = node_values_naive(tree, x).mean(axis=1)
        out.update(((target, p), float(v)) for p, v in zip(tree.paths, tv))
    return out


# -- layout ----------------------------------------------------------------------------------


@dataclass
class _Layout:
    """Box centres (x), tops (y) and widths of one tree's nodes, in the tree's own frame."""

    x: list[float]
    y: list[float]
    w: list[float]
    width: float
    height: float


def _layout(tree: Tree, widths: list[float], box_h: float) -> _Layout:
    """Top-down layout by subtree widths: every subtree owns a horizontal extent as wide as
    its box or its children's extents side by side, whichever is wider; extents of siblings
    never overlap, so neither do boxes. A parent sits over the middle of its children."""
    n = len(tree.tokens)
    sub = [0.0] * n
    kids_w = [0.0] * n
    # Reverse pre-order meets every child before its parent: no recursion, any depth.
    for i in range(n - 1, -1, -1):
        kids = tree.children(i)
        if kids:
            kids_w[i] = sum(sub[c] for c in kids) + _H_GAP * (len(kids) - 1)
        sub[i] = max(widths[i], kids_w[i])
    left = [0.0] * n
    x = [0.0] * n
    y = [0.0] * n
    for i in range(n):
        kids = tree.children(i)
        y[i] = tree.depth(i) * (box_h + _V_GAP)
        start = left[i] + (sub[i] - kids_w[i]) / 2.0
        for c in kids:
            left[c] = start
            start += sub[c] + _H_GAP
    # Centres bottom-up: over the children where they are wider, kept inside the own extent.
    for i in range(n - 1, -1, -1):
        kids = tree.children(i)
        if kids:
            mid = (x[kids[0]] + x[kids[-1]]) / 2.0
            half = widths[i] / 2.0
            x[i] = min(max(mid, left[i] + half), left[i] + sub[i] - half)
        else:
            x[i] = left[i] + sub[i] / 2.0
    height = (tree.height + 1) * (box_h + _V_GAP) - _V_GAP
    return _Layout(x, y, widths, sub[0], height)


# -- drawing ---------------------------------------------------------------------------------


@dataclass
class _Drawn:
    target: str
    tree: Tree
    layout: _Layout
    labels: list[str]
    values: list[float | None]
    title: str | None
    accent: str | None
    ox: float = 0.0
    oy: float = 0.0

    @property
    def panel_w(self) -> float:
        if self.title is None:
            return self.layout.width
        title_w = len(self.title) * _CHAR_W + 8.0  # the title is bold: a little wider
        return max(self.layout.width, title_w) + 2 * _PANEL_PAD

    @property
    def panel_h(self) -> float:
        extra = 2 * _PANEL_PAD + _TITLE_H if self.title is not None else 0.0
        return self.layout.height + extra

    @property
    def inner(self) -> tuple[float, float]:
        """Offset of the tree inside its panel (centred where the title is wider)."""
        if self.title is None:
            return 0.0, 0.0
        return (self.panel_w - self.layout.width) / 2.0, _PANEL_PAD + _TITLE_H


def _branch_marks(tree: Tree, vals: list[float | None]) -> tuple[dict[int, str], list[bool]]:
    """Edge classes (by child token index) and dimmed nodes from the conditionals' values."""
    edge: dict[int, str] = {}
    dim = [False] * len(tree.tokens)
    for i, tok in enumerate(tree.tokens):
        if not isinstance(tok, Op):
            continue
        kids = tree.children(i)
        if tok.name == "if_then_else":
            cond = vals[kids[2]]
            if cond is None:
                continue
            taken, untaken = (kids[0], kids[1]) if cond > 0 else (kids[1], kids[0])
            edge[taken] = "iil-taken"
            edge[untaken] = "iil-untaken"
            for j in range(untaken, tree.subtree_end(untaken)):
                dim[j] = True
        elif tok.name in ("and", "or"):
            own = vals[i]
            kv = [vals[c] for c in kids]
            if own is None or any(v is None for v in kv):
                continue
            truth = [v > 0 for v in kv]  # type: ignore[operator]
            # The deciding children: false ones of a false 'and', true ones of a true 'or'.
            if tok.name == "and":
                deciding = [not t for t in truth] if own <= 0 else []
            else:
                deciding = list(truth) if own > 0 else []
            if sum(deciding) == 1:
                for c, d in zip(kids, deciding):
                    edge[c] = "iil-taken" if d else "iil-untaken"
    return edge, dim


_ITE_LABELS = ("then", "else", "if")


def _draw_tree(
    d: _Drawn, box_h: float, scale: float, selected: NodeKey | None, has_values: bool, out: list[str]
) -> None:
    tree, lay = d.tree, d.layout
    edge_cls, dim = _branch_marks(tree, d.values)
    ix, iy = d.inner
    cls = "iil-panel" + (" iil-hi" if d.target == "hi" else " iil-lo" if d.target.startswith("lo:") else "")
    out.append(f'<g class="{cls}" data-target="{_esc(d.target)}" transform="translate({d.ox:.1f},{d.oy:.1f})">')
    if d.title is not None:
        # No fill: the links from x_k run beneath the frames and must stay visible.
        stroke = d.accent or "#4d4d4d"
        out.append(
            f'<rect class="iil-frame" x="0" y="0" width="{d.panel_w:.1f}" height="{d.panel_h:.1f}" rx="8" '
            f'fill="none" stroke="{stroke}" stroke-width="1.5"/>'
            f'<text class="iil-panel-title" x="{_PANEL_PAD:.1f}" y="{(_PANEL_PAD + 11):.1f}" '
            f'fill="{stroke}" font-weight="700">{_esc(d.title)}</text>'
        )
    out.append(f'<g transform="translate({ix:.1f},{iy:.1f})">')
    # Edges first, so boxes cover their ends.
    for i in range(1, len(tree.tokens)):
        p = tree.parent(i)
        x1, y1 = lay.x[p], lay.y[p] + box_h
        x2, y2 = lay.x[i], lay.y[i]
        ym = (y1 + y2) / 2.0
        mark = edge_cls.get(i, "")
        stroke, width, extra = _EDGE, "1.4", ""
        if mark == "iil-taken":
            stroke, width = _EDGE_TAKEN, "2.6"
        elif mark == "iil-untaken":
            extra = ' stroke-dasharray="4 3"'
        if dim[i]:
            extra += ' opacity="0.38"'
        out.append(
            f'<path class="{"iil-edge " + mark if mark else "iil-edge"}" data-edge="{format_path(tree.paths[i])}" d="M{x1:.1f},{y1:.1f} C{x1:.1f},{ym:.1f} '
            f'{x2:.1f},{ym:.1f} {x2:.1f},{y2:.1f}" fill="none" stroke="{stroke}" stroke-width="{width}"{extra}/>'
        )
        ptok = tree.tokens[p]
        if isinstance(ptok, Op) and ptok.name == "if_then_else":
            pos = tree.children(p).index(i)
            # Beside the edge, on its outer side, so that neighbouring labels do not collide.
            left = x2 < x1
            lx = (x1 + x2) / 2.0 + (-4.0 if left else 4.0)
            anchor = "end" if left else "start"
            out.append(
                f'<text class="iil-edge-label" x="{lx:.1f}" y="{(ym - 2):.1f}" font-size="9" '
                f'text-anchor="{anchor}" font-style="italic" fill="#555555">{_ITE_LABELS[pos]}</text>'
            )
    for i, (path, tok) in enumerate(tree.walk()):
        kind = _kind(tok)
        ptext = format_path(path)
        label = d.labels[i]
        shown = label if len(label) <= _MAX_LABEL else label[: _MAX_LABEL - 1] + "…"
        v = d.values[i]
        fill = value_colour(v, scale) if v is not None else "#ffffff"
        ink = _text_colour(fill)
        stroke = _STROKE[kind]
        sw = "1.2"
        classes = ["iil-node", f"iil-{kind}"]
        attrs = ""
        if isinstance(tok, Ref):
            attrs = f' data-ref="lo:{tok.k}"'
            stroke, sw = _ACCENTS[(tok.k - 1) % len(_ACCENTS)], "2.5"
        is_sel = selected is not None and selected == (d.target, path)
        if is_sel:
            classes.append("iil-selected")
            stroke, sw = "#111111", "3"
        if dim[i]:
            classes.append("iil-dim")
            attrs += ' opacity="0.38"'
        w = lay.w[i]
        tip = [label, _meaning(tok)]
        if v is not None:
            tip.append(f"value {v:.6g}")
        tip.append(f"{d.target} {ptext}")
        out.append(
            f'<g class="{" ".join(classes)}" data-target="{_esc(d.target)}" data-path="{ptext}" data-kind="{kind}"'
            f'{attrs} transform="translate({lay.x[i]:.1f},{lay.y[i]:.1f})">'
            f"<title>{_esc(chr(10).join(tip))}</title>"
        )
        if is_sel:
            out.append(
                f'<rect class="iil-halo" x="{(-w / 2 - 4):.1f}" y="-4" width="{(w + 8):.1f}" '
                f'height="{(box_h + 8):.1f}" rx="{(_RX[kind] + 3):.1f}" fill="none" stroke="#111111" '
                f'stroke-width="1.2" stroke-dasharray="3 2"/>'
            )
        weight = ' font-weight="600"' if kind != "const" else ' font-style="italic"'
        out.append(
            f'<rect class="iil-box" x="{(-w / 2):.1f}" y="0" width="{w:.1f}" height="{box_h:.1f}" '
            f'rx="{_RX[kind]:.1f}" fill="{fill}" stroke="{stroke}" stroke-width="{sw}"/>'
            f'<text class="iil-label" x="0" y="15" text-anchor="middle" fill="{ink}"{weight}>{_esc(shown)}</text>'
        )
        if has_values and v is not None:
            out.append(
                f'<text class="iil-value" x="0" y="30" text-anchor="middle" font-size="10" '
                f'fill="{ink}">{_esc(_compact(v, 3))}</text>'
            )
        out.append("</g>")
    out.append("</g></g>")


def _legend(scale: float, x: float, y: float, out: list[str]) -> None:
    steps = 9
    sw = 18.0
    out.append(f'<g class="iil-legend" transform="translate({x:.1f},{y:.1f})">')
    for s in range(steps):
        v = scale * (2.0 * s / (steps - 1) - 1.0)
        out.append(
            f'<rect x="{(s * sw):.1f}" y="0" width="{sw:.1f}" height="10" fill="{value_colour(v, scale)}" '
            f'stroke="#bbbbbb" stroke-width="0.5"/>'
        )
    s_text = _compact(scale, 3)
    out.append(
        f'<text x="0" y="22" font-size="10" fill="#333333">-{_esc(s_text)}</text>'
        f'<text x="{(steps * sw / 2):.1f}" y="22" font-size="10" text-anchor="middle" fill="#333333">0</text>'
        f'<text x="{(steps * sw):.1f}" y="22" font-size="10" text-anchor="end" fill="#333333">+{_esc(s_text)}</text>'
        f'<text x="{(steps * sw + 10):.1f}" y="9" font-size="10" fill="#333333">node value</text>'
        "</g>"
    )


def render_tree_svg(
    reward: Reward,
    inputs: InputSpace | Sequence[str] | None = None,
    *,
    values: Mapping[ValueKey, float] | None = None,
    selected: ValueKey | None = None,
    scale: float | None = None,
    lo_names: Sequence[str] = (),
    title: str | None = None,
    embed_css: bool = True,
) -> str:
    """Draw ``reward`` as a tree, as a standalone SVG string.

    :param reward: a :class:`Tree` or a :class:`HierarchicalReward`.
    :param inputs: input names (an :class:`InputSpace`, or any sequence of names, e.g. a
        dataset header); ``s_j`` without, and for inputs beyond the names.
    :param values: node values at one frame or means over a dataset (see
        :func:`node_values`), keyed as in the module docstring; they fill the boxes on the
        diverging scale, print under the labels and mark the conditionals' branches.
        Non-finite values and unknown nodes are ignored.
    :param selected: a node to highlight (same key forms), e.g. the one picked in the list.
    :param scale: the ``|value|`` drawn at full colour; default :func:`robust_scale` of the
        drawn values.
    :param lo_names: optional names of the LO trees, shown in their titles and ``x_k`` labels.
    :param title: optional caption above the drawing.
    :param embed_css: embed :func:`tree_css` in a ``<style>`` element.
    :return: the SVG text (UTF-8, no XML declaration), ready for ``gui.add_html``.
    """
    names = _names(inputs)
    trees = _trees(reward)
    default_target = trees[0][0]
    vals: dict[NodeKey, float] = {}
    if values:
        for key, v in values.items():
            fv = float(v)
            if math.isfinite(fv):
                vals[_coerce_key(key, default_target)] = fv
    sel = _coerce_key(selected, default_target) if selected is not None else None
    if isinstance(reward, HierarchicalReward):
        # A reference has the value of its LO tree's root where only the latter was given.
        for path, tok in reward.hi.walk():
            if isinstance(tok, Ref) and ("hi", path) not in vals and (f"lo:{tok.k}", ()) in vals:
                vals[("hi", path)] = vals[(f"lo:{tok.k}", ())]
    has_values = bool(vals)
    box_h = _BOX_H_VALUE if has_values else _BOX_H
    hier = isinstance(reward, HierarchicalReward)
    used_refs = reward.hi.refs() if isinstance(reward, HierarchicalReward) else frozenset()

    drawn: list[_Drawn] = []
    shown_values: list[float] = []
    for target, tree in trees:
        labels = [_label(t, names, lo_names) for t in tree.tokens]
        tv = [vals.get((target, p)) for p in tree.paths]
        shown_values.extend(v for v in tv if v is not None)
        widths = []
        for lab, v in zip(labels, tv):
            n_chars = min(len(lab), _MAX_LABEL)
            w = n_chars * _CHAR_W
            if v is not None:
                w = max(w, len(_compact(v, 3)) * _VALUE_CHAR_W)
            widths.append(max(_MIN_W, w + 2 * _PAD_X))
        lay = _layout(tree, widths, box_h)
        panel_title: str | None = None
        accent: str | None = None
        if hier:
            if target == "hi":
                panel_title = "HI tree"
            else:
                k = int(target[3:])
                accent = _ACCENTS[(k - 1) % len(_ACCENTS)]
                name = lo_names[k - 1] if k <= len(lo_names) and lo_names[k - 1] else ""
                panel_title = f"LO tree x{k}" + (f": {name}" if name else "") + ("" if k in used_refs else " (unused)")
        drawn.append(_Drawn(target, tree, lay, labels, tv, panel_title, accent))
    s = float(scale) if scale is not None and scale > 0 else robust_scale(shown_values)

    # Panels: the first on top, the LO trees side by side below it, all flush left, so a
    # drawing wider than its box (it scrolls) opens on the HI tree's root, not on a margin.
    top = _TITLE_H if title else 0.0
    first, rest = drawn[0], drawn[1:]
    row_w = sum(d.panel_w for d in rest) + _PANEL_GAP * max(len(rest) - 1, 0)
    width = max(first.panel_w, row_w, _LEGEND_W if has_values else 0.0, len(title) * _CHAR_W * 1.1 if title else 0.0)
    first.ox, first.oy = 0.0, top
    x = 0.0
    row_y = top + first.panel_h + _PANEL_GAP * 2
    for d in rest:
        d.ox, d.oy = x, row_y
        x += d.panel_w + _PANEL_GAP
    height = max(row_y + max(d.panel_h for d in rest), top + first.panel_h) if rest else top + first.panel_h
    legend_y = height + 12.0
    if has_values:
        height = legend_y + _LEGEND_H - 12.0
    margin = 4.0

    out: list[str] = [
        f'<svg xmlns="http://www.w3.org/2000/svg" class="iil-tree" width="{(width + 2 * margin):.1f}" '
        f'height="{(height + 2 * margin):.1f}" viewBox="{(-margin):.1f} {(-margin):.1f} '
        f'{(width + 2 * margin):.1f} {(height + 2 * margin):.1f}" role="img" '
        f'font-family="{_esc(_FONT)}" font-size="12" style="max-width:100%;height:auto">'
    ]
    if embed_css and (css := _css_or_empty()):
        out.append(f"<style>{_esc(css)}</style>")
    if title:
        out.append(
            f'<text class="iil-title" x="0" y="14" font-size="13" font-weight="700" fill="#222222">{_esc(title)}</text>'
        )
    if isinstance(reward, HierarchicalReward):
        # Links from each x_k in the HI tree to LO tree k's frame, under the panels.
        hi = first
        hx, hy = hi.inner
        for i, tok in enumerate(hi.tree.tokens):
            if not isinstance(tok, Ref) or tok.k > len(rest):
                continue
            lo = rest[tok.k - 1]
            x1 = hi.ox + hx + hi.layout.x[i]
            y1 = hi.oy + hy + hi.layout.y[i] + box_h
            x2 = lo.ox + lo.panel_w / 2.0
            y2 = lo.oy
            ym = (y1 + y2) / 2.0
            out.append(
                f'<path class="iil-ref-link" data-ref="lo:{tok.k}" d="M{x1:.1f},{y1:.1f} C{x1:.1f},{ym:.1f} '
                f'{x2:.1f},{ym:.1f} {x2:.1f},{y2:.1f}" fill="none" stroke="{lo.accent}" '
                f'stroke-width="1.5" stroke-dasharray="2 4" opacity="0.8"/>'
            )
    for d in drawn:
        _draw_tree(d, box_h, s, sel, has_values, out)
    if has_values:
        _legend(s, 0.0, legend_y, out)
    out.append("</svg>")
    return "".join(out)
