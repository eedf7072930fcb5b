"""The reward-tree SVG: structure, addressing, labels, values, branches, hierarchy, escaping."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pytest

from iil_studio.studio.tree_view import (
    format_key,
    node_list,
    node_values,
    render_tree_svg,
    robust_scale,
    tree_css,
    value_colour,
)
from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.evaluate import evaluate_naive
from iil_studio.symbolic.text import parse
from iil_studio.symbolic.tree import HierarchicalReward, InputSpace, Tree, format_path, random_tree

SVG = "{http://www.w3.org/2000/svg}"
INPUTS = InputSpace(("torso_height", "torso_angle", "vel", "s3"))
# if_then_else(a, b, c) is a where c > 0: then = 10 * vel, else = -torso_angle, condition c.
ITE = parse("if_then_else(10 * vel, -torso_angle, greater_than(torso_height, 1.2)) + 0.5", INPUTS)


def nodes(svg: str) -> dict[tuple[str, str], ET.Element]:
    """The node elements of a drawing by (data-target, data-path); fails on duplicates."""
    root = ET.fromstring(svg)
    out: dict[tuple[str, str], ET.Element] = {}
    for el in root.iter():
        if el.get("data-path") is not None:
            key = (el.get("data-target"), el.get("data-path"))
            assert key not in out, f"two node elements for {key}"
            out[key] = el
    return out


def label(el: ET.Element) -> str:
    return next(t for t in el.iter(f"{SVG}text") if t.get("class") == "iil-label").text or ""


def box_fill(el: ET.Element) -> str:
    return next(r for r in el.iter(f"{SVG}rect") if r.get("class") == "iil-box").get("fill", "")


def edges(svg: str) -> dict[str, ET.Element]:
    return {el.get("data-edge"): el for el in ET.fromstring(svg).iter(f"{SVG}path") if el.get("data-edge")}


def rgb(fill: str) -> tuple[int, int, int]:
    return int(fill[1:3], 16), int(fill[3:5], 16), int(fill[5:7], 16)


def test_one_node_element_per_node_with_target_and_path() -> None:
    svg = render_tree_svg(ITE, INPUTS)
    found = nodes(svg)
    assert set(found) == {("tree", format_path(p)) for p in ITE.paths}
    for (_, path), el in found.items():
        assert el.tag == f"{SVG}g" and "iil-node" in el.get("class", "")
        title = el.find(f"{SVG}title")
        assert title is not None and path in (title.text or "")
    # One edge into every node but the root.
    assert set(edges(svg)) == {format_path(p) for p in ITE.paths[1:]}


def test_labels_use_input_names_and_compact_constants() -> None:
    tree = parse("torso_height * 10 + 0.1 - s3 / 1.25e-05", INPUTS)
    found = nodes(render_tree_svg(tree, INPUTS))
    labels = {label(found[("tree", format_path(p))]) for p in tree.paths}
    assert {"torso_height", "s3", "10", "0.1", "1.25e-5", "add", "sub", "mul", "div"} <= labels
    # Without names, inputs are s_j.
    plain = nodes(render_tree_svg(tree))
    assert {label(el) for el in plain.values()} >= {"s0", "s3"}
    kinds = {el.get("data-kind") for el in found.values()}
    assert kinds == {"op", "var", "const"}


def test_values_colour_nodes_diverging_around_zero() -> None:
    tree = parse("add(s0, s1)")
    vals = {(): 0.0, (0,): 2.0, (1,): -2.0}
    found = nodes(render_tree_svg(tree, values=vals))
    pos, neg, zero = (box_fill(found[("tree", p)]) for p in ("root.0", "root.1", "root"))
    assert pos != neg
    r, _, b = rgb(pos)
    assert r > b  # orange side
    r, _, b = rgb(neg)
    assert b > r  # blue side
    assert min(rgb(zero)) > 240  # near white
    # Values print under the label and in the tooltip.
    texts = [t.text for t in found[("tree", "root.0")].iter(f"{SVG}text")]
    assert "2" in texts
    assert "value 2" in (found[("tree", "root.0")].find(f"{SVG}title").text or "")
    # Without values every box is white.
    assert {box_fill(el) for el in nodes(render_tree_svg(tree)).values()} == {"#ffffff"}


def test_colour_scale_is_symmetric_clipped_and_robust() -> None:
    assert value_colour(0.0, 1.0) == "#f7f7f7"
    assert value_colour(1.0, 1.0) == value_colour(5.0, 1.0) == "#e66101"
    assert value_colour(-1.0, 1.0) == value_colour(-5.0, 1.0) == "#2166ac"
    assert robust_scale([]) == 1.0 and robust_scale([0.0, 0.0]) == 1.0
    # One outlier does not set the scale.
    assert robust_scale([1.0] * 40 + [1000.0]) == pytest.approx(1.0)
    # An explicit scale is used: half of it is half-way to orange.
    half = nodes(render_tree_svg(Tree.from_prefix("s0"), values={(): 1.0}, scale=2.0))[("tree", "root")]
    assert box_fill(half) == value_colour(1.0, 2.0) != value_colour(1.0, 1.0)


@pytest.mark.parametrize("cond, taken, untaken", [(1.0, "root.0.0", "root.0.1"), (0.0, "root.0.1", "root.0.0")])
def test_if_then_else_marks_the_taken_branch(cond: float, taken: str, untaken: str) -> None:
    x = np.array([1.5 if cond > 0 else 1.0, 0.2, 1.0, 0.0])
    vals = node_values(ITE, x)
    assert vals[("tree", (0, 2))] == cond
    svg = render_tree_svg(ITE, INPUTS, values=vals)
    e = edges(svg)
    assert "iil-taken" in e[taken].get("class", "") and e[taken].get("stroke-width") == "2.6"
    assert "iil-untaken" in e[untaken].get("class", "") and e[untaken].get("stroke-dasharray")
    found = nodes(svg)
    for key, el in found.items():
        in_untaken = key[1] == untaken or key[1].startswith(untaken + ".")
        assert ("iil-dim" in el.get("class", "")) == in_untaken, key
        assert (el.get("opacity") is not None) == in_untaken
    # Edge labels say which argument is which (the condition is the last).
    labels = [t.text for t in ET.fromstring(svg).iter(f"{SVG}text") if t.get("class") == "iil-edge-label"]
    assert labels == ["then", "else", "if"]


def test_no_branch_marks_without_a_condition_value() -> None:
    svg = render_tree_svg(ITE, INPUTS, values={(): 3.0})
    assert not any("iil-taken" in el.get("class", "") for el in edges(svg).values())
    assert not any("iil-dim" in el.get("class", "") for el in nodes(svg).values())


def test_and_marks_the_deciding_child() -> None:
    tree = parse("and(s0, s1)")
    e = edges(render_tree_svg(tree, values={(): 0.0, (0,): 1.0, (1,): -1.0}))
    assert "iil-taken" in e["root.1"].get("class", "") and "iil-untaken" in e["root.0"].get("class", "")
    # Both true: nothing singled out.
    e = edges(render_tree_svg(tree, values={(): 1.0, (0,): 1.0, (1,): 1.0}))
    assert not any("iil-taken" in el.get("class", "") for el in e.values())


def test_selected_node_is_highlighted_in_every_key_form() -> None:
    for key in [(0, 2), "root.0.2", "tree/root.0.2", ("tree", (0, 2)), ("tree", "root.0.2")]:
        found = nodes(render_tree_svg(ITE, INPUTS, selected=key))
        sel = [k for k, el in found.items() if "iil-selected" in el.get("class", "")]
        assert sel == [("tree", "root.0.2")], key
    # A node that is not there (a stale selection) selects nothing; a malformed key is an error.
    found = nodes(render_tree_svg(ITE, INPUTS, selected=(9, 9)))
    assert not any("iil-selected" in el.get("class", "") for el in found.values())
    with pytest.raises(RewardError):
        render_tree_svg(ITE, INPUTS, selected="leaf.1")
    with pytest.raises(RewardError):
        render_tree_svg(ITE, INPUTS, values={("nope", (0,)): 1.0})


def hier() -> HierarchicalReward:
    hi = parse("x1 * greater_than(torso_height, 1.2) - x2 + x1", INPUTS, max_ref=3)
    lo = (parse("vel + 0.5", INPUTS), parse("n2(torso_angle)", INPUTS), parse("s3", INPUTS))
    return HierarchicalReward(hi, lo)


def test_hierarchical_reward_has_hi_and_lo_panels() -> None:
    r = hier()
    svg = render_tree_svg(r, INPUTS, lo_names=["speed", "", ""])
    root = ET.fromstring(svg)
    panels = {el.get("data-target"): el for el in root.iter(f"{SVG}g") if "iil-panel" in el.get("class", "")}
    assert list(panels) == ["hi", "lo:1", "lo:2", "lo:3"]
    assert "iil-hi" in panels["hi"].get("class", "") and "iil-lo" in panels["lo:2"].get("class", "")
    titles = [t.text for t in root.iter(f"{SVG}text") if t.get("class") == "iil-panel-title"]
    assert titles == ["HI tree", "LO tree x1: speed", "LO tree x2", "LO tree x3 (unused)"]
    found = nodes(svg)
    for target, tree in [("hi", r.hi), *((f"lo:{k}", lo) for k, lo in enumerate(r.lo, 1))]:
        assert {p for t, p in found if t == target} == {format_path(p) for p in tree.paths}
        # Every node of a panel is inside that panel's group.
        assert len([el for el in panels[target].iter() if el.get("data-path")]) == len(tree)
    refs = {k: el for k, el in found.items() if el.get("data-kind") == "ref"}
    assert {el.get("data-ref") for el in refs.values()} == {"lo:1", "lo:2"}
    assert sorted(label(el) for el in refs.values()) == ["x1: speed", "x1: speed", "x2"]
    links = [el for el in root.iter(f"{SVG}path") if "iil-ref-link" in el.get("class", "")]
    assert sorted(el.get("data-ref") for el in links) == ["lo:1", "lo:1", "lo:2"]


def test_node_values_of_a_hierarchical_reward() -> None:
    r = hier()
    X = np.random.default_rng(0).normal(size=(50, 4))
    vals = node_values(r, X)
    assert vals[("hi", ())] == pytest.approx(float(evaluate_naive(r, X).mean()))
    assert vals[("lo:2", ())] == pytest.approx(float((X[:, 1] ** 2).mean()))
    # A reference has its LO tree's value.
    assert vals[("hi", (0, 0, 0))] == pytest.approx(vals[("lo:1", ())])
    assert len(vals) == len(r.hi) + sum(len(lo) for lo in r.lo)
    svg = render_tree_svg(r, INPUTS, values=vals)
    assert len(nodes(svg)) == len(vals)
    with pytest.raises(RewardError):
        node_values(r, np.zeros((0, 4)))


def test_odd_names_are_escaped() -> None:
    odd = ['a<b&c>"d"', "it's", "]]>", "<script>alert(1)</script>"]
    tree = parse("add(mul(s0, s1), sub(s2, s3))")
    svg = render_tree_svg(tree, odd, title="<title> & 'more'")
    assert "<script" not in svg and "a<b" not in svg
    found = nodes(svg)  # parses as XML
    assert [label(found[("tree", p)]) for p in ("root.0.0", "root.0.1", "root.1.0")] == odd[:3]
    # A long name is cut in the box and whole in the tooltip.
    long_label = label(found[("tree", "root.1.1")])
    assert long_label.endswith("…") and odd[3].startswith(long_label[:-1])
    assert odd[3] in (found[("tree", "root.1.1")].find(f"{SVG}title").text or "")
    hr = HierarchicalReward(parse("x1", max_ref=1), (tree,))
    svg = render_tree_svg(hr, odd, lo_names=["<lo&>"])
    titles = [t.text for t in ET.fromstring(svg).iter(f"{SVG}text") if t.get("class") == "iil-panel-title"]
    assert titles == ["HI tree", "LO tree x1: <lo&>"]


def test_no_script_and_css_embedded_or_not() -> None:
    svg = render_tree_svg(ITE, INPUTS)
    root = ET.fromstring(svg)
    assert not list(root.iter(f"{SVG}script"))
    assert not any(k.startswith("on") for el in root.iter() for k in el.attrib)
    css = tree_css()
    assert ".iil-node" in css and "<" not in css and "&" not in css
    style = root.find(f"{SVG}style")
    assert style is not None and ".iil-dim" in (style.text or "")
    assert ET.fromstring(render_tree_svg(ITE, INPUTS, embed_css=False)).find(f"{SVG}style") is None


def test_node_list_matches_the_drawing() -> None:
    for reward in (ITE, hier()):
        entries = node_list(reward, INPUTS)
        drawn = nodes(render_tree_svg(reward, INPUTS))
        assert [(e.target, e.path) for e in entries] == list(drawn)
        for e in entries:
            assert e.label == label(drawn[(e.target, e.path)])
            assert e.kind == drawn[(e.target, e.path)].get("data-kind")
            assert e.depth == e.path.count(".")
            assert e.key == format_key(e.target, e.path)
            assert e.label in e.option
    entries = node_list(ITE, INPUTS)
    assert entries[0].path == "root" and entries[0].label == "add" and entries[0].kind == "op"
    assert [e.label for e in entries if e.kind == "var"] == ["vel", "torso_angle", "torso_height"]
    # An entry is a valid key, e.g. for selecting what the list picked.
    found = nodes(render_tree_svg(ITE, INPUTS, selected=entries[3]))
    assert "iil-selected" in found[("tree", entries[3].path)].get("class", "")
    assert format_key("lo:2", (0, 1)) == "lo:2/root.0.1"


def test_large_hierarchical_reward_draws_every_node() -> None:
    # benchmarks/bench_views.py times this drawing.
    rng = np.random.default_rng(0)
    hi = random_tree(rng, 17, 40, n_refs=5, min_length=38)
    arith = ("add", "sub", "mul", "div", "sin", "cos", "n2", "neg", "abs", "max", "min")
    lo = tuple(random_tree(rng, 17, 15, operators=arith, min_length=13) for _ in range(5))
    r = HierarchicalReward(hi, lo)
    vals = node_values(r, rng.normal(size=17))
    svg = render_tree_svg(r, values=vals, selected=("lo:3", ()))
    found = nodes(svg)
    assert len(found) == len(hi) + sum(len(t) for t in lo)
    assert {target for target, _ in found} == {"hi"} | {f"lo:{k}" for k in range(1, 6)}
