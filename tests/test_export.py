"""`rwm-lab export FILE.rrd --out DIR`: the folder plays the run in a browser served by a plain
static file server, with nothing fetched from outside 127.0.0.1; bad input is one line, exit 2,
nothing overwritten."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import urlparse

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "rwm_lab.cli"]
CHROMIUM = "/usr/bin/chromium"


def _cli(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*CLI, *args], check=False, cwd=ROOT, capture_output=True, text=True, timeout=timeout,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )  # fmt: skip


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    """A short walker-step recording (a moving MuJoCo body with a perturbation)."""
    path = tmp_path_factory.mktemp("rec") / "walker.rrd"
    r = _cli("record", "walker-step", "--steps", "120", "--out", str(path), "--no-progress",
             "--set", "perturbation.offset_steps=40", "--set", "perturbation.on_steps=40")  # fmt: skip
    assert r.returncode == 0, r.stderr
    return path


@pytest.fixture(scope="module")
def exported(recording, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("page") / "walker-page"
    r = _cli("export", str(recording), "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "Websocket" not in r.stdout and r.stdout.startswith("wrote ")  # no viser banner
    return out


def test_folder_holds_the_page_the_client_and_the_scene(exported, recording):
    from rwm_lab.sinks.readback import load_recording
    from rwm_lab.studies.export import frame_rows

    assert (exported / "index.html").is_file()
    assert (exported / "viewer" / "index.html").is_file()
    scene = (exported / "viewer" / "run.viser").read_bytes()
    assert len(scene) > 1000
    page = (exported / "index.html").read_text()
    assert "walker-step" in page and "Controller:" in page and "Perturbation:" in page
    assert "playbackPath=run.viser" in page
    # Nothing on the page or in the client names another host.
    for text in (page, (exported / "viewer" / "index.html").read_text()):
        assert "https://" not in text
    data = json.loads(page.split('type="application/json">')[1].split("</script>")[0])
    rec = load_recording(recording)
    rows = frame_rows(rec)
    assert data["frameSteps"] == [int(s) for s in rec.steps[rows]]
    # The simulated pace: the last frame plays at the recorded steps' simulated time.
    dt = float(np.median(np.diff(rec.sim_time)))
    assert data["frameTimes"][-1] == pytest.approx((rec.steps[rows[-1]] - rec.steps[0]) * dt)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def served(exported):
    port = _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "http.server", str(port), "--bind", "127.0.0.1",
         "--directory", str(exported)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    url = f"http://127.0.0.1:{port}/"
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            break
        except OSError:
            time.sleep(0.1)
    yield url
    proc.terminate()
    proc.wait(timeout=10)


@pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="needs Debian's chromium")
def test_page_plays_in_a_browser_with_nothing_from_outside(served, recording, tmp_path):
    from rwm_lab.sinks.readback import load_recording

    condition = load_recording(recording).condition
    sync_api = pytest.importorskip("playwright.sync_api")
    outside, failed = [], []
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True)
        try:
            page = browser.new_page(viewport={"width": 1200, "height": 1000})
            page.set_default_timeout(60_000)

            def on_request(req):
                host = urlparse(req.url).hostname
                if req.url.startswith(("data:", "blob:")):
                    return
                if host != "127.0.0.1":
                    outside.append(req.url)

            page.on("request", on_request)
            page.on("requestfailed", lambda req: failed.append(req.url))
            page.goto(served)
            # Caption and curves on the page itself.
            assert "walker-step" in page.locator("#caption h2").inner_text()
            assert page.locator("#controller").inner_text() == condition
            assert page.locator("#perturbation").inner_text().startswith("step:")
            paths = page.locator("svg.curve").evaluate_all("e => e.map(s => s.dataset.path)")
            assert paths == ["metrics/reward", "metrics/latent_error"]
            points = page.locator("svg.curve polyline").evaluate_all(
                "e => e.map(p => p.points.numberOfItems)"
            )
            assert all(n > 20 for n in points), points
            # The viewer: its canvas draws frames, the scene's body nodes exist.
            viewer = page.frame_locator("#viewer")
            viewer.locator('canvas[data-engine^="three.js"]').wait_for()
            frame = page.frame(url=lambda u: "viewer/index.html" in u)
            frame.wait_for_function(
                "() => (window.__viserTestpoints?.rendererInfo?.render?.frame ?? 0) > 5"
            )
            frame.wait_for_function(
                "() => Object.keys(window.__viserMutable?.nodeRefFromName ?? {})"
                ".some(k => k.startsWith('/mujoco/b'))"
            )
            # Playback advances: the step under the curves' cursor moves on.
            page.wait_for_function("() => document.getElementById('step').dataset.step")
            first = int(page.locator("#step").get_attribute("data-step"))
            page.wait_for_function(
                f"() => Number(document.getElementById('step').dataset.step) > {first}"
            )
            x1 = page.locator("line.cursor").first.get_attribute("x1")
            assert float(x1) > 44
            # Paused, the cursor names the step of the viewer's own playback time.
            frame.evaluate("window.dispatchEvent(new KeyboardEvent('keydown', {code: 'Space'}))")
            time_box = frame.locator("input.mantine-NumberInput-input")
            t = float(time_box.input_value())
            time.sleep(0.5)
            t2 = float(time_box.input_value())
            assert t2 == t, "Space did not pause the playback"
            data = json.loads(page.locator("#export-data").text_content())
            shown = max(k for k, ft in enumerate(data["frameTimes"]) if ft <= t + 1e-6)
            expected = data["frameSteps"][shown]
            page.wait_for_function(
                f"() => document.getElementById('step').dataset.step === '{expected}'"
            )
            shot = Path(os.environ.get("RWM_EXPORT_SHOT", tmp_path / "export.png"))
            time.sleep(1.0)
            page.screenshot(path=str(shot))
        finally:
            browser.close()
    assert not outside, f"requests outside 127.0.0.1: {outside}"
    assert not failed, f"failed requests: {failed}"


# ---- bad input --------------------------------------------------------------------------------


def _not_a_recording(tmp: Path) -> Path:
    p = tmp / "notes.rrd"
    p.write_text("not a recording\n")
    return p


@pytest.mark.parametrize(
    "case, expect",
    [
        ("not-a-recording", "is not a rerun recording"),
        ("missing-file", "no such file"),
        ("out-exists", "exists; pass --overwrite"),
        ("out-foreign-overwrite", "is not a folder written by `rwm-lab export`"),
        ("out-unwritable", "cannot write here"),
    ],
)
def test_bad_input_is_one_line_exit_2_nothing_overwritten(case, expect, recording, tmp_path):
    src, out = str(recording), tmp_path / "page"
    extra: list[str] = []
    keep = None
    if case == "not-a-recording":
        src = str(_not_a_recording(tmp_path))
    elif case == "missing-file":
        src = str(tmp_path / "absent.rrd")
    elif case in ("out-exists", "out-foreign-overwrite"):
        out.mkdir()
        keep = out / "mine.txt"
        keep.write_text("keep me\n")
        if case == "out-foreign-overwrite":
            extra = ["--overwrite"]
    elif case == "out-unwritable":
        out = Path("/proc/rwm-lab-page")
    r = _cli("export", src, "--out", str(out), *extra, timeout=120)
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rwm-lab: error:"), r.stderr
    assert expect in lines[0]
    assert "Traceback" not in r.stderr
    if keep is not None:
        assert keep.read_text() == "keep me\n" and sorted(p.name for p in out.iterdir()) == [
            "mine.txt"
        ]
    assert not list(tmp_path.glob(".page.tmp-*"))


def test_overwrite_replaces_an_earlier_export(exported, recording, tmp_path):
    out = tmp_path / "again"
    shutil.copytree(exported, out)
    (out / "index.html").write_text("old")
    r = _cli("export", str(recording), "--out", str(out), "--overwrite")
    assert r.returncode == 0, r.stderr
    assert "walker-step" in (out / "index.html").read_text()
    assert not list(tmp_path.glob(".again.*"))
