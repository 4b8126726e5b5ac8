"""Benchmark of the live panel (not a test): `python -m rwm_lab.studies.panel_bench`.

Per scene, with the RWM controller on and the real LabApp serving on 127.0.0.1:
- frame update cost on the Python side (the whole `on_frame`: poses, plots, status, flush);
- frames per second sent (the loop's frame rate) and delivered (websocket messages each of 1
  and of 3 raw websocket clients receives per second; a client speaking viser's protocol
  without a browser, so what is measured is the server, not a browser's WebGL);
- the fastest simulation speed vs real time (speed slider at max, one client connected);
- latency from a GUI update message (the `RWM` checkbox, as a browser sends it) to the loop
  applying it and to the first step that runs with it.
`--demo` times the whole after-effect demo (the panel's `Run after-effect demo`: 112 reaches
on pointmass-aftereffect) at maximum speed with one client connected, with the paper's RWM
controller and with No Adaptation in the same run: wall seconds from the demo's session being
swapped in to its result, and where that time goes (session steps vs drawing frames).
`--max` compares Speed `max` with `rwm-lab bench` on the same scene: agent steps per second of
the panel's loop at max (one client connected, the page's frames drawn) against the loop alone
(`rwm_lab.studies.bench.steps_per_second`, what `rwm-lab bench` measures), rounds interleaved,
the best of each, and their ratio.
A TD-MPC2 scene whose checkpoint is missing runs with an untrained network of the same sizes
(the same cost per step); `walker-untrained` / `humanoid-untrained` stand in for domains no
runnable scene file covers (the humanoid one with TD-MPC2's sizes, heavier than the LQR's).
"""

from __future__ import annotations

import math
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import viser

from rwm_lab.config.scene import Scene, available_scenes, load_scene, scene_from_dict
from rwm_lab.panel.app import LabApp
from rwm_lab.studies.raw_client import RawClient

UNTRAINED = {"walker-untrained": ("walker", "walk"), "humanoid-untrained": ("humanoid", "stand")}


def _export_untrained(domain: str, task: str, path: Path) -> None:
    from rwm_lab.agents.tdmpc2 import TDMPC2, TDMPC2Config
    from rwm_lab.envs.dmc import DMCEnv

    env = DMCEnv(domain, task)
    TDMPC2(env.obs_dim, env.action_dim, TDMPC2Config()).export(path, env.obs_dim, env.action_dim)


def untrained_scene(name: str, directory: Path) -> Scene:
    """A dm_control scene whose agent is an untrained TD-MPC2 network of the shipped sizes."""
    domain, task = UNTRAINED[name]
    path = directory / f"{name}.safetensors"
    _export_untrained(domain, task, path)
    data = {
        "name": name,
        "description": f"{domain}-{task}, untrained network (benchmark)",
        "env": {"kind": "dmc", "domain": domain, "task": task},
        "agent": {"kind": "tdmpc2", "checkpoint": str(path)},
        "controller": {"name": "rwm"},
        "perturbation": {"mode": "step"},
    }
    return scene_from_dict(data, directory / f"{name}.toml")


def bench_scenes(names: list[str], directory: Path) -> list[tuple[str, Scene | None]]:
    """(label, scene) per name. A TD-MPC2 scene whose checkpoint is missing gets an untrained
    network of the same sizes (same cost per step); another missing checkpoint -> (label, None)."""
    out: list[tuple[str, Scene | None]] = []
    for name in names:
        if name in UNTRAINED and name not in available_scenes():
            out.append((name, untrained_scene(name, directory)))
            continue
        scene = load_scene(name)
        if not scene.agent.checkpoint or scene.checkpoint_path().is_file():
            out.append((name, scene))
        elif scene.agent.kind == "tdmpc2":
            path = directory / f"{name}.safetensors"
            _export_untrained(scene.env.domain, scene.env.task, path)
            out.append(
                (
                    f"{name} (checkpoint missing: untrained network of the same sizes)",
                    scene.replace("agent", checkpoint=str(path)),
                )
            )
        else:
            out.append((f"{name}: skipped, checkpoint {scene.agent.checkpoint} missing", None))
    return out


def default_scenes() -> list[str]:
    """Every scene file, plus walker/humanoid stand-ins for domains no runnable scene covers."""
    names = list(available_scenes())
    covered = set()
    for n in names:
        scene = load_scene(n)
        runnable = (
            scene.agent.kind == "tdmpc2"
            or not scene.agent.checkpoint
            or scene.checkpoint_path().is_file()
        )
        if scene.env.kind == "dmc" and runnable:
            covered.add(scene.env.domain)
    return names + [n for n, (d, _) in UNTRAINED.items() if d not in covered]


def _measure(app: LabApp, clients: list[RawClient], seconds: float) -> dict:
    app._frame_costs.clear()
    frames0, t0 = app.runner.frames, time.perf_counter()
    news0 = app.frames_with_news
    sim0 = app.session.sim_time
    time.sleep(seconds)
    t1 = time.perf_counter()
    costs = app.frame_cost_ms
    return {
        "frame_ms_median": statistics.median(costs),
        "frame_ms_p90": float(np.percentile(costs, 90)),
        "fps_sent": (app.runner.frames - frames0) / (t1 - t0),
        "fps_with_news": (app.frames_with_news - news0) / (t1 - t0),
        "fps_delivered": [c.rate(t0, t1) for c in clients],
        "sim_speed": (app.session.sim_time - sim0) / (t1 - t0),
    }


def _latency(app: LabApp, client: RawClient, repeats: int) -> tuple[list[float], list[float]]:
    """(ms to the loop applying it, ms to the first step with it) per RWM checkbox toggle."""
    applied, stepped = [], []
    first_step: dict[str, float] = {}

    def sink(record) -> None:
        first_step.setdefault(record.controller, time.perf_counter())

    app.runner.sinks.append(sink)
    try:
        for i in range(repeats):
            want = "none" if app.session.controller.name == "rwm" else "rwm"
            first_step.clear()
            t0 = time.perf_counter()
            client.send_gui_value(app.controller.rwm_cb._impl.uuid, want == "rwm")
            while app.session.controller.name != want:
                if time.perf_counter() - t0 > 5:
                    raise RuntimeError("the RWM toggle was not applied within 5 s")
                time.sleep(0.0005)
            applied.append((time.perf_counter() - t0) * 1e3)
            while want not in first_step:
                time.sleep(0.0005)
            stepped.append((first_step[want] - t0) * 1e3)
            time.sleep(0.1)
    finally:
        app.runner.sinks.remove(sink)
    return applied, stepped


def bench_scene(scene: Scene, seconds: float, repeats: int) -> dict:
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    server.scene.configure_environment_map(hdri=None)
    app = LabApp(server, scene, recordings_dir=Path(tempfile.mkdtemp()))
    clients: list[RawClient] = []
    try:
        app.controller.set_controller("rwm")
        app.start()
        clients.append(RawClient(server.get_port()))
        time.sleep(1.0)  # the first client's initial state goes out
        one = _measure(app, clients, seconds)
        clients += [RawClient(server.get_port()) for _ in range(2)]
        time.sleep(1.0)
        three = _measure(app, clients, seconds)
        applied, stepped = _latency(app, clients[0], repeats)
        app.controller.set_controller("rwm")
        app.runner.set_speed(math.inf)
        time.sleep(0.5)
        fast = _measure(app, clients[:1], seconds)
    finally:
        for c in clients:
            c.close()
        app.stop()
    return {
        "scene": scene.name,
        "one": one,
        "three": three,
        "max": fast,
        "applied_ms": applied,
        "stepped_ms": stepped,
        "control_dt": app.session.env.control_dt,
    }


def bench_demo(scene: Scene, controller: str, twin: bool = False) -> dict:
    """Wall time of the after-effect demo at max speed (one raw client connected)."""
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    server.scene.configure_environment_map(hdri=None)
    app = LabApp(server, scene, recordings_dir=Path(tempfile.mkdtemp()))
    client = None
    step_s: list[float] = []
    runner_step = app.runner._step_once

    def timed_step() -> None:
        s0 = time.perf_counter()
        runner_step()
        step_s.append(time.perf_counter() - s0)

    try:
        app.controller.twin_cb.value = twin
        app.start()
        client = RawClient(server.get_port())
        time.sleep(1.0)
        old = app.session
        app.run_aftereffect_demo(controller)
        while app.session is old:
            time.sleep(0.001)
        t0 = time.perf_counter()
        app._frame_costs.clear()
        frames0 = app.runner.frames
        app.runner._step_once = timed_step
        while not app.demo.md.content.startswith("demo done"):
            if time.perf_counter() - t0 > 600:
                raise RuntimeError("the demo did not finish within 600 s")
            time.sleep(0.005)
        wall = time.perf_counter() - t0
        frames = app.runner.frames - frames0
        while not app.result_md.content and time.perf_counter() - t0 < wall + 2.0:
            time.sleep(0.005)  # the result line is written just after "demo done"
        costs = app.frame_cost_ms
        result = app.result_md.content
        steps = app.session.step_count
    finally:
        if client is not None:
            client.close()
        app.stop()
    return {
        "controller": controller,
        "twin": twin,
        "wall_s": wall,
        "steps": steps,
        "step_s": sum(step_s),
        "step_ms_median": 1e3 * statistics.median(step_s),
        "frames": frames,
        "frame_ms_median": statistics.median(costs) if costs else 0.0,
        "frame_s_total": sum(costs) / 1e3,
        "result": result,
    }


def bench_max(scene: Scene, seconds: float, rounds: int = 2) -> dict:
    """Steps/s of the panel at Speed max vs the loop alone, both with the scene's controller."""
    from rwm_lab.sim.session import Session
    from rwm_lab.studies.bench import steps_per_second

    bench_session = Session(scene)
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    server.scene.configure_environment_map(hdri=None)
    app = LabApp(server, scene, recordings_dir=Path(tempfile.mkdtemp()))
    client = None
    panel, alone = [], []
    try:
        app.runner.set_speed(math.inf)
        app.start()
        client = RawClient(server.get_port())
        time.sleep(1.0)
        for _ in range(rounds):
            app.runner.play()
            time.sleep(0.5)
            s0, t0 = app.session.step_count, time.perf_counter()
            time.sleep(seconds)
            sps = (app.session.step_count - s0) / (time.perf_counter() - t0)
            panel.append(sps)
            app.runner.pause()
            time.sleep(0.3)
            alone.append(steps_per_second(bench_session, max(int(seconds * sps), 50)))
    finally:
        if client is not None:
            client.close()
        app.stop()
    return {
        "scene": scene.name,
        "controller": bench_session.controller.name,
        "panel": max(panel),
        "alone": max(alone),
        "control_dt": bench_session.env.control_dt,
    }


def _report_max(r: dict) -> str:
    dt = r["control_dt"]
    return (
        f"{r['scene']} ({r['controller']}): Speed max {r['panel']:.0f} agent steps/s "
        f"({r['panel'] * dt:.2f}x real time); the loop alone (rwm-lab bench) {r['alone']:.0f} "
        f"steps/s ({r['alone'] * dt:.2f}x); ratio {r['panel'] / r['alone']:.2f}"
    )


def loop_floor(scene: Scene, steps: int = 3000, repeats: int = 3) -> dict:
    """ms per agent step of the lab's loop alone (no panel, no sink) with the scene's controller
    and with No Adaptation, interleaved rounds, the best of each: what the demo's steps cost
    before anything is drawn."""
    from rwm_lab.sim.conditions import condition_session
    from rwm_lab.studies.bench import steps_per_second

    sessions = {c: condition_session(scene, c, scene.run.seed) for c in ("rwm", "none")}
    best = dict.fromkeys(sessions, 0.0)
    for _ in range(repeats):
        for c, session in sessions.items():
            best[c] = max(best[c], steps_per_second(session, steps))
    from rwm_lab.panel.demo import demo_steps

    return {
        "ms": {c: 1e3 / sps for c, sps in best.items()},
        "demo_steps": demo_steps(scene.perturbation),
    }


def _report_floor(r: dict) -> str:
    rwm, none, n = r["ms"]["rwm"], r["ms"]["none"], r["demo_steps"]
    return (
        f"  the loop alone (no panel): rwm {rwm:.3f} ms per step, none {none:.3f} ms; the "
        f"controller's share of the demo's {n} steps: {(rwm - none) * n / 1e3:.1f} s, the whole "
        f"loop {rwm * n / 1e3:.1f} s"
    )


def _report_demo(r: dict) -> str:
    twin = " + No-Adaptation twin" if r["twin"] else ""
    rest = r["wall_s"] - r["step_s"] - r["frame_s_total"]
    return (
        f"  demo, controller {r['controller']}{twin}: {r['wall_s']:.1f} s wall for "
        f"{r['steps']} steps; stepping {r['step_s']:.1f} s ({r['step_ms_median']:.3f} ms per "
        f"step, median), {r['frames']} frames drawn in {r['frame_s_total']:.1f} s "
        f"({r['frame_ms_median']:.1f} ms median), rest {rest:.1f} s\n    {r['result']}"
    )


def _report(r: dict) -> str:
    one, three, fast = r["one"], r["three"], r["max"]
    lat, st = r["applied_ms"], r["stepped_ms"]
    lines = [f"{r['scene']} (agent step {r['control_dt'] * 1e3:.0f} ms of sim time, RWM on)"]
    for label, m in (("1 client ", one), ("3 clients", three)):
        lines.append(
            f"  {label}: frame {m['frame_ms_median']:.2f} ms (p90 {m['frame_ms_p90']:.2f}), "
            f"{m['fps_sent']:.1f} fps drawn, {m['fps_with_news']:.1f} with something new, "
            f"delivered {_fmt(m['fps_delivered'])}, "
            f"sim {m['sim_speed']:.2f}x"
        )
    lines.append(
        f"  max speed: {fast['sim_speed']:.2f}x real time at {fast['fps_sent']:.1f} fps "
        f"(frame {fast['frame_ms_median']:.2f} ms)"
    )
    lines.append(
        f"  RWM toggle -> applied: median {statistics.median(lat):.1f} ms, max "
        f"{max(lat):.1f} ms; -> first step with it: median {statistics.median(st):.1f} "
        f"ms, max {max(st):.1f} ms ({len(lat)} toggles)"
    )
    return "\n".join(lines)


def _fmt(rates: list[float]) -> str:
    return "/".join(f"{x:.1f}" for x in rates) + " msg/s"


def main(argv: list[str] | None = None) -> int:
    """`python -m rwm_lab.studies.panel_bench` = `rwm-lab panel-bench`."""
    from rwm_lab.studies.options import alias

    return alias("panel-bench", argv)


def run(args) -> int:
    """`rwm-lab panel-bench` with its options (`studies.options.PanelBenchOptions`)."""
    if args.memory:
        from rwm_lab.studies.panel_memory import measure, report

        results = [measure(kind, args.cycles) for kind in ("recordings", "switches", "connects")]
        for r in results:
            print(report(r), flush=True)
        return 0 if all(r["flat"] for r in results) else 1
    if args.max:
        names = [n.strip() for n in args.scenes.split(",")] if args.scenes else default_scenes()
        for name in names:
            print(_report_max(bench_max(load_scene(name), args.seconds)), flush=True)
        return 0
    if args.demo:
        scene = load_scene(args.scenes or "pointmass-aftereffect")
        print(f"{scene.name}: after-effect demo at max speed, 1 client", flush=True)
        runs = [("rwm", False), ("none", False)] + ([("rwm", True)] if args.twin else [])
        for controller, twin in runs:
            print(_report_demo(bench_demo(scene, controller, twin)), flush=True)
        print(_report_floor(loop_floor(scene)), flush=True)
        return 0
    tmp = Path(tempfile.mkdtemp(prefix="rwm-panel-bench-"))
    names = [n.strip() for n in args.scenes.split(",")] if args.scenes else default_scenes()
    for label, scene in bench_scenes(names, tmp):
        if scene is None:
            print(label, flush=True)
            continue
        result = bench_scene(scene, args.seconds, args.repeats)
        result["scene"] = label
        print(_report(result), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
