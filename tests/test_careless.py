"""The panel under a careless hand, in a real browser: number fields typed into as a hurried
student would, sliders dragged to their ends until the divergence guard storms, buttons clicked
twice, the Scene dropdown switched quickly. Each checks what the page shows, what the loop uses
and what the messages say."""

from __future__ import annotations

import time

import pytest

sync_api = pytest.importorskip("playwright.sync_api")

from _panel_browser import HAS_CHROMIUM, chromium_page, close_alerts, wait_for

from rwm_lab.panel import serve
from rwm_lab.panel.controls import LR_RANGE
from rwm_lab.panel.page import SETTLE_S

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(
        not HAS_CHROMIUM, reason="needs Debian's chromium (apt-get install chromium)"
    ),
]


@pytest.fixture
def lab(tmp_path):
    app = serve(
        scene="pointmass-gains", port=0, block=False, environment_map=False, recordings_dir=tmp_path
    )
    yield app
    app.stop()


@pytest.fixture
def page():
    with chromium_page(sync_api) as p:
        yield p


def _open(page, lab) -> None:
    page.goto(f"http://127.0.0.1:{lab.server.get_port()}/")
    page.get_by_text("Connected").wait_for()
    wait_for(lambda: len(lab.server.get_clients()) > 0, what="a server-side client")
    close_alerts(page)


def _type(page, label: str, text: str) -> str:
    """Type `text` into the number field `label` as a person does, wait until the panel has
    checked it (the field is quiet for SETTLE_S), and return what the field then shows."""
    field = page.get_by_label(label, exact=True)
    field.click()
    field.press("Control+A")
    field.press("Backspace")
    field.press_sequentially(text, delay=20)
    field.press("Tab")
    time.sleep(SETTLE_S + 1.0)
    return field.input_value()


def _rwm_lr(lab) -> float:
    return float(lab.session._get_controller("rwm").lr)


def _messages(lab) -> str:
    return lab.message_md.content


def test_number_fields_show_what_the_loop_uses(lab, page):
    """The field, the loop and the messages agree: a value outside the documented range is
    clamped, said, and the field shows the clamped value the loop then uses."""
    _open(page, lab)
    hi, lo = LR_RANGE[1], LR_RANGE[0]
    # "1e999": the browser's field keeps digits only (1999), beyond the range: clamped to hi
    shown = _type(page, "RWM learning rate", "1e999")
    wait_for(lambda: _rwm_lr(lab) == pytest.approx(hi), what="the loop's lr clamped")
    assert float(shown) == pytest.approx(hi) and lab.controller.lr.value == pytest.approx(hi)
    page.get_by_text(f"clamped to {hi:g}").first.wait_for()
    # "-5": below the range, clamped to lo, said (the browser no longer clamps it silently)
    shown = _type(page, "RWM learning rate", "-5")
    wait_for(lambda: _rwm_lr(lab) == pytest.approx(lo), what="the loop's lr clamped low")
    assert float(shown) == pytest.approx(lo)
    page.get_by_text(f"clamped to {lo:g}").first.wait_for()
    # a decimal typed key by key ("0", "0.", ..., each sent): the whole value used, unclamped
    shown = _type(page, "RWM learning rate", "0.0003")
    wait_for(lambda: _rwm_lr(lab) == pytest.approx(3e-4), what="lr 0.0003 used")
    assert float(shown) == pytest.approx(3e-4) and "clamped to 0.0003" not in _messages(lab)

    # Magnitude (gains: the spread p, accepted [0, 1]): -5 and 1999 clamped and said
    shown = _type(page, "Magnitude", "-5")
    assert float(shown) == 0.0 and lab.perturbation.magnitude.value == 0.0
    page.get_by_text("clamped to 0").first.wait_for()
    shown = _type(page, "Magnitude", "1e999")
    assert float(shown) == 1.0 and lab.perturbation.magnitude.value == 1.0
    shown = _type(page, "Magnitude", "0.25")
    assert float(shown) == 0.25
    page.get_by_role("button", name="Inject perturbation").click()
    wait_for(lambda: lab.session.perturbation.manual, what="the injected perturbation")
    gains = lab.session.perturbation.state(lab.session.step_count).gains
    assert all(0.75 - 1e-9 <= g <= 1.25 + 1e-9 for g in gains), gains  # p drawn within 0.25


def test_a_guard_storm_pauses_adaptation_and_says_so_once(lab, page):
    """Sliders at their ends and a huge learning rate: the guard fires a few times, then the
    adaptation pauses, visibly, with its reason; the messages are not flooded; a lower
    learning rate resumes it."""
    _open(page, lab)
    _type(page, "RWM learning rate", "10")
    page.get_by_text("Actuator gains").click()
    sliders = page.get_by_role("slider")
    for i, key in enumerate(("End", "Home")):  # gain 0 to 2, gain 1 to 0
        thumb = sliders.nth(sliders.count() - 2 + i)
        thumb.focus()
        thumb.press(key)
    paused_note = page.locator("p", has_text="learns nothing; Reset controller")
    paused_note.first.wait_for(timeout=60_000)
    c = lab.session.controller
    assert c.paused and c.resets >= 5
    time.sleep(3.0)
    msgs = _messages(lab)
    assert msgs.count("divergence guard") <= 2, msgs  # one grouped line (and the pause's)
    assert msgs.count("\n\n") <= 10, msgs  # the area keeps its few lines
    shown_status = page.locator("p", has_text="adaptation paused (guard storm)")
    shown_status.first.wait_for()
    _type(page, "RWM learning rate", "0.0003")
    wait_for(lambda: not lab.session.controller.paused, what="adaptation resumed")
    paused_note.first.wait_for(state="detached")


def test_a_double_click_says_once_and_quick_switches_queue(lab, page):
    """Start recording clicked twice: one line, counted, no warning sign, the scene named once.
    The Scene dropdown switched quickly: each request while one loads is queued (the newest
    wins), the dropdown stays where it is (the status box above it keeps its height while its
    numbers change) and clickable, and the last choice is what runs."""
    _open(page, lab)
    start = page.get_by_role("button", name="Start recording")
    start.click()
    wait_for(lambda: lab.recorder.recording is not None, what="recording")
    start.click()
    start.click()
    page.get_by_text("already recording to").first.wait_for()
    line = page.locator("p", has_text="already recording to").first.inner_text()
    assert "(x2)" in line and "⚠" not in line and "[pointmass-gains]" not in line, line
    page.get_by_role("button", name="Stop recording").click()

    dropdown = page.get_by_label("Scene", exact=True)
    ys = set()
    for _ in range(30):  # 3 s of frames: the dropdown does not move
        ys.add(round(dropdown.bounding_box()["y"]))
        time.sleep(0.1)
    assert len(ys) == 1, f"the Scene dropdown moves with the status line: y in {sorted(ys)}"
    order = ["walker-step", "pointmass-curl", "pointmass-aftereffect", "pointmass-savings"]
    for name in order:
        t0 = time.perf_counter()
        dropdown.click()
        page.get_by_role("option", name=name, exact=True).click()
        took = time.perf_counter() - t0
        assert took < 20.0, f"the dropdown took {took:.1f} s to answer ({name})"
        time.sleep(0.3)
    wait_for(lambda: lab.session.scene.name == order[-1], timeout=180, what="the last choice")
    wait_for(lambda: dropdown.input_value() == order[-1], what="the dropdown shows it")
    page.locator("p", has_text=f"{order[-1]}").first.wait_for()
    dropdown.click()  # still usable afterwards
    page.get_by_role("option", name="pointmass-gains", exact=True).click()
    wait_for(lambda: lab.session.scene.name == "pointmass-gains", timeout=120, what="usable")
