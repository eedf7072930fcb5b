"""The Studio: a Viser app over a running training loop.

One :class:`Studio` serves one session. A pump thread reads the training process's events
(:mod:`iil_studio.studio.channel`) and updates the page. Every connected browser sees the
same training state (status, charts, the tree in force, versions, rollout, explanation),
which lives in the server's shared GUI; the editor is each page's own
(:mod:`iil_studio.studio.editor`), so two people editing at once never touch each other's
pending edit. The page has:

* a status line: the stage running (expert cost, discovery, agent) with its progress, the
  method, step and reward version, and pause/resume;
* **Training**: learning curves (task return, augmented return) and fit curves (R, RMSE,
  disagreement), live;
* **Reward**: the tree drawn as a tree (:mod:`iil_studio.studio.tree_view`), coloured by
  each node's value at the rollout frame shown, its formula in LaTeX, and the version
  history with what changed between versions;
* **Rollout**: the latest episode replayed in the 3D scene with a scrubber and speed
  control (:mod:`iil_studio.studio.rollout_view`), and each branch's contribution to b;
* **Edit**: this page's reward editor (select a node; set a constant, change the operator,
  replace or prune a branch, add a branch), a preview of the edit on the cost dataset (R
  and disagreement against the expert cost, learned vs expert cost, value distributions,
  values the evaluator would clip), the pending tree, then apply (hot-swapped into
  training as the next version), undo and redo;
* **Explain**: a generated description of the reward (:mod:`iil_studio.symbolic.description`).
"""

from __future__ import annotations

import html
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import plotly.graph_objects as go
import viser

from iil_studio.rollouts import Rollout, load_rollout
from iil_studio.studio.channel import ProcessExited, TrainingProcess
from iil_studio.studio.editor import EditorPage, EditState, check_values, error_html, plot_figure, refusal
from iil_studio.studio.tree_view import node_values, render_tree_svg
from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.text import to_infix, to_latex
from iil_studio.symbolic.tree import Reward, as_tree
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

__all__ = ["Studio", "VersionInfo", "error_html"]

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
    #: the constants locked in refits from this version on, ``"target/path"`` keys.
    locked: tuple[str, ...] = ()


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


def _lock_keys(stored: Any) -> tuple[str, ...]:
    """The ``locked`` keys stored with a version (anything else there: none)."""
    if not isinstance(stored, (list, tuple)):
        return ()
    return tuple(k for k in stored if isinstance(k, str))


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
        self._pause_notice = ""
        #: Each open page's editor, by viser client id (built when the page connects).
        self.editors: dict[int, EditorPage] = {}
        #: The edit of Python callers (tests, benchmarks), which no page shows.
        self.script_edit = EditState()
        self._swap_page: int | None = None  # the page whose swap training answers next
        self.undo_stack: list[Reward] = [v.reward for v in self.versions[:-1]]
        self.redo_stack: list[Reward] = []
        self.applied_at: dict[int, float] = {}
        self.listeners: list[Callable[[Any], None]] = []
        self._redraw = threading.Event()
        self._dirty: set[str] = set()
        self._dirty_lock = threading.Lock()
        self._running = False

        self.server = viser.ViserServer(host=host, port=port, label="iIL Studio", verbose=False)
        self.server.gui.configure_theme(control_width="large", show_share_button=False, brand_color=(33, 102, 172))
        self.server.gui.main_panel.dock_right()  # what control_layout="fixed" did before viser deprecated it
        self._build_gui()
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)
        paths = session.rollout_paths()
        if paths:
            try:
                self._show_rollout(load_rollout(paths[-1]))
            except (RewardError, OSError):  # an unreadable last snapshot: the next one replaces it
                pass
        self._refresh_all()
        self._running = True
        self._drawer = threading.Thread(target=self._redraw_loop, daemon=True, name="iil-studio-redraw")
        self._drawer.start()
        self._pump = threading.Thread(target=self._pump_events, daemon=True, name="iil-studio-events")
        self._pump.start()

    # -- reading state ---------------------------------------------------------------------

    @staticmethod
    def _info_from_stored(v: Any) -> VersionInfo:
        m = v.metadata
        return VersionInfo(v.version, v.reward, v.source, str(m.get("author", "")), int(m.get("step", 0)),
                           dict(m.get("fit") or {}), str(m.get("changes", "")), str(m.get("note", "")),
                           _lock_keys(m.get("locked")))

    @property
    def reward(self) -> Reward | None:
        """The reward in force."""
        return self.versions[-1].reward if self.versions else None

    @property
    def version(self) -> int:
        """The version in force (0: none yet)."""
        return self.versions[-1].version if self.versions else 0

    def load_dataset(self) -> None:
        """Read the cost dataset again if training wrote a new one."""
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
            self.h_returns = gui.add_plotly(plot_figure("Returns"), aspect=1.6)
            self.h_fits = gui.add_plotly(plot_figure("Fit to the expert cost"), aspect=1.6)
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
            self.h_branches = gui.add_plotly(plot_figure("Branch contributions to b"), aspect=1.4)
        #: The shared Edit tab, where each page's editor places its elements (for that page only).
        self.edit_tab = tabs.add_tab("Edit", viser.Icon.PENCIL)
        with self.edit_tab:
            gui.add_markdown("Your own editor: other open pages see the versions you apply, not your pending edit.")
        with tabs.add_tab("Explain", viser.Icon.INFO_CIRCLE):
            self.h_explain = gui.add_markdown("No reward yet.")

    # -- each page's editor --------------------------------------------------------------------

    def _on_connect(self, client: viser.ClientHandle) -> None:
        # viser nests a client's elements inside a server container for that client only
        # (ClientHandle's documented "GUI containers nest one way"), so the page's editor
        # sits in the shared Edit tab. A tab's ``with`` block is one context at a time:
        # the Studio's lock keeps two pages connecting at once from entering it together.
        with self.lock:
            with self.edit_tab:
                page = EditorPage(self, client)
            if client.client_id not in self.server.get_clients():
                return  # the page closed while its editor was being built
            self.editors[client.client_id] = page
            page.refresh()

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self.lock:
            self.editors.pop(client.client_id, None)

    def edit_state(self, page: int | None = None) -> EditState:
        """The edit of page ``page`` (a viser client id); ``None``: the edit of Python
        callers, which no page shows (set its ``pending`` and call :meth:`apply`).

        :raises RewardError: if no such page is open.
        """
        if page is None:
            return self.script_edit
        try:
            return self.editors[page].state
        except KeyError:
            raise RewardError(f"no open page has client id {page}") from None

    def mark_page(self, page: int) -> None:
        """Ask for page ``page``'s editor tree to be redrawn."""
        self._mark(f"page:{page}")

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
                page = self._swap_page if event.command == "swap_reward" else None
                self._alert(f"training refused the {event.command}: {event.message}", page)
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
                           event.changes, str(meta.get("note", "")), _lock_keys(meta.get("locked")))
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
        self.load_dataset()
        self._refresh_all()
        # Every pending edit was made on the tree before; each page is told on its own.
        self.script_edit.new_version(event.reward)
        for page in list(self.editors.values()):
            page.on_version(event, previous is not None)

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
            except (RewardError, OSError) as exc:
                self._alert(str(exc))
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
        self.load_dataset()
        self._refresh_status()
        self._refresh_charts()
        self._refresh_tree()
        self._refresh_formula()
        self._refresh_versions()
        self._refresh_explain()
        self._refresh_branches()
        for page in list(self.editors.values()):
            page.refresh_history()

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
        fig = plot_figure("Returns")
        for key, name in _CURVES:
            ys = [r.get(key) for r in rows]
            if any(y is not None for y in ys):
                fig.add_trace(go.Scatter(x=steps, y=ys, mode="lines", name=name))
        fig.update_xaxes(title_text="environment steps")
        self.h_returns.figure = fig
        fit = plot_figure("Fit to the expert cost")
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
            jobs = [(name, draw[name]) for name in ("tree", "branches", "formula", "charts", "explain")
                    if name in parts]
            # Each page's editor tree is a part of its own, "page:<client id>".
            jobs += [(name, editor.draw_tree) for name in sorted(parts) if name.startswith("page:")
                     and (editor := self.editors.get(int(name[5:]))) is not None]
            for name, fn in jobs:
                try:
                    fn()
                except Exception as exc:  # noqa: BLE001 - a failed drawing must not stop later ones
                    self.failures.append(f"redraw {name}: {type(exc).__name__}: {exc}")
            time.sleep(1 / 30)

    def _draw_tree(self) -> None:
        # The version in force: each page's pending edit is drawn in its own editor.
        reward = self.reward
        if reward is None:
            self.h_tree.content = "<p>No reward tree yet: the first appears when discovery ends.</p>"
            return
        title = f"version {self.version}" + (f", frame {self.frame}" if self.rollout is not None else "")
        svg = render_tree_svg(reward, self.inputs, values=self._current_values(), title=title)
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

    # -- commands to training ------------------------------------------------------------

    def _alert(self, message: str, page: int | None = None) -> None:
        """Show ``message`` under the training controls (every page) and, when it answers
        page ``page``, in that page's editor too."""
        self.h_alert.content = error_html(message)
        editor = self.editors.get(page) if page is not None else None
        if editor is not None:
            editor.show_error(message)

    def _pause(self) -> None:
        if self._send(Pause()) and self.stage in ("expert cost", "discovery"):
            # Stages 1 and 2 run to their end; the pause waits for the agent stage.
            self._pause_notice = error_html(f"pause requested: it takes effect when the {self.stage} stage ends")
            self.h_alert.content = self._pause_notice

    def _send(self, command: Any, page: int | None = None) -> bool:
        if self.process is None or not self.process.alive:
            self._alert("training is not running; nothing can be sent to it", page)
            return False
        if isinstance(command, SwapReward):
            self._swap_page = page
        self.process.send(command)
        return True

    def apply(self, page: int | None = None) -> bool:
        """Send the pending edit of page ``page`` to training as the next reward version,
        under that page's name and with its locks.

        :param page: the viser client id of the page whose Apply was clicked; ``None``: the
            edit of Python callers (:meth:`edit_state`).
        :return: whether it was sent (``False``: nothing pending, or training not running).
        :raises RewardError: if a part of the tree made of constants only overflows float64
            (such a tree can only produce clipped values), naming that part.
        """
        with self.lock:
            state = self.edit_state(page)
            if state.pending is None:
                return False
            refused = refusal(check_values(state.pending, None, self.inputs))
            if refused:
                raise RewardError(refused)
            command = SwapReward(state.pending, "edit", state.author, "", tuple(state.records), state.sent_locks(),
                                 base_version=self.version)
            if not self._send(command, page):
                return False
            self.applied_at[self.version + 1] = time.perf_counter()
            state.applied = state.pending
            return True

    def discard(self, page: int | None = None) -> None:
        """Drop the pending edit of page ``page`` (``None``: of Python callers), no other's."""
        with self.lock:
            editor = self.editors.get(page) if page is not None else None
            if editor is not None:
                editor.discard()
            else:
                self.edit_state(page).discard()

    def undo(self, page: int | None = None) -> None:
        """Put the previous version back in force (as a new version, source ``undo``),
        under the name of page ``page`` (``None``: of Python callers)."""
        with self.lock:
            if not self.undo_stack:
                return
            self._send(SwapReward(self.undo_stack[-1], "undo", self.edit_state(page).author,
                                  f"undo of version {self.version}", base_version=self.version), page)

    def redo(self, page: int | None = None) -> None:
        """Put the last undone version back in force (source ``redo``), under the name of
        page ``page`` (``None``: of Python callers)."""
        with self.lock:
            if not self.redo_stack:
                return
            self._send(SwapReward(self.redo_stack[-1], "redo", self.edit_state(page).author, "redo",
                                  base_version=self.version), page)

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
        # A drawing still under way would write to the stopped server's elements.
        self._drawer.join(2)
        self.player.close()
        self.server.stop()

