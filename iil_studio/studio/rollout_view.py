"""Replaying a rollout in the Studio: the 3D player, the branch-contribution chart and per-frame node values.

:class:`RolloutPlayer` draws a MuJoCo model in a Viser server's 3D scene (through
``mjviser``) and poses it from a :class:`~iil_studio.rollouts.Rollout`'s ``qpos``, frame
by frame: a timeline slider, a play/pause button, a speed dropdown and a line of episode
information. A rollout of ``T`` steps has ``T + 1`` frames (the pose before each step and
after the last); frame ``i < T`` shows the pose in which step ``i``'s tree inputs
``X[i]`` were recorded, and the last frame shows the final pose with the last step's
values.

:func:`branch_series` and :func:`branch_contributions` split a reward into its top-level
branches the way :mod:`iil_studio.symbolic.description` reads it (the signed terms of a
sum, the factors of a product, the condition and branches of an ``if_then_else``, the
arguments of any other operator; a hierarchical reward at its HI tree) and follow each
branch over an episode. :func:`frame_values` gives every node's value at one frame, keyed
for :func:`~iil_studio.studio.tree_view.render_tree_svg`, so that the tree can be redrawn
per frame with its taken branches marked.

Everything is evaluated with the float64 reference semantics
(:func:`~iil_studio.symbolic.evaluate.evaluate_naive`): an episode is at most a few
thousand rows, for which numpy is fast, exact, and needs no compilation.
"""

from __future__ import annotations

import copy
import html
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Union

import mujoco
import numpy as np
import plotly.graph_objects as go
import viser
from mjviser.scene import ViserMujocoScene

from iil_studio.rollouts import Rollout, RolloutError
from iil_studio.studio.tree_view import NodeKey, node_values
from iil_studio.symbolic.description import _num, _top_level
from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.evaluate import evaluate_naive
from iil_studio.symbolic.text import to_infix
from iil_studio.symbolic.tree import HierarchicalReward, InputSpace, Reward, Tree

__all__ = ["SPEEDS", "RolloutPlayer", "branch_contributions", "branch_series", "frame_values"]

#: The speed dropdown's options and the factors they stand for.
SPEEDS: dict[str, float] = {"0.25×": 0.25, "0.5×": 0.5, "1×": 1.0, "2×": 2.0, "4×": 4.0}
# Faster than this the browser cannot show the frames anyway; playback skips frames
# instead, so that it keeps to real time x speed (Hopper's 125 Hz at 4x would be 500 Hz).
_MAX_FPS = 60.0
#: Where :class:`RolloutPlayer` may put its controls.
GuiTarget = Union[viser.GuiApi, viser.GuiFolderHandle, viser.GuiTabHandle]
# mjviser's top-level scene nodes: it has no prefix option, so these names are fixed.
_SCENE_ROOTS = ("/bodies", "/fixed_bodies", "/hull", "/decor")
_NAME_CHARS = 48
# Okabe-Ito, without black (the total) and yellow (unreadable on white).
_COLOURS = ("#0072b2", "#e69f00", "#009e73", "#cc79a7", "#d55e00", "#56b4e9", "#882255", "#999933")




def _versions_text(versions: np.ndarray) -> str:
    vs = sorted({int(v) for v in versions})
    if vs == [0]:
        return "no reward tree"
    names = ["none" if v == 0 else f"v{v}" for v in vs]
    return "reward " + (", ".join(names) if len(names) <= 4 else f"{names[0]} … {names[-1]}")


def _info_markdown(rollout: Rollout | None, frame: int, dt: float) -> str:
    if rollout is None:
        return "*No episode loaded.*"
    ended = "fell" if rollout.terminated else "time limit"
    head = (
        f"**Episode {rollout.episode}** · training step {rollout.step:,} · {rollout.length} steps ({ended}) · "
        f"task return {_num(rollout.task_return)} · {_versions_text(rollout.reward_version)}"
    )
    row = min(frame, rollout.length - 1)
    now = f"frame {frame} / {rollout.length} · t = {frame * dt:.2f} s · task reward {_num(float(rollout.task_reward[row]))}"
    if np.unique(rollout.reward_version).size > 1:
        # The tree changed during the episode: say which one this step was rewarded by.
        version = int(rollout.reward_version[row])
        now += " · " + ("no reward tree" if version == 0 else f"reward v{version}")
    return f"{head}  \n{now}"


class RolloutPlayer:
    """Replay rollouts of one MuJoCo model in a Viser server's 3D scene.

    The scene is shared by every client of the server (Viser has one 3D scene per
    server); the controls go where ``gui`` says. ``mjviser`` names its scene nodes
    ``/bodies/...`` and ``/fixed_bodies/...`` with no prefix, so one server shows one
    player: :meth:`close` the old one before creating a player for another model.

    Every method may be called from any thread; playback runs on a daemon thread that
    starts with the first :meth:`play`.

    :param server: the Viser server.
    :param mj_model: the task's model (``env.unwrapped.model``). The player draws a copy,
        since ``mjviser`` rescales the model's visual settings in place.
    :param dt: seconds between frames, the environment's control timestep
        (``env.unwrapped.dt``: 0.04 s for InvertedPendulum-v5, 0.008 s for Hopper-v5).
    :param gui: where the controls go: a ``GuiApi`` (``server.gui``, the default, or a
        ``client.gui``), or a folder or tab handle (the controls are created inside it).
        Creating the player inside a ``with folder:`` block works too.
    :param on_frame: called with the frame index after every frame is shown (from the
        caller's thread, the playback thread or Viser's callback pool; calls do not
        overlap, and a frame already superseded by a newer one is not reported).
    :raises ValueError: if ``dt`` is not a positive number.
    :raises TypeError: if ``gui`` is none of the above.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        mj_model: mujoco.MjModel,
        *,
        dt: float,
        gui: GuiTarget | None = None,
        on_frame: Callable[[int], None] | None = None,
    ) -> None:
        try:
            step = float(dt)
        except (TypeError, ValueError):
            step = math.nan
        if isinstance(dt, bool) or not (math.isfinite(step) and step > 0):
            raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
        api, container = _gui_target(server, gui)  # refused before anything is drawn
        self.server = server
        self.dt = step
        self.model = copy.deepcopy(mj_model)
        self._data = mujoco.MjData(self.model)
        self._on_frame = on_frame
        self._lock = threading.RLock()
        self._cond = threading.Condition(self._lock)
        # Serialises on_frame without holding the state lock, so a slow callback (a tree
        # redraw) delays no scrub, load or pause.
        self._notify_lock = threading.RLock()
        self._rollout: Rollout | None = None
        self._frame = 0
        self._playing = False
        self._speed = 1.0
        self._reanchor = True
        self._closed = False
        self._thread: threading.Thread | None = None
        #: The ``mjviser`` scene (camera tracking, overlays, ... can be set on it).
        self.scene = ViserMujocoScene(server, self.model, num_envs=1)
        mujoco.mj_forward(self.model, self._data)
        self.scene.update_from_mjdata(self._data)

        if container is not None:
            with container:
                self._build_controls(api)
        else:
            self._build_controls(api)

    def _build_controls(self, gui: viser.GuiApi) -> None:
        #: The timeline slider (frames 0 .. T).
        self.slider = gui.add_slider("Frame", min=0, max=1, step=1, initial_value=0, disabled=True)
        #: The play/pause button.
        self.play_button = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY, disabled=True)
        #: The speed dropdown (:data:`SPEEDS`).
        self.speed_dropdown = gui.add_dropdown("Speed", tuple(SPEEDS), initial_value="1×")
        #: The episode information.
        self.info = gui.add_markdown(_info_markdown(None, 0, self.dt))
        self.slider.on_update(self._on_slider)
        self.play_button.on_click(lambda _: self.toggle())
        self.speed_dropdown.on_update(self._on_speed)

    # -- state -----------------------------------------------------------------------------

    @property
    def rollout(self) -> Rollout | None:
        """The loaded rollout, or ``None``."""
        return self._rollout

    @property
    def frame(self) -> int:
        """The frame shown (0 .. T)."""
        return self._frame

    @property
    def playing(self) -> bool:
        """Whether playback is running."""
        return self._playing

    @property
    def speed(self) -> float:
        """Playback speed, a factor of real time."""
        return self._speed

    @property
    def mj_data(self) -> mujoco.MjData:
        """The player's own ``MjData``, posed at the frame shown (read it, do not write it)."""
        return self._data

    # -- loading and posing ------------------------------------------------------------------

    def load(self, rollout: Rollout) -> None:
        """Show ``rollout`` from frame 0; playback, if running, goes on from there.

        :param rollout: an episode of this player's model.
        :raises RolloutError: if its poses do not fit the model (another task's rollout).
        :raises RuntimeError: after :meth:`close`.
        """
        nq, nv = self.model.nq, self.model.nv
        if rollout.qpos.shape[1] != nq or rollout.qvel.shape[1] != nv:
            raise RolloutError(
                f"rollout of {rollout.env_id or 'an unknown task'} has poses (nq={rollout.qpos.shape[1]}, "
                f"nv={rollout.qvel.shape[1]}) that do not fit this player's model (nq={nq}, nv={nv})"
            )
        with self._lock:
            self._check_open()
            self._rollout = rollout
            # Frame 0 before the slider moves: its callback then sees no change to make.
            self._frame = 0
            self.slider.value = 0
            self.slider.max = rollout.length
            self.slider.disabled = False
            self.play_button.disabled = False
            self._reanchor = True
            self._cond.notify_all()
        self._show(0, rollout)

    def set_frame(self, i: int) -> None:
        """Pose the scene at frame ``i`` and report it to ``on_frame``.

        :param i: frame index, 0 .. T (T: the pose after the last step).
        :raises RolloutError: if no rollout is loaded or ``i`` is out of range.
        """
        with self._lock:
            r = self._rollout
            if r is None:
                raise RolloutError("no rollout loaded; call load() first")
        if not self._show(int(i), r):
            raise RolloutError(f"frame {i} is outside 0..{r.length} (or another rollout was loaded meanwhile)")

    def _show(self, i: int, rollout: Rollout) -> bool:
        """Pose frame ``i`` of ``rollout`` if that rollout is still the loaded one."""
        with self._lock:
            if self._closed or rollout is not self._rollout or not 0 <= i <= rollout.length:
                return False
            self._frame = i
            self._data.qpos[:] = rollout.qpos[i]
            self._data.qvel[:] = rollout.qvel[i]
            mujoco.mj_forward(self.model, self._data)
            self.scene.update_from_mjdata(self._data)
            self.slider.value = i
            self.info.content = _info_markdown(rollout, i, self.dt)
        if self._on_frame is not None:
            with self._notify_lock:
                if self._frame == i and self._rollout is rollout:
                    self._on_frame(i)
        return True

    def _on_slider(self, event: viser.GuiEvent) -> None:
        v = int(round(float(event.target.value)))
        with self._lock:
            r = self._rollout
            if r is None or v == self._frame or not 0 <= v <= r.length:
                return
        self._show(v, r)

    # -- playback ----------------------------------------------------------------------------

    def play(self) -> None:
        """Start playback (from frame 0 if at the last frame); nothing without a rollout.

        :raises RuntimeError: after :meth:`close`.
        """
        with self._lock:
            self._check_open()
            r = self._rollout
            if r is None or self._playing:
                return
            at_end = self._frame >= r.length
        if at_end:
            # Posed before playing starts, or the thread would see the end and stop at once.
            self._show(0, r)
        with self._lock:
            if self._closed or self._playing or self._rollout is not r:
                return
            self._set_playing(True)
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="rollout-player", daemon=True)
                self._thread.start()

    def pause(self) -> None:
        """Stop playback at the frame shown."""
        with self._lock:
            if self._playing:
                self._set_playing(False)

    def toggle(self) -> None:
        """Play if paused, pause if playing (the button's action)."""
        with self._lock:
            if self._closed:
                return
            playing = self._playing
        # Outside the lock: play() may pose a frame, and on_frame must not run under it.
        if playing:
            self.pause()
        else:
            self.play()

    def set_speed(self, speed: float) -> None:
        """Set the playback speed.

        :param speed: factor of real time (> 0); the dropdown shows it if it is one of
            :data:`SPEEDS`.
        :raises ValueError: if ``speed`` is not positive.
        """
        speed = float(speed)
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be a positive factor of real time, got {speed!r}")
        with self._lock:
            if self._closed:
                return
            self._speed = speed
            self._reanchor = True
            for label, f in SPEEDS.items():
                if f == speed:
                    self.speed_dropdown.value = label
            self._cond.notify_all()

    def _on_speed(self, event: viser.GuiEvent) -> None:
        f = SPEEDS.get(str(event.target.value))
        if f is not None and f != self._speed:
            self.set_speed(f)

    def _set_playing(self, on: bool) -> None:
        # Caller holds the lock.
        self._playing = on
        self._reanchor = True
        self.play_button.label = "Pause" if on else "Play"
        self.play_button.icon = viser.Icon.PLAYER_PAUSE if on else viser.Icon.PLAYER_PLAY
        self._cond.notify_all()

    def _run(self) -> None:
        # Frames follow the wall clock from an anchor (frame, time), re-anchored whenever
        # the pace or the position changes under it (speed, load, a scrub): slow drawing
        # then skips frames instead of slowing the episode down.
        anchor_frame, anchor_time = 0, 0.0
        shown = -1
        while True:
            with self._cond:
                while not self._playing and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                r = self._rollout
                assert r is not None  # play() needs a rollout
                now = time.monotonic()
                if self._reanchor or self._frame != shown:
                    anchor_frame, anchor_time = self._frame, now
                    self._reanchor = False
                speed = self._speed
                target = min(anchor_frame + int((now - anchor_time) * speed / self.dt + 1e-9), r.length)
            if target != shown:
                self._show(target, r)
                shown = target
            with self._cond:
                if self._rollout is r and self._playing and self._frame >= r.length and not self._reanchor:
                    self._set_playing(False)
                    continue
                # Sleep until the next frame is due; any change of state wakes us early.
                due = anchor_time + (target - anchor_frame + 1) * self.dt / speed
                wait = max(due - time.monotonic(), 1.0 / _MAX_FPS)
                self._cond.wait(timeout=wait)

    # -- closing ---------------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("this RolloutPlayer is closed")

    def close(self, *, remove: bool = True) -> None:
        """Stop playback and its thread; by default also remove the controls and the model
        from the scene. Closing twice does nothing.

        :param remove: remove the GUI controls and ``mjviser``'s scene nodes
            (``/bodies``, ``/fixed_bodies``, ...), making room for another model's player.
        """
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._playing = False
            self._cond.notify_all()
            thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=5.0)
        if remove:
            for handle in (self.slider, self.play_button, self.speed_dropdown, self.info):
                handle.remove()
            for name in _SCENE_ROOTS:
                self.server.scene.remove_by_name(name)


def _gui_target(server: viser.ViserServer, gui: GuiTarget | None) -> tuple[viser.GuiApi, Any]:
    """The ``GuiApi`` to add controls through, and a container to enter around it (or ``None``)."""
    if gui is None:
        return server.gui, None
    if isinstance(gui, viser.GuiApi):
        return gui, None
    if hasattr(gui, "__enter__"):
        # A folder or tab belongs to one GuiApi (the server's or a client's): add through
        # that one, or Viser refuses to nest a server element in a client's container.
        # Viser has no public accessor for it; a tab reaches it through its tab group.
        owner = getattr(gui, "_parent", gui)
        api = getattr(getattr(owner, "_impl", None), "gui_api", None)
        return (api if isinstance(api, viser.GuiApi) else server.gui), gui
    raise TypeError(f"gui must be a viser GuiApi, a folder or tab handle, or None; got {type(gui).__name__}")


# -- branches over an episode --------------------------------------------------------------


@dataclass(frozen=True)
class _Series:
    name: str
    formula: str
    role: str
    values: np.ndarray


def _input_space(inputs: InputSpace | Sequence[str] | None) -> InputSpace | None:
    if inputs is None or isinstance(inputs, InputSpace):
        return inputs
    try:
        return InputSpace(tuple(str(n) for n in inputs))
    except RewardError:
        # Names that are no identifiers (a free-form header) cannot be printed back as
        # formulas; s_j is still correct.
        return None


def _short(text: str, n: int = _NAME_CHARS) -> str:
    return text if len(text) <= n else text[: n - 1] + "…"


def _samples(X: np.ndarray) -> np.ndarray:
    x = np.asarray(X, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] == 0:
        raise RewardError(f"an episode's inputs are (T, q) with T >= 1, got shape {np.shape(X)}")
    return x


def _series(
    reward: Reward, X: np.ndarray, inputs: InputSpace | Sequence[str] | None, lo_names: Sequence[str]
) -> tuple[list[_Series], np.ndarray]:
    """The top-level branches over the rows of ``X``, and the reward itself."""
    if not isinstance(reward, (Tree, HierarchicalReward)):
        raise RewardError(f"a reward is a Tree or a HierarchicalReward, got {type(reward).__name__}")
    x = _samples(X)
    names = _input_space(inputs)
    tree = reward.hi if isinstance(reward, HierarchicalReward) else reward
    refs: list[np.ndarray] | None = None
    if isinstance(reward, HierarchicalReward):
        refs = [evaluate_naive(lo, x) for lo in reward.lo]
    total = evaluate_naive(reward, x)
    _, parts = _top_level(tree)
    values = {i: evaluate_naive(Tree.trusted(tree.tokens[i : tree.subtree_end(i)]), x, refs) for i, _, _ in parts}
    cond = next((values[i] > 0 for i, role, _ in parts if role == "condition"), None)
    out: list[_Series] = []
    n_args = 0
    for i, role, sign in parts:
        sub = Tree.trusted(tree.tokens[i : tree.subtree_end(i)])
        formula = to_infix(sub, names)
        v = values[i]
        if role == "term":
            label, series = ("− " if sign < 0 else "+ ") + formula, sign * v
        elif role == "condition":
            label, series = "if " + formula, (v > 0).astype(np.float64)
        elif role in ("then", "else"):
            assert cond is not None
            chosen = cond if role == "then" else ~cond
            label, series = f"{role}: {formula}", np.where(chosen, v, 0.0)
        elif role == "factor":
            label, series = "× " + formula, v
        elif role == "argument":
            n_args += 1
            label, series = f"arg {n_args}: {formula}", v
        else:
            label, series = formula, v
        if isinstance(reward, HierarchicalReward) and sub.refs():
            refs_text = []
            for k in sorted(sub.refs()):
                lo_name = lo_names[k - 1] if k <= len(lo_names) and lo_names[k - 1] else ""
                refs_text.append(f"x{k} = {lo_name or _short(to_infix(reward.lo[k - 1], names), 24)}")
            formula = f"{formula}  [{'; '.join(refs_text)}]"
            label = f"{_short(label, 32)} [{', '.join(refs_text)}]"
        out.append(_Series(_short(label), formula, role, np.asarray(series, dtype=np.float64)))
    return out, total


def branch_series(
    reward: Reward, X: np.ndarray, inputs: InputSpace | Sequence[str] | None = None, *, lo_names: Sequence[str] = ()
) -> list[tuple[str, np.ndarray]]:
    """Each top-level branch of ``reward`` over an episode, as the chart draws it.

    * a sum: each term's signed contribution (the series add up to the reward);
    * ``if_then_else(a, b, c)``: the condition's truth (1.0 / 0.0) first, then ``a`` where
      it is true and 0 elsewhere, then ``b`` where it is false and 0 elsewhere (the two
      branches add up to the reward);
    * a product: each factor's value; any other operator: each argument's value; a single
      leaf: its value;
    * a :class:`HierarchicalReward`: the same at its HI tree, LO trees named in the labels.

    :param reward: a tree or a hierarchical reward.
    :param X: the episode's tree inputs (T, q), e.g. :attr:`Rollout.X`.
    :param inputs: input names for the labels (an :class:`InputSpace` or names); ``s_j``
        without.
    :param lo_names: optional names of the LO trees, used for ``x_k`` in the labels.
    :return: ``(label, values (T,))`` per branch, in the order of the formula; labels are
        short formulas (at most 48 characters), prefixed ``+``/``−`` (terms), ``×``
        (factors), ``if``, ``then:``, ``else:`` or ``arg k:``.
    :raises RewardError: for a non-reward or inputs that are not (T, q).
    """
    series, _ = _series(reward, X, inputs, lo_names)
    return [(s.name, s.values) for s in series]


def branch_contributions(
    reward: Reward,
    X: np.ndarray,
    inputs: InputSpace | Sequence[str] | None = None,
    frame: int | None = None,
    *,
    lo_names: Sequence[str] = (),
    height: int = 320,
) -> go.Figure:
    """A chart of every top-level branch of ``reward`` over an episode, and the reward ``b``.

    One line per branch of :func:`branch_series` (named by its short formula, the full
    formula in the hover text), an ``if_then_else`` condition as a shaded step trace on a
    0–1 axis at the right, the reward as a thick black line named ``"total b"`` (the last
    trace), and, with ``frame``, a dotted vertical marker at that step: a layout shape
    named ``"frame"``, so a caller can move it with
    ``fig.update_shapes(x0=i, x1=i, selector={"name": "frame"})``.

    :param reward: a tree or a hierarchical reward.
    :param X: the episode's tree inputs (T, q).
    :param inputs: input names for the labels; ``s_j`` without.
    :param frame: the frame to mark (0 .. T; frame T, the final pose, marks the last step).
    :param lo_names: optional names of the LO trees.
    :param height: figure height in pixels.
    :return: the Plotly figure (for ``gui.add_plotly``).
    :raises RewardError: for a non-reward or inputs that are not (T, q).
    """
    series, total = _series(reward, X, inputs, lo_names)
    steps = np.arange(total.shape[0])
    fig = go.Figure()
    has_condition = False
    colour = 0
    for s in series:
        tip = html.escape(s.formula)
        if s.role == "condition":
            has_condition = True
            fig.add_trace(
                go.Scatter(
                    x=steps, y=s.values, name=s.name, yaxis="y2", mode="lines", line={"shape": "hv", "width": 0.5,
                    "color": "rgba(120,120,120,0.6)"}, fill="tozeroy", fillcolor="rgba(150,150,150,0.18)",
                    hovertemplate=f"{tip}<br>step %{{x}}: %{{y:.0f}}<extra>condition</extra>",
                )
            )
            continue
        fig.add_trace(
            go.Scatter(
                x=steps, y=s.values, name=s.name, mode="lines",
                line={"width": 1.6, "color": _COLOURS[colour % len(_COLOURS)]},
                hovertemplate=f"{tip}<br>step %{{x}}: %{{y:.4g}}<extra></extra>",
            )
        )
        colour += 1
    fig.add_trace(
        go.Scatter(
            x=steps, y=total, name="total b", mode="lines", line={"width": 2.6, "color": "#111111"},
            hovertemplate="reward b<br>step %{x}: %{y:.4g}<extra></extra>",
        )
    )
    layout: dict[str, Any] = {
        "template": "plotly_white",
        "height": height,
        "margin": {"l": 50, "r": 40 if has_condition else 10, "t": 10, "b": 40},
        "xaxis": {"title": {"text": "step"}, "range": [0, max(int(steps[-1]), 1)]},
        "yaxis": {"title": {"text": "contribution to b"}, "zeroline": True},
        "legend": {"orientation": "h", "y": -0.25, "x": 0, "font": {"size": 10}},
        "hovermode": "x unified",
    }
    if has_condition:
        layout["yaxis2"] = {
            "overlaying": "y", "side": "right", "range": [-0.05, 1.05], "showgrid": False,
            "tickvals": [0, 1], "ticktext": ["false", "true"], "title": {"text": "condition"},
        }
    fig.update_layout(**layout)
    if frame is not None:
        x = min(max(int(frame), 0), int(steps[-1]))
        fig.add_shape(
            type="line", name="frame", x0=x, x1=x, xref="x", y0=0, y1=1, yref="paper",
            line={"color": "#444444", "width": 1.5, "dash": "dot"},
        )
    return fig


def frame_values(reward: Reward, X: np.ndarray, frame: int) -> dict[NodeKey, float]:
    """Every node's value at one frame of an episode, for ``render_tree_svg(values=...)``.

    :param reward: a tree or a hierarchical reward.
    :param X: the episode's tree inputs (T, q).
    :param frame: 0 .. T; frame T (the final pose, after the last step) gives the last
        step's values.
    :return: ``{(target, path): value}`` for every node of every tree (targets ``"tree"``,
        or ``"hi"`` and ``"lo:k"``), as :func:`~iil_studio.studio.tree_view.node_values`.
    :raises RewardError: if ``frame`` is outside 0 .. T or ``X`` is not (T, q).
    """
    x = _samples(X)
    f = int(frame)
    if not 0 <= f <= x.shape[0]:
        raise RewardError(f"frame {frame} is outside 0..{x.shape[0]} of an episode of {x.shape[0]} steps")
    return node_values(reward, x[min(f, x.shape[0] - 1)])
