"""The live panel in a real browser: Debian's chromium driven by playwright (see RECIPES.md).

Opens the page, waits for the connection, toggles `RWM`, presses `Inject perturbation`, and
checks on the server that the loop applied both and in the page that the status text and the
plot data change; a second tab shows the same state. Waits on conditions only; a screenshot goes to recordings/browser-test.png.
"""

from __future__ import annotations

import re
import shutil
import time

import numpy as np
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


# ---- docs/lesson.md, click by click ---------------------------------------------------------------
SHOTS = PROJECT_DIR / "recordings" / "lesson"


def _close_alerts(page) -> None:
    alerts = page.get_by_role("alert")
    for i in range(alerts.count()):  # the software-WebGL notice hides part of the page
        close = alerts.nth(i).get_by_role("button")
        if close.count():
            close.first.click()


def _shot(page, name: str) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    _close_alerts(page)
    page.screenshot(path=str(SHOTS / f"{name}.png"))


def _console_errors(page) -> list[str]:
    errors: list[str] = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    return errors


def _plot(page, handle) -> list[list[float]]:
    return page.evaluate(
        "(u) => (window.__viserTestpoints?.uplots?.[u]?.chart?.data ?? []).map(a => [...a])",
        handle._impl.uuid,
    )


@pytest.mark.slow
def test_the_lesson_in_a_real_browser(lab, page):
    """Every step of docs/lesson.md: the clicks, and what the lesson says the class sees."""
    errors = _console_errors(page)
    page.set_viewport_size({"width": 1600, "height": 1000})
    page.goto(f"http://127.0.0.1:{lab.server.get_port()}/")
    page.get_by_text("Connected").wait_for()
    _wait(lambda: len(lab.server.get_clients()) > 0, what="a server-side client")

    # Step 1: large plots for the projector; the legend of the paths is visible.
    page.get_by_role("checkbox", name="Large plots (projector)").click()
    _wait(lambda: lab.large_plots.value, what="large plots")
    page.locator("p", has_text="blue = actual path").wait_for()
    page.locator("p", has_text="controller rwm").wait_for()
    _shot(page, "1-start")

    # Step 2: no adaptation, a 45-degree rotation by hand: the reach errs by about +22 deg.
    page.get_by_role("checkbox", name="RWM", exact=True).click()
    page.locator("p", has_text="controller none").wait_for()
    page.get_by_role("button", name="Remove perturbation").click()  # the scene's schedule too
    page.locator("p", has_text="perturbation off").wait_for()
    page.get_by_role("button", name="Resume schedule").wait_for()
    n = lab.session.step_count
    _wait(lambda: lab.session.step_count > n + 400, timeout=60, what="calm steps")
    calm = np.median(_plot(page, lab.plots["latent_error"])[1])  # log10, as plotted
    page.get_by_role("button", name="Inject perturbation").click()
    page.locator("p", has_text="rotation 45 deg (manual)").wait_for()
    n = lab._reaches.count
    _wait(lambda: lab._reaches.count >= n + 3, timeout=60, what="three rotated reaches")
    rotated = lab._reaches.view()[-2:, 1]
    assert np.all((rotated > 15) & (rotated < 30)), rotated
    perturbed = np.median(_plot(page, lab.plots["latent_error"])[1])
    assert perturbed > calm + 1.0, (calm, perturbed)  # orders of magnitude up
    _shot(page, "2-rotated-no-adaptation")
    page.get_by_role("button", name="Remove perturbation").click()
    page.locator("p", has_text="perturbation off").wait_for()

    # Step 3: the No-Adaptation twin, then the demo: both bodies, the same rotation.
    before = lab.session
    page.get_by_role("checkbox", name="No-Adaptation twin").click()
    _wait(lambda: lab.session is not before and lab.runner.twin is not None, what="the twin")
    page.locator("p", has_text="No-Adaptation twin: return").wait_for()
    page.get_by_role("button", name="Run after-effect demo").click()
    page.locator("p", has_text="demo running").wait_for()
    _wait(lambda: lab.runner.twin is not None and lab.session.step_count > 2560 + 4000,
          timeout=120, what="the demo half way through the rotation")  # fmt: skip
    _shot(page, "3-demo-rotation")
    page.locator("p", has_text="demo done").wait_for(timeout=240_000)
    result = page.locator("p", has_text="Demo result")
    result.wait_for()
    text = result.inner_text()
    # What the lesson tells the class to read: the first rotated reach about +22 deg, the
    # last 8 a few degrees, the after-effect below -10 deg; the twin stays at about +22 deg
    # and has no after-effect; the two-state rates beside the human ones.
    nums = [float(x) for x in re.findall(r"([+-]\d+\.\d) deg", text)]
    first, last8, after, twin_last8, twin_after = nums[0], nums[1], nums[2], nums[-2], nums[-1]
    assert 19 < first < 25 and 0 < last8 < 8 and after < -10, text
    assert "No-Adaptation twin" in text and twin_last8 > 20 and abs(twin_after) < 1, text
    assert "A_f" in text and "humans 0.92" in text, text
    reach = _plot(page, lab.reach_plot)
    assert len(reach) == 4 and len(reach[0]) >= 112  # reach, RWM, rotation, twin (then 1x)
    rwm, twin = np.array(reach[1][:112]), np.array(reach[3][:112])
    assert np.median(twin[16 + 56 : 80]) > 15 and abs(np.median(rwm[16 + 56 : 80])) < 10
    assert rwm[80] < -10 and abs(twin[80]) < 2  # the after-effect, RWM's only
    assert "sim speed -" not in page.locator("p", has_text="sim speed").inner_text()
    # The result is where the eye is: at the top of the panel, on screen.
    box = result.bounding_box()
    assert box is not None and box["y"] < 400
    _shot(page, "4-demo-result")

    # Step 4: scene switch and back: no console errors at any point.
    page.get_by_role("checkbox", name="No-Adaptation twin").click()
    _wait(lambda: lab.runner.twin is None, what="twin dropped")
    assert not [e for e in errors if "non-existent component" in e], errors
    assert not errors, errors
