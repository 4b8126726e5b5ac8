"""Nothing lost on SIGTERM or a full disk; a panel only its own page can drive.

- SIGTERM (what `timeout`, systemd and container runtimes send) during `record` and during
  `serve` with a recording open: the file ends with its footer (`rerun rrd verify` passes).
- A full disk (a small tmpfs, as root): the run stops at once with one clear error and the file
  reads back with every step written up to the failure.
- The panel refuses a WebSocket handshake from another page's Origin, accepts its own, and
  refuses a port in use.
"""

from __future__ import annotations

import asyncio
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

RERUN = Path(sys.executable).with_name("rerun")
FAST = ["--set", "agent.fit_steps=1000", "--set", "controller.hidden=[64,64]"]
ENV = {**os.environ, "RERUN_ANALYTICS": "0"}


def _verify(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(RERUN), "rrd", "verify", str(path)],
        check=False,
        capture_output=True,
        text=True,
        timeout=120,
        env=ENV,
    )


def _rows(path: Path, entity: str) -> int:
    from rerun.chunk import RrdReader

    chunks = RrdReader(str(path)).stream().filter(content=entity).to_chunks()
    return sum(c.to_record_batch().num_rows for c in chunks if not c.is_static)


def _wait(cond, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError("timed out")
        time.sleep(0.1)


def _record(out: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "rwm_lab.cli",
            "record",
            "pointmass-aftereffect",
            "--steps",
            "1000000",
            "--out",
            str(out),
            "--no-progress",
            *FAST,
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=ENV,
    )


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT])
def test_sigterm_sighup_and_sigquit_during_record_close_the_file(tmp_path, sig):
    out = tmp_path / "term.rrd"
    proc = _record(out)
    try:
        _wait(lambda: out.exists() and out.stat().st_size > 40_000)
        opened = out.stat().st_size
        _wait(lambda: out.stat().st_size > opened)  # steps are being written (a flush each 2 s)
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 128 + sig, stderr
    assert "Traceback" not in stderr
    done = int(stdout.split("interrupted after ")[1].split()[0])
    assert done > 0 and signal.Signals(sig).name in stdout
    v = _verify(out)
    assert v.returncode == 0, v.stdout + v.stderr
    assert _rows(out, "/metrics/latent_error") == done


def test_two_sigterms_10_ms_apart_exit_143_saying_sigterm(tmp_path):
    """The second signal stops at once, and the exit status and the message still name the
    first (not SIGINT, 130)."""
    out = tmp_path / "twice.rrd"
    proc = _record(out)
    try:
        _wait(lambda: out.exists() and out.stat().st_size > 40_000)
        opened = out.stat().st_size
        _wait(lambda: out.stat().st_size > opened)
        proc.send_signal(signal.SIGTERM)
        time.sleep(0.01)
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 143, stderr
    assert "Traceback" not in stderr and "SIGINT" not in stdout + stderr
    assert "(SIGTERM; the file is closed)" in stdout
    done = int(stdout.split("interrupted after ")[1].split()[0])
    v = _verify(out)
    assert v.returncode == 0, v.stdout + v.stderr
    assert _rows(out, "/metrics/latent_error") == done


def test_sigterm_as_the_file_opens_still_closes_it(tmp_path):
    """A signal while the recording is being set up (before the first step) stops the run there."""
    out = tmp_path / "early.rrd"
    proc = _record(out)
    try:
        _wait(lambda: out.exists(), timeout=120.0)
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 143, stderr
    assert "Traceback" not in stderr
    done = int(stdout.split("interrupted after ")[1].split()[0])
    v = _verify(out)
    assert v.returncode == 0, v.stdout + v.stderr
    assert _rows(out, "/metrics/latent_error") == done


SERVE = """
import sys
import rwm_lab.panel.app as app
from rwm_lab.cli import main
start = app.LabApp.start
def start_recording_too(self):  # as if the user pressed "Start recording" at once
    start(self)
    self.runner.call(lambda _: self._start_recording())
    return self
app.LabApp.start = start_recording_too
app.RECORDINGS_DIR = sys.argv[1]
serve = app.serve
app.serve = lambda *a, **k: serve(*a, **{**k, "recordings_dir": sys.argv[1],
                                       "environment_map": False})
import rwm_lab.panel
rwm_lab.panel.serve = app.serve
sys.exit(main(["serve", "--port", "0", "--set", "agent.fit_steps=1000",
               "--set", "controller.hidden=[64,64]"]))
"""


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_sigterm_or_ctrl_c_during_serve_closes_the_open_recording(tmp_path, sig):
    """Exit 128 + the signal: 143 for SIGTERM, 130 for Ctrl-C (as the README says)."""
    proc = subprocess.Popen(
        [sys.executable, "-c", SERVE, str(tmp_path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=ENV,
    )
    try:
        for line in proc.stdout:
            if "serving scene" in line:
                break
        _wait(lambda: any(p.stat().st_size > 20_000 for p in tmp_path.glob("*.rrd")))
        proc.send_signal(sig)
        out = proc.communicate(timeout=60)[0]
    finally:
        proc.kill()
    assert proc.returncode == 128 + sig, out
    assert "Traceback" not in out
    (rrd,) = tmp_path.glob("pointmass-aftereffect-*.rrd")
    assert f"recording saved to {rrd}" in out
    v = _verify(rrd)
    assert v.returncode == 0, v.stdout + v.stderr
    assert _rows(rrd, "/metrics/latent_error") > 0


@pytest.fixture
def small_disk():
    if os.geteuid() != 0 or not shutil.which("mount"):
        pytest.skip("needs root to mount a tmpfs")
    d = Path(tempfile.mkdtemp(prefix="rwm-full-"))
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(d)],
        check=False,
        capture_output=True,
    )
    if r.returncode != 0:
        d.rmdir()
        pytest.skip(f"cannot mount a tmpfs: {r.stderr!r}")
    try:
        yield d
    finally:
        subprocess.run(["umount", str(d)], check=False)
        d.rmdir()


def test_full_disk_stops_the_run_and_leaves_a_readable_file(small_disk):
    out = small_disk / "full.rrd"
    proc = _record(out)
    try:
        stdout, stderr = proc.communicate(timeout=600)
    finally:
        proc.kill()
    assert proc.returncode == 1, stdout + stderr
    assert "Traceback" not in stderr
    (line,) = [x for x in stderr.splitlines() if x.startswith("rwm-lab: error:")]
    assert "full.rrd" in line and "disk full" in line, stderr
    v = _verify(out)
    assert v.returncode == 0, v.stdout + v.stderr
    kept = int(line.split("stopped after ")[1].split()[0])
    assert kept >= 512  # every flush up to the failure (256 steps each) ...
    assert _rows(out, "/metrics/latent_error") == kept  # ... and the message says how many


@pytest.fixture(scope="module")
def panel():
    from rwm_lab.panel import serve

    app = serve(
        "pointmass-aftereffect",
        port=0,
        block=False,
        environment_map=False,
        playing=False,
        overrides=["agent.fit_steps=1000", "controller.hidden=[64, 64]"],
    )
    yield app
    app.stop()


def _handshake(port: int, origin: str | None, host: str = "127.0.0.1") -> str:
    """'open' or the refusal's status code, from a raw websockets client."""
    from websockets.asyncio.client import connect
    from websockets.exceptions import InvalidStatus

    async def go() -> str:
        headers = {"Origin": origin} if origin else {}
        try:
            async with connect(
                f"ws://{host}:{port}",
                additional_headers=headers,
                subprotocols=["viser-v" + __import__("viser").__version__],
                open_timeout=20,
            ):
                return "open"
        except InvalidStatus as exc:
            return str(exc.response.status_code)

    return asyncio.run(go())


def test_cross_origin_handshake_is_refused(panel):
    port = panel.server.get_port()
    assert _handshake(port, "http://evil.example") == "403"
    assert _handshake(port, f"http://evil.example:{port}") == "403"
    assert _handshake(port, "null") == "403"
    assert _handshake(port, f"http://127.0.0.1:{port + 1}") == "403"
    assert _handshake(port, f"http://127.0.0.1:{port}") == "open"  # the panel's own page
    assert _handshake(port, f"http://localhost:{port}", host="localhost") == "open"
    assert _handshake(port, None) == "open"  # not a browser: no page to forge


def test_port_in_use_is_an_error_not_another_port(panel):
    from rwm_lab.panel.security import check_bind

    port = panel.server.get_port()
    with pytest.raises(OSError, match=f"port {port} on 127.0.0.1 is in use"):
        check_bind("127.0.0.1", port)
    with pytest.raises(ValueError, match="cannot be resolved"):
        check_bind("not a host!", 0)
    with pytest.raises(ValueError, match="host is empty"):
        check_bind("", 0)
    with pytest.raises(ValueError, match="0..65535"):
        check_bind("127.0.0.1", 70000)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        busy = s.getsockname()[1]
        p = subprocess.run(
            [sys.executable, "-m", "rwm_lab.cli", "serve", "--port", str(busy)],
            check=False,
            capture_output=True,
            text=True,
            timeout=120,
            env=ENV,
        )
    assert p.returncode == 1 and f"port {busy} on 127.0.0.1 is in use" in p.stderr, p.stderr
    assert "Traceback" not in p.stderr
