"""The Studio: a Viser app over a running training loop.

One :class:`Studio` serves one session. A pump thread reads the training process's events
(:mod:`iil_studio.studio.channel`) and updates the page; every connected browser sees the
same state, because every control lives in the server's shared GUI — including the editor,
which several people therefore use like a shared document. The page has:

* a status line: the stage running (expert cost, discovery, agent) with its progress, the
  method, step and reward version, and pause/resume;
* **Training**: learning curves (task return, augmented return) and fit curves (R, RMSE,
  disagreement), live;
* **Reward**: the tree drawn as a tree (:mod:`iil_studio.studio.tree_view`), coloured by
  each node's value at the rollout frame shown, its formula in LaTeX, and the version
  history with what changed between versions;
* **Rollout**: the latest episode replayed in the 3D scene with a scrubber and speed
  control (:mod:`iil_studio.studio.rollout_view`), and each branch's contribution to b;
* **Edit**: the reward editor (select a node; set a constant, change the operator, replace
  or prune a branch, add a branch), a preview of the edit on the cost dataset (R and
  disagreement against the expert cost, learned vs expert cost, value distributions), then
  apply (hot-swapped into training as the next version), undo and redo;
* **Explain**: a generated description of the reward (:mod:`iil_studio.symbolic.description`).
"""

from __future__ import annotations

import html
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import plotly.graph_objects as go
import viser

from iil_studio.discovery.training_signal import fit_metrics
from iil_studio.rollouts import Rollout, load_rollout
from iil_studio.studio.channel import ProcessExited, TrainingProcess
from iil_studio.studio.tree_view import NodeEntry, node_list, node_values, render_tree_svg
from iil_studio.symbolic import edits
from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.evaluate import evaluate
from iil_studio.symbolic.operators import OPERATORS
from iil_studio.symbolic.text import to_infix, to_latex
from iil_studio.symbolic.tree import Const, Reward, as_tree, parse_path
from iil_studio.tasks import make_env
from iil_studio.training.loop import (
    CheckpointSaved,
    CommandFailed,
    Finished,
    Metrics,
    NewRewardVersion,
    Pause,
    Resume,
    RolloutSnapshot,
    StageChanged,
    SwapReward,
)
from iil_studio.training.session import Session

__all__ = ["Studio", "VersionInfo"]

_STAGES = ("expert cost", "discovery", "agent")
_LATEST = "latest (follows training)"
_CURVES = (("task_return", "task return"), ("augmented_return", "augmented return"))
_FITS = (("R", "R"), ("RMSE", "RMSE"), ("disagreement", "disagreement"))


@dataclass(frozen=True)
class VersionInfo:
    """One reward version as the page lists it."""

    version: int
    reward: Reward
    source: str
    author: str
    step: int
    fit: dict[str, float]
    changes: str
    note: str = ""


def _figure(title: str, height: int = 260) -> go.Figure:
    fig = go.Figure()
    fig.update_layout(title=dict(text=title, font=dict(size=13)), height=height, margin=dict(l=40, r=10, t=36, b=30),
                      legend=dict(orientation="h", y=-0.25), template="plotly_white")
    return fig


def latex_svg(latex: str, fontsize: int = 13) -> str:
    """The LaTeX formula typeset as inline SVG by matplotlib's mathtext (viser's markdown
    does not typeset mathematics); "" if mathtext cannot read it."""
    import io

    from matplotlib.figure import Figure

    fig = Figure(figsize=(0.01, 0.01))
    fig.text(0, 0, f"${latex}$", fontsize=fontsize)
    buf = io.StringIO()
    try:
        fig.savefig(buf, format="svg", bbox_inches="tight", pad_inches=0.05, transparent=True)
    except (ValueError, RuntimeError):
        return ""
    svg = buf.getvalue()
    return svg[svg.index("<svg"):]


def _constant(text: str) -> float:
    """The number typed in the Constant box; a clear error for anything else."""
    try:
        value = float(str(text).strip())
    except ValueError:
        raise RewardError(f"{str(text)[:40]!r} is not a number (write e.g. 0.5, -2 or 1e-4)") from None
    if not math.isfinite(value):
        raise RewardError(f"a constant must be a finite number, got {str(text)[:40]!r}")
    return value


def error_html(message: str, text: str = "", position: int | None = None) -> str:
    """An inline error: the message, and the text with a caret under ``position``."""
    out = f'<div class="iil-error"><b>Error:</b> {html.escape(message)}'
    if text and position is not None and 0 <= position <= len(text):
        caret = " " * position + "^"
        out += (f'<pre data-testid="error-position">{html.escape(text)}\n'
                f"{caret}</pre>")
    return out + "</div>"


class Studio:
    """The web app of one session.

    :param session: the session (its history is read from disk first).
    :param process: the training process to drive (``None``: show the stored session only).
    :param host: interface to bind (127.0.0.1 unless told otherwise).
    :param port: TCP port.
    """

    def __init__(self, session: Session, process: TrainingProcess | None, host: str = "127.0.0.1",
                 port: int = 8080) -> None:
        self.session = session
        self.process = process
        cfg = session.config
        self.env_id = str(cfg["env"])
        self.method = str(cfg["method"])
        from iil_studio.agent.algorithms import METHODS
        from iil_studio.tasks import task_inputs

        self.method_label = METHODS[self.method].label
        self.inputs = task_inputs(self.env_id)
        env = make_env(self.env_id)
        self.mj_model = env.unwrapped.model
        self.dt = float(env.unwrapped.dt)
        env.close()
        self.lock = threading.RLock()
        self.stage = "starting"
        self.stage_message = ""
        self.progress: float | None = None
        self.step = int(session.data.get("step", 0))
        self.metrics: list[dict[str, Any]] = session.metrics()
        self.versions: list[VersionInfo] = [self._info_from_stored(v) for v in session.reward_versions()]
        self.rollout: Rollout | None = None
        self.frame = 0
        self.dataset: tuple[np.ndarray, np.ndarray] | None = None
        self._dataset_mtime = 0.0
        self.finished: str | None = None
        self.failures: list[str] = []
        self.refit_notice = ""
        # Editor state: the pending (previewed, not yet applied) edit and the undo/redo stacks.
        self.pending: Reward | None = None
        self.pending_records: list[dict[str, Any]] = []
        self.locks: set[str] = set()
        self._pause_notice = ""
        self._applied: Reward | None = None  # what the last Apply sent, until its version arrives
        #: Each open page's name, by viser client id (see :meth:`_note_author`).
        self._authors: dict[int, str] = {}
        self.undo_stack: list[Reward] = [v.reward for v in self.versions[:-1]]
        self.redo_stack: list[Reward] = []
        self.applied_at: dict[int, float] = {}
        self.listeners: list[Callable[[Any], None]] = []
        self._entries: list[NodeEntry] = []
        self._redraw = threading.Event()
        self._dirty: set[str] = set()
        self._dirty_lock = threading.Lock()
        self._running = False

        self.server = viser.ViserServer(host=host, port=port, label="iIL Studio", verbose=False)
        self.server.gui.configure_theme(control_layout="fixed", control_width="large", show_share_button=False,
                                        brand_color=(33, 102, 172))
        self._build_gui()
        paths = session.rollout_paths()
        if paths:
            try:
                self._show_rollout(load_rollout(paths[-1]))
            except RewardError:
                pass
        self._refresh_all()
        self._running = True
        threading.Thread(target=self._redraw_loop, daemon=True, name="iil-studio-redraw").start()
        self._pump = threading.Thread(target=self._pump_events, daemon=True, name="iil-studio-events")
        self._pump.start()

    # -- reading state ---------------------------------------------------------------------

    @staticmethod
    def _info_from_stored(v: Any) -> VersionInfo:
        m = v.metadata
        return VersionInfo(v.version, v.reward, v.source, str(m.get("author", "")), int(m.get("step", 0)),
                           dict(m.get("fit") or {}), str(m.get("changes", "")), str(m.get("note", "")))

    @property
    def reward(self) -> Reward | None:
        """The reward in force."""
        return self.versions[-1].reward if self.versions else None

    @property
    def version(self) -> int:
        """The version in force (0: none yet)."""
        return self.versions[-1].version if self.versions else 0

    def _load_dataset(self) -> None:
        path = self.session.dataset_path
        if not path.exists() or path.stat().st_mtime == self._dataset_mtime:
            return
        stored = self.session.load_cost_dataset()
        if stored is not None:
            self.dataset = (stored[0], stored[1])
            self._dataset_mtime = path.stat().st_mtime

    # -- the page --------------------------------------------------------------------------

    def _build_gui(self) -> None:
        from iil_studio.web_assets import asset_text

        gui = self.server.gui
        # viser renders <style> in an HTML element, so the page's classes come from web_assets/.
        gui.add_html(f"<style>{asset_text('studio.css')}</style>")
        gui.add_markdown(f"### iIL Studio\n`{self.session.name}` · **{self.env_id}** · {self.method_label}")
        self.h_stage = gui.add_html("")
        self.h_progress = gui.add_progress_bar(0.0, animated=True)
        with gui.add_folder("Training control", expand_by_default=True):
            self.h_pause = gui.add_button("Pause training", icon=viser.Icon.PLAYER_PAUSE)
            self.h_resume = gui.add_button("Resume training", icon=viser.Icon.PLAYER_PLAY, visible=False)
            # What training refused or why it ended, whichever tab is open.
            self.h_alert = gui.add_html("")
        self.h_pause.on_click(lambda _: self._pause())
        self.h_resume.on_click(lambda _: self._send(Resume()))
        tabs = gui.add_tab_group()
        with tabs.add_tab("Training", viser.Icon.CHART_LINE):
            self.h_returns = gui.add_plotly(_figure("Returns"), aspect=1.6)
            self.h_fits = gui.add_plotly(_figure("Fit to the expert cost"), aspect=1.6)
        with tabs.add_tab("Reward", viser.Icon.BINARY_TREE):
            self.h_tree = gui.add_html("<p>No reward tree yet.</p>")
            self.h_formula = gui.add_html("")
            self.h_versions = gui.add_html("")
        with tabs.add_tab("Rollout", viser.Icon.PLAYER_PLAY):
            from iil_studio.studio.rollout_view import RolloutPlayer

            self.h_episode = gui.add_dropdown("Episode", [_LATEST], initial_value=_LATEST,
                                              hint="follow the latest snapshot, or replay a stored one")
            self.h_episode.on_update(lambda _: self._on_episode())
            self.player = RolloutPlayer(self.server, self.mj_model, dt=self.dt, gui=gui, on_frame=self._on_frame)
            self.h_branches = gui.add_plotly(_figure("Branch contributions to b"), aspect=1.4)
        with tabs.add_tab("Edit", viser.Icon.PENCIL):
            self._build_editor(gui)
        with tabs.add_tab("Explain", viser.Icon.INFO_CIRCLE):
            self.h_explain = gui.add_markdown("No reward yet.")

    def _build_editor(self, gui: Any) -> None:
        self.h_author = gui.add_text("Your name", "", hint="stored with every edit you apply")
        self.h_node = gui.add_dropdown("Node", ["(no tree yet)"])
        self.h_node_info = gui.add_markdown("")
        # A text box, not a number input: viser's rounds to its step and mangles 1e-4.
        self.h_const = gui.add_text("Constant", "0.0", hint="a finite number, e.g. 0.5, -2, 1e-4")
        self.h_set_const = gui.add_button("Set constant")
        self.h_lock = gui.add_checkbox("Lock this constant in refits", False)
        self.h_op = gui.add_dropdown("Operator", ["-"])
        self.h_set_op = gui.add_button("Change operator")
        self.h_expr = gui.add_text("Expression", "", hint="a subtree in infix, e.g. greater_than(torso_height, 1.2)")
        self.h_replace = gui.add_button("Replace subtree")
        self.h_prune = gui.add_button("Prune branch")
        self.h_wrap_op = gui.add_dropdown("Add branch with", [n for n, o in OPERATORS.items() if o.arity == 2],
                                          initial_value="add")
        self.h_wrap_expr = gui.add_text("New branch", "", hint="the other argument, e.g. 0.1 * forward_velocity")
        self.h_wrap = gui.add_button("Add branch")
        self.h_error = gui.add_html("")
        self.h_preview = gui.add_html("")
        self.h_scatter = gui.add_plotly(_figure("Learned vs expert cost"), aspect=1.2, visible=False)
        self.h_hist = gui.add_plotly(_figure("Reward values"), aspect=1.6, visible=False)
        self.h_apply = gui.add_button("Apply", color="green", disabled=True)
        self.h_discard = gui.add_button("Discard", disabled=True)
        self.h_undo = gui.add_button("Undo", icon=viser.Icon.ARROW_BACK_UP)
        self.h_redo = gui.add_button("Redo", icon=viser.Icon.ARROW_FORWARD_UP, disabled=True)
        self.h_author.on_update(self._note_author)
        self.h_node.on_update(lambda _: self._on_select())
        self.h_set_const.on_click(lambda e: self._edit("set_constant", e))
        self.h_set_op.on_click(lambda e: self._edit("change_operator", e))
        self.h_replace.on_click(lambda e: self._edit("replace_subtree", e))
        self.h_prune.on_click(lambda e: self._edit("prune", e))
        self.h_wrap.on_click(lambda e: self._edit("wrap", e))
        self.h_lock.on_update(lambda _: self._on_lock())
        self.h_apply.on_click(self.apply)
        self.h_discard.on_click(lambda _: self.discard())
        self.h_undo.on_click(self.undo)
        self.h_redo.on_click(self.redo)

    def _note_author(self, event: Any) -> None:
        # The editor's widgets are shared by every open page, the name box too: each page's
        # own name is kept from its own typing, so that an edit is stored under the name of
        # whoever clicked, not of whoever typed last.
        if getattr(event, "client_id", None) is not None:
            self._authors[event.client_id] = str(self.h_author.value).strip()

    def _author(self, event: Any = None) -> str:
        """The name of the page that sent ``event`` (a page that never typed one: none);
        without an event (called from Python), the name box's."""
        client_id = getattr(event, "client_id", None)
        if client_id is None:
            return self.h_author.value.strip()
        return self._authors.get(client_id, "")

    # -- events from training ----------------------------------------------------------------

    def _pump_events(self) -> None:
        while self._running:
            if self.process is None:
                time.sleep(0.2)
                continue
            for event in self.process.poll(timeout=0.1):
                try:
                    self.handle(event)
                except Exception as exc:  # noqa: BLE001 - one bad update must not freeze the page
                    self.failures.append(f"{type(event).__name__}: {type(exc).__name__}: {exc}")

    def handle(self, event: Any) -> None:
        """Take one event of the training loop (called by the pump thread)."""
        with self.lock:
            if isinstance(event, StageChanged):
                self.stage, self.stage_message, self.progress = event.stage, event.message, event.progress
                if event.stage == "paused" and self.h_alert.content == self._pause_notice:
                    self.h_alert.content = ""
                self.step = max(self.step, event.step)
                self._refresh_status()
            elif isinstance(event, Metrics):
                self.metrics.append(event.values)
                self.step = event.step
                self._refresh_status()
                self._refresh_charts()
            elif isinstance(event, NewRewardVersion):
                self._on_version(event)
            elif isinstance(event, RolloutSnapshot):
                self._show_rollout(event.rollout)
            elif isinstance(event, CommandFailed):
                self._alert(f"training refused the {event.command}: {event.message}")
            elif isinstance(event, CheckpointSaved):
                pass
            elif isinstance(event, Finished):
                self.finished = event.reason
                self._refresh_status()
            elif isinstance(event, ProcessExited):
                self.finished = self.finished or event.reason
                if event.reason == "error":
                    self.failures.append(event.detail)
                    self._alert("the training process failed: " + event.detail.splitlines()[0])
                self._refresh_status()
        for fn in list(self.listeners):
            fn(event)

    def _on_version(self, event: NewRewardVersion) -> None:
        meta = event.metadata
        info = VersionInfo(event.version, event.reward, event.source, event.author, event.step, dict(event.fit),
                           event.changes, str(meta.get("note", "")))
        previous = self.versions[-1] if self.versions else None
        self.versions.append(info)
        # Undo walks back through the versions people saw, redo forward again; a version
        # from anywhere else (an edit, a refit) starts a new branch of that history.
        if previous is not None:
            if event.source == "undo":
                if self.undo_stack:
                    self.undo_stack.pop()
                self.redo_stack.append(previous.reward)
            else:
                self.undo_stack.append(previous.reward)
                if event.source == "redo":
                    if self.redo_stack:
                        self.redo_stack.pop()
                else:
                    self.redo_stack.clear()
        self.refit_notice = ""
        if event.source == "refit" and previous is not None and previous.source in ("edit", "undo", "redo"):
            self.refit_notice = (f"The refit started from your edited version {previous.version} and changed: "
                                 f"{event.changes or 'nothing'}." + (f" ({info.note})" if info.note else ""))
        self._load_dataset()
        # The version that an Apply on this page asked for is no news; any other arrived under
        # the page's pending edit and selection.
        ours = self._applied is not None and event.reward == self._applied
        self._applied = None
        if self.pending is not None and not ours:
            # Training moved on under the edit: it cannot be applied to a tree it was not made on.
            self.h_error.content = error_html(
                f"training installed version {event.version} ({event.source}) while your edit was pending; "
                "the edit was discarded, since it was made on the tree before: make it again on this one")
        selected = self.h_node.value
        self.pending, self.pending_records = None, []
        self._refresh_all()
        self._preview()
        if previous is not None and not ours and selected not in self.h_node.options and not self.h_error.content:
            self.h_error.content = error_html(
                f"the node you had selected ({selected}) is not in version {event.version}; select a node again")

    def _episode_options(self) -> None:
        names = [p.stem for p in self.session.rollout_paths()[-200:]]
        self.h_episode.options = [_LATEST, *reversed(names)]

    def _on_episode(self) -> None:
        with self.lock:
            choice = self.h_episode.value
            if choice == _LATEST:
                paths = self.session.rollout_paths()
            else:
                paths = [self.session.rollout_folder / f"{choice}.npz"]
            if not paths or not paths[-1].exists():
                return
            try:
                rollout = load_rollout(paths[-1])
            except RewardError as exc:
                self.h_error.content = error_html(str(exc))
                return
            self._show_rollout(rollout, chosen=True)

    def _show_rollout(self, rollout: Rollout, chosen: bool = False) -> None:
        self._episode_options()
        if not chosen and self.h_episode.value != _LATEST:
            return  # a person is replaying a chosen episode: new snapshots only join the list
        self.rollout = rollout
        self.player.load(rollout)
        self._refresh_branches()

    def _on_frame(self, frame: int) -> None:
        with self.lock:
            self.frame = frame
            self._refresh_tree()
            self._refresh_branches()

    # -- refreshing the page ---------------------------------------------------------------

    def _refresh_all(self) -> None:
        self._load_dataset()
        self._refresh_status()
        self._refresh_charts()
        self._refresh_tree()
        self._refresh_formula()
        self._refresh_versions()
        self._refresh_node_list()
        self._refresh_explain()
        self._refresh_branches()
        self.h_redo.disabled = not self.redo_stack
        self.h_undo.disabled = not self.undo_stack

    def _refresh_status(self) -> None:
        stage = self.stage
        if self.finished:
            stage = f"training {self.finished}"
        steps = [f'<span class="{"iil-stage-current" if s == self.stage else "iil-stage"}">{s}</span>'
                 for s in _STAGES]
        total = self.session.config.get("steps", 0)
        self.h_stage.content = (
            f'<div data-testid="status"><div>Stage: <b data-testid="stage">{html.escape(stage)}</b> '
            f'({" → ".join(steps)})</div><div class="iil-muted">{html.escape(self.stage_message)}</div>'
            f'<div>step <b data-testid="step">{self.step}</b> / {total} · reward version '
            f'<b data-testid="version">{self.version}</b></div></div>'
        )
        if self.progress is not None:
            self.h_progress.value = float(np.clip(self.progress * 100, 0, 100))
        elif total:
            self.h_progress.value = float(np.clip(100 * self.step / total, 0, 100))
        paused = self.stage == "paused"
        self.h_pause.visible = not paused and not self.finished
        self.h_resume.visible = paused and not self.finished

    def _refresh_charts(self) -> None:
        self._mark("charts")

    def _draw_charts(self) -> None:
        rows = list(self.metrics)
        steps = [r.get("step", 0) for r in rows]
        fig = _figure("Returns")
        for key, name in _CURVES:
            ys = [r.get(key) for r in rows]
            if any(y is not None for y in ys):
                fig.add_trace(go.Scatter(x=steps, y=ys, mode="lines", name=name))
        fig.update_xaxes(title_text="environment steps")
        self.h_returns.figure = fig
        fit = _figure("Fit to the expert cost")
        for key, name in _FITS:
            ys = [r.get(key) for r in rows]
            if any(y is not None for y in ys):
                fit.add_trace(go.Scatter(x=steps, y=ys, mode="lines", name=name, line_shape="hv"))
        fit.update_xaxes(title_text="environment steps")
        self.h_fits.figure = fit

    def _current_values(self) -> dict | None:
        reward = self.reward
        if reward is None:
            return None
        try:
            if self.rollout is not None and self.rollout.X.shape[1] >= self.inputs.size:
                return node_values(reward, self.rollout.X[min(self.frame, self.rollout.length - 1)])
            if self.dataset is not None:
                return node_values(reward, self.dataset[0][:2000])
        except RewardError:
            return None
        return None

    def _selected(self) -> NodeEntry | None:
        options = [e.option for e in self._entries]
        try:
            return self._entries[options.index(self.h_node.value)]
        except ValueError:
            return None

    def _refresh_tree(self) -> None:
        self._mark("tree")

    def _mark(self, *parts: str) -> None:
        """Ask for parts of the page to be redrawn. Drawing (SVG, plotly figures, LaTeX) runs
        on its own thread, without the state lock, and coalesces requests: a playing
        rollout asks 60 times a second, and a click's direct answer (the node's details)
        must not wait behind a drawing or an event from training."""
        with self._dirty_lock:
            self._dirty.update(parts)
        self._redraw.set()

    def _redraw_loop(self) -> None:
        draw = {"tree": self._draw_tree, "branches": self._draw_branches, "charts": self._draw_charts,
                "formula": self._draw_formula, "explain": self._draw_explain}
        while self._running:
            if not self._redraw.wait(0.5):
                continue
            self._redraw.clear()
            with self._dirty_lock:
                parts, self._dirty = self._dirty, set()
            for name in ("tree", "branches", "formula", "charts", "explain"):
                if name not in parts:
                    continue
                try:
                    draw[name]()
                except Exception as exc:  # noqa: BLE001 - a failed drawing must not stop later ones
                    self.failures.append(f"redraw {name}: {type(exc).__name__}: {exc}")
            time.sleep(1 / 30)

    def _draw_tree(self) -> None:
        reward = self.pending if self.pending is not None else self.reward
        if reward is None:
            self.h_tree.content = "<p>No reward tree yet: the first appears when discovery ends.</p>"
            return
        sel = self._selected()
        title = (f"pending edit of version {self.version}" if self.pending is not None
                 else f"version {self.version}" + (f", frame {self.frame}" if self.rollout is not None else ""))
        svg = render_tree_svg(reward, self.inputs, values=self._current_values() if self.pending is None else None,
                              selected=(sel.target, sel.path) if sel else None, title=title)
        # Natural size in a scrolling box: a 40-node tree shrunk to the panel is unreadable.
        self.h_tree.content = f'<div data-testid="tree" class="iil-tree-box">{svg}</div>'

    def _refresh_formula(self) -> None:
        self._mark("formula")

    def _draw_formula(self) -> None:
        reward = self.reward
        if reward is None:
            self.h_formula.content = ""
            return
        tree = as_tree(reward)
        try:
            latex = to_latex(tree, self.inputs)
        except Exception:  # noqa: BLE001 - sympy may refuse an exotic tree; the infix stays
            latex = ""
        formula = latex_svg(latex) if latex else ""
        text = (f"<div><b>Formula (v{self.version})</b></div>"
                f'<div data-testid="formula" class="iil-formula">{formula}</div>'
                f'<pre class="iil-infix">{html.escape(to_infix(tree, self.inputs))}</pre>')
        if self.refit_notice:
            text += f'<div data-testid="refit-notice" class="iil-notice">{html.escape(self.refit_notice)}</div>'
        self.h_formula.content = text

    def _refresh_versions(self) -> None:
        rows = []
        for v in reversed(self.versions[-30:]):
            r = v.fit.get("R")
            rows.append(
                f"<tr><td>v{v.version}</td><td>{html.escape(v.source)}</td><td>{html.escape(v.author)}</td>"
                f"<td>{v.step}</td><td>{'' if r is None else f'{r:.4f}'}</td>"
                f"<td class='iil-changes'>{html.escape(v.changes[:400])}</td></tr>"
            )
        self.h_versions.content = (
            '<table data-testid="versions" class="iil-table">'
            "<tr><th>ver</th><th>source</th><th>by</th><th>step</th><th>R</th><th>what changed</th></tr>"
            + "".join(rows) + "</table>"
        )

    def _refresh_node_list(self) -> None:
        reward = self.pending if self.pending is not None else self.reward
        if reward is None:
            return
        old = self.h_node.value
        self._entries = node_list(reward, self.inputs)
        options = [e.option for e in self._entries]
        self.h_node.options = options
        self.h_node.value = old if old in options else options[0]
        self._on_select()

    def _refresh_explain(self) -> None:
        self._mark("explain")

    def _draw_explain(self) -> None:
        reward = self.reward
        if reward is None or self.dataset is None:
            return
        from iil_studio.symbolic.description import describe_reward

        try:
            self.h_explain.content = describe_reward(reward, self.dataset[0], self.inputs).markdown()
        except RewardError as exc:
            self.h_explain.content = f"Cannot describe this reward: {exc}"

    def _refresh_branches(self) -> None:
        self._mark("branches")

    def _draw_branches(self) -> None:
        if self.rollout is None or self.reward is None:
            return
        from iil_studio.studio.rollout_view import branch_contributions

        try:
            self.h_branches.figure = branch_contributions(self.reward, self.rollout.X, self.inputs, frame=self.frame)
        except RewardError:
            pass

    # -- the editor ------------------------------------------------------------------------

    def _on_select(self) -> None:
        with self.lock:
            entry = self._selected()
            reward = self.pending if self.pending is not None else self.reward
            if entry is None or reward is None:
                return
            self.h_node_info.content = f"`{entry.target} {entry.path}` · {entry.kind} · **{html.escape(entry.label)}**"
            is_const = entry.kind == "const"
            self.h_const.visible = self.h_set_const.visible = self.h_lock.visible = is_const
            if is_const:
                node = edits.get_tree(reward, entry.target).subtree(parse_path(entry.path))
                self.h_const.value = repr(float(node.tokens[0].value))
                self.h_lock.value = f"{entry.target}/{entry.path}" in self.locks
            ops = []
            if entry.kind == "op":
                try:
                    ops = edits.compatible_operators(reward, entry.target, entry.path)
                except RewardError:
                    ops = []
            self.h_op.visible = self.h_set_op.visible = bool(ops)
            if ops:
                self.h_op.options = ops
                self.h_op.value = ops[0]
            self._refresh_tree()

    def _on_lock(self) -> None:
        entry = self._selected()
        if entry is None or entry.kind != "const":
            return
        key = f"{entry.target}/{entry.path}"
        (self.locks.add if self.h_lock.value else self.locks.discard)(key)

    def _edit(self, kind: str, event: Any = None) -> None:
        """Make an edit of the selected node into the pending reward and preview it."""
        with self.lock:
            entry = self._selected()
            base = self.pending if self.pending is not None else self.reward
            if entry is None or base is None:
                return
            author = self._author(event)
            text = ""
            try:
                if kind == "set_constant":
                    result = edits.set_constant(base, entry.target, entry.path, _constant(self.h_const.value),
                                                inputs=self.inputs, author=author)
                elif kind == "change_operator":
                    result = edits.change_operator(base, entry.target, entry.path, self.h_op.value,
                                                   inputs=self.inputs, author=author)
                elif kind == "replace_subtree":
                    text = self.h_expr.value
                    result = edits.replace_subtree(base, entry.target, entry.path, text, inputs=self.inputs,
                                                   author=author)
                elif kind == "prune":
                    result = edits.prune(base, entry.target, entry.path, inputs=self.inputs, author=author)
                else:
                    text = self.h_wrap_expr.value
                    result = edits.wrap(base, entry.target, entry.path, self.h_wrap_op.value, [text],
                                        inputs=self.inputs, author=author)
            except (RewardError, ValueError) as exc:
                position = getattr(exc, "position", None)
                message = getattr(exc, "message", None) or str(exc)
                self.h_error.content = error_html(message, text, position)
                return
            self.h_error.content = ""
            self.pending = result.reward
            self.pending_records.append(result.record.to_dict())
            self._preview()
            self._refresh_node_list()

    def _preview(self) -> None:
        """R, disagreement, learned vs expert cost and value distributions, before and after."""
        pending, current = self.pending, self.reward
        self.h_apply.disabled = self.h_discard.disabled = pending is None
        if pending is None or current is None:
            self.h_preview.content = ""
            self.h_scatter.visible = self.h_hist.visible = False
            return
        self._load_dataset()
        if self.dataset is None:
            self.h_preview.content = "<p>No cost dataset yet to preview on.</p>"
            return
        X, cost = self.dataset
        before, after = evaluate(current, X), evaluate(pending, X)
        mb, ma = fit_metrics(before, cost), fit_metrics(after, cost)
        self.h_preview.content = (
            '<table data-testid="preview" class="iil-table"><tr><th></th><th>now</th><th>edited</th></tr>'
            f"<tr><td>R</td><td>{mb.r:.4f}</td><td><b>{ma.r:.4f}</b></td></tr>"
            f"<tr><td>RMSE</td><td>{mb.rmse:.4g}</td><td><b>{ma.rmse:.4g}</b></td></tr>"
            f"<tr><td>disagreement</td><td>{mb.disagreement:.1%}</td><td><b>{ma.disagreement:.1%}</b></td></tr>"
            f"</table><div class='iil-small'>on {len(cost)} transitions of the cost dataset</div>"
        )
        idx = np.random.default_rng(0).permutation(len(cost))[:1500]
        sc = _figure("Learned vs expert cost")
        sc.add_trace(go.Scattergl(x=cost[idx], y=before[idx], mode="markers", name="now", marker=dict(size=3, opacity=0.5)))
        sc.add_trace(go.Scattergl(x=cost[idx], y=after[idx], mode="markers", name="edited", marker=dict(size=3, opacity=0.5)))
        sc.update_xaxes(title_text="expert cost c")
        sc.update_yaxes(title_text="tree value x(s, a)")
        self.h_scatter.figure = sc
        hist = _figure("Reward values")
        hist.add_trace(go.Histogram(x=before, name="now", opacity=0.6, nbinsx=40))
        hist.add_trace(go.Histogram(x=after, name="edited", opacity=0.6, nbinsx=40))
        hist.update_layout(barmode="overlay")
        self.h_hist.figure = hist
        self.h_scatter.visible = self.h_hist.visible = True

    def _alert(self, message: str) -> None:
        self.h_error.content = self.h_alert.content = error_html(message)

    def _pause(self) -> None:
        if self._send(Pause()) and self.stage in ("expert cost", "discovery"):
            # Stages 1 and 2 run to their end; the pause waits for the agent stage.
            self._pause_notice = error_html(f"pause requested: it takes effect when the {self.stage} stage ends")
            self.h_alert.content = self._pause_notice

    def _send(self, command: Any) -> bool:
        if self.process is None or not self.process.alive:
            self._alert("training is not running; nothing can be sent to it")
            return False
        self.process.send(command)
        return True

    def apply(self, event: Any = None) -> None:
        """Send the pending edit to training as the next reward version.

        :param event: the click that asked for it; its page's name is the author.
        """
        with self.lock:
            if self.pending is None:
                return
            locks = tuple(k for k in sorted(self.locks) if self._is_const(self.pending, k))
            command = SwapReward(self.pending, "edit", self._author(event), "", tuple(self.pending_records), locks,
                                 base_version=self.version)
            if self._send(command):
                self.applied_at[self.version + 1] = time.perf_counter()
                self._applied = self.pending

    def discard(self) -> None:
        """Drop the pending edit."""
        with self.lock:
            self.pending, self.pending_records = None, []
            self._preview()
            self._refresh_node_list()
            self._refresh_tree()

    def undo(self, event: Any = None) -> None:
        """Put the previous version back in force (as a new version, source ``undo``)."""
        with self.lock:
            if not self.undo_stack:
                return
            self._send(SwapReward(self.undo_stack[-1], "undo", self._author(event), f"undo of version {self.version}",
                                  base_version=self.version))

    def redo(self, event: Any = None) -> None:
        """Put the last undone version back in force (source ``redo``)."""
        with self.lock:
            if not self.redo_stack:
                return
            self._send(SwapReward(self.redo_stack[-1], "redo", self._author(event), "redo",
                                  base_version=self.version))

    @staticmethod
    def _is_const(reward: Reward, key: str) -> bool:
        target, _, path = key.partition("/")
        try:
            node = edits.get_tree(reward, target).subtree(parse_path(path))
        except (RewardError, IndexError, ValueError):
            return False
        return len(node) == 1 and isinstance(node.tokens[0], Const)

    # -- lifetime --------------------------------------------------------------------------

    @property
    def url(self) -> str:
        """The address of the page."""
        return f"http://{self.server.get_host()}:{self.server.get_port()}"

    def close_training(self, process: TrainingProcess, timeout: float = 120.0) -> None:
        """Stop the training process cleanly (it writes a checkpoint); the pump keeps
        reading its events meanwhile, so its queue never fills up and blocks its exit."""
        process.send_stop()
        deadline = time.monotonic() + timeout
        while process.alive and time.monotonic() < deadline:
            time.sleep(0.1)
        process.stop(timeout=1.0)

    def close(self) -> None:
        """Stop the pump, the player and the web server (training is stopped by the caller)."""
        self._running = False
        self._pump.join(2)
        self.player.close()
        self.server.stop()

