"""``iil-studio score``: how well a given reward tree fits a dataset (e.g. held-out data).

A reward file's tree reads the data's columns by the file's input names, wherever they stand
in the data; a name the data lacks is an error. Where the file or the data has only the
default names ``s0 …``, there is nothing to match and columns are read by position (with a
warning when the other side has names).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from iil_studio.discovery.command import format_metrics
from iil_studio.discovery.dataset import load_dataset
from iil_studio.discovery.training_signal import fit_metrics
from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.tree import as_tree


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``iil-studio score``."""
    p.add_argument("files", nargs="+", metavar="[TREE.json] DATA",
                   help="a reward JSON and a dataset, or only the dataset with --expr")
    p.add_argument("--expr", default=None, help="score this expression instead of a reward file")
    p.add_argument("--json", type=Path, default=None, dest="json_path", help="write the figures here")


def run(args: argparse.Namespace) -> int:
    """Run ``iil-studio score``."""
    from iil_studio.symbolic.evaluate import evaluate

    want = 1 if args.expr is not None else 2
    if len(args.files) != want:
        usage = "score --expr TEXT DATA" if args.expr is not None else "score TREE.json DATA"
        raise RewardError(f"expected `{usage}`, got {len(args.files)} file argument(s)")
    dataset = load_dataset(args.files[-1])
    if args.expr is not None:
        from iil_studio.symbolic.text import parse

        tree = as_tree(parse(args.expr, dataset.inputs))
    else:
        from iil_studio.symbolic.files import load_reward

        reward, warning = load_reward(args.files[0]).reading(dataset.inputs, dataset.source, args.files[0])
        if warning is not None:
            print(f"iil-studio score: warning: {warning}", file=sys.stderr)
        tree = as_tree(reward)
    out_of_range = sorted(j for j in tree.variables() if j >= dataset.q)
    if out_of_range:
        raise RewardError(f"the tree uses input s{out_of_range[0]}, but {dataset.source} has {dataset.q} inputs")
    from iil_studio.symbolic.text import to_infix

    m = fit_metrics(evaluate(tree, dataset.X), dataset.cost)
    print(f"tree: {to_infix(tree, dataset.inputs)}")
    print(format_metrics("score", m))
    if args.json_path is not None:
        args.json_path.write_text(json.dumps({"tree": to_infix(tree, dataset.inputs), **m.as_dict()}, indent=2))
    return 0

