"""What the real-browser tests of the panel share: Debian's chromium driven by playwright (see
RECIPES.md), a condition poll, and the software-WebGL notice closed before a screenshot."""

from __future__ import annotations

import shutil
import time
from contextlib import contextmanager

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
TIMEOUT_MS = 30_000
HAS_CHROMIUM = shutil.which(CHROMIUM) is not None


def wait_for(cond, timeout: float = 30.0, what: str = "condition") -> None:
    """Poll `cond` until it is true; AssertionError naming `what` after `timeout` seconds."""
    t0 = time.perf_counter()
    while not cond():
        if time.perf_counter() - t0 > timeout:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


@contextmanager
def chromium_page(sync_api, width: int = 1400, height: int = 900):
    """A headless chromium tab (playwright's sync API), closed on exit."""
    pw = sync_api.sync_playwright().start()
    browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True)
    try:
        context = browser.new_context(viewport={"width": width, "height": height})
        context.set_default_timeout(TIMEOUT_MS)
        yield context.new_page()
    finally:
        browser.close()
        pw.stop()


def close_alerts(page) -> None:
    """Close viser's notifications (the software-WebGL notice hides part of the page)."""
    alerts = page.get_by_role("alert")
    for i in range(alerts.count()):
        close = alerts.nth(i).get_by_role("button")
        if close.count():
            close.first.click()
