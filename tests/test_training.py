"""The training loop (Algorithm 2), its sessions and its recording, with real short training."""

from __future__ import annotations

import json
import math
import os
import platform
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from iil_studio.rollouts import Rollout, RolloutError, load_rollout
from iil_studio.symbolic.errors import RewardError as RewardErrorLike
from iil_studio.symbolic.explain import explain
from iil_studio.symbolic.text import parse
from iil_studio.symbolic.tree import as_tree
from iil_studio.tasks import get_task, task_inputs
from iil_studio.training import (
    CommandFailed,
    Finished,
    Metrics,
    NewRewardVersion,
    Pause,
    Resume,
    RolloutSnapshot,
    Session,
    SessionError,
    StageChanged,
    Stop,
    SwapReward,
    TrainConfig,
    TrainingError,
    TrainingLoop,
)
from iil_studio.training.loop import EXPLANATION_SAMPLES

PENDULUM = "InvertedPendulum-v5"
FAST = dict(n_steps=256, batch_size=64, epoch_steps=256, warmup_steps=512, discovery_seconds=2.0,
            refit_seconds=1.0, discriminator_rounds=10, refit_rounds=5, checkpoint_every=2)


def fast_config(**kw) -> TrainConfig:
    return TrainConfig(**{"env": PENDULUM, "method": "iil-re", "steps": 1024, "refit_every": 2, **FAST, **kw})


def send_at(loop: TrainingLoop, step: int, command) -> None:
    """Send ``command()`` to ``loop`` when it reports the metrics of ``step``."""
    loop.subscribe(lambda e: loop.send(command()) if isinstance(e, Metrics) and e.step == step else None)


class Log:
    """Collects a loop's events."""

    def __init__(self, loop: TrainingLoop) -> None:
        self.events: list = []
        loop.subscribe(self.events.append)

    def of(self, kind) -> list:
        return [e for e in self.events if isinstance(e, kind)]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """One real iil-re run on InvertedPendulum with a session, shared by several tests."""
    root = tmp_path_factory.mktemp("sessions")
    cfg = fast_config(explanation_statistics="refit", bonus_statistics="refit", explanation_gate=True)
    session = Session.create("pendulum", cfg.to_dict(), root)
    loop = TrainingLoop(cfg, session)
    log = Log(loop)
    loop.whitening = []  # the explanation entries' statistics as each new version is swapped in
    loop.bonus_statistics = []  # and the bonus normaliser's

    def note_whitening(event) -> None:
        if isinstance(event, NewRewardVersion):
            rms = loop.venv.obs_rms
            obs, act = loop.buffer.latest(EXPLANATION_SAMPLES)
            loop.whitening.append((event.reward, rms.mean.copy(), rms.var.copy(), np.concatenate((obs, act), 1)))
            loop.bonus_statistics.append(loop.reward_wrappers[0].get_statistics())

    loop.subscribe(note_whitening)
    reason = loop.run()
    return loop, session, log, reason, root


def test_run_goes_through_the_stages_and_finishes(trained):
    loop, session, log, reason, _ = trained
    assert reason == "done" and loop.step >= 1024
    stages = [e.stage for e in log.of(StageChanged)]
    for stage in ("expert cost", "discovery", "agent", "finished"):
        assert stage in stages
    assert stages.index("expert cost") < stages.index("discovery") < stages.index("agent")
    assert log.of(Finished)[-1].reason == "done"


def test_reward_versions_are_numbered_stored_and_refit(trained):
    loop, session, log, _, _ = trained
    versions = log.of(NewRewardVersion)
    assert [v.version for v in versions] == list(range(1, len(versions) + 1))
    assert versions[0].source == "discovery" and len(versions) >= 2 and versions[1].source == "refit"
    assert 0 < versions[0].fit["R"] <= 1 and 0 <= versions[0].fit["disagreement"] <= 1
    stored = session.reward_versions()
    assert [v.version for v in stored] == [v.version for v in versions]
    assert stored[-1].reward == versions[-1].reward
    assert stored[1].metadata["parent"] == 1 and stored[1].metadata["changes"]
    # A refit stores the search's R of its tree and of the tree it replaced (never higher).
    assert "search_r" not in stored[0].metadata
    assert 0 < stored[1].metadata["search_r_replaced"] <= stored[1].metadata["search_r"] <= 1


def test_each_new_tree_sets_the_whitening_of_its_explanations(trained):
    loop, _, _, _, _ = trained
    layout = loop.reward_wrappers[0].explanation_layout
    n, p = layout.obs_dim, layout.explanation_size
    assert len(loop.whitening) >= 2
    for reward, mean, var, x in loop.whitening:
        e = explain(reward, x.astype(np.float64))
        for w in range(layout.window):
            np.testing.assert_allclose(mean[n + w * p : n + (w + 1) * p], e.mean(0), rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(var[n + w * p : n + (w + 1) * p], e.var(0), rtol=1e-9, atol=1e-12)
    # Sessions written before the setting existed kept running statistics, the default, and read so.
    legacy = {k: v for k, v in loop.config.to_dict().items() if k != "explanation_statistics"}
    assert TrainConfig.from_dict(legacy).explanation_statistics == TrainConfig().explanation_statistics == "running"
    assert loop.config.explanation_statistics == "refit"


def test_a_gated_agent_opens_the_gate_on_its_explanations(trained):
    loop, _, _, _, _ = trained
    gate = loop.model.policy.features_extractor.gate
    assert gate is not None and gate.shape == (32,)
    assert 0 < float(gate.detach().abs().max()) < 1  # it started at zero and PPO's updates moved it
    legacy = {k: v for k, v in loop.config.to_dict().items() if k != "explanation_gate"}
    assert TrainConfig.from_dict(legacy).explanation_gate is False


def test_each_new_tree_sets_the_normalisation_of_its_bonus(trained):
    from iil_studio.agent.symbolic_reward import bonus_return_statistics
    from iil_studio.symbolic.evaluate import evaluate

    loop, _, _, _, _ = trained
    assert len(loop.bonus_statistics) == len(loop.whitening) >= 2
    for (reward, _, _, x), stats in zip(loop.whitening, loop.bonus_statistics, strict=True):
        want = bonus_return_statistics(evaluate(reward, x.astype(np.float64)), 0.99)
        np.testing.assert_allclose(stats[1:], want, rtol=1e-9)
        assert stats[3] == x.shape[0] > 0
    legacy = {k: v for k, v in loop.config.to_dict().items() if k != "bonus_statistics"}
    # Sessions written before the setting existed ran with running statistics, and read so.
    assert TrainConfig.from_dict(legacy).bonus_statistics == "running"
    assert TrainConfig().bonus_statistics == "refit"
    assert TrainConfig.from_dict(TrainConfig().to_dict()).bonus_statistics == "refit"


def test_state_only_trees_never_read_the_action(tmp_path):
    cfg = fast_config(method="iil-r", steps=768, refit_every=1, reward_inputs="state")
    session = Session.create("state-only", cfg.to_dict(), tmp_path)
    TrainingLoop(cfg, session).run()
    versions = session.reward_versions()
    n_obs = len(get_task(PENDULUM).obs_names)  # the inputs are (s, a): the action comes after
    assert len(versions) >= 2
    leaves = [as_tree(v.reward).variables() for v in versions]
    assert any(leaves) and all(max(v, default=-1) < n_obs for v in leaves)
    assert TrainConfig.from_dict(session.config).reward_inputs == "state"


def test_running_bonus_statistics_carry_over_a_swap():
    cfg = fast_config(method="iil-r", steps=768, refit_every=1, bonus_statistics="running")
    loop = TrainingLoop(cfg)
    seen = []
    loop.subscribe(lambda e: seen.append(loop.reward_wrappers[0].get_statistics())
                   if isinstance(e, NewRewardVersion) else None)
    loop.run()
    # The first tree starts from fresh statistics; every later one keeps the count so far.
    assert len(seen) >= 2 and seen[0][1:] == [0.0, 1.0, 1e-4]
    assert all(later[3] > 256 for later in seen[1:])


def test_running_explanation_statistics_are_left_to_vecnormalize(tmp_path):
    cfg = fast_config(steps=512, refit_every=100)
    loop = TrainingLoop(cfg)
    seen = []
    loop.subscribe(lambda e: seen.append(loop.venv.obs_rms.var.copy()) if isinstance(e, NewRewardVersion) else None)
    loop.run()
    layout = loop.reward_wrappers[0].explanation_layout
    # The warm-up ran without a tree: all-zero explanations, whose running variance is ~0.
    assert seen and np.all(seen[0][layout.obs_dim:] < 1e-3)


def test_metrics_and_rollouts_know_their_reward_version(trained):
    loop, session, log, _, _ = trained
    rows = session.metrics()
    assert len(rows) == len(log.of(Metrics)) >= 4
    assert [r["step"] for r in rows] == sorted(r["step"] for r in rows)
    for key in ("task_return", "augmented_return", "R", "RMSE", "disagreement", "fps", "reward_version"):
        assert key in rows[-1], key
    # PPO's update diagnostics: none before the first update, then the update before each row.
    assert not any(k.startswith("train/") for k in rows[0])
    for row in rows[1:]:
        for key in ("train/approx_kl", "train/clip_fraction", "train/value_loss", "train/entropy_loss",
                    "train/explained_variance", "train/std"):
            assert math.isfinite(row[key]), (row["epoch"], key)
    assert len({r["train/value_loss"] for r in rows[1:]}) == len(rows) - 1  # a new update each epoch
    snaps = log.of(RolloutSnapshot)
    assert snaps and snaps[-1].path is not None and snaps[-1].path.exists()
    snap = snaps[-1]
    assert snap.bonus.shape == (snap.rollout.length,)
    assert snap.channels.shape[1] == snap.rollout.length and len(snap.channel_paths) == snap.channels.shape[0]
    back = load_rollout(snap.path)
    np.testing.assert_array_equal(back.qpos, snap.rollout.qpos)
    assert back.reward_version.min() >= 1
    # The version recorded with each step is one that was in force when the step ran.
    assert set(np.unique(back.reward_version)) <= {v.version for v in log.of(NewRewardVersion)}


def test_recording_is_readable_by_rerun(trained):
    _, session, _, _, _ = trained
    parts = session.recording_parts()
    assert len(parts) == 1 and parts[0].stat().st_size > 1000
    rerun = Path(sys.executable).with_name("rerun")
    out = subprocess.run([str(rerun), "rrd", "stats", str(parts[0])], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    text = out.stdout + out.stderr
    assert session.recording_id in text
    # Read back: the scalars, each version's tree as text, the poses and explanation channels.
    for entity in ("/metrics/task_return", "/metrics/R", "/metrics/RMSE", "/metrics/disagreement",
                   "/reward/tree", "/rollout/bodies", "/rollout/skeleton", "/rollout/bonus", "/rollout/explanations/"):
        assert entity in text, entity


def test_resume_continues_where_it_stopped(trained, tmp_path):
    _, session, _, _, root = trained
    copy = tmp_path / "pendulum"
    shutil.copytree(session.folder, copy)
    resumed_session = Session.open(copy)
    before = resumed_session.metrics()
    loop = TrainingLoop.resume(resumed_session, steps=1536)
    assert loop.step == before[-1]["step"]
    assert loop.version == resumed_session.latest_reward().version
    log = Log(loop)
    assert loop.run() == "done"
    after = resumed_session.metrics()
    new = after[len(before):]
    assert new and new[0]["step"] > before[-1]["step"] and loop.step >= 1536
    assert len(resumed_session.recording_parts()) == 2
    # Versions continue from the stored ones (no renumbering from 1).
    assert all(v.version > before[-1]["reward_version"] for v in log.of(NewRewardVersion))


def test_a_session_records_the_code_it_ran_on(tmp_path):
    from importlib import metadata

    import iil_studio

    session = Session.create("code", fast_config().to_dict(), tmp_path)
    software = json.loads((session.folder / "session.json").read_text())["software"]
    assert software["iil_studio"] == iil_studio.__version__ and software["python"] == platform.python_version()
    for dist in ("torch", "stable-baselines3", "gymnasium", "mujoco", "numpy"):
        assert software[dist] == metadata.version(dist), dist
    root = Path(iil_studio.__file__).resolve().parent.parent
    if (root / ".git").exists() and shutil.which("git"):
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
        assert software["commit"] == head and isinstance(software["modified"], bool)
    else:  # installed from a wheel: no checkout of its own
        assert software["commit"] is None and software["modified"] is None


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_only_a_checkout_of_its_own_gives_a_commit(tmp_path):
    from iil_studio.provenance import _git_commit

    outer = tmp_path / "outer checkout"  # a space in the path, as in many home folders
    (outer / "pkg").mkdir(parents=True)
    none = {"commit": None, "modified": None}
    assert _git_commit(outer) == none  # not a repository
    git = ["git", "-C", str(outer), "-c", "user.name=t", "-c", "user.email=t@example.org"]
    subprocess.run(["git", "init", "-q", str(outer)], check=True)
    (outer / "f.txt").write_text("a")
    subprocess.run([*git, "add", "f.txt"], check=True)
    subprocess.run([*git, "commit", "-qm", "first"], check=True)
    head = subprocess.run([*git, "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
    assert _git_commit(outer) == {"commit": head, "modified": False}
    (outer / "f.txt").write_text("b")
    assert _git_commit(outer) == {"commit": head, "modified": True}
    # A package folder inside someone else's repository (a venv in a project) has no commit.
    assert _git_commit(outer / "pkg") == none


def test_a_resume_on_other_code_names_that_code(trained, tmp_path, monkeypatch):
    import iil_studio.training.loop as loop_module

    _, session, _, _, _ = trained
    same, other = tmp_path / "same", tmp_path / "other"
    shutil.copytree(session.folder, same)
    shutil.copytree(session.folder, other)
    TrainingLoop.resume(Session.open(same)).session.release()
    assert all("software" not in e for e in Session.open(same).events() if e["kind"] == "resume")
    created = Session.open(other).data["software"]
    changed = {**created, "commit": "0" * 40, "torch": "9.9.9"}
    monkeypatch.setattr(loop_module, "code_provenance", lambda: dict(changed))
    TrainingLoop.resume(Session.open(other)).session.release()
    resumed = Session.open(other)
    assert [e["software"] for e in resumed.events() if e["kind"] == "resume"] == [changed]
    assert resumed.data["software"] == created  # what it was created with stays


@pytest.mark.parametrize("name", ["state.json", "agent.zip", "vecnormalize.pkl", "expert_cost.pt", "policy_buffer.npz",
                                  "discovery.pt"])
def test_a_damaged_checkpoint_file_is_named_and_nothing_stored_changes(trained, tmp_path, name):
    _, session, _, _, _ = trained
    copy = tmp_path / "damaged"
    shutil.copytree(session.folder, copy)
    (copy / "checkpoints" / "latest" / name).write_bytes(b"garbage")
    before = {p: p.read_bytes() for p in copy.rglob("*") if p.is_file()}
    with pytest.raises(TrainingError, match=f"checkpoint file {name} is unreadable"):
        TrainingLoop.resume(Session.open(copy), steps=4096)  # a new budget must not be stored either
    assert {p: p.read_bytes() for p in copy.rglob("*") if p.is_file()} == before


def _files(folder: Path) -> dict[Path, bytes]:
    return {p: p.read_bytes() for p in folder.rglob("*") if p.is_file() and p.name != ".lock"}


def _resume_is_refused(trained, folder: Path, damage: str, match: str) -> None:
    """Copy the trained session to ``folder``, delete its checkpoint file ``damage``, and
    check that a resume is refused with ``match`` and changes no stored byte."""
    shutil.copytree(trained[1].folder, folder)
    (folder / "checkpoints" / "latest" / damage).unlink()
    before = _files(folder)
    with pytest.raises(TrainingError, match=match):
        TrainingLoop.resume(Session.open(folder), steps=4096)
    assert _files(folder) == before


def test_a_checkpoint_that_lacks_a_file_it_listed_is_refused(trained, tmp_path):
    _resume_is_refused(trained, tmp_path / "lacking", "policy_buffer.npz", "lacks policy_buffer.npz")


def test_a_session_that_trained_is_never_started_over_without_its_checkpoint(trained, tmp_path):
    _, session, _, _, _ = trained
    _resume_is_refused(trained, tmp_path / "no-state", "state.json", "has trained .* no complete checkpoint")
    # A crash inside the checkpoint swap (the latest moved aside, the new one not yet in
    # place) is recovered from the previous checkpoint.
    crashed = tmp_path / "mid-swap"
    shutil.copytree(session.folder, crashed)
    (crashed / "checkpoints" / "latest").rename(crashed / "checkpoints" / ".previous")
    step = json.loads((crashed / "checkpoints" / ".previous" / "state.json").read_text())["step"]
    loop = TrainingLoop.resume(Session.open(crashed))
    assert loop.step == step and loop.recorders[0].episodes > 0 and loop.recorders[0].training_step == step
    loop.session.release()


def test_one_process_at_a_time_writes_a_session(trained, tmp_path):
    _, session, _, _, _ = trained
    copy = tmp_path / "busy"
    shutil.copytree(session.folder, copy)
    holder = Session.open(copy)
    holder.acquire()
    before = _files(copy)
    with pytest.raises(SessionError, match="in use by another process"):
        TrainingLoop.resume(Session.open(copy), steps=4096)
    assert _files(copy) == before
    holder.release()
    loop = TrainingLoop.resume(Session.open(copy), steps=4096)
    with pytest.raises(SessionError, match="in use"):
        Session.open(copy).acquire()
    loop.session.release()


def test_the_studio_training_process_of_a_session_in_use_reports_the_refusal(tmp_path):
    from iil_studio.studio.channel import TrainingProcess

    cfg = fast_config(method="ppo", steps=256)
    session = Session.create("held", cfg.to_dict(), tmp_path)
    session.acquire()  # a `train` of it is running
    before = _files(session.folder)
    process = TrainingProcess(session.folder, warm_kernels=False)
    process.start()
    for _ in range(1200):  # up to two minutes
        if not process.alive:
            break
        list(process.poll(timeout=0.1))  # a child's exit waits for its queued events to be read
    list(process.poll(timeout=5))
    assert process.exited is not None and process.exited.reason == "error"
    assert "in use by another process" in process.exited.detail
    assert _files(session.folder) == before
    session.release()


def test_a_killed_training_process_is_reported_to_the_studio(tmp_path):
    from iil_studio.studio.channel import TrainingProcess

    cfg = fast_config(method="iil-r", warmup_steps=1_000_000)
    session = Session.create("killed", cfg.to_dict(), tmp_path)
    process = TrainingProcess(session.folder, warm_kernels=False)
    process.start()
    seen = []
    for _ in range(600):  # until it is in its warm-up, at most a minute
        seen += list(process.poll(timeout=0.1))
        if any(isinstance(e, StageChanged) and e.stage == "expert cost" for e in seen):
            break
    process.process.kill()
    process.process.join(30)
    seen += list(process.poll(timeout=1))
    assert process.exited is not None and process.exited.reason == "error"
    assert "died (exit code -9)" in process.exited.detail
    # The dead process left session.json "running"; the Studio's side records the death.
    stored = Session.open(session.folder)
    assert stored.data["status"] == "interrupted"
    assert stored.events()[-1]["kind"] == "interrupted"
    # Its recording part, cut short by the kill, is known to be so: no sign of damage.
    assert stored.events()[-1]["recording_part"] == stored.recording_parts()[-1].name
    from iil_studio.cli import main

    assert main(["replay", str(session.folder), "--check"]) == 0


def test_damaged_log_lines_and_version_files_are_named_or_set_aside(tmp_path):
    s = Session.create("logs", fast_config().to_dict(), tmp_path)
    s.append_metrics({"step": 256, "task_return": 1.0})
    with open(s.folder / "metrics.jsonl", "a") as f:
        f.write('{"step": 512, "task_ret')  # what a process killed mid-write leaves
    again = Session.open(s.folder)
    again.append_metrics({"step": 512, "task_return": 2.0})
    with open(s.folder / "metrics.jsonl", "a") as f:
        f.write("null\n")
    assert [r["step"] for r in again.metrics()] == [256, 512]
    with open(s.folder / "metrics.jsonl", "a") as f:
        f.write('{"step": "late"}\n')
    with pytest.raises(SessionError, match="row 3 has no whole-number step"):
        again.discard_metrics_after(0)
    inputs = task_inputs(PENDULUM)
    path = s.save_reward_version(1, parse("s0 + s1"), inputs, "file")
    path.rename(path.with_name("v0002.reward.json"))
    with pytest.raises(SessionError, match="disagree on the version number"):
        s.reward_versions()


def test_a_killed_run_resumes_from_its_checkpoint_without_repeating_epochs(tmp_path):
    # The disk state of a process killed between two checkpoints: the folder as it is when
    # epoch 5's metrics are out (checkpoints at epochs 1 and 3; training thread, so nothing
    # else writes meanwhile).
    cfg = fast_config(method="ppo", steps=2048)
    loop = TrainingLoop(cfg, Session.create("whole", cfg.to_dict(), tmp_path))
    crashed = tmp_path / "crashed"
    loop.subscribe(lambda e: shutil.copytree(loop.session.folder, crashed)
                   if isinstance(e, Metrics) and e.step == 5 * 256 else None)
    loop.run()
    session = Session.open(crashed)
    assert [r["step"] for r in session.metrics()] == [256, 512, 768, 1024, 1280]
    resumed = TrainingLoop.resume(session)
    assert resumed.step == 768
    steps = [r["step"] for r in session.metrics()]
    assert steps == [256, 512, 768]
    set_aside = [json.loads(line)["step"] for line in (crashed / "metrics-discarded.jsonl").read_text().splitlines()]
    assert set_aside == [1024, 1280]
    assert session.events()[-1]["kind"] == "resume" and session.events()[-1]["discarded_metrics"] == 2
    # It was left "running" by the process that died; the lock taken by resume notes it.
    assert session.events()[-2]["kind"] == "interrupted" and session.events()[-2]["step"] == 768
    assert session.events()[-1]["versions_after_checkpoint"] == []  # ppo stores no versions
    assert resumed.run() == "done"
    steps = [r["step"] for r in session.metrics()]
    assert steps == sorted(set(steps)) and steps[-1] >= 2048
    # The resumed run logs the epochs the whole one did, each once.
    assert steps == [r["step"] for r in loop.session.metrics()]
    # The earlier part's curves past step 768 cannot be cut: the new part says they are trained again.
    rerun = Path(sys.executable).with_name("rerun")
    out = subprocess.run([str(rerun), "rrd", "print", "-vvv", str(session.recording_parts()[-1])],
                         capture_output=True, text=True, timeout=120)
    assert "resumed from the checkpoint at step 768" in out.stdout


def test_discarding_metrics_moves_rows_and_keeps_the_rest(tmp_path):
    s = Session.create("rows", fast_config().to_dict(), tmp_path)
    for step in (256, 512, 768):
        s.append_metrics({"step": step, "task_return": float(step), "R": float("nan")})
    assert s.discard_metrics_after(1024) == 0 and not (s.folder / "metrics-discarded.jsonl").exists()
    assert s.discard_metrics_after(256) == 2
    assert s.metrics() == [{"step": 256, "task_return": 256.0, "R": None}]
    # No checkpoint at all: a resume starts over, and every row is set aside (appended).
    assert s.discard_metrics_after(0) == 1 and s.metrics() == []
    moved = [json.loads(line)["step"] for line in (s.folder / "metrics-discarded.jsonl").read_text().splitlines()]
    assert moved == [512, 768, 256]


def test_normalized_task_reward_is_rescaled_and_its_statistics_resume(tmp_path):
    cfg = fast_config(method="iil-r", steps=768, normalize_reward=True)
    session = Session.create("norm", cfg.to_dict(), tmp_path)
    loop = TrainingLoop(cfg, session)
    assert loop.run() == "done"
    norm = loop.reward_normalizers[0]
    assert len(loop.reward_normalizers) == cfg.n_envs and norm.return_rms.count > 768
    # The agent sees r / sigma + beta * b; the recorded task return stays the true one
    # (InvertedPendulum pays 1 a step but 0 for the step that ends an episode).
    rows = [r for r in session.metrics() if r.get("task_return") is not None]
    assert rows and all(r["task_return"] == pytest.approx(r["episode_length"] - 1) for r in rows)
    # ... while the agent's return, r / sigma + beta * b, is on the normalised scale.
    assert all(r["augmented_return"] < 0.6 * r["task_return"] for r in rows)
    assert norm.return_rms.var > 1.0
    state = json.loads((session.checkpoint / "state.json").read_text())["reward_statistics"][0]
    resumed = TrainingLoop.resume(Session.open(session.folder), steps=1024)
    assert resumed.reward_normalizers[0].return_rms.count == pytest.approx(state[2])
    assert float(resumed.reward_normalizers[0].return_rms.var) == pytest.approx(state[1])


def test_swap_mid_run_takes_effect_and_nonfinite_tree_is_guarded(tmp_path):
    cfg = fast_config(method="iil-r", steps=1024, refit_every=100)
    session = Session.create("swap", cfg.to_dict(), tmp_path)
    loop = TrainingLoop(cfg, session)
    inputs = task_inputs(PENDULUM)
    # Overflows to inf in float64 after a few squarings: the evaluator must sanitise it.
    exploding = parse("n2(n2(n2(n2(exp(mult_by_10(mult_by_10(abs(pole_angle) + 1.0)))))))", inputs)
    log = Log(loop)
    sent = []

    def on(event):
        if isinstance(event, Metrics) and not sent:
            sent.append(event.step)
            loop.send(SwapReward(exploding, author="tester", note="explodes"))

    loop.subscribe(on)
    loop.run()
    versions = log.of(NewRewardVersion)
    assert versions[-1].reward == exploding and versions[-1].author == "tester" and versions[-1].source == "edit"
    swapped_at = versions[-1].step
    assert swapped_at == sent[0]  # carried out before the next step
    later = [m.values for m in log.of(Metrics) if m.step > swapped_at]
    assert later and all(v["reward_version"] == versions[-1].version for v in later)

    wrapper = loop.reward_wrappers[0]
    assert wrapper.version == versions[-1].version
    assert wrapper.nonfinite_values > 0  # the tree really produced non-finite values...
    rewards = loop.model.rollout_buffer.rewards
    assert np.all(np.isfinite(rewards))  # ...and the agent never saw one
    stored = session.reward_versions()[-1]
    assert stored.source == "edit" and stored.metadata["author"] == "tester" and stored.metadata["note"] == "explodes"


def test_an_epoch_split_by_a_swap_names_both_versions(tmp_path):
    cfg = fast_config(method="iil-r", steps=1024, refit_every=100)
    loop = TrainingLoop(cfg, Session.create("split", cfg.to_dict(), tmp_path))
    log = Log(loop)
    edit = parse("pole_angle * 0.5", task_inputs(PENDULUM))

    def swap_mid_epoch() -> None:
        while loop.step < 300:  # inside the epoch of steps 257-512
            threading.Event().wait(0.001)
        loop.send(SwapReward(edit))

    threading.Thread(target=swap_mid_epoch, daemon=True).start()
    assert loop.run() == "done"
    swapped_at = log.of(NewRewardVersion)[-1].step
    assert 256 < swapped_at < 512
    rows = {m.step: m.values["reward_versions"] for m in log.of(Metrics)}
    assert rows[256] == [1] and rows[512] == [1, 2] and rows[768] == [2]


def test_a_snapshot_spanning_a_swap_values_each_step_with_its_own_version(tmp_path):
    cfg = fast_config(method="iil-re", steps=256)
    loop = TrainingLoop(cfg)
    inputs = task_inputs(PENDULUM)
    first, second = parse("pole_angle * 0.5", inputs), parse("cart_position + 2", inputs)
    loop._install(first, "edit")
    loop._install(second, "edit")
    rng = np.random.default_rng(0)
    X = rng.normal(size=(6, inputs.size))
    rollout = Rollout(PENDULUM, np.zeros((7, 2)), np.zeros((7, 2)), X, np.zeros(6), np.zeros(6),
                      np.array([0, 1, 1, 2, 2, 2]))
    bonus, channels, _ = loop.node_values(rollout)
    assert np.isnan(bonus[0])  # no tree was in force
    np.testing.assert_allclose(bonus[1:3], 0.5 * X[1:3, inputs.index("pole_angle")])
    np.testing.assert_allclose(bonus[3:], X[3:, inputs.index("cart_position")] + 2)
    assert np.isnan(channels[:, :3]).all() and np.isfinite(channels[:, 3:]).all()


def test_bad_swap_is_refused_and_changes_nothing(tmp_path):
    cfg = fast_config(method="iil-r", steps=512, refit_every=100)
    loop = TrainingLoop(cfg, Session.create("bad", cfg.to_dict(), tmp_path))
    log = Log(loop)
    send_at(loop, 256, lambda: SwapReward(parse("s0 + s40")))
    loop.run()
    failed = log.of(CommandFailed)
    assert failed and "s40" in failed[0].message
    assert [v.version for v in log.of(NewRewardVersion)] == [1]
    assert [v.version for v in loop.session.reward_versions()] == [1]


def test_swaps_that_cannot_be_stored_are_refused_and_training_goes_on(tmp_path):
    cfg = fast_config(method="iil-r", steps=1024, refit_every=100)
    session = Session.create("unstorable", cfg.to_dict(), tmp_path)
    loop = TrainingLoop(cfg, session)
    log = Log(loop)
    inputs = task_inputs(PENDULUM)
    good = parse("pole_angle * 0.5", inputs)
    # Finite everywhere but about 8e277: its fit figures overflow, and are stored as null.
    huge = parse("n2(n2(n2(exp(80.0 + 0.0 * pole_angle))))", inputs)
    clash = {}

    def on(event):
        if isinstance(event, Metrics) and event.step == 256:
            loop.send(SwapReward(huge, note="huge"))
            loop.send(SwapReward(good, note="n", edits=({"kind": "constant", "after": float("nan")},),
                                 locked=("tree/root.1",)))
            loop.send(SwapReward(good, edits=("not a record",)))
            loop.send(SwapReward(good, author=b"bytes"))
            loop.send(SwapReward(good, author="x" * 201))
            loop.send(SwapReward(good, base_version=1))  # made on version 1; the huge tree is 2 now
        if isinstance(event, Metrics) and event.step == 512:
            # Another writer takes the next version number first.
            clash["path"] = session.save_reward_version(loop.version + 1, good, inputs, "file")
            clash["bytes"] = clash["path"].read_bytes()
            loop.send(SwapReward(good))

    loop.subscribe(on)
    assert loop.run() == "done"
    versions = log.of(NewRewardVersion)
    assert [v.reward for v in versions[1:]] == [huge]
    assert versions[1].fit["RMSE"] is None and session.reward_versions()[1].metadata["fit"]["RMSE"] is None
    failed = [e.message for e in log.of(CommandFailed)]
    assert len(failed) == 6, failed
    assert "JSON" in failed[0] and "edit record must be a mapping" in failed[1] and "author must be text" in failed[2]
    assert "at most 200" in failed[3] and "made on version 1, but version 2 is in force" in failed[4]
    assert "already exists" in failed[5]
    assert loop.locks == [] and loop.version == 2
    assert clash["path"].read_bytes() == clash["bytes"]
    assert json.loads((session.folder / "session.json").read_text())["status"] == "done"


def test_a_stop_is_taken_in_the_expert_cost_stage(tmp_path):
    cfg = fast_config(method="iil-r", warmup_steps=200_000)
    loop = TrainingLoop(cfg, Session.create("early", cfg.to_dict(), tmp_path))
    log = Log(loop)
    loop.subscribe(lambda e: loop.send(Stop()) if isinstance(e, StageChanged) and e.stage == "expert cost" else None)
    assert loop.run() == "stopped"
    assert len(loop.buffer) < 1000  # the 200,000 warm-up steps were cut short
    assert "discovery" not in {e.stage for e in log.of(StageChanged)} and not log.of(NewRewardVersion)
    assert loop.session.reward_versions() == []
    loop.send(Stop())  # a late stop asks for nothing more
    with pytest.raises(TrainingError, match="ended"):
        loop.send(SwapReward(parse("pole_angle * 0.5", task_inputs(PENDULUM))))


def test_commands_sent_during_discovery_act_before_the_first_agent_step(tmp_path):
    cfg = fast_config(method="iil-r", steps=512, refit_every=100)
    loop = TrainingLoop(cfg, Session.create("early-swap", cfg.to_dict(), tmp_path))
    log = Log(loop)
    edit = parse("pole_angle * 0.5", task_inputs(PENDULUM))
    sent = []

    def on(event):
        if isinstance(event, StageChanged) and event.stage == "discovery" and not sent:
            sent.append(1)
            loop.send(SwapReward(edit))

    loop.subscribe(on)
    assert loop.run() == "done"
    versions = log.of(NewRewardVersion)
    assert [(v.version, v.source, v.step) for v in versions] == [(1, "discovery", 0), (2, "edit", 0)]
    assert {m.values["reward_version"] for m in log.of(Metrics)} == {2}


def test_a_stop_during_discovery_stores_a_waiting_edit_but_no_interrupted_search(tmp_path):
    cfg = fast_config(method="iil-r", steps=512, discovery_seconds=30.0)
    loop = TrainingLoop(cfg, Session.create("stop-search", cfg.to_dict(), tmp_path))
    log = Log(loop)
    edit = parse("pole_angle * 0.5", task_inputs(PENDULUM))

    def on(event):
        if isinstance(event, StageChanged) and event.stage == "discovery" and not log.of(CommandFailed):
            if not getattr(on, "sent", False):
                on.sent = True
                loop.send(SwapReward(edit, note="while searching"))
                loop.send(Stop())

    loop.subscribe(on)
    assert loop.run() == "stopped"
    stored = loop.session.reward_versions()
    assert [(v.version, v.source) for v in stored] == [(1, "edit")] and stored[0].reward == edit
    assert loop.step == 0
    # The resume makes stages 1-2 again from the start, once: one warm-up in the buffer.
    stopped = Session.open(loop.session.folder)
    stopped.update(config={**stopped.config, "discovery_seconds": 2.0})
    again = TrainingLoop.resume(stopped)
    assert len(again.buffer) == 0 and again.version == 1
    log = Log(again)
    assert again.run() == "done"
    assert [(v.version, v.source) for v in log.of(NewRewardVersion)] == [(2, "discovery")]
    assert len(again.buffer) == cfg.warmup_steps + 512
    assert [e for e in again.session.events() if e["kind"] == "resume"][-1]["stages_restarted"] is True


@pytest.mark.parametrize("how", ["unsubscribes itself", "registered twice"])
def test_a_raising_subscriber_is_called_once_and_reported_at_most_once(tmp_path, how):
    cfg = fast_config(method="ppo", steps=256)
    loop = TrainingLoop(cfg, Session.create("broken", cfg.to_dict(), tmp_path))
    calls = []

    def broken(event):
        calls.append(event)
        if how == "unsubscribes itself":
            unsubscribe()  # then raises: already gone, so dropped quietly
        raise RuntimeError("broken")

    unsubscribe = loop.subscribe(broken)
    if how == "registered twice":
        loop.subscribe(broken)
    assert loop.run() == "done" and len(calls) == 1
    reports = [e["kind"] for e in loop.session.events()].count("subscriber_failed")
    assert reports == (0 if how == "unsubscribes itself" else 1)


def test_pause_resume_and_stop_from_another_thread(tmp_path):
    cfg = fast_config(method="ppo", steps=100_000)
    loop = TrainingLoop(cfg, Session.create("ctl", cfg.to_dict(), tmp_path))
    log = Log(loop)
    paused = threading.Event()

    def on(event):
        if isinstance(event, Metrics) and event.step == 256:
            loop.send(Pause())
        if isinstance(event, StageChanged) and event.stage == "paused":
            paused.set()

    loop.subscribe(on)
    t = threading.Thread(target=loop.run)
    t.start()
    assert paused.wait(60)
    step = loop.step
    threading.Event().wait(0.5)
    assert loop.step == step  # nothing moves while paused
    loop.send(Resume())
    loop.send(Stop())
    t.join(60)
    assert not t.is_alive()
    assert log.of(Finished)[-1].reason == "stopped"
    assert loop.session.has_checkpoint()
    assert json.loads((loop.session.folder / "session.json").read_text())["status"] == "stopped"


@pytest.mark.parametrize("method", ["gail", "ppo-gp"])
def test_baselines_train(method, tmp_path):
    cfg = fast_config(method=method, steps=512, refit_every=100)
    loop = TrainingLoop(cfg, Session.create(method, cfg.to_dict(), tmp_path))
    log = Log(loop)
    assert loop.run() == "done"
    rows = loop.session.metrics()
    assert rows and rows[-1]["step"] >= 512
    if method == "gail":
        assert "discriminator_accuracy" in rows[-1] and not log.of(NewRewardVersion)
    else:
        assert log.of(NewRewardVersion)[0].source == "genetic_programming"


def test_the_gradient_penalty_reaches_the_discriminator_of_a_run(tmp_path):
    cfg = fast_config(method="gail", steps=512, refit_every=100, gradient_penalty=10.0)
    loop = TrainingLoop(cfg, Session.create("penalised", cfg.to_dict(), tmp_path))
    assert loop.expert_cost.config.gradient_penalty == 10.0
    assert loop.run() == "done"
    assert Session.open("penalised", tmp_path).config["gradient_penalty"] == 10.0
    assert 0.0 < loop.session.metrics()[-1]["expert_cost_agent"] < 1.0


def test_a_refit_under_the_swap_margin_keeps_the_tree_in_force(tmp_path):
    from iil_studio.discovery.hall_of_fame import reward_key
    from iil_studio.discovery.training_signal import fit_metrics
    from iil_studio.symbolic.evaluate import evaluate

    # No refit of a tree with R > 0.001 can gain 0.999 in R, so every refit keeps version 1.
    cfg = fast_config(method="iil-r", swap_margin=0.999)
    session = Session.create("margin", cfg.to_dict(), tmp_path)
    loop = TrainingLoop(cfg, session)
    log = Log(loop)
    assert loop.run() == "done"
    versions = log.of(NewRewardVersion)
    assert [(v.version, v.source) for v in versions] == [(1, "discovery")]
    assert [v.version for v in session.reward_versions()] == [1]
    kept = [e for e in session.events() if e["kind"] == "refit_kept"]
    assert len(kept) >= 1 and all(e["version"] == 1 and e["margin"] == 0.999 for e in kept)
    assert all(e["found_r"] >= e["kept_r"] > 0.001 for e in kept)
    assert any("refit kept version 1" in e.message for e in log.of(StageChanged))
    assert any("the refit kept it" in e.message for e in log.of(StageChanged) if e.stage == "agent")
    # The search goes on from the tree in force, and the fit figures are the new data's.
    assert reward_key(loop.discovery.best) == reward_key(loop.reward)
    X, cost, fitted_by = session.load_cost_dataset()
    assert fitted_by == 1
    assert loop.fit["R"] == pytest.approx(fit_metrics(evaluate(loop.reward, X), cost).r, rel=1e-12)
    # Every transition was paid by version 1.
    assert {m["reward_version"] for m in session.metrics()} == {1}


def test_rank_agreement_of_a_tree_with_the_cost():
    from iil_studio.discovery.training_signal import rank_agreement

    cost = np.array([0.1, 0.2, 0.3, 0.4, np.nan])
    assert rank_agreement(np.array([1.0, 2.0, 3.0, 4.0, 5.0]), cost) == pytest.approx(1.0)
    assert rank_agreement(np.array([4.0, 3.0, 2.0, np.inf, 0.0]), cost) == pytest.approx(-1.0)  # rows 0-2 only
    assert rank_agreement(np.full(5, 2.0), cost) is None  # a constant tree orders nothing
    assert rank_agreement(np.array([1.0, np.nan, np.nan, np.nan, 2.0]), cost) is None  # one finite pair


def test_the_order_gate_keeps_a_tree_that_orders_the_agent_rows_as_the_cost_does(tmp_path, monkeypatch):
    from iil_studio.discovery.hall_of_fame import reward_key
    from iil_studio.discovery.training_signal import rank_agreement
    from iil_studio.symbolic.evaluate import evaluate

    # Every refit's tree is made to look reversed on the agent's rows, the tree in force not.
    real = TrainingLoop._agent_order

    def agent_order(self, reward):
        real(self, reward)  # the figure itself still runs on the real data
        return 0.5 if self.reward is not None and reward_key(reward) == reward_key(self.reward) else -0.25

    monkeypatch.setattr(TrainingLoop, "_agent_order", agent_order)
    cfg = fast_config(method="iil-r", order_gate=True)
    session = Session.create("ordered", cfg.to_dict(), tmp_path)
    loop = TrainingLoop(cfg, session)
    log = Log(loop)
    assert loop.run() == "done"
    # No other tree replaces the first; a refit whose search ends on the tree in force (a
    # loaded machine gives the search fewer iterations) installs it again, as without the gate.
    versions = log.of(NewRewardVersion)
    assert versions[0].source == "discovery" and {reward_key(v.reward) for v in versions} == {reward_key(versions[0].reward)}
    kept = [e for e in session.events() if e["kind"] == "refit_kept"]
    assert all(e["reason"] == "agent_order" and e["found_order"] == -0.25 and e["kept_order"] == 0.5 for e in kept)
    if kept:
        assert any("orders the agent's rows against the cost" in e.message for e in log.of(StageChanged))
    # Without the gate the same run swaps trees in.
    monkeypatch.setattr(TrainingLoop, "_agent_order", real)
    loop = TrainingLoop(fast_config(method="iil-r"), Session.create("free", cfg.to_dict(), tmp_path))
    log = Log(loop)
    assert loop.run() == "done" and len(log.of(NewRewardVersion)) > 1
    # The fit figures carry the real agent order: the second half of the cost dataset.
    X, cost, _ = loop.session.load_cost_dataset()
    n = len(cost) // 2
    assert loop.fit["agent_order"] == pytest.approx(rank_agreement(evaluate(loop.reward, X[n:]), cost[n:]))
    assert "agent_order" in loop.session.reward_versions()[-1].metadata["fit"]


def _seeded_run(seed: int, method: str) -> tuple[list, list, list]:
    loop = TrainingLoop(fast_config(method=method, seed=seed, steps=1536, discovery_iterations=3, refit_iterations=2))
    log = Log(loop)
    assert loop.run() == "done"
    trees = [(v.version, v.step, str(v.reward), v.metadata.get("iterations")) for v in log.of(NewRewardVersion)]
    # Every figure of the run but its speed.
    figures = [(m.step, {k: v for k, v in m.values.items() if k != "fps"}) for m in log.of(Metrics)]
    # What the Studio's progress bar shows while each search runs.
    progress = [(e.step, e.progress) for e in log.of(StageChanged) if e.stage == "discovery" and "iteration" in e.message]
    return trees, figures, progress


@pytest.mark.parametrize("method", ["iil-re", "ppo-gp"])
def test_an_iteration_budget_makes_a_seed_train_the_same_run_again(method):
    first = _seeded_run(0, method)
    trees, figures, progress = first
    assert len(trees) >= 2 and len(figures) == 6  # a first discovery, refits, and every epoch's figures
    if method == "iil-re":  # each search ran exactly its budget, and its progress counts its own iterations
        assert [t[3] for t in trees] == [3] + [2] * (len(trees) - 1)
        assert [p for step, p in progress if step == 0] == pytest.approx([1 / 3, 2 / 3, 1.0])
        assert [p for step, p in progress if step == trees[1][1]] == pytest.approx([0.5, 1.0])
    assert _seeded_run(0, method) == first
    # Not so because the runs never depend on the seed at all.
    assert _seeded_run(1, method)[0] != trees


def test_a_beta_schedule_weighs_the_bonus_by_step_and_a_resumed_run_goes_on_with_it(tmp_path):
    # beta 1.0 to step 256, then linearly to 0 at 768: each epoch's row names the weight that paid it.
    cfg = fast_config(method="iil-r", beta=1.0, beta_final=0.0, beta_decay=(256, 768), refit_every=100)
    assert [cfg.beta_at(s) for s in (0, 256, 512, 768, 2048)] == [1.0, 1.0, 0.5, 0.0, 0.0]
    # A tree that pays every state something (a short search may find one that pays nothing).
    tree = parse("abs(pole_angle) + 0.25", task_inputs(PENDULUM))
    loop = TrainingLoop(cfg, Session.create("whole", cfg.to_dict(), tmp_path))
    send_at(loop, 256, lambda: SwapReward(tree))
    assert loop.run() == "done"
    rows = loop.session.metrics()
    assert [(r["step"], r["beta"]) for r in rows] == [(256, 1.0), (512, 1.0), (768, 0.5), (1024, 0.0)]
    assert loop.reward_wrappers[0].beta == 0.0
    # The last rollout was paid by the task alone: InvertedPendulum's 1 a step (0 for the step
    # that ends an episode), no bonus.
    assert set(np.unique(loop.model.rollout_buffer.rewards)) <= {0.0, 1.0}
    # Stopped at 512 and resumed, the run carries on with the weight of its step.
    part = TrainingLoop(TrainConfig.from_dict({**cfg.to_dict(), "steps": 512}),
                        Session.create("part", {**cfg.to_dict(), "steps": 512}, tmp_path))
    send_at(part, 256, lambda: SwapReward(tree))
    assert part.run() == "done"
    assert not set(np.unique(part.model.rollout_buffer.rewards)) <= {0.0, 1.0}  # beta 1.0 paid a bonus here
    resumed = TrainingLoop.resume(Session.open(part.session.folder), steps=1024)
    assert resumed.reward_wrappers[0].beta == 1.0  # as the checkpoint left it, until the run goes on
    assert resumed.run() == "done"
    assert [(r["step"], r["beta"]) for r in resumed.session.metrics()] == [(s, b) for s, b in
                                                                          ((r["step"], r["beta"]) for r in rows)]
    assert resumed.reward_wrappers[0].beta == 0.0
    # PPO has no bonus: the schedule is not among the settings that can change its run.
    assert "beta_final" not in fast_config(method="ppo", beta_final=0.0, beta_decay=(0, 1)).outcome_settings()
    assert "beta_decay" in cfg.outcome_settings() and TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_the_order_gate_refuses_only_a_tree_ordering_the_agent_rows_against_the_cost_worse():
    from iil_studio.training.loop import order_gate_refuses

    assert order_gate_refuses(-0.2, 0.3) and order_gate_refuses(-0.2, -0.1) and order_gate_refuses(-0.2, None)
    assert not order_gate_refuses(0.1, 0.5)  # worse than the tree in force, but not reversed
    assert not order_gate_refuses(-0.3, -0.4)  # reversed, but less so than the tree in force
    assert not order_gate_refuses(None, 0.5) and not order_gate_refuses(-0.2, -0.2)


def test_config_errors_name_the_problem():
    with pytest.raises(RewardErrorLike, match="unknown method"):
        TrainConfig(env=PENDULUM, method="magic")
    with pytest.raises(RewardErrorLike, match="unknown task"):
        TrainConfig(env="Nope-v9")
    with pytest.raises(RewardErrorLike, match="steps must be at least 1"):
        TrainConfig(env=PENDULUM, steps=0)
    with pytest.raises(TrainingError, match="unknown training setting"):
        TrainConfig.from_dict({"env": PENDULUM, "colour": "red"})
    with pytest.raises(TrainingError, match="explanation_statistics must be 'running' or 'refit', got 'fresh'"):
        TrainConfig(env=PENDULUM, explanation_statistics="fresh")
    with pytest.raises(TrainingError, match="explanation_gate must be true or false, got 'yes'"):
        TrainConfig(env=PENDULUM, explanation_gate="yes")
    with pytest.raises(TrainingError, match="bonus_statistics must be 'running' or 'refit', got 'reset'"):
        TrainConfig(env=PENDULUM, bonus_statistics="reset")
    with pytest.raises(TrainingError, match="reward_inputs must be 'state-action' or 'state', got 'action'"):
        TrainConfig(env=PENDULUM, reward_inputs="action")
    with pytest.raises(TrainingError, match="method ppo-gp fits its tree with gplearn"):
        TrainConfig(env=PENDULUM, method="ppo-gp", reward_inputs="state")
    for bad in (-0.01, 1.0, float("nan"), True, "0.1"):
        with pytest.raises(TrainingError, match="swap_margin is a gain in R in \\[0, 1\\)"):
            TrainConfig(env=PENDULUM, swap_margin=bad)
    for bad in (-1.0, float("nan"), float("inf"), True, "10"):
        with pytest.raises(TrainingError, match="gradient_penalty is a weight >= 0"):
            TrainConfig(env=PENDULUM, gradient_penalty=bad)
    with pytest.raises(TrainingError, match="order_gate must be true or false, got 1"):
        TrainConfig(env=PENDULUM, order_gate=1)
    for bad in (0, -3, True, 2.5, "10"):
        with pytest.raises(TrainingError, match="refit_iterations is a number of search iterations, at least 1"):
            TrainConfig(env=PENDULUM, refit_iterations=bad)
    with pytest.raises(TrainingError, match="discovery_iterations is a number of search iterations"):
        TrainConfig(env=PENDULUM, discovery_iterations=0)
    with pytest.raises(TrainingError, match="beta_final and beta_decay go together"):
        TrainConfig(env=PENDULUM, beta_final=0.3)
    with pytest.raises(TrainingError, match="beta_final and beta_decay go together"):
        TrainConfig(env=PENDULUM, beta_decay=(0, 10))
    for bad in (-0.1, float("nan"), True, "0.3"):
        with pytest.raises(TrainingError, match="beta_final must be a non-negative number"):
            TrainConfig(env=PENDULUM, beta_final=bad, beta_decay=(0, 10))
    for bad in ((10, 10), (-1, 5), (0, 2.5), (0, True), (1, 2, 3), "0:10"):
        with pytest.raises(TrainingError, match="beta_decay is \\(start, end\\) in steps with 0 <= start < end"):
            TrainConfig(env=PENDULUM, beta_final=0.3, beta_decay=bad)


def test_session_folder_errors(tmp_path):
    with pytest.raises(SessionError, match="not allowed"):
        Session.create("../escape", {}, tmp_path)
    Session.create("one", {}, tmp_path)
    with pytest.raises(SessionError, match="already exists"):
        Session.create("one", {}, tmp_path)
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "session.json").write_text('{"format": "other"}')
    with pytest.raises(SessionError, match="not an iIL Studio session"):
        Session.open("foreign", tmp_path)
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "session.json").write_text("{not json")
    with pytest.raises(SessionError, match="unreadable"):
        Session.open("broken", tmp_path)
    with pytest.raises(SessionError, match="no session"):
        Session.open("missing", tmp_path)
    (tmp_path / "afile").write_text("x")
    with pytest.raises(SessionError, match="exists and is not a session"):
        Session.create("afile", {}, tmp_path)
    shutil.copytree(tmp_path / "one", tmp_path / "copy")
    assert Session.open("copy", tmp_path).name == "copy"  # named by its folder, as the messages say


def test_a_bare_session_name_is_looked_up_under_its_root_only(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    Session.create("twin", {"beta": 0.9}, tmp_path)  # ./twin, in the working directory
    root = tmp_path / "sessions"
    with pytest.raises(SessionError, match="no session"):
        Session.open("twin", root)
    Session.create("twin", {"beta": 0.3}, root)
    assert Session.open("twin", root).config == {"beta": 0.3}
    with pytest.raises(SessionError, match="not allowed"):
        Session.create("abc\n", {}, root)


def test_session_rejects_overwriting_a_reward_version(tmp_path):
    s = Session.create("v", {}, tmp_path)
    inputs = task_inputs(PENDULUM)
    s.save_reward_version(1, parse("s0 + s1"), inputs, "file")
    with pytest.raises(SessionError, match="already exists"):
        s.save_reward_version(1, parse("s0 + s2"), inputs, "file")
    assert s.reward_versions()[0].reward == parse("s0 + s1")


def test_rollout_file_errors(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(RolloutError, match="not a readable"):
        load_rollout(bad)
    other = tmp_path / "other.npz"
    np.savez(other, x=np.zeros(3))
    with pytest.raises(RolloutError, match="not an iIL Studio rollout"):
        load_rollout(other)
    with pytest.raises(RolloutError, match="NaN"):
        Rollout(PENDULUM, np.zeros((3, 2)), np.zeros((3, 2)), np.full((2, 5), np.nan), np.zeros(2), np.zeros(2),
                np.zeros(2, dtype=int))


def test_train_command_creates_and_resumes(tmp_path):
    from iil_studio.cli import main

    args = ["train", "--env", PENDULUM, "--method", "ppo", "--steps", "512", "--session", "cli",
            "--sessions-dir", str(tmp_path), "--quiet", "--beta", "0.5", "--normalize-reward", "--explanation-gate", "--swap-margin", "0.02",
            "--gradient-penalty", "2.5", "--order-gate", "--discovery-iterations", "7", "--refit-iterations", "3",
            "--beta-final", "0.1", "--beta-decay", "1e5", "2e5"]
    assert main(args) == 0
    s = Session.open("cli", tmp_path)
    assert s.data["status"] == "done" and s.has_checkpoint()
    assert s.config["beta"] == 0.5 and s.config["normalize_reward"] is True and s.config["explanation_gate"] is True
    assert s.config["swap_margin"] == 0.02 and s.config["gradient_penalty"] == 2.5 and s.config["order_gate"] is True
    assert s.config["discovery_iterations"] == 7 and s.config["refit_iterations"] == 3
    assert s.config["beta_final"] == 0.1 and s.config["beta_decay"] == [100_000, 200_000]
    assert main(["train", "--session", "nan", "--sessions-dir", str(tmp_path), "--beta", "nan", "--quiet"]) == 2
    assert main(["train", "--session", "cli", "--sessions-dir", str(tmp_path), "--steps", "4096", "--quiet",
                 "--method", "iil-r"]) == 2  # would change the method
    assert main(["train", "--session", "cli", "--sessions-dir", str(tmp_path), "--steps", "4096", "--quiet",
                 "--beta-decay", "0", "2e5"]) == 2  # would change the schedule
    # Giving the stored schedule again is a resume, not a change.
    assert main(["train", "--session", "cli", "--sessions-dir", str(tmp_path), "--steps", "3072", "--quiet",
                 "--beta-decay", "1e5", "2e5", "--beta-final", "0.1"]) == 0
    assert Session.open("cli", tmp_path).metrics()[-1]["step"] >= 3072


def test_train_command_prints_the_session_path_whole(tmp_path, capsys):
    from iil_studio.cli import main

    # Longer than a console line, and with what rich would read as markup.
    root = tmp_path / ("a-folder-name-long-enough-to-pass-eighty-columns-" * 2) / "[red]runs[/]"
    assert main(["train", "--env", PENDULUM, "--method", "ppo", "--steps", "512", "--session", "p",
                 "--sessions-dir", str(root), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert f"session {root / 'p'} ·" in err and err.rstrip().endswith(f"; session {root / 'p'}")


def test_train_refuses_unusable_demonstrations_before_making_a_session(tmp_path, capsys):
    from iil_studio.cli import main
    from iil_studio.demonstrations import bundled_demonstrations

    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    walker = tmp_path / "sessions"
    for demos, message in ((junk, "not a zip archive"),
                           # HalfCheetah's 17 + 6 inputs are Walker2d's sizes too: the env must decide.
                           (bundled_demonstrations("HalfCheetah-v5"), "were recorded in HalfCheetah-v5")):
        args = ["train", "--env", "iil_studio/Walker2dSparse-v0", "--method", "iil-r", "--steps", "512",
                "--demonstrations", str(demos), "--session", "bad", "--sessions-dir", str(walker), "--quiet"]
        assert main(args) == 2
        assert message in capsys.readouterr().err
        # No half-made session is left to fail again at every resume.
        assert not (walker / "bad").exists()


def test_refit_keeps_locked_constants_and_starts_from_the_edit(tmp_path):
    cfg = fast_config(method="iil-r", steps=1024, refit_every=2)
    loop = TrainingLoop(cfg, Session.create("locks", cfg.to_dict(), tmp_path))
    log = Log(loop)
    inputs = task_inputs(PENDULUM)
    edited = parse("0.37 * pole_angle + cart_position", inputs)
    sent = []

    def on(event):
        if isinstance(event, Metrics) and not sent:
            sent.append(True)
            # Discovery is hierarchical: keep the shape, put the edit into the HI tree.
            from iil_studio.symbolic.edits import put_tree

            reward = put_tree(loop.reward, "hi", edited, inputs)
            loop.send(SwapReward(reward, author="ana", locked=("hi/root.0.0",)))

    loop.subscribe(on)
    loop.run()
    versions = log.of(NewRewardVersion)
    edit = next(v for v in versions if v.source == "edit")
    refits = [v for v in versions if v.source == "refit" and v.version > edit.version]
    assert refits, "no refit after the edit"
    from iil_studio.symbolic.edits import get_tree
    from iil_studio.symbolic.tree import parse_path

    for v in refits:
        node = get_tree(v.reward, "hi").subtree(parse_path("root.0.0"))
        assert node.tokens[0].value == pytest.approx(0.37)
        assert "hi/root.0.0" in v.metadata["locked"]
    stored = loop.session.reward_versions()[-1]
    assert stored.metadata["locked"] == ["hi/root.0.0"]


def test_locking_a_non_constant_is_refused(tmp_path):
    cfg = fast_config(method="iil-r", steps=512, refit_every=100)
    loop = TrainingLoop(cfg, Session.create("badlock", cfg.to_dict(), tmp_path))
    log = Log(loop)
    send_at(loop, 256, lambda: SwapReward(loop.reward, locked=("hi/root",)))
    loop.run()
    assert any("only constants can be locked" in f.message for f in log.of(CommandFailed))


def test_replay_check_reads_the_recording(trained, capsys):
    from iil_studio.cli import main

    _, session, _, _, root = trained
    assert main(["replay", session.name, "--sessions-dir", str(root), "--check"]) == 0
    assert session.recording_id in capsys.readouterr().out
    assert main(["replay", "nope", "--sessions-dir", str(root), "--check"]) == 2


@pytest.mark.parametrize("content", [b"", b"not a recording at all" * 40])
def test_replay_check_refuses_a_recording_rerun_cannot_decode(trained, tmp_path, capsys, content):
    from iil_studio.cli import main

    _, session, _, _, _ = trained
    copy = tmp_path / "bad-rrd"
    shutil.copytree(session.folder, copy)
    part = Session.open(copy).recording_parts()[0]
    part.write_bytes(content)
    assert main(["replay", str(copy), "--check"]) == 2
    assert f"{part.name}: rerun cannot read it" in capsys.readouterr().err


def test_replay_check_names_a_part_cut_before_its_footer_unless_it_is_being_written(trained, tmp_path, capsys):
    from iil_studio.cli import main

    _, session, _, _, _ = trained
    copy = tmp_path / "cut-rrd"
    shutil.copytree(session.folder, copy)
    stored = Session.open(copy)
    part = stored.recording_parts()[0]
    part.write_bytes(part.read_bytes()[: part.stat().st_size * 2 // 3])  # what SIGKILL leaves
    assert main(["replay", str(copy), "--check"]) == 2
    captured = capsys.readouterr()
    assert "INCOMPLETE" in captured.out and f"footer without a record of why: {part.name}" in captured.err
    stored.acquire()  # a training writing its newest part now: not judged
    try:
        assert main(["replay", str(copy), "--check"]) == 0
        assert f"being written by the training process {os.getpid()}" in capsys.readouterr().out
    finally:
        stored.release()


def test_bench_grid_writes_table_curves_and_json(tmp_path):
    from iil_studio.cli import main

    out = tmp_path / "bench"
    args = ["bench", "--envs", PENDULUM, "--methods", "ppo", "--seeds", "0,1", "--steps", "2048", "--out", str(out)]
    assert main(args) == 0
    table = (out / "table.md").read_text()
    assert "| InvertedPendulum-v5 | ppo |" in table and "± " in table
    png = (out / "curves-InvertedPendulum-v5.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    data = json.loads((out / "bench.json").read_text())
    assert data["summary"][PENDULUM]["ppo"]["seeds"] == 2 and len(data["runs"]) == 2
    # A second run reuses the finished sessions instead of training again.
    assert main(args) == 0
    assert json.loads((out / "bench.json").read_text())["seconds"] < data["seconds"]
    # A run killed after a checkpoint resumes from it, and the time up to it still counts.
    killed = sorted((out / "sessions").glob("*-s1-*"))[0]
    stored = json.loads((killed / "session.json").read_text())
    assert stored["bench_seconds_at_checkpoint"] == pytest.approx(stored["bench_seconds"], abs=1.0)
    stored.update(status="running", bench_seconds_at_checkpoint=1000.0)
    (killed / "session.json").write_text(json.dumps(stored))
    assert main(args) == 0
    assert json.loads((killed / "session.json").read_text())["status"] == "done"
    assert 1000.0 <= json.loads((out / "bench.json").read_text())["runs"][1]["seconds"] < 1000.0 + data["seconds"]
    assert main(["bench", "--envs", PENDULUM, "--methods", "magic", "--out", str(out)]) == 2
    # Sessions of other settings are not passed off as this grid's.
    assert main([*args, "--normalize-reward"]) == 2
    # A session made before a setting existed ran with its default, and is reused.
    for path in (out / "sessions").glob("*/session.json"):
        stored = json.loads(path.read_text())
        del stored["config"]["normalize_reward"]
        path.write_text(json.dumps(stored))
    assert main(args) == 0
    assert main([*args, "--normalize-reward"]) == 2
    # Rollout snapshots (on for `train` sessions, off in a grid) cannot change a run: such a session is reused.
    for path in (out / "sessions").glob("*/session.json"):
        stored = json.loads(path.read_text())
        stored["config"]["snapshot_every"] = 1
        path.write_text(json.dumps(stored))
    assert main(args) == 0
    # PPO never reads beta: its sessions serve a grid at another beta, untouched.
    before = {p: p.read_bytes() for p in (out / "sessions").glob("*/session.json")}
    assert main([*args, "--beta", "0.05"]) == 0
    assert {p: p.read_bytes() for p in before} == before
    # A finished session whose metrics were cut short is not summarised.
    metrics = killed / "metrics.jsonl"
    metrics.write_text("".join(metrics.read_text().splitlines(keepends=True)[:-1]))
    assert main(args) == 2


def test_bench_runs_flat_discovery_and_keeps_it_apart(tmp_path, capsys):
    from iil_studio.cli import main

    out = tmp_path / "bench"
    args = ["bench", "--envs", PENDULUM, "--methods", "iil-r", "--seeds", "0", "--steps", "2048",
            "--discovery-seconds", "2", "--refit-seconds", "1", "--out", str(out)]
    assert main([*args, "--flat"]) == 0
    (session,) = (out / "sessions").glob("*/session.json")
    assert json.loads(session.read_text())["config"]["discovery_mode"] == "flat"
    capsys.readouterr()
    # The grid's hierarchical twin must not pass the flat run off as its own.
    assert main(args) == 2
    assert "discovery_mode='flat'" in capsys.readouterr().err


def test_outcome_settings_drop_only_what_cannot_change_the_run():
    from iil_studio.training.loop import TrainConfig

    ppo, iil_r, iil_e, gail = (TrainConfig(env=PENDULUM, method=m) for m in ("ppo", "iil-r", "iil-e", "gail"))
    assert "beta" not in ppo.outcome_settings() and "refit_every" not in ppo.outcome_settings()
    assert "warmup_steps" not in ppo.outcome_settings() and "normalize_reward" in ppo.outcome_settings()
    assert iil_r.outcome_settings() == {k: v for k, v in iil_r.to_dict().items()
                                        if k not in ("checkpoint_every", "snapshot_every", "explanation_statistics",
                                                     "explanation_gate")}
    assert TrainConfig(env=PENDULUM, method="iil-r", checkpoint_every=0).outcome_settings() == iil_r.outcome_settings()
    assert TrainConfig(env=PENDULUM, method="iil-r", snapshot_every=0).outcome_settings() == iil_r.outcome_settings()
    assert "beta" not in iil_e.outcome_settings() and "refit_every" in iil_e.outcome_settings()
    assert "refit_rounds" in gail.outcome_settings() and "discovery_seconds" not in gail.outcome_settings()
    assert TrainConfig(env=PENDULUM, method="ppo", beta=0.05).outcome_settings() == ppo.outcome_settings()
    assert TrainConfig(env=PENDULUM, method="iil-r", beta=0.05).outcome_settings() != iil_r.outcome_settings()
    assert "explanation_statistics" not in iil_r.outcome_settings() and "explanation_statistics" in iil_e.outcome_settings()
    assert "bonus_statistics" not in ppo.outcome_settings() and "bonus_statistics" in iil_r.outcome_settings()
    assert "reward_inputs" not in ppo.outcome_settings() and "reward_inputs" in iil_r.outcome_settings()
    assert "gradient_penalty" not in ppo.outcome_settings()
    assert "gradient_penalty" in gail.outcome_settings() and "gradient_penalty" in iil_r.outcome_settings()
    assert (TrainConfig(env=PENDULUM, method="iil-r", bonus_statistics="running").outcome_settings()
            != iil_r.outcome_settings())
    assert (TrainConfig(env=PENDULUM, method="iil-re", explanation_statistics="refit").outcome_settings()
            != TrainConfig(env=PENDULUM, method="iil-re").outcome_settings())
    assert (TrainConfig(env=PENDULUM, method="iil-e", explanation_gate=True).outcome_settings()
            != iil_e.outcome_settings())
    assert "swap_margin" not in ppo.outcome_settings() and "swap_margin" in iil_r.outcome_settings()
    assert "swap_margin" not in TrainConfig(env=PENDULUM, method="ppo-gp").outcome_settings()
    assert "order_gate" not in ppo.outcome_settings() and "order_gate" in iil_r.outcome_settings()
    assert "refit_iterations" not in ppo.outcome_settings() and "refit_iterations" in iil_r.outcome_settings()
    assert (TrainConfig(env=PENDULUM, method="iil-r", refit_iterations=5).outcome_settings()
            != iil_r.outcome_settings())
    scheduled = {"beta_final": 0.1, "beta_decay": (10, 20)}
    assert TrainConfig(env=PENDULUM, method="iil-r", **scheduled).outcome_settings() != iil_r.outcome_settings()
    assert TrainConfig(env=PENDULUM, method="ppo", **scheduled).outcome_settings() == ppo.outcome_settings()


def test_steps_to_reach_and_final_return():
    from iil_studio.training.bench import final_return, steps_to_reach

    rows = [{"step": 1000 * i, "task_return": float(i)} for i in range(1, 21)]
    assert final_return(rows) == pytest.approx((19 + 20) / 2)
    assert steps_to_reach(rows, 10.0) == 11_000  # the 3-epoch mean first reaches 10 at epoch 11
    assert np.isnan(steps_to_reach(rows, 100.0))


def test_mean_curve_averages_seeds_over_their_common_epochs():
    from iil_studio.training.bench import _table, mean_curve, summarise

    def run(method, seed, values):
        rows = [{"step": 1024 * (i + 1), "task_return": v} for i, v in enumerate(values)]
        return {"env": "E", "method": method, "seed": seed, "metrics": rows, "seconds": 1.0,
                "final_return": values[-1], "disagreement": None}

    a, b = run("iil-r", 0, [0.0, 4.0, 8.0, 12.0]), run("iil-r", 1, [2.0, 6.0, 10.0])
    assert [r["task_return"] for r in mean_curve([a, b])] == [1.0, 5.0, 9.0]
    ppo = [run("ppo", 0, [0.0, 1.0, 2.0, 3.0, 4.0, 5.0])]
    summary = summarise(ppo + [a, b])["E"]
    # ppo's final return is 5 (its last 10 %: one epoch); the iil-r mean curve's 3-epoch
    # average first reaches 5 at its third epoch, ppo's own never does.
    assert summary["iil-r"]["mean_curve_steps_to_ppo_final"] == 3 * 1024
    assert summary["ppo"]["mean_curve_steps_to_ppo_final"] is None
    assert summary["ppo"]["starts_at_final"] is False
    # Each seed's own figures, in seed order: seed 0's 3-epoch mean first reaches 5 at its
    # fourth epoch, seed 1's at its third.
    assert summary["iil-r"]["per_seed"] == [{"seed": 0, "final_return": 12.0, "steps_to_ppo_final": 4 * 1024},
                                            {"seed": 1, "final_return": 10.0, "steps_to_ppo_final": 3 * 1024}]
    assert summary["ppo"]["per_seed"][0]["steps_to_ppo_final"] is None
    assert "| s0 12.0 @ 4,096; s1 10.0 @ 3,072 |" in _table({"E": summary})
    assert "| s0 5.0 @ never |" in _table({"E": summary})


def test_mean_curve_matches_seeds_by_step():
    from iil_studio.training.bench import final_return, mean_curve, summarise

    def run(method, seed, points):
        # An epoch in which no episode ended logs no task return (None here).
        rows = [{"step": s, **({} if v is None else {"task_return": v})} for s, v in points]
        return {"env": "E", "method": method, "seed": seed, "metrics": rows, "seconds": 1.0,
                "final_return": final_return(rows), "disagreement": None}

    a = run("iil-r", 0, [(1000, 1.0), (2000, 2.0), (3000, 3.0), (4000, 4.0), (5000, 5.0)])
    b = run("iil-r", 1, [(1000, 1.0), (2000, None), (3000, 3.0), (4000, 4.0), (5000, 5.0)])
    assert [(r["step"], r["task_return"]) for r in mean_curve([a, b])] == [
        (1000.0, 1.0), (2000.0, 2.0), (3000.0, 3.0), (4000.0, 4.0), (5000.0, 5.0)]
    ppo = run("ppo", 0, [(1000 * i, 3.5) for i in range(1, 6)])
    # The seed mean 1 … 5 first averages 3.5 or more over 3 epochs at step 5000 (mean 4).
    assert summarise([ppo, a, b])["E"]["iil-r"]["mean_curve_steps_to_ppo_final"] == 5000


def test_bench_gives_no_ratio_when_ppo_never_improved():
    from iil_studio.training.bench import _table, summarise

    def run(method, values):
        rows = [{"step": 1024 * (i + 1), "task_return": v} for i, v in enumerate(values)]
        return {"env": "E", "method": method, "seed": 0, "metrics": rows, "seconds": 1.0,
                "final_return": values[-1], "disagreement": None}

    # PPO earns nothing throughout (a milestone task it never solves): every curve "reaches"
    # its final return 0 at once, and a ratio of 1.00 would read as a tie.
    summary = summarise([run("ppo", [0.0] * 6), run("iil-r", [0.0, 1.0, 2.0, 2.0, 2.0, 2.0])])
    assert summary["E"]["ppo"]["starts_at_final"] is True
    table = _table(summary)
    assert "no ratio" in table and "× PPO's" not in table


def test_bench_measures_against_an_earlier_grids_ppo():
    from iil_studio.cli import UserError
    from iil_studio.training.bench import PPO_REFERENCE, _table, summarise

    def run(method, values, env="E"):
        rows = [{"step": 1000 * (i + 1), "task_return": v} for i, v in enumerate(values)]
        return {"env": env, "method": method, "seed": 0, "metrics": rows, "seconds": 1.0,
                "final_return": values[-1], "disagreement": None}

    iil = run("iil-re", [0.0, 2.0, 4.0, 6.0, 8.0, 10.0])
    summary = summarise([iil], ppo_reference=(4.0, 12_000))["E"]
    # The 3-epoch mean of iil-re first reaches 4 at its fourth epoch: a third of PPO's 12,000.
    assert summary["iil-re"]["mean_curve_steps_to_ppo_final"] == 4000
    assert summary[PPO_REFERENCE]["final_mean"] == 4.0
    table = _table({"E": summary})
    assert "ppo (reference) | 4.0 (given) | 12,000 (given)" in table
    assert "4,000 (0.33 × PPO's)" in table
    # A grid with its own PPO, or of several tasks, cannot take one reference.
    with pytest.raises(UserError, match="without ppo runs"):
        summarise([iil, run("ppo", [1.0, 2.0, 3.0])], ppo_reference=(4.0, 12_000))
    with pytest.raises(UserError, match="one task"):
        summarise([iil, run("iil-re", [1.0], env="F")], ppo_reference=(4.0, 12_000))
    with pytest.raises(UserError, match="positive step count"):
        summarise([iil], ppo_reference=(4.0, 0.0))


def test_bench_refuses_a_ppo_reference_before_running_anything(tmp_path, capsys):
    from iil_studio.cli import main

    out = tmp_path / "grid"
    assert main(["bench", "--envs", PENDULUM, "--methods", "ppo,iil-r", "--ppo-reference", "5", "1000",
                 "--out", str(out)]) == 2
    assert "without ppo runs" in capsys.readouterr().err
    assert not out.exists()


def test_sparse_hopper_trains_with_the_shipped_demonstrations(tmp_path):
    cfg = TrainConfig(env="iil_studio/HopperSparse-v0", method="iil-r", steps=1024, refit_every=2, **FAST)
    loop = TrainingLoop(cfg, Session.create("hopper", cfg.to_dict(), tmp_path))
    log = Log(loop)
    assert loop.run() == "done"
    rows = loop.session.metrics()
    assert rows[-1]["step"] >= 1024 and rows[-1]["reward_version"] >= 1
    # The task reward is sparse (paid every 20 steps) while the dense return is kept beside it.
    snap = log.of(RolloutSnapshot)[-1].rollout
    paid = np.flatnonzero(snap.task_reward)
    assert snap.length < 20 or (len(paid) <= snap.length // 20 + 1 and snap.dense_reward.astype(bool).sum() > len(paid))
    assert snap.task_return == pytest.approx(snap.dense_return)
    # Trees read as the task's input names, never as bare column indices.
    import re

    assert not re.search(r"\bs\d+\b", log.of(NewRewardVersion)[0].infix)


def test_bench_curves_mark_ppo_final_return_and_half_its_steps():
    from iil_studio.training.bench import PPO_REFERENCE, summarise, target_marks

    # Curves that climb for 1,000 steps, then hold.
    runs = [{"env": "T", "method": m, "seed": s, "seconds": 1.0, "disagreement": None,
             "final_return": f, "metrics": [{"step": 100 * (i + 1), "task_return": f * min(1.0, (i + 1) / 10)} for i in range(30)]}
            for m, f in (("ppo", 10.0), ("iil-r", 20.0)) for s in (0, 1)]
    summary = summarise(runs)
    final, half = target_marks(summary, "T")
    assert final == 10.0 and half == summary["T"]["ppo"]["mean_curve_steps_to_ppo_final"] / 2
    # An earlier grid's PPO stands in for the grid's own.
    ref = summarise([r for r in runs if r["method"] == "iil-r"], (15.0, 800.0))
    assert target_marks(ref, "T") == (15.0, 400.0) and PPO_REFERENCE in ref["T"]
    # No PPO, or a PPO curve that never reached its own final return: nothing to mark.
    assert target_marks(summarise([r for r in runs if r["method"] == "iil-r"]), "T") is None
    assert target_marks({"T": {"ppo": {"final_mean": 1.0, "mean_curve_steps_to_ppo_final": None}}}, "T") is None
    assert target_marks(summary, "other task") is None
