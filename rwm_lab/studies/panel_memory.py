"""The panel's memory under repetition: the server's resident set size at the start and after
`cycles` repetitions of what a class does to it, for each of:

- recordings: `Start recording`, a few dozen steps, `Stop recording`;
- switches: the Scene dropdown to another point-mass scene and back;
- connects: a tab (a websocket client) connecting, receiving the page and closing.

    rwm-lab panel-bench --memory --cycles 100

Each kind starts after a warm-up of `WARMUP` cycles (the first recording starts the writer's
process server, the first switch builds the other scene's caches); the verdict is the growth
from there, which must stay within `TOLERANCE`.
"""

from __future__ import annotations

import gc
import tempfile
import time
from pathlib import Path

WARMUP = 5
TOLERANCE = 0.05
"""Largest growth of the resident set over the cycles, as a fraction of its start."""
SCENES = ("pointmass-gains", "pointmass-curl")


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2**20


def _wait(cond, timeout: float, what: str) -> None:
    t0 = time.perf_counter()
    while not cond():
        if time.perf_counter() - t0 > timeout:
            raise TimeoutError(f"timed out waiting for {what}")
        time.sleep(0.02)


def _record_once(app) -> None:
    done = []
    app.runner.call(lambda _: (app.recorder.start(), done.append(1)))
    _wait(lambda: done and app.recorder.recording is not None, 30, "a recording")
    n = app.session.step_count
    _wait(lambda: app.session.step_count >= n + 30, 30, "steps recorded")
    done.clear()
    app.runner.call(lambda _: (app.recorder.stop("stopped"), done.append(1)))
    _wait(lambda: done, 90, "the recording closed")


def _switch_once(app, i: int) -> None:
    before = app.session
    _wait(lambda: not app.scenes.loading.locked(), 60, "no scene loading")
    app.switch_scene(SCENES[(i + 1) % 2])
    _wait(lambda: app.session is not before, 90, "the switch")


def _connect_once(app) -> None:
    from rwm_lab.studies.raw_client import RawClient

    client = RawClient(app.server.get_port())
    _wait(lambda: len(client.times) > 20, 30, "the page's messages")
    client.close()
    _wait(lambda: len(app.server.get_clients()) == 0, 30, "the client gone")


def measure(kind: str, cycles: int) -> dict:
    """RSS (MB) after the warm-up and after `cycles` more of `kind`, in a fresh panel."""
    from rwm_lab.panel import serve

    with tempfile.TemporaryDirectory() as d:
        app = serve(
            scene=SCENES[0], port=0, block=False, environment_map=False, recordings_dir=Path(d)
        )
        try:
            once = {
                "recordings": lambda i: _record_once(app),
                "switches": lambda i: _switch_once(app, i),
                "connects": lambda i: _connect_once(app),
            }[kind]
            for i in range(WARMUP):
                once(i)
            gc.collect()
            start = rss_mb()
            t0 = time.perf_counter()
            for i in range(cycles):
                once(WARMUP + i)
            gc.collect()
            end = rss_mb()
        finally:
            app.stop()
    growth = (end - start) / start
    return {
        "kind": kind,
        "cycles": cycles,
        "rss_start_mb": round(start, 1),
        "rss_end_mb": round(end, 1),
        "growth": round(growth, 4),
        "per_cycle_mb": round((end - start) / cycles, 3),
        "flat": growth <= TOLERANCE,
        "seconds": round(time.perf_counter() - t0, 1),
    }


def report(r: dict) -> str:
    verdict = "flat" if r["flat"] else f"GROWS beyond {TOLERANCE:.0%}"
    return (
        f"{r['kind']}: RSS {r['rss_start_mb']:.1f} -> {r['rss_end_mb']:.1f} MB after "
        f"{r['cycles']} cycles ({r['growth']:+.1%}, {r['per_cycle_mb']:+.2f} MB per cycle): "
        f"{verdict} ({r['seconds']:.0f} s)"
    )
