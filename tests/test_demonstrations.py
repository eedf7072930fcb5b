"""Demonstrations: a real (tiny) expert run writes a file that reloads; bad files are refused."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from iil_studio.cli import main
from iil_studio.demonstrations import (
    DemonstrationError,
    Demonstrations,
    bundled_demonstrations,
    load_demonstrations,
    save_demonstrations,
)
from iil_studio.symbolic.errors import RewardError


@pytest.fixture(scope="module")
def expert_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("expert")
    code = main(["expert", "--env", "InvertedPendulum-v5", "--steps", "1024", "--transitions", "300",
                 "--eval-episodes", "2", "--seed", "3", "--out", str(out), "--quiet"])
    assert code == 0
    return out


def test_expert_writes_demonstrations_and_teacher(expert_run, capsys):
    demos = load_demonstrations(expert_run / "InvertedPendulum-v5.npz")
    assert (expert_run / "InvertedPendulum-v5-teacher.zip").is_file()
    assert (expert_run / "InvertedPendulum-v5-teacher-vecnormalize.pkl").is_file()
    assert demos.n == 300 and demos.obs.shape == (300, 4) and demos.act.shape == (300, 1)
    assert demos.obs.dtype == np.float32 and demos.done.dtype == bool
    meta = demos.metadata
    assert meta["env_id"] == "InvertedPendulum-v5" and meta["seed"] == 3 and meta["steps_trained"] >= 1024
    assert meta["teacher_eval_episodes"] == 2 and meta["teacher_mean_return"] > 0 and meta["teacher_std_return"] >= 0
    assert meta["date"] and meta["teacher_hyperparameters"]["n_steps"] == 512
    assert demos.inputs.names == ("cart_position", "pole_angle", "cart_velocity", "pole_angular_velocity", "cart_force")
    # next_obs is the successor, and the next row starts from it unless the episode ended
    cont = ~demos.done[:-1]
    np.testing.assert_array_equal(demos.next_obs[:-1][cont], demos.obs[1:][cont])
    assert demos.done.sum() == meta["complete_episodes"] >= 1
    assert np.abs(demos.act).max() <= 3.0


def test_expert_records_again_from_a_saved_teacher(expert_run, tmp_path, capsys):
    code = main(["expert", "--env", "InvertedPendulum-v5", "--teacher", str(expert_run / "InvertedPendulum-v5-teacher.zip"),
                 "--transitions", "50", "--eval-episodes", "1", "--out", str(tmp_path), "--quiet"])
    assert code == 0
    printed = capsys.readouterr().out
    meta = json.loads(printed[: printed.rindex("}") + 1])
    again = load_demonstrations(tmp_path / "InvertedPendulum-v5.npz")
    assert again.n == 50 and meta["n_transitions"] == 50 and meta["steps_trained"] >= 1024
    assert not (tmp_path / "InvertedPendulum-v5-teacher.zip").exists()


def test_bundled_hopper_teacher_hops(tmp_path, capsys):
    """The shipped Hopper teacher is the one its demonstrations report: it hops the whole episode."""
    code = main(["expert", "--env", "iil_studio/HopperSparse-v0", "--teacher", "bundled", "--transitions", "200",
                 "--eval-episodes", "1", "--out", str(tmp_path), "--quiet"])
    assert code == 0
    meta = load_demonstrations(tmp_path / "Hopper-v5.npz").metadata
    shipped = load_demonstrations(bundled_demonstrations("Hopper-v5")).metadata
    assert meta["teacher_mean_return"] > 3000 and shipped["teacher_mean_return"] > 3000
    assert meta["steps_trained"] == shipped["steps_trained"]


@pytest.mark.parametrize(("env", "at_least"), [("Hopper-v5", 3000), ("HalfCheetah-v5", 5000), ("Walker2d-v5", 3500),
                                              ("Ant-v5", 2000)])
def test_shipped_locomotion_demonstrations_are_expert_and_match_their_task(env, at_least):
    from iil_studio.demonstrations import bundled_teacher
    from iil_studio.tasks import task_inputs

    demos = load_demonstrations(bundled_demonstrations(env))
    assert demos.n == 10_000 and demos.metadata["teacher_mean_return"] > at_least
    assert demos.obs.shape[1] + demos.act.shape[1] == task_inputs(env).size
    assert list(demos.metadata["obs_names"]) + list(demos.metadata["act_names"]) == list(task_inputs(env).names)
    teacher = bundled_teacher(env)
    assert teacher.with_name(f"{env}-teacher-vecnormalize.pkl").is_file()


def test_teacher_training_keeps_its_best_policy():
    from iil_studio.demonstrations.teacher import evaluate_teacher, train_teacher

    teacher = train_teacher("InvertedPendulum-v5", 4096, seed=0, progress_bar=False, eval_every=1024, eval_episodes=2)
    steps = [s for s, _ in teacher.evaluations]
    assert steps == [1024, 2048, 3072, 4096]  # training ends on an evaluation: no second one
    best_step, best_return = max(teacher.evaluations, key=lambda e: e[1])
    assert teacher.selected_step == best_step
    # The evaluation episodes are seeded: the restored policy scores exactly the best return.
    assert np.mean(evaluate_teacher(teacher, 2, seed=10_000)) == pytest.approx(best_return)


def test_expert_user_errors_exit_2(tmp_path, capsys):
    assert main(["expert", "--env", "Nope-v0", "--out", str(tmp_path)]) == 2
    assert "known tasks" in capsys.readouterr().err
    assert main(["expert", "--env", "InvertedPendulum-v5", "--teacher", str(tmp_path / "none.zip"),
                 "--out", str(tmp_path)]) == 2
    assert "no such teacher" in capsys.readouterr().err
    (tmp_path / "bad.zip").write_bytes(b"not a zip")
    assert main(["expert", "--env", "InvertedPendulum-v5", "--teacher", str(tmp_path / "bad.zip"),
                 "--out", str(tmp_path)]) == 2
    assert "not a Stable-Baselines3" in capsys.readouterr().err


def _teacher_copy(folder, stats=None):
    """The shipped Hopper teacher's zip in ``folder``, with ``stats`` (bytes) as its statistics file."""
    from iil_studio.demonstrations import bundled_teacher

    zip_path, pkl_path = folder / "Hopper-v5-teacher.zip", folder / "Hopper-v5-teacher-vecnormalize.pkl"
    zip_path.write_bytes(bundled_teacher("Hopper-v5").read_bytes())
    if stats is not None:
        pkl_path.write_bytes(stats)
    return zip_path, pkl_path


def test_a_teacher_without_its_statistics_is_refused(tmp_path, capsys):
    zip_path, pkl_path = _teacher_copy(tmp_path)
    assert main(["expert", "--env", "Hopper-v5", "--teacher", str(zip_path), "--transitions", "10",
                 "--eval-episodes", "1", "--out", str(tmp_path / "out"), "--quiet"]) == 2
    assert f"observation statistics {pkl_path} are missing" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_foreign_or_damaged_teacher_files_are_refused(tmp_path):
    from iil_studio.demonstrations import bundled_teacher
    from iil_studio.demonstrations.teacher import load_teacher

    with pytest.raises(DemonstrationError, match="not a Stable-Baselines3 model file .*no item named 'data'"):
        load_teacher(bundled_demonstrations("Hopper-v5"), "Hopper-v5")
    good = bundled_teacher("Hopper-v5").with_name("Hopper-v5-teacher-vecnormalize.pkl").read_bytes()
    zip_path, pkl_path = _teacher_copy(tmp_path, good[: len(good) // 2])
    with pytest.raises(DemonstrationError, match=f"{pkl_path}: not a readable VecNormalize.*truncated"):
        load_teacher(zip_path, "Hopper-v5")
    walker = bundled_teacher("Walker2d-v5").with_name("Walker2d-v5-teacher-vecnormalize.pkl")
    pkl_path.write_bytes(walker.read_bytes())
    with pytest.raises(DemonstrationError, match=r"not observation statistics for Hopper-v5 .*\(17,\) != \(11,\)"):
        load_teacher(zip_path, "Hopper-v5")


def test_a_teacher_of_another_algorithm_on_raw_observations_is_recorded(tmp_path, capsys):
    from stable_baselines3 import SAC

    model = SAC("MlpPolicy", "InvertedPendulum-v5", learning_starts=50, batch_size=32, seed=0, device="cpu")
    model.learn(100)
    zip_path = tmp_path / "sac.zip"
    model.save(zip_path)
    common = ["expert", "--env", "InvertedPendulum-v5", "--teacher", str(zip_path), "--transitions", "200",
              "--eval-episodes", "1", "--quiet"]
    # Whether it normalises is not in the zip: without statistics it must be said, not guessed.
    assert main([*common, "--out", str(tmp_path / "refused")]) == 2
    assert "its observation statistics" in capsys.readouterr().err and not (tmp_path / "refused").exists()
    assert main([*common, "--teacher-raw-observations", "--out", str(tmp_path / "out")]) == 0
    demos = load_demonstrations(tmp_path / "out" / "InvertedPendulum-v5.npz")
    assert demos.metadata["teacher_algorithm"].startswith("SAC ") and len(demos.obs) == 200
    act, _ = model.predict(demos.obs[:5], deterministic=True)
    np.testing.assert_allclose(demos.act[:5], act, atol=1e-5)  # one batch against one row at a time
    capsys.readouterr()
    # Only with --teacher: a trained teacher has its own statistics.
    assert main(["expert", "--env", "InvertedPendulum-v5", "--teacher-raw-observations", "--out", str(tmp_path)]) == 2
    assert "give it with --teacher" in capsys.readouterr().err
    assert main(["expert", "--env", "Hopper-v5", "--teacher", "bundled", "--teacher-raw-observations",
                 "--out", str(tmp_path / "bundled")]) == 2
    assert "the bundled teacher normalises" in capsys.readouterr().err and not (tmp_path / "bundled").exists()


@pytest.mark.parametrize("name", ["PPO", "A2C", "TRPO", "TD3", "DDPG", "TQC"])
def test_a_saved_model_loads_with_its_own_algorithm(tmp_path, name):
    import sb3_contrib
    import stable_baselines3

    from iil_studio.demonstrations.teacher import load_teacher

    cls = getattr(stable_baselines3, name, None) or getattr(sb3_contrib, name)
    cls("MlpPolicy", "InvertedPendulum-v5", device="cpu").save(tmp_path / "m.zip")
    assert type(load_teacher(tmp_path / "m.zip", "InvertedPendulum-v5", raw_observations=True).model) is cls


def test_a_model_that_is_no_policy_is_refused_by_its_class(tmp_path):
    from iil_studio.demonstrations.teacher import load_teacher

    path = tmp_path / "dqn.zip"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("data", json.dumps({"policy_class": {"__module__": "stable_baselines3.dqn.policies"}}))
    with pytest.raises(DemonstrationError, match="a policy of stable_baselines3.dqn.policies; a teacher is a model of "):
        load_teacher(path, "Hopper-v5", raw_observations=True)


def test_expert_refuses_a_negative_evaluation_interval(tmp_path, capsys):
    from iil_studio.demonstrations.teacher import train_teacher

    with pytest.raises(SystemExit) as stop:  # argparse's own exit
        main(["expert", "--env", "InvertedPendulum-v5", "--eval-every", "-1", "--out", str(tmp_path)])
    assert stop.value.code == 2
    assert "argument --eval-every: must be from 0 to" in capsys.readouterr().err
    with pytest.raises(ValueError, match="eval_every must be 0 or more"):
        train_teacher("InvertedPendulum-v5", 64, eval_every=-1, progress_bar=False)


def test_expert_checks_its_output_files_before_training(tmp_path, capsys):
    (tmp_path / "InvertedPendulum-v5-teacher.zip").mkdir()
    assert main(["expert", "--env", "InvertedPendulum-v5", "--steps", "512", "--out", str(tmp_path), "--quiet"]) == 2
    assert f"--out {tmp_path / 'InvertedPendulum-v5-teacher.zip'} is a folder, expected a file" in capsys.readouterr().err
    assert not (tmp_path / "InvertedPendulum-v5.npz").exists()


def test_expert_keeps_the_trained_teacher_when_recording_fails(tmp_path, monkeypatch, capsys):
    import iil_studio.demonstrations.teacher as teacher_module

    def fail(*args, **kwargs):
        raise OSError("recording failed")

    monkeypatch.setattr(teacher_module, "record_demonstrations", fail)
    assert main(["expert", "--env", "InvertedPendulum-v5", "--steps", "512", "--eval-every", "0", "--out", str(tmp_path),
                 "--quiet"]) == 2
    assert "recording failed" in capsys.readouterr().err
    assert teacher_module.load_teacher(tmp_path / "InvertedPendulum-v5-teacher.zip", "InvertedPendulum-v5").steps_trained >= 512


def _demos(n=20, **over):
    rng = np.random.default_rng(0)
    arrays = {"obs": rng.normal(size=(n, 4)), "act": rng.normal(size=(n, 1)), "next_obs": rng.normal(size=(n, 4)),
              "done": np.zeros(n, bool), "terminated": np.zeros(n, bool), "rewards": np.ones(n),
              "metadata": {"env_id": "InvertedPendulum-v5"}}
    arrays.update(over)
    return Demonstrations(**arrays)


def test_round_trip_keeps_arrays_and_metadata(tmp_path):
    demos = _demos(metadata={"env_id": "InvertedPendulum-v5", "note": "hand-made"})
    back = load_demonstrations(save_demonstrations(demos, tmp_path / "d.npz"))
    for name in ("obs", "act", "next_obs", "done", "terminated", "rewards"):
        np.testing.assert_array_equal(getattr(back, name), getattr(demos, name))
    assert back.metadata["note"] == "hand-made" and back.metadata["format"] == "iil_studio.demonstrations"


@pytest.mark.parametrize("content, match", [
    (b"\x00garbage\xff" * 50, "not a readable .npz"),
    (b"", "not a readable .npz"),
])
def test_corrupt_files_are_refused(tmp_path, content, match):
    (tmp_path / "d.npz").write_bytes(content)
    with pytest.raises(DemonstrationError, match=match):
        load_demonstrations(tmp_path / "d.npz")


def test_truncated_file_is_refused(tmp_path):
    path = save_demonstrations(_demos(), tmp_path / "d.npz")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DemonstrationError, match="not a readable"):
        load_demonstrations(path)


def test_foreign_npz_is_refused(tmp_path):
    np.savez(tmp_path / "cost.npz", obs=np.zeros((3, 4)), act=np.zeros((3, 1)), cost=np.zeros(3))
    with pytest.raises(DemonstrationError, match="not an iIL Studio demonstrations file"):
        load_demonstrations(tmp_path / "cost.npz")
    np.savez(tmp_path / "other.npz", metadata=np.array(json.dumps({"format": "something else"})))
    with pytest.raises(DemonstrationError, match="metadata format"):
        load_demonstrations(tmp_path / "other.npz")
    np.savez(tmp_path / "json.npz", metadata=np.array("{not json"))
    with pytest.raises(DemonstrationError, match="not valid JSON"):
        load_demonstrations(tmp_path / "json.npz")


def test_missing_array_is_named(tmp_path):
    path = save_demonstrations(_demos(), tmp_path / "d.npz")
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files if k != "next_obs"}
    np.savez(path, **arrays)
    with pytest.raises(DemonstrationError, match="missing array.*next_obs"):
        load_demonstrations(path)


@pytest.mark.parametrize("over, match", [
    ({"obs": np.zeros((20, 5)), "next_obs": np.zeros((20, 5))}, "has 4 observation entries, the data has 5"),
    ({"act": np.zeros((19, 1))}, "act has shape"),
    ({"next_obs": np.zeros((20, 3))}, "next_obs has shape"),
    ({"obs": np.zeros(20)}, "must be 2-D"),
    ({"rewards": np.ones((20, 2))}, "rewards has shape"),
    ({"obs": np.full((20, 4), np.nan)}, "obs holds 80 NaN"),
    # finite in float64, inf once stored as float32
    ({"obs": np.where(np.arange(80).reshape(20, 4) == 29, 1e39, 0.0)}, "obs holds 1 NaN, inf or beyond-float32.*row 7"),
    ({"rewards": np.full(20, -5e38)}, "rewards holds 20 NaN, inf or beyond-float32"),
    ({"done": np.full(20, 2)}, "only 0/1"),
    ({"terminated": np.ones(20, bool)}, "terminated but not done"),
    ({"metadata": {}}, "env_id"),
    ({"metadata": {"env_id": "InvertedPendulum-v5", "obs_names": ["a"]}}, "must list 4 names"),
    ({"obs": np.zeros((0, 4)), "act": np.zeros((0, 1)), "next_obs": np.zeros((0, 4)),
      "done": np.zeros(0, bool), "terminated": np.zeros(0, bool), "rewards": np.zeros(0)}, "no transitions"),
])
def test_wrong_shapes_and_values_are_refused(tmp_path, over, match):
    with pytest.raises(DemonstrationError, match=match):
        _demos(**over)


def test_bundled_inverted_pendulum_is_an_expert():
    path = bundled_demonstrations("InvertedPendulum-v5")
    demos = load_demonstrations(path)
    assert path.stat().st_size < 400_000
    assert demos.n == 10_000 and demos.metadata["teacher_mean_return"] >= 950
    # an expert keeps the pole up: every recorded episode reaches the time limit
    assert not demos.terminated.any() and demos.rewards.sum() == demos.n


def test_no_bundled_demonstrations_is_a_clear_error(tmp_path, monkeypatch):
    import iil_studio.demonstrations as demonstrations

    assert bundled_demonstrations("iil_studio/AntSparse-v0").name == "Ant-v5.npz"
    assert bundled_demonstrations("iil_studio/HopperSparse-v0").name == "Hopper-v5.npz"
    # Every task ships demonstrations now; an installation without them must still say what to do.
    monkeypatch.setattr(demonstrations, "bundled_folder", lambda: tmp_path)
    with pytest.raises(DemonstrationError, match="no demonstrations ship for Ant-v5.*iil-studio expert --env Ant-v5"):
        bundled_demonstrations("iil_studio/AntSparse-v0")
    with pytest.raises(DemonstrationError, match="no teacher ships for Ant-v5"):
        demonstrations.bundled_teacher("Ant-v5")
    with pytest.raises(RewardError, match="unknown task"):
        bundled_demonstrations("Pong-v5")


def test_directory_and_missing_paths(tmp_path):
    with pytest.raises(DemonstrationError, match="is a folder"):
        load_demonstrations(tmp_path)
    with pytest.raises(DemonstrationError, match="no such file"):
        load_demonstrations(tmp_path / "none.npz")
    assert zipfile.is_zipfile(bundled_demonstrations("InvertedPendulum-v5"))
