"""The iil-studio command: help, exit codes, discover / score / show on real files."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from iil_studio.cli import SUBCOMMANDS, main
from iil_studio.symbolic.files import load_reward


def cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "iil_studio.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture
def data_csv(tmp_path):
    rng = np.random.default_rng(0)
    X = rng.normal(size=(800, 3))
    y = X[:, 0] * X[:, 1]
    path = tmp_path / "d.csv"
    rows = ["height,speed,angle,cost"] + [",".join(f"{v:.17g}" for v in (*x, c)) for x, c in zip(X, y)]
    path.write_text("\n".join(rows) + "\n")
    return path


def test_help_lists_every_subcommand():
    out = cli("--help")
    assert out.returncode == 0
    for name in SUBCOMMANDS:
        assert name in out.stdout


def test_unknown_flag_and_missing_command_exit_2():
    assert cli("--frobnicate").returncode == 2
    assert cli("discover", "--frobnicate").returncode == 2
    assert main([]) == 2


def test_discover_then_score(tmp_path, data_csv):
    out_tree, metrics = tmp_path / "t.json", tmp_path / "m.json"
    res = cli("discover", str(data_csv), "--budget-seconds", "60", "--seed", "0", "--flat", "--ops", "add,sub,mul,sin",
              "--out", str(out_tree), "--json", str(metrics), "--quiet")
    assert res.returncode == 0, res.stderr
    assert "held-out" in res.stdout and "RMSE" in res.stdout
    saved = load_reward(out_tree)
    assert saved.inputs.names == ("height", "speed", "angle")
    m = json.loads(metrics.read_text())
    assert m["metrics"]["holdout"]["r"] > 0.999 and m["history"]
    res = cli("score", str(out_tree), str(data_csv), "--json", str(tmp_path / "s.json"))
    assert res.returncode == 0, res.stderr
    assert json.loads((tmp_path / "s.json").read_text())["r"] > 0.999


def test_score_expression(data_csv):
    res = cli("score", "--expr", "height * speed", str(data_csv))
    assert res.returncode == 0, res.stderr
    assert "R 1.000000" in res.stdout and "on 0.00%" in res.stdout


@pytest.mark.parametrize(
    "args, message",
    [
        (["score", "--expr", "height * (speed", "DATA"], "position"),
        (["score", "--expr", "frobnicate(height)", "DATA"], "unknown"),
        (["score", "--expr", "height", "missing.csv"], "no such file"),
        (["score", "DATA"], "expected `score TREE.json DATA`"),
        (["score", "DATA", "DATA"], "reward file"),
        (["discover", "missing.npz", "--quiet"], "no such file"),
        (["discover", "--quiet"], "DATA file or --demo"),
        (["discover", "DATA", "--ops", "add,frob", "--quiet"], "unknown operator"),
        (["show", "--expr", "max(s0)"], "max takes 2 arguments"),
        (["show", "--expr", "+".join(["s0"] * 600)], "levels deep"),
        (["train", "--steps", "1e400"], "must be from 1 to"),
        (["train", "--steps", "2.5e0"], "is not a whole number"),
        (["train", "--steps", "1e99"], "must be from 1 to"),
        (["train", "--seed", "-1"], "a seed is from 0"),
        (["train", "--discovery-seconds", "0"], "finite number above 0"),
        (["train", "--session", "", "--steps", "100"], "is not allowed"),
        (["bench", "--seeds", ","], "empty entry"),
        (["bench", "--methods", "ppo,ppo"], "more than once"),
        (["bench", "--envs", "InvertedPendulum-v5", "--methods", "iil-r", "--beta-final", "0.3"], "go together"),
        (["bench", "--envs", "InvertedPendulum-v5", "--beta-final", "0.3", "--beta-decay", "9", "9"], "0 <= start < end"),
        (["train", "--beta-decay", "5", "-1"], "must be from 0"),
        (["bench", "--out", "DATA/inside", "--envs", "InvertedPendulum-v5", "--methods", "ppo"], "Not a directory"),
        (["discover", "DATA", "--budget-seconds", "nan", "--quiet"], "finite number above 0"),
        (["discover", "DATA", "--iterations", "-5", "--quiet"], "must be from 1"),
        # Refused before the search or the teacher's recording, whose result they would lose.
        (["discover", "DATA", "--checkpoint", "DATA/state.pt", "--quiet"], "is a file, not a folder"),
        (["discover", "DATA", "--out", "DATA", "--json", "DATA/x/m.json", "--quiet"], "--json"),
        (["expert", "--env", "InvertedPendulum-v5", "--teacher", "bundled", "--out", "DATA/x"], "is a file, not a"),
        (["expert", "--env", "InvertedPendulum-v5", "--teacher", "bundled", "--out", "DATA"], "is a file, expected"),
        (["expert", "--env", "InvertedPendulum-v5", "--eval-every", "-1", "--out", "DATA/x"], "must be from 0 to"),
    ],
)
def test_user_errors_are_one_line_and_exit_2(args, message, data_csv):
    args = [str(data_csv) + a[4:] if a.startswith("DATA") else a for a in args]
    res = cli(*args)
    assert res.returncode == 2, (res.stdout, res.stderr)
    assert message in res.stderr
    assert "Traceback" not in res.stderr


def test_show_prints_every_form():
    res = cli("show", "--expr", "greater_than(height, 1.2) * 0.5 + sin(speed)", "--inputs", "height,speed")
    assert res.returncode == 0, res.stderr
    for part in ("infix:", "prefix:", "latex:", "simplified:", "root.0.0", "explanation"):
        assert part in res.stdout


def test_checkpoint_resume_and_warm_start(tmp_path, data_csv):
    state, tree = tmp_path / "s.pt", tmp_path / "t.json"
    common = ["--flat", "--ops", "add,sin,cos", "--quiet", "--budget-seconds", "60"]
    res = cli("discover", str(data_csv), "--iterations", "2", "--checkpoint", str(state), "--out", str(tree), *common)
    assert res.returncode == 0, res.stderr
    assert "2 iterations" in res.stdout and state.exists()
    res = cli("discover", str(data_csv), "--iterations", "1", "--resume", str(state), *common)
    assert res.returncode == 0, res.stderr
    assert "3 iterations" in res.stdout
    res = cli("discover", str(data_csv), "--iterations", "1", "--warm-start", str(tree), *common)
    assert res.returncode == 0, res.stderr
    (tmp_path / "bad.pt").write_text("not a state")
    res = cli("discover", str(data_csv), "--resume", str(tmp_path / "bad.pt"), *common)
    assert res.returncode == 2 and "not a readable discovery state" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    # The same width with other values is other data: the saved search is not passed off as a search of it.
    other = tmp_path / "other.csv"
    lines = data_csv.read_text().splitlines()
    other.write_text("\n".join([lines[0], *lines[1:][::-1][:500]]) + "\n")
    res = cli("discover", str(other), "--iterations", "1", "--resume", str(state), *common)
    assert res.returncode == 2 and "saved on other data" in res.stderr, res.stderr


def test_score_reads_the_columns_by_the_reward_files_input_names(tmp_path, capsys):
    from iil_studio.symbolic.files import save_reward
    from iil_studio.symbolic.text import parse
    from iil_studio.symbolic.tree import InputSpace

    rng = np.random.default_rng(0)
    h, s = rng.random(300), rng.random(300)
    (tmp_path / "d.csv").write_text("height,speed,cost\n" + "".join(f"{a},{b},{b}\n" for a, b in zip(h, s)))
    np.savez(tmp_path / "unnamed.npz", X=np.stack([h, s], axis=1), y=s)
    saved = InputSpace(("speed", "height"))
    save_reward(tmp_path / "speed.json", parse("speed", saved), saved)
    assert main(["score", str(tmp_path / "speed.json"), str(tmp_path / "d.csv")]) == 0
    out = capsys.readouterr().out
    assert "tree: speed" in out and "R 1.000000" in out
    other = InputSpace(("speed", "angle"))
    save_reward(tmp_path / "angle.json", parse("angle * speed", other), other)
    assert main(["score", str(tmp_path / "angle.json"), str(tmp_path / "d.csv")]) == 2
    assert f"reads inputs (speed, angle); {tmp_path / 'd.csv'} has (height, speed), without angle" in capsys.readouterr().err
    # Data without names: nothing to match, the columns are read by position.
    assert main(["score", str(tmp_path / "speed.json"), str(tmp_path / "unnamed.npz")]) == 0
    captured = capsys.readouterr()
    assert "has no input names; the reward reads the columns by position" in captured.err and "tree: s0" in captured.out


def test_warm_start_reads_the_columns_by_the_reward_files_input_names(tmp_path, capsys):
    from iil_studio.symbolic.files import save_reward
    from iil_studio.symbolic.text import parse
    from iil_studio.symbolic.tree import InputSpace

    rng = np.random.default_rng(0)
    h, s = rng.normal(size=400), rng.normal(size=400)
    cost = np.sin(s) * np.cos(h) + s
    data = tmp_path / "d.csv"
    data.write_text("height,speed,cost\n" + "".join(f"{a:.17g},{b:.17g},{c:.17g}\n" for a, b, c in zip(h, s, cost)))
    # Saved with the columns the other way round: by position the tree would read height as speed.
    saved = InputSpace(("speed", "height"))
    save_reward(tmp_path / "warm.json", parse("sin(speed) * cos(height) + speed", saved), saved)
    out = tmp_path / "best.json"
    common = ["--flat", "--ops", "add,mul,sin,cos", "--quiet", "--budget-seconds", "60", "--iterations", "1"]
    assert main(["discover", str(data), "--warm-start", str(tmp_path / "warm.json"), "--out", str(out), *common]) == 0
    best = load_reward(out)
    assert best.inputs.names == ("height", "speed")
    from iil_studio.symbolic.evaluate import evaluate

    np.testing.assert_allclose(evaluate(best.reward, np.stack([h, s], axis=1)), cost, rtol=1e-5, atol=1e-5)
    capsys.readouterr()
    other = InputSpace(("speed", "angle"))
    save_reward(tmp_path / "angle.json", parse("angle * speed", other), other)
    assert main(["discover", str(data), "--warm-start", str(tmp_path / "angle.json"), *common]) == 2
    assert f"reads inputs (speed, angle); {data} has (height, speed), without angle" in capsys.readouterr().err


def test_a_hierarchical_reward_file_reads_other_data_by_name():
    from iil_studio.symbolic.files import RewardFile
    from iil_studio.symbolic.text import parse
    from iil_studio.symbolic.tree import HierarchicalReward, InputSpace

    saved = InputSpace(("speed", "height", "angle"))
    reward = HierarchicalReward(parse("greater_than(x1, angle)", saved, max_ref=1), (parse("speed + 2 * height", saved),),
                                n_inputs=3)
    data = InputSpace(("angle", "torque", "height", "speed"))
    moved, warning = RewardFile(reward, saved).reading(data, "data", "r.json")
    assert warning is None and isinstance(moved, HierarchicalReward) and moved.n_inputs == 4
    assert moved.hi.prefix() == parse("greater_than(x1, angle)", data, max_ref=1).prefix()
    assert moved.lo[0].prefix() == parse("speed + 2 * height", data).prefix()
    # The same reward on unnamed data keeps its indices and says so.
    same, warning = RewardFile(reward, saved).reading(InputSpace.default(3), "plain.npz", "r.json")
    assert same is reward and warning == "plain.npz has no input names; the reward reads the columns by position"
