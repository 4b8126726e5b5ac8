"""The live panel in a real browser: Debian's chromium driven by playwright (see RECIPES.md).

Opens the page, waits for the connection, toggles `RWM`, presses `Inject perturbation`, and
checks on the server that the loop applied both and in the page that the status text and the
plot data change; a second tab shows the same state. Waits on conditions only; a screenshot goes to recordings/browser-test.png.
"""

from __future__ import annotations

import shutil
import time

import pytest

sync_api = pytest.importorskip("playwright.sync_api")

from rwm_lab.config.scene import PROJECT_DIR
from rwm_lab.panel import serve

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
TIMEOUT_MS = 30_000

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(
        shutil.which(CHROMIUM) is None, reason="needs Debian's chromium (apt-get install chromium)"
    ),
]


def _wait(cond, timeout=30.0, what="condition"):
    t0 = time.perf_counter()
    while not cond():
        if time.perf_counter() - t0 > timeout:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


@pytest.fixture
def lab(tmp_path):
    app = serve(port=0, block=False, environment_map=False, recordings_dir=tmp_path)
    yield app
    app.stop()


@pytest.fixture
def page():
    pw = sync_api.sync_playwright().start()
    browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True)
    context = browser.new_context(viewport={"width": 1400, "height": 900})
    context.set_default_timeout(TIMEOUT_MS)
    page = context.new_page()
    yield page
    browser.close()
    pw.stop()


def _plot_last_x(page, handle) -> float:
    return page.evaluate(
        """(uuid) => {
            const tp = window.__viserTestpoints?.uplots?.[uuid];
            const x = tp?.chart?.data?.[0];
            return x && x.length ? x[x.length - 1] : -1;
        }""",
        handle._impl.uuid,
    )


def test_toggle_rwm_and_inject_in_a_real_browser(lab, page):
    session = lab.session
    assert session.controller.name == "rwm" and not session.perturbation.manual
    page.goto(f"http://127.0.0.1:{lab.server.get_port()}/")
    page.get_by_text("Connected").wait_for()
    _wait(lambda: len(lab.server.get_clients()) > 0, what="a server-side client")

    # The status line streams: its step count moves.
    status = page.locator("p", has_text="sim speed")
    status.wait_for()
    first = status.inner_text()
    page.wait_for_function(
        "(s) => [...document.querySelectorAll('p')].some("
        "p => p.innerText.includes('sim speed') && p.innerText !== s)",
        arg=first,
    )

    # Plot data as the browser holds it grows.
    page.wait_for_function(
        "(u) => (window.__viserTestpoints?.uplots?.[u]?.chart?.data?.[0]?.length ?? 0) > 1",
        arg=lab.plots["reward"]._impl.uuid,
    )
    x0 = _plot_last_x(page, lab.plots["reward"])
    page.wait_for_function(
        "([u, x0]) => { const x = window.__viserTestpoints.uplots[u]"
        ".chart.data[0]; return x[x.length - 1] > x0; }",
        arg=[lab.plots["reward"]._impl.uuid, x0],
    )

    # RWM off: the loop switches to No Adaptation and the page says so.
    rwm = page.get_by_role("checkbox", name="RWM", exact=True)
    assert rwm.is_checked()
    rwm.click()
    _wait(lambda: lab.session.controller.name == "none", what="controller none")
    page.locator("p", has_text="controller none").wait_for()
    assert not rwm.is_checked()

    # Inject: the scene's mode is rotation, so the magnitude (45) is a manual rotation.
    page.get_by_role("button", name="Inject perturbation").click()
    _wait(lambda: lab.session.perturbation.manual, what="manual perturbation")
    assert lab.session.perturbation.state(lab.session.step_count).angle_deg == 45.0
    page.locator("p", has_text="rotation 45 deg (manual)").wait_for()
    _wait(lambda: any(r == 45.0 for r in lab._metrics.view()[:, 4]), what="rotated steps")

    # A second tab sees the same state.
    other = page.context.new_page()
    other.goto(page.url)
    other.get_by_text("Connected").wait_for()
    other.locator("p", has_text="rotation 45 deg (manual)").wait_for()
    assert not other.get_by_role("checkbox", name="RWM", exact=True).is_checked()
    other.close()

    # RWM back on.
    rwm.click()
    _wait(lambda: lab.session.controller.name == "rwm", what="controller rwm")
    page.locator("p", has_text="controller rwm").wait_for()
    assert lab.runner.running and lab.session is session

    alerts = page.get_by_role("alert")
    for i in range(alerts.count()):  # the software-WebGL notice hides part of the page
        close = alerts.nth(i).get_by_role("button")
        if close.count():
            close.first.click()
    out = PROJECT_DIR / "recordings" / "browser-test.png"
    out.parent.mkdir(exist_ok=True)
    page.screenshot(path=str(out))
    assert out.stat().st_size > 0
