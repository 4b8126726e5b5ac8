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
    _wait(lambda: any(r == 45.0 for r in lab.live.steps["rotation"]), what="rotated steps")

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


# ---- the panel stays right across scenes ----------------------------------------------------------
PLOTS_JS = """(uuids) => uuids.map(u => {
    const c = window.__viserTestpoints?.uplots?.[u]?.chart;
    if (!c) return null;
    const ctx = document.createElement('canvas').getContext('2d');
    const px = window.devicePixelRatio || 1;
    const axes = c.axes.map(a => {
        ctx.font = a.labelFont?.[0] ?? a.labelFont ?? '12px sans-serif';
        const shown = (a._splits ?? []).map(v => new Intl.NumberFormat().format(v));
        return {label: a.label ?? '', width: ctx.measureText(a.label ?? '').width,
                ticks: shown.length, distinct: new Set(shown).size};
    });
    const ys = c.data.slice(1).flatMap(a => [...a]).filter(Number.isFinite);
    const x = c.data[0];
    return {x0: x[0], x1: x[x.length - 1], n: x.length, xmin: c.scales.x.min,
            xmax: c.scales.x.max, ymin: c.scales.y.min, ymax: c.scales.y.max,
            dmin: Math.min(...ys), dmax: Math.max(...ys), data: c.data.map(a => [...a]),
            plot_w: c.bbox.width / px, plot_h: c.bbox.height / px, axes};
})"""


def _plots_read(page, handles: dict) -> dict:
    out = page.evaluate(PLOTS_JS, [h._impl.uuid for h in handles.values()])
    return dict(zip(handles, out))


def _check_plots(page, lab, what: str) -> dict:
    """Every live plot as the page has it: the x range covers its data (and not much more),
    the y range its data, labels that fit the plot, at least two y ticks."""
    handles = {**lab.plots, "reach": lab.reach_plot} if lab.demo.folder.visible else lab.plots
    if lab.theory.sink is not None:
        handles["theory"] = lab.theory_plot
    got = {}

    def ready() -> bool:
        got.update(_plots_read(page, handles))
        return all(v is not None and v["n"] > 1 for k, v in got.items() if k != "reach")

    _wait(ready, timeout=60, what=f"every plot drawn ({what})")
    for name, p in got.items():
        if p is None or p["n"] <= 1:
            continue
        span = p["x1"] - p["x0"]
        assert p["xmin"] <= p["x0"] and p["xmax"] >= p["x1"], (what, name, p["xmin"], p["xmax"])
        assert p["xmax"] - p["xmin"] <= 1.5 * span + 10, (what, name, p["xmin"], p["xmax"], span)
        assert p["ymin"] <= p["dmin"] and p["ymax"] >= p["dmax"], (what, name, p)
        x_axis, y_axis = p["axes"]
        assert y_axis["label"] and y_axis["width"] <= p["plot_h"], (what, name, y_axis, p["plot_h"])
        assert x_axis["width"] <= p["plot_w"], (what, name, x_axis)
        assert y_axis["ticks"] >= 2, (what, name, y_axis)
        assert y_axis["distinct"] == y_axis["ticks"], (what, name, y_axis)  # no label twice
    return got


PROJECT_JS = """(names) => {
    const m = window.__viserMutable, cam = m.camera;
    cam.updateMatrixWorld();
    const mul = (M, v) => [0, 1, 2, 3].map(r => M[r] * v[0] + M[4 + r] * v[1] + M[8 + r] * v[2]
                                            + M[12 + r] * v[3]);
    return names.map(n => {
        const o = m.nodeRefFromName[n];
        if (!o) return null;
        o.updateWorldMatrix(true, false);
        const e = o.matrixWorld.elements;
        const c = mul(cam.projectionMatrix.elements,
                      mul(cam.matrixWorldInverse.elements, [e[12], e[13], e[14], 1]));
        return [c[0] / c[3], c[1] / c[3], c[3]];
    });
}"""


def _switch_in_page(page, lab, name: str, timeout: float = 120) -> None:
    before = lab.session
    _wait(lambda: not lab.scenes.loading.locked(), timeout=timeout, what="no scene loading")
    lab.switch_scene(name)  # what the Scene dropdown's callback does
    _wait(lambda: lab.session is not before, timeout=timeout, what=f"scene {name}")
    page.locator("p", has_text=f"{name}").first.wait_for()
    time.sleep(10.0)  # the old page kept a wrong x range only after some seconds of updates


@pytest.mark.slow
def test_the_panel_stays_right_across_scenes(lab, page):
    """Defects seen in headless chromium, each checked where a person sees it: plot ranges,
    labels and ticks after every scene switch; no result or message from another scene; the
    status in words for a slow loop; the mode in force after a manual inject; the controls
    of the selected controller; the theory gauge before it has a bound; the walker's twin in
    view; the density caption."""
    errors = _console_errors(page)
    page.goto(f"http://127.0.0.1:{lab.server.get_port()}/")
    page.get_by_text("Connected").wait_for()
    _wait(lambda: len(lab.server.get_clients()) > 0, what="a server-side client")
    n = lab.session.step_count
    _wait(lambda: lab.session.step_count > n + 100, timeout=60, what="steps")
    _check_plots(page, lab, "point mass at start")

    # The Controller dropdown lists the condition registry; identify shows no RWM field.
    page.get_by_label("Controller", exact=True).click()
    page.get_by_role("option", name="rwm-paper", exact=True).wait_for()
    page.get_by_role("option", name="identify", exact=True).click()
    _wait(lambda: lab.session.controller.name == "identify", what="identify")
    page.locator("p", has_text="controller identify").wait_for()
    page.get_by_text("RWM learning rate").wait_for(state="detached")
    page.get_by_label("Controller", exact=True).click()
    page.get_by_role("option", name="rwm", exact=True).click()
    page.get_by_text("RWM learning rate").wait_for()

    # Schedule stopped, a manual rotation: the mode shown is the one in force.
    page.get_by_role("button", name="Remove perturbation").click()
    page.locator("p", has_text="perturbation off").wait_for()
    page.get_by_role("button", name="Inject perturbation").click()
    page.locator("p", has_text="rotation 45 deg (manual)").wait_for()
    mode = page.get_by_label("Perturbation mode", exact=True)
    _wait(lambda: mode.input_value() == "rotation", what="the mode in force shown")
    page.locator("p", has_text="in force: rotation 45 deg, set by hand").wait_for()
    rotation = lambda: (_plot(page, lab.plots["rotation"]) or [[], []])[1]
    _wait(lambda: 45.0 in rotation(), timeout=60, what="the rotation plotted")
    got = _check_plots(page, lab, "point mass, rotated by hand")  # the line at 45 within range
    assert got["rotation"]["ymax"] >= 45 and len(got["rotation"]["axes"]) == 2
    # routine actions carry no warning sign, and the scene is named once
    msgs = page.locator("p", has_text="schedule (rotation) is stopped at start").inner_text()
    assert "⚠" not in msgs and "[pointmass-aftereffect]" not in msgs, msgs

    # Twin ticked: the controller and the stopped schedule are kept, and said so.
    page.get_by_role("checkbox", name="RWM", exact=True).click()
    _wait(lambda: lab.session.controller.name == "none", what="controller none")
    before = lab.session
    page.get_by_role("checkbox", name="No-Adaptation twin").click()
    _wait(lambda: lab.session is not before and lab.runner.twin is not None, what="the twin")
    page.locator("p", has_text="restarted with its No-Adaptation twin").wait_for()
    assert lab.session.controller.name == "none"
    assert lab.session.scene.perturbation.mode == "off"
    assert not page.get_by_role("checkbox", name="RWM", exact=True).is_checked()
    page.locator("p", has_text="controller none").wait_for()
    page.get_by_role("checkbox", name="No-Adaptation twin").click()
    _wait(lambda: lab.runner.twin is None, what="twin dropped")

    # A slow loop: the real speed, in words (each step made to take 150 ms here).
    real_step = lab.runner._step_records
    lab.runner._step_records = lambda: (time.sleep(0.15), real_step())
    try:
        status = page.locator("p", has_text="sim speed")

        def slowed() -> bool:  # the 3-s window and the step-cost average have caught up
            m = re.search(r"sim speed ([\d.]+)x", status.inner_text())
            return m is not None and float(m.group(1)) < 0.1

        _wait(slowed, timeout=60, what="the slowed loop in the status")
        text = status.inner_text()
        assert "slower than real time" in text and "ms to compute" in text, text
        assert "0.00x" not in text, text
        fps = float(re.search(r"page (\d+) fps", text).group(1))
        assert fps <= 31, text  # never above the 30 frames/s drawn (not "113 fps")
    finally:
        lab.runner._step_records = real_step
    # Speed max says what it means
    page.get_by_label("Speed", exact=True).click()
    page.get_by_role("option", name="max", exact=True).click()
    page.locator("p", has_text="set max: as fast as this machine allows").wait_for()

    # A finished demo's result, then a walker: neither it nor the point mass's messages stay.
    lab.result_md.content = "**Demo result** (rwm): stands in for a finished demo"
    page.locator("p", has_text="Demo result").wait_for()
    _switch_in_page(page, lab, "walker-step")
    page.locator("p", has_text="Demo result").wait_for(state="detached")
    assert page.locator("p", has_text="schedule (rotation) stopped").count() == 0
    n = lab.session.step_count
    _wait(lambda: lab.session.step_count > n + 300, timeout=120, what="walker steps")
    _check_plots(page, lab, "walker-step after a switch")
    assert lab.plots["gains"].series[1]["label"] == "gain right_hip"

    # Theory gauge after an inject: says what it needs, never draws the floor as a bound.
    page.get_by_role("button", name="Inject perturbation").click()
    _wait(lambda: lab.session.perturbation.manual, what="manual gains")
    page.get_by_text("Theorem 1 (live)", exact=True).click()  # the folder, collapsed
    page.get_by_role("checkbox", name="Theory gauge").click()
    page.locator("p", has_text="bound not known yet").wait_for(timeout=60_000)
    assert page.locator("p", has_text="epsilon nan").count() == 0
    _wait(
        lambda: len((_plot(page, lab.theory_plot) or [[]])[0]) > 20, timeout=60, what="gauge steps"
    )
    drawn = _plot(page, lab.theory_plot)
    assert len(drawn) == 2 and not np.any(np.isclose(drawn[1], -12.0)), drawn  # no bound drawn
    page.get_by_role("button", name="Remove perturbation").click()
    page.locator("p", has_text=re.compile(r"bound \d")).wait_for(timeout=60_000)  # epsilon known
    _wait(lambda: len(_plot(page, lab.theory_plot)) == 3, timeout=60, what="the bound drawn")
    bound = np.array(_plot(page, lab.theory_plot)[2])
    assert np.all(np.isfinite(bound)) and not np.any(np.isclose(bound, -12.0)), bound
    _check_plots(page, lab, "walker-step with the gauge")
    page.get_by_role("checkbox", name="Theory gauge").click()

    # Density caption with the scene's names for its axes.
    _wait(lambda: "torso orientation" in lab.density.md.content, timeout=60, what="density")
    assert "obs[0]" not in lab.density.md.content

    # The walker's twin stays in view however far it falls behind.
    page.get_by_role("button", name="Resume schedule").click()
    before = lab.session
    page.get_by_role("checkbox", name="No-Adaptation twin").click()
    _wait(lambda: lab.session is not before and lab.runner.twin is not None, what="the twin")
    lab.runner.submit("inject_perturbation", magnitude=0.6)  # weak actuators: the twin lags
    b = lab.view.follow_body
    names = [lab.view.nodes.frames[b].name, lab.view.ghost.frames[b].name]
    t0 = time.perf_counter()
    far = False
    while time.perf_counter() - t0 < 150 and not far:
        time.sleep(2.0)
        far = abs(lab.view.twin_gap) > 2.0
        for p in page.evaluate(PROJECT_JS, names):
            assert p is not None and p[2] > 0 and abs(p[0]) < 1 and abs(p[1]) < 1, p
    assert far, "the twin never fell 2 m behind: the test did not test anything"
    page.locator("p", has_text="to stay in view").wait_for()
    _check_plots(page, lab, "walker-step with its twin")
    page.get_by_role("checkbox", name="No-Adaptation twin").click()
    _wait(lambda: lab.runner.twin is None, what="twin dropped")

    _switch_in_page(page, lab, "humanoid-stand")
    n = lab.session.step_count
    _wait(lambda: lab.session.step_count > n + 200, timeout=120, what="humanoid steps")
    _check_plots(page, lab, "humanoid-stand after a switch")
    _switch_in_page(page, lab, "pointmass-aftereffect")
    n = lab.session.step_count
    _wait(lambda: lab.session.step_count > n + 200, timeout=120, what="point-mass steps")
    _check_plots(page, lab, "point mass after switching back")
    assert not [e for e in errors if "non-existent component" in e], errors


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
    _wait(lambda: lab.view.large_plots.value, what="large plots")
    page.locator("p", has_text="blue = actual path").wait_for()
    page.locator("p", has_text="controller rwm").wait_for()
    # Before the class and step 1: the scene's schedule is stopped at start, so nothing has
    # rotated the puck however long the class took to settle (the schedule's rotation would
    # have come on after 2,560 steps).
    page.locator("p", has_text="perturbation off").wait_for()
    page.get_by_role("button", name="Resume schedule").wait_for()
    assert lab.perturbation.mode_dd.value == "off"
    _shot(page, "1-start")

    # Step 2: no adaptation, a 45-degree rotation by hand: the reach errs by about +22 deg.
    page.get_by_role("checkbox", name="RWM", exact=True).click()
    page.locator("p", has_text="controller none").wait_for()
    n = lab.session.step_count
    _wait(lambda: lab.session.step_count > n + 400, timeout=60, what="calm steps")
    calm = np.median(_plot(page, lab.plots["latent_error"])[1])  # log10, as plotted
    before_inject = lab.demo.reaches.count  # reaches finished before the click
    page.get_by_role("button", name="Inject perturbation").click()
    page.locator("p", has_text="rotation 45 deg (manual)").wait_for()
    n = lab.demo.reaches.count
    _wait(lambda: lab.demo.reaches.count >= n + 3, timeout=60, what="three rotated reaches")
    rotated = lab.demo.reaches["error"][-2:]
    assert np.all((rotated > 15) & (rotated < 30)), rotated
    straight = lab.demo.reaches["error"][:before_inject]  # every reach before the inject
    assert len(straight) > 0 and np.all(np.abs(straight) < 3), straight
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
    assert len(reach) == 4 and len(reach[0]) == 112  # reach, rotation, twin, RWM (on top)
    rwm, twin = np.array(reach[3]), np.array(reach[2])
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
