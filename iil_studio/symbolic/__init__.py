"""The symbolic reward language: operators, trees, evaluation, explanations, text, files, edits.

Usable on its own::

    from iil_studio.symbolic import parse, evaluate
    tree = parse("greater_than(s0, 1.2) * 0.5 + sin(s3)")
    values = evaluate(tree, X)          # X: (N, q) array of (obs, act) rows
"""

from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.evaluate import BatchEvaluator, StepEvaluator, compile_step, evaluate, evaluate_naive
from iil_studio.symbolic.explain import StepExplainer, explain, explanation_size
from iil_studio.symbolic.files import RewardFile, load_reward, save_reward
from iil_studio.symbolic.operators import OPERATOR_NAMES, OPERATORS, PAPER_CONSTANTS, Operator
from iil_studio.symbolic.text import parse, to_infix, to_latex, to_sympy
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
    TreeRules,
    Var,
    as_tree,
    format_path,
    parse_path,
)

__all__ = [
    "BatchEvaluator",
    "RewardFile",
    "StepEvaluator",
    "StepExplainer",
    "compile_step",
    "evaluate",
    "evaluate_naive",
    "explain",
    "explanation_size",
    "load_reward",
    "parse",
    "save_reward",
    "to_infix",
    "to_latex",
    "to_sympy",
    "OPERATORS",
    "OPERATOR_NAMES",
    "PAPER_CONSTANTS",
    "Const",
    "HierarchicalReward",
    "InputSpace",
    "Op",
    "Operator",
    "Path",
    "Ref",
    "Reward",
    "RewardError",
    "Token",
    "Tree",
    "TreeRules",
    "Var",
    "as_tree",
    "format_path",
    "parse_path",
]
