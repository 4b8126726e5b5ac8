"""Screenshots of the live panel on every scene, as a person sees it in a browser.

    .venv/bin/python scripts/panel_screenshots.py [--scenes a,b] [--out docs/figures/panel]

Per scene (`rwm-lab scenes` lists them), in headless chromium at 1280x800 (playwright +
Debian's /usr/bin/chromium, see the README's development notes), five PNGs:
  SCENE-1-start.png   the page of `rwm-lab serve SCENE` once it runs
  SCENE-2-inject.png  after `Inject perturbation` (the scene's kind, default magnitude), the
                      live plots scrolled into view
  SCENE-3-gauge.png   `Theory gauge` ticked, its folder scrolled into view
  SCENE-4-twin.png    `No-Adaptation twin` ticked (the scene restarted with its ghost)
  NEXT-5-switch.png   the next scene in the list, after `Scene` switched to it from this one
Each is quantised to 256 colours, undithered (a few tens of kB). The 3-D view uses no environment map
(software WebGL builds one in 8-12 s, freezing the page): the lighting is plainer than the
default's. Slow on two cores: about 2 minutes per scene, more for humanoid-walk-mppi.
"""

from __future__ import annotations

import argparse
import io
import tempfile
import time
from pathlib import Path

from PIL import Image

from rwm_lab.config.scene import PROJECT_DIR, available_scenes
from rwm_lab.panel import serve

CHROMIUM = "/usr/bin/chromium"
VIEWPORT = {"width": 1280, "height": 800}


def _wait(cond, timeout: float, what: str) -> None:
    t0 = time.perf_counter()
    while not cond():
        if time.perf_counter() - t0 > timeout:
            raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(0.1)


def _steps(app, n: int, timeout: float) -> None:
    """Wait for n more agent steps of the running session."""
    s, k = app.session, app.session.step_count
    _wait(lambda: app.session is not s or s.step_count >= k + n, timeout, f"{n} steps")


def _save(page, path: Path) -> None:
    alerts = page.get_by_role("alert")
    for i in range(alerts.count()):  # the software-WebGL notice hides part of the page
        close = alerts.nth(i).get_by_role("button")
        if close.count():
            close.first.click()
    page.mouse.move(5, 790)  # no hint tooltip under the pointer
    time.sleep(1.5)  # a click shows with the next rendered frame
    png = page.screenshot()
    image = Image.open(io.BytesIO(png)).convert("RGB")
    # an octree palette keeps the thin plot lines' colours (a median cut greys them)
    image = image.quantize(256, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE)
    image.save(path, optimize=True)
    shown = path.relative_to(PROJECT_DIR) if path.is_relative_to(PROJECT_DIR) else path
    print(f"  {shown} ({path.stat().st_size // 1024} kB)", flush=True)


def _to_top(locator) -> None:
    """Scroll the panel so that `locator` is at its top."""
    locator.evaluate("e => e.scrollIntoView({block: 'start'})")


def _restart(app, action, timeout: float) -> None:
    """Run `action` (a click that restarts the scene) and wait for the new session."""
    before = app.session
    action()
    _wait(lambda: app.session is not before, timeout, "the restarted scene")


def shoot(scene: str, after: str | None, out: Path, page_factory, slow: bool) -> None:
    steps = 8 if slow else 150
    wait = 600 if slow else 180
    app = serve(
        scene, port=0, block=False, environment_map=False, recordings_dir=tempfile.mkdtemp()
    )
    try:
        page = page_factory()
        page.goto(f"http://127.0.0.1:{app.server.get_port()}/")
        page.get_by_text("Connected").wait_for(timeout=60_000)
        _wait(lambda: app.server.get_clients(), 30, "a client")
        _steps(app, steps, wait)
        page.locator("p", has_text="fps").first.wait_for(timeout=60_000)
        _save(page, out / f"{scene}-1-start.png")

        page.get_by_role("button", name="Inject perturbation").click()
        _wait(lambda: app.session.perturbation.manual, 30, "the inject")
        _steps(app, steps, wait)
        _to_top(page.get_by_text("Live plots", exact=True))
        _save(page, out / f"{scene}-2-inject.png")

        folder = page.get_by_text("Theorem 1 (live)", exact=True)
        folder.scroll_into_view_if_needed()
        if not page.get_by_role("checkbox", name="Theory gauge").is_visible():
            folder.click()
        gauge = page.get_by_role("checkbox", name="Theory gauge")
        if not gauge.is_checked():
            gauge.click()
        _wait(lambda: app.theory.sink is not None, 30, "the gauge")
        _steps(app, steps, wait)
        _to_top(page.get_by_text("Theorem 1 (live)", exact=True))
        _save(page, out / f"{scene}-3-gauge.png")
        page.get_by_role("checkbox", name="Theory gauge").click()

        page.get_by_text("Simulation", exact=True).scroll_into_view_if_needed()
        twin = page.get_by_role("checkbox", name="No-Adaptation twin")
        twin.scroll_into_view_if_needed()
        _restart(app, twin.click, wait)
        _wait(lambda: app.runner.twin is not None, 60, "the twin")
        app.runner.submit("inject_perturbation", magnitude=app.perturbation.magnitude.value)
        _steps(app, 4 * steps, 2 * wait)
        _to_top(page.locator("p", has_text="No-Adaptation twin: return").first)
        _save(page, out / f"{scene}-4-twin.png")
        twin.click()
        _wait(lambda: app.runner.twin is None, 60, "the twin dropped")

        if after is not None:
            _wait(lambda: not app.scenes.loading.locked(), 120, "no scene loading")
            _restart(app, lambda: app.switch_scene(after), 900)
            _steps(app, 8 if "mppi" in after else 150, 600 if "mppi" in after else 180)
            page.locator("p", has_text=after).first.wait_for(timeout=60_000)
            page.locator("p", has_text="fps").first.wait_for(timeout=120_000)
            _to_top(page.locator("p", has_text="fps").first)
            _save(page, out / f"{after}-5-switch.png")
        page.close()
    finally:
        app.stop()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--scenes", default=None, help="comma-separated (default: every scene)")
    p.add_argument("--out", type=Path, default=PROJECT_DIR / "docs" / "figures" / "panel")
    args = p.parse_args()
    names = args.scenes.split(",") if args.scenes else list(available_scenes())
    args.out.mkdir(parents=True, exist_ok=True)
    from playwright.sync_api import sync_playwright

    pw = sync_playwright().start()
    browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True)
    context = browser.new_context(viewport=VIEWPORT)
    context.set_default_timeout(60_000)
    try:
        for i, name in enumerate(names):
            after = names[(i + 1) % len(names)] if len(names) > 1 else None
            print(f"{name} (then a switch to {after})", flush=True)
            shoot(name, after, args.out, context.new_page, slow="mppi" in name)
    finally:
        browser.close()
        pw.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
