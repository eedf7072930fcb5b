"""The rollout player (real MuJoCo tasks, a real Viser server, one real browser), the
branch-contribution chart and per-frame node values."""

from __future__ import annotations

import dataclasses
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import viser

from iil_studio.rollouts import Rollout, RolloutError, RolloutRecorder
from iil_studio.studio.rollout_view import (
    SPEEDS,
    RolloutPlayer,
    branch_contributions,
    branch_series,
    frame_values,
)
from iil_studio.studio.tree_view import node_values, render_tree_svg
from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.evaluate import evaluate_naive
from iil_studio.symbolic.text import parse
from iil_studio.symbolic.tree import HierarchicalReward
from iil_studio.tasks import task_inputs

CHROMIUM = Path("/usr/bin/chromium")
PENDULUM = task_inputs("InvertedPendulum-v5")
HOPPER = task_inputs("Hopper-v5")
SUM = parse("10 * pole_angle - n2(cart_force) + 0.5", PENDULUM)
ITE = parse("if_then_else(10 * cart_velocity, -pole_angle, greater_than(cart_position, 0))", PENDULUM)


def record(env_id: str, steps: int, policy) -> tuple[Rollout, gym.Env]:
    """One episode of at most ``steps`` steps through the recorder, as the training loop sees it."""
    env = RolloutRecorder(gym.make(env_id, max_episode_steps=steps))
    obs, _ = env.reset(seed=0)
    env.action_space.seed(0)
    rng = np.random.default_rng(0)
    done = False
    while not done:
        obs, _, terminated, truncated, _ = env.step(policy(env, obs, rng))
        done = terminated or truncated
    (rollout,) = env.drain_rollouts()
    return rollout, env


@pytest.fixture(scope="module")
def pendulum() -> Iterator[tuple[Rollout, gym.Env]]:
    # Uniform random forces topple the pole within about 5 steps; a noisy balancing
    # controller keeps it up for the whole 50 and still moves the cart visibly.
    def noisy_balance(env, obs, rng):
        return np.clip([3.0 * obs[1] + 0.5 * obs[3] + 0.3 * rng.standard_normal()], -3.0, 3.0)

    rollout, env = record("InvertedPendulum-v5", 50, noisy_balance)
    yield rollout, env
    env.close()


@pytest.fixture(scope="module")
def hopper() -> Iterator[tuple[Rollout, gym.Env]]:
    rollout, env = record("Hopper-v5", 50, lambda env, obs, rng: 0.3 * env.action_space.sample())
    yield rollout, env
    env.close()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def server() -> Iterator[viser.ViserServer]:
    srv = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    yield srv
    srv.stop()


def wait_until(cond, timeout: float = 5.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


# -- the player ------------------------------------------------------------------------------


def test_rollouts_are_real_episodes(pendulum, hopper) -> None:
    r, _ = pendulum
    assert r.length == 50 and not r.terminated and r.qpos.shape == (51, 2) and r.X.shape == (50, 5)
    assert np.ptp(r.qpos[:, 0]) > 0.05  # the cart moved
    h, _ = hopper
    assert h.qpos.shape[1] == 6 and h.X.shape[1] == HOPPER.size and h.length >= 10


def test_set_frame_poses_exactly_and_reports(server, pendulum) -> None:
    r, env = pendulum
    seen: list[int] = []
    player = RolloutPlayer(server, env.unwrapped.model, dt=env.unwrapped.dt, on_frame=seen.append)
    try:
        with pytest.raises(RolloutError, match="no rollout"):
            player.set_frame(0)
        player.load(r)
        assert player.frame == 0 and seen == [0]
        assert player.slider.max == r.length and player.slider.value == 0 and not player.slider.disabled
        assert np.array_equal(player.mj_data.qpos, r.qpos[0])
        for i in (1, 17, r.length, 3):
            player.set_frame(i)
            assert np.array_equal(player.mj_data.qpos, r.qpos[i]) and np.array_equal(player.mj_data.qvel, r.qvel[i])
            assert player.frame == i and player.slider.value == i and seen[-1] == i
            assert f"frame {i} / {r.length}" in player.info.content
        assert f"**Episode {r.episode}**" in player.info.content and "task return" in player.info.content
        for bad in (-1, r.length + 1):
            with pytest.raises(RolloutError, match="outside"):
                player.set_frame(bad)
        # Scrubbing: the slider, moved from Python (the path a client's drag takes), poses.
        player.slider.value = 9
        assert player.frame == 9 and seen[-1] == 9 and np.array_equal(player.mj_data.qpos, r.qpos[9])
        # An episode during which the tree changed names both versions, and each frame's.
        versions = np.repeat([1, 2], [20, r.length - 20]).astype(np.int64)
        player.load(dataclasses.replace(r, reward_version=versions))
        assert "reward v1, v2" in player.info.content and player.info.content.endswith("reward v1")
        player.set_frame(30)
        assert player.info.content.endswith("reward v2")
        # The player draws a copy: mjviser's rescaling of the visuals leaves the env's model alone.
        assert player.model is not env.unwrapped.model
        assert env.unwrapped.model.vis.scale.framewidth == pytest.approx(player.model.vis.scale.framewidth / 0.3)
    finally:
        player.close()


def test_play_runs_in_real_time_and_stops_at_the_end(server, pendulum) -> None:
    r, env = pendulum
    seen: list[int] = []
    player = RolloutPlayer(server, env.unwrapped.model, dt=env.unwrapped.dt, on_frame=seen.append)
    try:
        player.load(r)
        player.speed_dropdown.value = "4×"  # as a client's choice arrives
        assert player.speed == 4.0
        t0 = time.monotonic()
        player.play()
        assert player.playing and player.play_button.label == "Pause"
        assert wait_until(lambda: player.frame > 0, 2.0)
        assert wait_until(lambda: not player.playing, 5.0)
        elapsed = time.monotonic() - t0
        assert player.frame == r.length and player.play_button.label == "Play"
        assert np.array_equal(player.mj_data.qpos, r.qpos[-1])
        # 50 frames of 0.04 s at 4x: 0.5 s of wall clock.
        expected = r.length * env.unwrapped.dt / 4.0
        assert expected * 0.8 < elapsed < expected + 1.0, elapsed
        assert seen == sorted(seen) and seen[-1] == r.length and len(set(seen)) > 10
        # Play at the end starts over.
        player.set_speed(1.0)
        assert player.speed_dropdown.value == "1×"
        player.play()
        assert wait_until(lambda: 0 < player.frame < r.length, 2.0)
        player.pause()
        time.sleep(0.02)
        stopped = player.frame
        time.sleep(0.15)
        assert not player.playing and player.frame == stopped
    finally:
        player.close()


def test_loads_from_another_thread_while_playing_and_close(server, hopper, pendulum) -> None:
    h, env = hopper
    # The controls may go into a folder handle.
    folder = server.gui.add_folder("Replay")
    player = RolloutPlayer(server, env.unwrapped.model, dt=env.unwrapped.dt, gui=folder)
    assert player.slider._impl.parent_container_id == folder._impl.uuid
    player.load(h)
    player.set_speed(SPEEDS["0.25×"])
    player.play()
    assert wait_until(lambda: player.frame >= 3, 2.0)
    short = Rollout(h.env_id, h.qpos[:11], h.qvel[:11], h.X[:10], h.task_reward[:10], h.dense_reward[:10],
                    h.reward_version[:10], episode=h.episode + 1)
    errors: list[BaseException] = []

    def load_many() -> None:
        try:
            for _ in range(20):
                player.load(short)
                player.load(h)
            player.load(short)
        except BaseException as exc:  # noqa: BLE001 - reported by the assertion below
            errors.append(exc)

    threads = [threading.Thread(target=load_many) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert player.rollout is short and player.slider.max == short.length and player.playing
    assert 0 <= player.frame <= short.length
    assert np.array_equal(player.mj_data.qpos, short.qpos[player.frame])
    pendulum_rollout, _ = pendulum
    with pytest.raises(RolloutError, match="do not fit"):
        player.load(pendulum_rollout)
    thread = player._thread
    player.close()
    assert thread is not None and not thread.is_alive()
    assert server.scene.get_handle_by_name("/bodies") is None
    player.close()  # twice is fine
    with pytest.raises(RuntimeError, match="closed"):
        player.load(h)
    # Room for another task's player in the same server.
    tab = server.gui.add_tab_group().add_tab("Replay")
    other = RolloutPlayer(server, pendulum[1].unwrapped.model, dt=pendulum[1].unwrapped.dt, gui=tab)
    other.load(pendulum_rollout)
    assert server.scene.get_handle_by_name("/bodies/pole") is not None
    other.close()


def test_bad_arguments(server, pendulum) -> None:
    _, env = pendulum
    with pytest.raises(ValueError, match="dt"):
        RolloutPlayer(server, env.unwrapped.model, dt=0.0)
    with pytest.raises(TypeError, match="gui"):
        RolloutPlayer(server, env.unwrapped.model, dt=0.04, gui=3)  # type: ignore[arg-type]
    assert server.scene.get_handle_by_name("/bodies") is None  # nothing drawn for a refused player


# -- branches over an episode ------------------------------------------------------------------


def test_branch_series_of_a_sum_add_up_to_the_reward(pendulum) -> None:
    r, _ = pendulum
    series = branch_series(SUM, r.X, PENDULUM)
    assert [n for n, _ in series] == ["+ 10.0 * pole_angle", "− n2(cart_force)", "+ 0.5"]
    total = evaluate_naive(SUM, r.X)
    assert np.max(np.abs(sum(v for _, v in series) - total)) < 1e-9
    assert np.allclose(series[1][1], -(r.X[:, 4] ** 2))


def test_branch_series_of_a_switch(pendulum) -> None:
    r, _ = pendulum
    (cname, cond), (tname, then), (ename, other) = branch_series(ITE, r.X, PENDULUM)
    assert cname.startswith("if greater_than(cart_position") and tname.startswith("then: ") and ename.startswith("else: ")
    assert set(np.unique(cond)) <= {0.0, 1.0} and 0 < cond.mean() < 1  # both branches taken
    assert np.max(np.abs(then + other - evaluate_naive(ITE, r.X))) < 1e-9
    assert np.all(then[cond == 0] == 0) and np.all(other[cond == 1] == 0)


def test_branch_series_of_a_hierarchical_reward(pendulum) -> None:
    r, _ = pendulum
    lo = (parse("n2(pole_angle)", PENDULUM), parse("cart_velocity - 0.1", PENDULUM))
    hr = HierarchicalReward(parse("x1 * 10 - x2 + cart_position", PENDULUM, max_ref=2), lo)
    series = branch_series(hr, r.X, PENDULUM, lo_names=("upright",))
    names = [n for n, _ in series]
    assert names[0].startswith("+ x1 * 10") and "x1 = upright" in names[0]
    assert names[1].startswith("− x2") and "x2 = cart_velocity - 0.1" in names[1]
    assert names[2] == "+ cart_position"
    assert np.max(np.abs(sum(v for _, v in series) - evaluate_naive(hr, r.X))) < 1e-9


def test_branch_contributions_figure(pendulum) -> None:
    r, _ = pendulum
    fig = branch_contributions(SUM, r.X, PENDULUM, frame=12)
    series = branch_series(SUM, r.X, PENDULUM)
    assert len(fig.data) == len(series) + 1
    assert [t.name for t in fig.data] == [n for n, _ in series] + ["total b"]
    assert np.allclose(fig.data[-1].y, evaluate_naive(SUM, r.X))
    (marker,) = [s for s in fig.layout.shapes if s.name == "frame"]
    assert marker.x0 == marker.x1 == 12
    assert "pole_angle" in fig.data[0].hovertemplate
    fig = branch_contributions(ITE, r.X, PENDULUM, frame=r.length)  # the final pose marks the last step
    assert fig.data[0].yaxis == "y2" and fig.data[0].line.shape == "hv" and fig.data[0].fill == "tozeroy"
    assert fig.layout.yaxis2.overlaying == "y"
    assert fig.layout.shapes[0].x0 == r.length - 1
    assert not branch_contributions(SUM, r.X, PENDULUM).layout.shapes
    fig.to_json()  # what viser's add_plotly sends
    with pytest.raises(RewardError):
        branch_series(SUM, np.zeros((0, 5)), PENDULUM)


def test_frame_values_are_node_values_of_the_frame(pendulum) -> None:
    r, _ = pendulum
    vals = frame_values(ITE, r.X, 7)
    assert set(vals) == {("tree", p) for p in ITE.paths}
    assert vals == node_values(ITE, r.X[7])
    assert vals[("tree", ())] == pytest.approx(float(evaluate_naive(ITE, r.X[7:8])[0]))
    assert frame_values(ITE, r.X, r.length) == frame_values(ITE, r.X, r.length - 1)
    svg = render_tree_svg(ITE, PENDULUM, values=vals)
    assert "iil-taken" in svg and "iil-untaken" in svg
    lo = (parse("n2(pole_angle)", PENDULUM),)
    hr = HierarchicalReward(parse("x1 + cart_position", PENDULUM, max_ref=1), lo)
    hv = frame_values(hr, r.X, 0)
    assert set(hv) == {("hi", p) for p in hr.hi.paths} | {("lo:1", p) for p in lo[0].paths}
    for bad in (-1, r.length + 1):
        with pytest.raises(RewardError, match="outside"):
            frame_values(ITE, r.X, bad)


# -- in a browser ------------------------------------------------------------------------------


@pytest.mark.skipif(not CHROMIUM.exists(), reason=f"no Chromium at {CHROMIUM} (Debian package chromium)")
def test_in_a_browser(server, hopper, tmp_path: Path) -> None:
    from playwright.sync_api import sync_playwright

    h, env = hopper
    player = RolloutPlayer(server, env.unwrapped.model, dt=env.unwrapped.dt)
    player.load(h)
    player.set_frame(5)
    # mjviser lights the scene with an HDR environment map, which software WebGL spends
    # some 10 s of CPU prefiltering before the first frame; the page works the same without.
    server.scene.configure_environment_map(hdri=None)
    port = server.get_port()
    shot = tmp_path / "rollout_player.png"
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(
                executable_path=str(CHROMIUM),
                args=["--use-gl=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"],
            )
            try:
                page = browser.new_page(viewport={"width": 1000, "height": 700})
                page.goto(f"http://127.0.0.1:{port}/")
                page.wait_for_selector("canvas", timeout=20_000)
                knob = page.locator("[role=slider]").first
                knob.wait_for(timeout=20_000)
                page.wait_for_function(
                    "() => document.querySelector('[role=slider]')?.getAttribute('aria-valuenow') === '5'",
                    timeout=10_000,
                )
                page.wait_for_timeout(1000)  # a few rendered frames of the scene
                page.screenshot(path=str(shot))
                # Python -> browser: the player's frame moves the page's slider.
                player.set_frame(23)
                page.wait_for_function(
                    "() => document.querySelector('[role=slider]')?.getAttribute('aria-valuenow') === '23'",
                    timeout=10_000,
                )
                # Browser -> Python: typing a frame into the slider's number box poses it.
                box = page.locator("input.mantine-NumberInput-input").first
                box.fill("31")
                box.press("Enter")
                assert wait_until(lambda: player.frame == 31, 5.0)
                assert np.array_equal(player.mj_data.qpos, h.qpos[31])
            finally:
                browser.close()
    finally:
        player.close()
    from PIL import Image

    img = np.asarray(Image.open(shot).convert("RGB"))
    print(f"screenshot: {shot} {img.shape}")
    assert img.shape[0] >= 600 and img.shape[1] >= 900
    colours = np.unique(img.reshape(-1, 3)[::7], axis=0)
    assert len(colours) > 50  # a drawn scene and panel, not one flat colour
    # The scene's middle (the Hopper, tracked at the centre) is not plain background.
    mid = img[250:450, 350:650].reshape(-1, 3)
    assert np.ptp(mid.astype(int), axis=0).max() > 60
