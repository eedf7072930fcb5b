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


def _open(browser, url):
    page = browser.new_page(viewport={"width": 1500, "height": 950})
    page.goto(url)
    page.wait_for_selector("[data-testid=status]", timeout=60_000)
    # viser warns about software WebGL (headless chromium has no GPU); hide the notice so
    # screenshots show the page.
    page.add_style_tag(content="[class*=mantine-Notifications-root]{display:none !important}")
    return page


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
    err = page.wait_for_selector("[data-testid=error-position]", timeout=10_000)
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
    _select_node(page, r"^\S")
    _fill(page, "Expression", "0.5 * pole_angle + cart_position")
    _click(page, "Replace subtree")
    page.wait_for_selector("[data-testid=preview]", timeout=10_000)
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
    page.wait_for_selector("text=is not a number", timeout=10_000)
    _fill(page, "Constant", "0.75")
    _click(page, "Set constant")
    page.wait_for_selector("[data-testid=preview]", timeout=10_000)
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
    # Every page shares the name box; a version is stored under the clicking page's name.
    _tab(other, "Edit")
    _fill(other, "Your name", "bo")
    _click(page, "Redo")
    v4 = _wait_version(page, v3 + 1)
    stored = _stored(session)
    assert stored[-1].version == v4 and stored[-1].source == "redo" and stored[-1].metadata["author"] == "ana"
    page.close()
    other.close()


def test_ctrl_c_leaves_the_session_resumable(served):
    url, session, proc = served
    proc.send_signal(signal.SIGINT)
    assert proc.wait(120) == 0
    from iil_studio.training.session import Session

    s = Session.open(session)
    assert s.has_checkpoint() and s.data["status"] == "stopped"
