"""Benchmark of replay in the panel (not a test): `python -m rwm_lab.studies.replay_bench`.

Per scene, a recording (`DIR/<scene>.rrd`, written with `rwm-lab record SCENE --steps N` when
it is not there) is opened in the real LabApp's Replay folder on 127.0.0.1 and played at 1x from
its first step, with 1 and then 3 raw websocket clients connected (`raw_client.RawClient`: a
client speaking viser's protocol without a browser, so what is measured is the server): frames
drawn per second with something new, frames delivered per second to each client, the replay's
pace in x real time (recorded simulated seconds per wall second) and the Python-side cost of a
frame.
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import viser

from rwm_lab.config.scene import available_scenes, load_scene
from rwm_lab.panel.app import LabApp
from rwm_lab.studies.raw_client import RawClient

STEPS = {"humanoid-walk-mppi": 200}
"""Agent steps recorded per scene where not the default (the planner is ~14x slower than real
time: 200 steps, 5 s of walking, take minutes to record)."""
DEFAULT_STEPS = {"pointmass": 700, "dmc": 300}
"""Per env kind: 7 s of point mass, 15 s of walker or 7.5 s of humanoid at 1x."""


def recording_of(scene: str, folder: Path, steps: int | None = None) -> Path:
    """`folder/<scene>.rrd`, recorded headless first when it is not there."""
    path = folder / f"{scene}.rrd"
    if not path.is_file():
        n = steps or STEPS.get(scene, DEFAULT_STEPS[load_scene(scene).env.kind])
        cmd = [sys.executable, "-m", "rwm_lab.cli", "record", scene, "--steps", str(n)]
        subprocess.run([*cmd, "--out", str(path), "--no-progress"], check=True)
    return path


def _measure(app: LabApp, clients: list[RawClient], seconds: float) -> dict:
    replay = app.replay
    app.runner.call(lambda r: (replay._move(lambda c: c.seek_row(0)), replay._set_playing(True)))
    time.sleep(0.5)
    app._frame_costs.clear()
    news0, t0, p0 = app.frames_with_news, time.perf_counter(), replay.cursor.position
    time.sleep(seconds)
    t1, p1 = time.perf_counter(), replay.cursor.position
    costs = app.frame_cost_ms
    return {
        "fps_with_news": (app.frames_with_news - news0) / (t1 - t0),
        "fps_delivered": [c.rate(t0, t1) for c in clients],
        "pace": (p1 - p0) * replay.cursor.control_dt / (t1 - t0),
        "frame_ms_median": statistics.median(costs) if costs else float("nan"),
        "ended": not replay.cursor.playing,
    }


def bench_replay(path: Path, seconds: float) -> dict:
    from rwm_lab.sinks.readback import load_recording

    rec = load_recording(path)
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    server.scene.configure_environment_map(hdri=None)
    app = LabApp(server, rec.scene, recordings_dir=Path(tempfile.mkdtemp()), playing=False)
    clients: list[RawClient] = []
    try:
        if not app.replay.open(path):
            raise ValueError(app.replay.md.content)
        app.start()
        while not app.replay.active:
            time.sleep(0.05)
        clients.append(RawClient(server.get_port()))
        time.sleep(1.0)
        one = _measure(app, clients, seconds)
        clients += [RawClient(server.get_port()) for _ in range(2)]
        time.sleep(1.0)
        three = _measure(app, clients, seconds)
    finally:
        for c in clients:
            c.close()
        app.stop()
    return {"scene": rec.scene.name, "rows": len(rec), "one": one, "three": three}


def _report(r: dict) -> str:
    def part(m: dict) -> str:
        per = ", ".join(f"{x:.1f}" for x in m["fps_delivered"])
        end = " (reached the end)" if m["ended"] else ""
        return (
            f"{m['fps_with_news']:.1f} fps drawn, per client {per}; pace {m['pace']:.2f}x real "
            f"time; frame {m['frame_ms_median']:.1f} ms{end}"
        )

    return (
        f"{r['scene']} ({r['rows']} steps): 1 client: {part(r['one'])}\n"
        f"{'':{len(r['scene'])}}  3 clients: {part(r['three'])}"
    )


def run(opts) -> int:
    """`rwm-lab replay-bench`: each scene's recording replayed at 1x, 1 and 3 clients."""
    folder = opts.recordings or Path(tempfile.mkdtemp())
    folder.mkdir(parents=True, exist_ok=True)
    names = opts.scenes.split(",") if opts.scenes else list(available_scenes())
    for name in [s.strip() for s in names if s.strip()]:
        scene = load_scene(name)
        if scene.agent.checkpoint and not scene.checkpoint_path().is_file():
            print(f"{name}: skipped (checkpoint {scene.agent.checkpoint} missing)", flush=True)
            continue
        print(_report(bench_replay(recording_of(name, folder), opts.seconds)), flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    """`python -m rwm_lab.studies.replay_bench` = `rwm-lab replay-bench`."""
    from rwm_lab.studies.options import alias

    return alias("replay-bench", argv)


if __name__ == "__main__":
    raise SystemExit(main())
