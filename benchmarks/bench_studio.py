"""Studio latencies: "apply" to the training process using the new reward, and UI round trips.

Runs a real Studio on a real session (training in its own process) and measures, with the
training loop running ("load") and paused ("idle"):

* **apply** — from :meth:`Studio.apply` (what the Apply button calls) until the training
  process reports the new reward version in force: the loop emits ``NewRewardVersion``
  right after swapping the tree into its environments, so this is an upper bound of the
  time until the next step uses it.
* **round trip** — in headless Debian chromium (Playwright): choose a node in the editor's
  list; timed inside the page from the pointer going down on the option until the DOM shows
  that node's details (the choice goes over the websocket, the server's callback answers,
  the page updates).

Prints median and p95 of each and writes them with ``--json PATH``. Targets: apply ≤ 1 s,
round trip p95 ≤ 200 ms under load.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import threading
import time
from pathlib import Path

from common import free_port, latency_stats, write_json

from iil_studio.studio.app import Studio
from iil_studio.studio.channel import TrainingProcess
from iil_studio.symbolic.text import parse
from iil_studio.training.loop import NewRewardVersion, Pause, Resume, TrainConfig
from iil_studio.training.session import Session

CHROMIUM = "/usr/bin/chromium"


def measure_apply(studio: Studio, n: int) -> list[float]:
    """``n`` applies of a constant change; seconds from apply() to the version event."""
    got = threading.Event()
    want = {"v": 0}

    def listen(event):
        if isinstance(event, NewRewardVersion) and event.version >= want["v"]:
            got.set()

    studio.listeners.append(listen)
    out = []
    for i in range(n):
        with studio.lock:
            edit = studio.edit_state()  # the edit of Python callers, which no page shows
            edit.pending = parse(f"{0.5 + 0.01 * i} * pole_angle + cart_position", studio.inputs)
            edit.records = []
            want["v"] = studio.version + 1
        got.clear()
        t0 = time.perf_counter()
        studio.apply()
        if not got.wait(30):
            raise RuntimeError("the training process did not report the new version within 30 s")
        out.append(time.perf_counter() - t0)
        time.sleep(0.2)
    studio.listeners.remove(listen)
    return out


_WATCH = """p => {
  window.__rt0 = null; window.__rt1 = null;
  document.addEventListener('pointerdown', () => { window.__rt0 = performance.now(); }, {capture: true, once: true});
  const shown = () => [...document.querySelectorAll('code')].some(c => c.innerText.trim().endsWith(p));
  const obs = new MutationObserver(() => {
    if (window.__rt0 !== null && shown()) { window.__rt1 = performance.now(); obs.disconnect(); }
  });
  obs.observe(document.body, {subtree: true, childList: true, characterData: true});
}"""


def measure_round_trips(url: str, n: int) -> list[float]:
    """``n`` node selections in the browser; seconds until the page shows the node."""
    from playwright.sync_api import sync_playwright

    out = []
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=["--use-gl=swiftshader", "--enable-unsafe-swiftshader"])
        page = b.new_page(viewport={"width": 1400, "height": 900})
        page.goto(url)
        page.wait_for_selector("[data-testid=status]", timeout=60_000)
        page.get_by_role("tab", name="Edit").click()
        time.sleep(1.0)
        for i in range(n):
            page.get_by_label("Node").click()
            options = page.get_by_role("option")
            k = options.count()
            option = options.nth((i % (k - 1)) + 1 if k > 1 else 0)
            path = option.inner_text().split("(")[-1].rstrip(")").strip()
            # Timed inside the page: from the pointer going down on the option to the DOM
            # showing the server's answer, so Playwright's own overhead is not counted.
            page.evaluate(_WATCH, path)
            option.click()
            page.wait_for_function("window.__rt1 !== null", timeout=10_000)
            out.append(page.evaluate("(window.__rt1 - window.__rt0) / 1000"))
            time.sleep(0.1)
        b.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="InvertedPendulum-v5")
    ap.add_argument("--applies", type=int, default=15)
    ap.add_argument("--round-trips", type=int, default=30)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    if not Path(CHROMIUM).exists():
        sys.exit("Debian chromium is missing: apt-get install -y chromium")
    root = Path(tempfile.mkdtemp(prefix="bench-studio-"))
    cfg = TrainConfig(env=args.env, method="iil-re", steps=2_000_000, discovery_seconds=5, refit_every=100_000)
    session = Session.create("bench", cfg.to_dict(), root)
    process = TrainingProcess(session.folder)
    process.start()
    studio = Studio(session, process, port=free_port())
    results: dict = {"env": args.env, "machine": "2-core CPU"}
    try:
        t0 = time.perf_counter()
        while studio.version < 1 or studio.stage != "agent":
            if process.exited is not None:
                raise RuntimeError(f"training ended: {process.exited}")
            time.sleep(0.2)
        results["first_tree_seconds"] = time.perf_counter() - t0
        time.sleep(3)  # let PPO get going
        results["apply_load"] = latency_stats(measure_apply(studio, args.applies))
        results["round_trip_load"] = latency_stats(measure_round_trips(studio.url, args.round_trips))
        process.send(Pause())
        while studio.stage != "paused":
            time.sleep(0.1)
        time.sleep(1)
        results["apply_idle"] = latency_stats(measure_apply(studio, args.applies))
        results["round_trip_idle"] = latency_stats(measure_round_trips(studio.url, args.round_trips))
        process.send(Resume())
    finally:
        studio.close_training(process)
        studio.close()
    for key in ("apply_load", "apply_idle", "round_trip_load", "round_trip_idle"):
        r = results[key]
        print(f"{key:<16} median {r['median_ms']:8.1f} ms   p95 {r['p95_ms']:8.1f} ms   (n={r['n']})")
    print(f"first tree after {results['first_tree_seconds']:.1f} s")
    write_json(args.json, results)


if __name__ == "__main__":
    main()
