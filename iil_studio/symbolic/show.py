"""``iil-studio show``: read a reward (typed or from a file) and print every form of it."""

from __future__ import annotations

import argparse

from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.tree import HierarchicalReward, InputSpace, Reward, Tree, as_tree, format_path, token_text


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``iil-studio show``."""
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--expr", help="an expression, e.g. 'greater_than(s0, 1.2) * 0.5 + sin(s3)'")
    src.add_argument("--file", help="a reward JSON file")
    p.add_argument("--inputs", default=None, help="comma-separated input names for --expr (default s0, s1, ...)")
    p.add_argument("--depth", type=int, default=3, help="explanation depth d (default 3)")


def node_table(tree: Tree, inputs: InputSpace | None) -> list[str]:
    """One line per node: path, depth and token, indented by depth."""
    lines = []
    for i, (path, tok) in enumerate(tree.walk()):
        name = inputs.name(tok.index) if inputs is not None and hasattr(tok, "index") else token_text(tok)
        lines.append(f"  {format_path(path):<20} depth {tree.depth(i)}  {'  ' * tree.depth(i)}{name}")
    return lines


def describe(reward: Reward, inputs: InputSpace | None, depth: int = 3) -> str:
    """The text ``show`` prints for ``reward``."""
    from iil_studio.symbolic.explain import explanation_paths
    from iil_studio.symbolic.text import simplified_infix, to_infix, to_latex

    tree = as_tree(reward)
    out = [f"infix:      {to_infix(tree, inputs)}", f"prefix:     {tree.prefix()}"]
    # Any tree the file format accepts is shown: a sympy view it is too deep for says so.
    for label, view in (("latex:      ", to_latex), ("simplified: ", simplified_infix)):
        try:
            out.append(label + view(tree, inputs))
        except RewardError as exc:
            out.append(f"{label}(not attempted: {exc})")
    if isinstance(reward, HierarchicalReward):
        out.append(f"HI tree:    {to_infix(reward.hi, inputs)}")
        out += [f"LO x{k}:      {to_infix(lo, inputs)}" for k, lo in enumerate(reward.lo, start=1)]
    out.append(f"tokens {len(tree)}, height {tree.height}")
    out.append("nodes:")
    out += node_table(tree, inputs)
    paths = explanation_paths(tree, depth)
    out.append(f"explanation (depth <= {depth}): {len(paths)} node values, then zero padding:")
    out.append("  " + ", ".join(format_path(p) for p in paths))
    return "\n".join(out)


def run(args: argparse.Namespace) -> int:
    """Run ``iil-studio show``."""
    if args.file:
        from iil_studio.symbolic.files import load_reward

        f = load_reward(args.file)
        reward, inputs = f.reward, f.inputs
    else:
        from iil_studio.symbolic.text import parse

        inputs = InputSpace(tuple(n.strip() for n in args.inputs.split(","))) if args.inputs else None
        reward = parse(args.expr, inputs)
    print(describe(reward, inputs, args.depth))
    return 0
