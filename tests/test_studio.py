"""The Studio in a real browser against a real ``iil-studio serve`` with real training.

Debian chromium is driven by Playwright (``executable_path="/usr/bin/chromium"``; the CI
script installs it). The screenshots this module takes are the ones the README shows.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

CHROMIUM = "/usr/bin/chromium"
SCREENSHOTS = Path(__file__).resolve().parents[1] / "docs" / "screenshots"


@pytest.fixture(scope="module", autouse=True)
def _chromium():
    # A missing browser is a missing install step, so it fails (skip only on request).
    if not Path(CHROMIUM).exists():
        if os.environ.get("IIL_SKIP_BROWSER"):
            pytest.skip("IIL_SKIP_BROWSER is set and Debian chromium is not installed")
        pytest.fail("Debian chromium is missing: apt-get install -y chromium (or set IIL_SKIP_BROWSER=1)")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """``iil-studio serve`` on InvertedPendulum with short searches, in its own process group."""
    root = tmp_path_factory.mktemp("sessions")
    port = _free_port()
    exe = Path(sys.executable).with_name("iil-studio")
    cmd = [str(exe), "serve", "--env", "InvertedPendulum-v5", "--method", "iil-re", "--steps", "300000",
           "--discovery-seconds", "4", "--refit-seconds", "2", "--refit-every", "1000", "--session", "ui",
           "--sessions-dir", str(root), "--port", str(port)]
    log = open(root / "serve.log", "w")
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            break
        except OSError:
            assert proc.poll() is None, (root / "serve.log").read_text()
            time.sleep(0.5)
    yield url, root / "ui", proc
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(120)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        raise
    log.close()


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=["--use-gl=swiftshader", "--enable-unsafe-swiftshader",
                                                              "--ignore-gpu-blocklist"])
        yield b
        b.close()


def _open(browser, url, n: int = 1):
    """A new page (``n`` > 1: a list of ``n``, each in its own browser context, loading at once)."""
    pages = [browser.new_page(viewport={"width": 1500, "height": 950}) for _ in range(n)]
    for page in pages:
        page.goto(url, wait_until="commit")
    for page in pages:
        page.wait_for_selector("[data-testid=status]", timeout=60_000)
        # viser warns about software WebGL (headless chromium has no GPU); hide the notice so
        # screenshots show the page.
        page.add_style_tag(content="[class*=mantine-Notifications-root]{display:none !important}")
    return pages[0] if n == 1 else pages


def _version(page) -> int:
    return int(page.locator("[data-testid=version]").first.inner_text())


def _wait_version(page, at_least: int, timeout: float = 30.0) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = _version(page)
        if v >= at_least:
            return v
        time.sleep(0.2)
    raise AssertionError(f"version stayed at {_version(page)}, wanted {at_least}")


def _tab(page, name):
    page.get_by_role("tab", name=name).click()


def _select_node(page, pattern: str):
    page.get_by_label("Node").click()
    page.get_by_role("option").filter(has_text=re.compile(pattern)).first.click()
    time.sleep(0.5)


def _fill(page, label: str, text: str):
    # viser's text and number inputs carry no id for their <label for=...>: find the input
    # in the label's row instead.
    box = page.locator(f"label:text-is('{label}')").locator("xpath=ancestor::div[2]").locator("input").first
    box.fill(text)
    box.press("Enter")
    time.sleep(0.4)


def _click(page, name: str):
    page.get_by_role("button", name=name, exact=True).click()


def _edit_root(page, box: str, text: str, button: str):
    """Edit the root with ``text`` typed in ``box`` and ``button``; wait for the preview."""
    _select_node(page, r"^\S")
    _fill(page, box, text)
    _click(page, button)
    page.wait_for_selector("[data-testid=preview]", timeout=30_000)


def _stored(session: Path) -> list:
    from iil_studio.training.session import Session

    return Session.open(session).reward_versions()


def test_page_shows_a_tree_from_real_training(served, browser):
    url, session, _ = served
    page = _open(browser, url)
    _tab(page, "Reward")
    page.wait_for_selector("[data-testid=tree] svg [data-path]", timeout=120_000)
    assert _version(page) >= 1
    stored = _stored(session)
    assert stored and stored[-1].source == "discovery"
    from iil_studio.studio.tree_view import node_list

    nodes = page.locator("[data-testid=tree] svg g[data-path]").count()
    assert nodes == len(node_list(stored[-1].reward))
    page.wait_for_function("document.querySelector('[data-testid=stage]').innerText.includes('agent')",
                           timeout=60_000)
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SCREENSHOTS / "studio-reward.png"))
    _tab(page, "Training")
    time.sleep(2)
    page.screenshot(path=str(SCREENSHOTS / "studio-training.png"))
    _tab(page, "Rollout")
    time.sleep(2)
    page.screenshot(path=str(SCREENSHOTS / "studio-rollout.png"))
    page.close()


def test_malformed_expression_shows_error_and_changes_nothing(served, browser):
    url, session, _ = served
    page = _open(browser, url)
    _wait_version(page, 1, 120)
    _tab(page, "Edit")
    before = _version(page)
    n_stored = len(_stored(session))
    _select_node(page, r"^\S")  # the root
    _fill(page, "Expression", "pole_angle + * 2")
    _click(page, "Replace subtree")
    err = page.wait_for_selector("[data-testid=error-position]", timeout=30_000)
    assert "^" in err.inner_text()
    assert _version(page) == before and len(_stored(session)) == n_stored
    assert page.get_by_role("button", name="Apply", exact=True).is_disabled()
    page.close()


def test_constant_edit_is_applied_hot_swapped_and_undone(served, browser):
    url, session, _ = served
    page = _open(browser, url)
    other = _open(browser, url)  # a second browser, watching
    start = _wait_version(page, 1, 120)
    _tab(page, "Edit")
    _fill(page, "Your name", "ana")
    _edit_root(page, "Expression", "0.5 * pole_angle + cart_position", "Replace subtree")
    _click(page, "Apply")
    v1 = _wait_version(page, start + 1)
    time.sleep(0.5)
    assert "was pending" not in page.content()  # the page's own Apply is no news to it
    stored = _stored(session)
    assert stored[-1].version == v1 and stored[-1].source == "edit" and stored[-1].metadata["author"] == "ana"
    # Now a constant edit on the tree just applied.
    _select_node(page, r"0\.5")
    _fill(page, "Constant", "not a number")
    _click(page, "Set constant")
    page.wait_for_selector("text=is not a number", timeout=30_000)
    _fill(page, "Constant", "0.75")
    _click(page, "Set constant")
    page.wait_for_selector("[data-testid=preview]", timeout=30_000)
    # The selection stays on the constant just set, now showing its new value.
    page.wait_for_function("[...document.querySelectorAll('input')].some(i => /0\\.75 +\\(root/.test(i.value))",
                           timeout=30_000)
    page.screenshot(path=str(SCREENSHOTS / "studio-edit-preview.png"), full_page=True)
    _click(page, "Apply")
    v2 = _wait_version(page, v1 + 1)
    stored = _stored(session)
    assert "0.75" in stored[-1].path.read_text() and stored[-1].metadata["edits"][0]["kind"] == "set_constant"
    # The training process reports the version in force: the metrics it writes carry it.
    from iil_studio.training.session import Session

    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        rows = Session.open(session).metrics()
        if rows and rows[-1]["reward_version"] == v2:
            break
        time.sleep(0.5)
    else:
        raise AssertionError("training never reported the edited version")
    # Two browsers see the same version.
    assert _wait_version(other, v2) == v2
    # Undo restores the previous version's tree (as a new version).
    _click(page, "Undo")
    v3 = _wait_version(page, v2 + 1)
    stored = _stored(session)
    assert stored[-1].version == v3 and stored[-1].source == "undo"
    assert stored[-1].reward == next(s.reward for s in stored if s.version == v1)
    # Each page has its own name box; a version is stored under the clicking page's name.
    _tab(other, "Edit")
    _fill(other, "Your name", "bo")
    _click(page, "Redo")
    v4 = _wait_version(page, v3 + 1)
    stored = _stored(session)
    assert stored[-1].version == v4 and stored[-1].source == "redo" and stored[-1].metadata["author"] == "ana"
    page.close()
    other.close()


def _value(page, label: str) -> str:
    return page.locator(f"label:text-is('{label}')").locator("xpath=ancestor::div[2]").locator("input").first.input_value()


def _apply_enabled(page) -> bool:
    return page.get_by_role("button", name="Apply", exact=True).is_enabled()


def test_each_page_has_its_own_editor(served, browser):
    """Two people (two browser contexts) edit at once: neither stacks onto, applies or
    discards the other's edit; a closed page's edit is gone from a page opened later."""
    url, session, _ = served
    alice, bob = _open(browser, url, 2)
    _wait_version(alice, 1, 120)
    # Paused, training installs no refit that would discard the pending edits under test.
    _click(alice, "Pause training")
    alice.get_by_role("button", name="Resume training", exact=True).wait_for(timeout=60_000)
    try:
        for page in (alice, bob):
            _tab(page, "Edit")
        _fill(alice, "Your name", "alice")
        assert _value(bob, "Your name") == ""
        _edit_root(alice, "Expression", "0.7 * pole_angle", "Replace subtree")
        alice.wait_for_function("document.querySelector('[data-testid=editor-tree]')?.innerText"
                                ".includes('your pending edit')", timeout=30_000)
        assert _apply_enabled(alice) and not _apply_enabled(bob)
        # Bob's page draws the version in force, not Alice's pending edit.
        bob.wait_for_selector("[data-testid=editor-tree]", timeout=30_000)
        assert "pending" not in bob.locator("[data-testid=editor-tree]").inner_text()
        assert _value(bob, "Expression") == "" and bob.locator("[data-testid=preview]").count() == 0
        # Bob's edit and his Discard leave Alice's pending edit alone.
        _fill(bob, "Your name", "bob")
        _edit_root(bob, "New branch", "cart_position", "Add branch")
        _click(bob, "Discard")
        bob.wait_for_function("!document.querySelector('[data-testid=preview]')", timeout=30_000)
        assert not _apply_enabled(bob) and _apply_enabled(alice)
        assert alice.locator("[data-testid=preview]").count() == 1
        _edit_root(bob, "Expression", "0.3 * cart_position", "Replace subtree")
        # Alice applies her edit alone, under her name; Bob's pending edit goes, on his page only.
        before = _version(alice)
        _click(alice, "Apply")
        v = _wait_version(alice, before + 1)
        stored = _stored(session)[-1]
        assert stored.version == v and stored.metadata["author"] == "alice"
        assert [(e["kind"], e["author"]) for e in stored.metadata["edits"]] == [("replace_subtree", "alice")]
        from iil_studio.symbolic.text import parse
        from iil_studio.symbolic.tree import as_tree
        from iil_studio.tasks import task_inputs

        assert as_tree(stored.reward) == parse("0.7 * pole_angle", task_inputs("InvertedPendulum-v5"))
        bob.wait_for_selector("text=while your edit was pending", timeout=30_000)
        assert not _apply_enabled(bob)
        time.sleep(0.5)
        assert "was pending" not in alice.content()
        # An overflowing constant part is named on the page and cannot be applied.
        _edit_root(alice, "Expression", "1e300 * 1e300 * pole_angle", "Replace subtree")
        warning = alice.wait_for_selector("[data-testid=value-warning]", timeout=30_000).inner_text()
        assert "overflows float64" in warning and "1e+300 * 1e+300" in warning and not _apply_enabled(alice)
        # A page closed mid-edit takes its edit and its half-typed text with it.
        _fill(bob, "Expression", "cart_pos")
        bob.close()
        carol = _open(browser, url)
        _tab(carol, "Edit")
        carol.get_by_role("button", name="Apply", exact=True).wait_for(timeout=30_000)
        assert _value(carol, "Expression") == "" and _value(carol, "Your name") == ""
        assert not _apply_enabled(carol) and carol.locator("[data-testid=preview]").count() == 0
        assert _stored(session)[-1].version == v  # neither the overflowing edit nor Bob's was stored
        carol.close()
    finally:
        _click(alice, "Resume training")
        alice.close()


def test_ctrl_c_leaves_the_session_resumable(served):
    url, session, proc = served
    proc.send_signal(signal.SIGINT)
    assert proc.wait(120) == 0
    from iil_studio.training.session import Session

    s = Session.open(session)
    assert s.has_checkpoint() and s.data["status"] == "stopped"
