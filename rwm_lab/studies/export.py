"""`rwm-lab export FILE.rrd --out DIR`: a folder that plays a recorded run in a browser with no
Python and no network (for a class without the lab installed: copy the folder, serve it with
any static file server, open `index.html`).

What the folder holds:
  index.html         the caption (scene, controller, perturbation), the reward and latent-error
                     curves (inline SVG, with a cursor at the step being drawn) and the viewer
  viewer/index.html  viser's prebuilt web client (one file, shipped in the viser wheel)
  viewer/run.viser   the bodies' poses per frame, written by viser's scene serializer; the
                     client plays it with `?playbackPath=run.viser` at the simulated pace

The bodies are posed from the recording's physics state (`Recording.state`), drawn with the
panel's geometry (`panel/geometry.py`), so the page shows what the panel showed.
"""

from __future__ import annotations

import contextlib
import html
import io
import json
import math
import shutil
import string
import uuid
from pathlib import Path

import numpy as np

EXPORT_MARK = "rwm-lab-export.json"
"""A file in every exported folder: --overwrite replaces only a folder that has it."""
FPS = 30.0
"""Frames per simulated second at most (fewer when an agent step is longer)."""
MAX_FRAMES = 18_000
"""Frames in one page at most (10 minutes at 30 fps); longer runs are drawn less often."""
CURVES = (
    ("metrics/reward", "reward", "#1f77b4"),
    ("metrics/latent_error", "latent prediction error", "#d62728"),
)
"""The curves under the viewer: entity path, label, colour."""


def check_out(out: Path, overwrite: bool) -> None:
    """OSError (one line) unless `out` may be written: a new folder, or with `overwrite` a
    folder an earlier export wrote (never any other folder: replacing it would delete it)."""
    import errno

    if out.exists() or out.is_symlink():
        if not overwrite:
            raise FileExistsError(
                errno.EEXIST, "exists; pass --overwrite to replace it, or another --out", str(out)
            )
        if not out.is_dir() or not (out / EXPORT_MARK).is_file():
            raise FileExistsError(
                errno.EEXIST,
                "is not a folder written by `rwm-lab export`; accepted with --overwrite: an "
                "earlier export",
                str(out),
            )
    parent = out.absolute().parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        probe = parent / f".rwm-lab-probe-{uuid.uuid4().hex[:8]}"
        probe.mkdir()
        probe.rmdir()
    except OSError as exc:
        raise type(exc)(exc.errno, f"cannot write here ({exc.strerror})", str(parent)) from None


def export_page(rec, out: Path, overwrite: bool = False) -> dict:
    """Write the page of recording `rec` to folder `out` (built beside it, then moved in
    place: a failure leaves `out` as it was). Returns what the page shows (frames, curves)."""
    check_out(out, overwrite)
    out = out.absolute()
    tmp = out.parent / f".{out.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        frames = frame_rows(rec)
        viser_bytes, camera = scene_file(rec, frames)
        viewer = tmp / "viewer"
        viewer.mkdir()
        shutil.copyfile(client_html(), viewer / "index.html")
        (viewer / "run.viser").write_bytes(viser_bytes)
        info = page_info(rec, frames, camera)
        (tmp / "index.html").write_text(page_html(info), encoding="utf-8")
        mark = {"recording": str(rec.path), **info["caption"]}
        (tmp / EXPORT_MARK).write_text(json.dumps(mark, indent=2) + "\n")
        if out.exists():
            old = out.parent / f".{out.name}.old-{uuid.uuid4().hex[:8]}"
            out.rename(old)
            tmp.rename(out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return info


def client_html() -> Path:
    """viser's prebuilt client: one HTML file with its scripts inlined."""
    import viser

    path = Path(viser.__file__).parent / "client" / "build" / "index.html"
    if not path.is_file():
        raise FileNotFoundError(
            2, "viser's prebuilt client is missing (reinstall viser)", str(path)
        )
    return path


# ---- which rows become frames ---------------------------------------------------------------


def step_seconds(rec) -> float:
    """Simulated seconds per agent step (the median over the recording; sim_time restarts at
    each episode)."""
    dt = np.diff(np.asarray(rec.sim_time, np.float64))
    dt = dt[dt > 0]
    return float(np.median(dt)) if len(dt) else 0.05


def frame_rows(rec) -> np.ndarray:
    """Rows of the recording drawn as frames: every agent step up to FPS frames a simulated
    second and MAX_FRAMES in all."""
    n = len(rec.steps)
    if n == 0:
        raise ValueError(f"{getattr(rec, 'path', 'the recording')}: no steps to export")
    stride = max(1, math.ceil(1.0 / (FPS * step_seconds(rec)) - 1e-9))
    stride = max(stride, math.ceil(n / MAX_FRAMES))
    return np.arange(0, n, stride)


# ---- the 3-D scene -----------------------------------------------------------------------------


def _pose(env, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(nbody, 3) positions and (nbody, 4) quaternions of the body at a recorded state."""
    env.set_state(np.asarray(state, np.float64))  # with mj_forward: xpos / xquat follow
    return np.array(env.data.xpos), np.array(env.data.xquat)


def scene_file(rec, rows: np.ndarray) -> tuple[bytes, dict]:
    """The `.viser` file: the body (and the twin's ghost) posed at each frame's state, frames
    spaced by their simulated time. Returns it and the starting camera."""
    import viser

    from rwm_lab.envs.registry import build_env
    from rwm_lab.panel.geometry import BodyNodes, follow_body, geom_specs
    from rwm_lab.panel.view import TWIN_OFFSET, TWIN_SHOWN_GAP
    from rwm_lab.sim.families import family_of

    env = build_env(rec.scene, rec.seed)
    model = env.model
    family = family_of(rec.scene)
    specs = geom_specs(model)
    with contextlib.redirect_stdout(io.StringIO()):  # viser prints its address banner
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        scene = server.scene
        scene.set_up_direction("+z")
        serializer = server.get_scene_serializer()
        nodes = BodyNodes(scene, model, "/mujoco", specs)
        for i, (x, y) in enumerate(getattr(env, "targets", ())):
            scene.add_cylinder(f"/mujoco/task/target{i}", radius=0.008, height=0.001,
                               color=(200, 200, 200), position=(float(x), float(y), 0.0005),
                               cast_shadow=False)  # fmt: skip
        ghost = None
        if rec.twin_state is not None:
            moving = [_grey(s) for s in specs if s.body_id != 0]
            ghost = BodyNodes(scene, model, "/mujoco_twin", moving)
        body = follow_body(model)
        dt = step_seconds(rec)
        steps = np.asarray(rec.steps)
        follow = None
        last = None
        for k, row in enumerate(rows):
            if k:
                t_prev, t_now = steps[rows[k - 1]], steps[row]
                serializer.insert_sleep(max(0.0, float(t_now - t_prev)) * dt)
            xpos, xquat = _pose(env, rec.state[row])
            offset = np.zeros(3)
            if not family.reaching:  # the view follows the walker as the panel's does
                target = xpos[body][:2]
                # An episode restart puts the body back at the start: the view jumps too.
                if follow is None or np.linalg.norm(target - follow) > 1.0:
                    follow = target.copy()
                else:
                    alpha = 1.0 - math.exp(-(steps[row] - steps[last]) * dt / 0.4)
                    follow = follow + alpha * (target - follow)
                offset[:2] = -follow
            nodes.pose(xpos, xquat)
            nodes.set_offset(offset)
            if ghost is not None and np.isfinite(rec.twin_state[row]).all():
                gpos, gquat = _pose(env, rec.twin_state[row])
                ghost.pose(gpos, gquat)
                shift = np.zeros(3)
                if not family.reaching:
                    gap = float(gpos[body][0] - xpos[body][0])
                    shown = float(np.clip(gap, -TWIN_SHOWN_GAP, TWIN_SHOWN_GAP))
                    shift = np.array([shown - gap, xpos[body][1] - gpos[body][1], 0.0])
                    shift += TWIN_OFFSET
                ghost.set_offset(offset + shift)
            last = row
        data = serializer.serialize()
    finally:
        with contextlib.redirect_stdout(io.StringIO()):
            server.stop()
    camera = {"position": family.camera.position, "look_at": family.camera.look_at}
    return data, camera


def _grey(spec):
    """The twin's ghost: the panel's translucent grey."""
    from dataclasses import replace

    from rwm_lab.panel.view import TWIN_OPACITY

    return replace(spec, rgba=np.array([0.55, 0.55, 0.55, TWIN_OPACITY], np.float32))


# ---- the page ----------------------------------------------------------------------------------


def caption(rec) -> dict:
    """What the page says about the run: scene, controller, perturbation, steps, events."""
    scene = rec.scene
    p = scene.perturbation
    if p.mode == "off":
        perturbation = "none"
    elif p.mode == "step":
        what = (
            f"fixed gains {', '.join(f'{g:g}' for g in p.gains)}"
            if p.gains
            else f"gains 1+p, p ~ U[{p.gain_low:g}, {p.gain_high:g}]"
        )
        on = f"{p.on_steps}" + (f"-{p.on_steps_max}" if p.on_steps_max > p.on_steps else "")
        perturbation = f"step: {what}, ON {on} steps, OFF {p.off_steps or 'as long'}"
    elif p.mode == "drift":
        perturbation = (
            f"drift: gains 1+p, p filtered noise (mean {p.drift_mean:g}, sd {p.drift_sigma:g}, "
            f"tau {p.drift_tau_steps:g} steps)"
        )
    elif p.mode == "rotation":
        perturbation = f"rotation of the action by {p.rotation_deg:g} degrees while ON"
    else:
        perturbation = f"curl field, strength {p.curl:g} N s/m while ON"
    steps = np.asarray(rec.steps)
    shown = [e for e in rec.events if e.kind != "episode-start"]
    return {
        "scene": scene.name,
        "description": scene.description,
        "controller": rec.condition,
        "perturbation": perturbation,
        "seed": int(rec.seed),
        "steps": f"{int(steps[0])}-{int(steps[-1])}",
        "events": [f"step {e.step}: {e.text or e.kind}" for e in shown[:40]],
        "twin": rec.twin_state is not None,
    }


def on_periods(rec) -> list[tuple[int, int]]:
    """(first, last) steps of each perturbation-ON stretch, from the recording's events."""
    steps = np.asarray(rec.steps)
    periods, start = [], None
    for e in sorted(rec.events, key=lambda e: e.step):
        if e.kind == "perturbation-on" and start is None:
            start = e.step
        elif e.kind == "perturbation-off" and start is not None:
            periods.append((start, e.step))
            start = None
    if start is not None:
        periods.append((start, int(steps[-1])))
    return periods


def page_info(rec, rows: np.ndarray, camera: dict) -> dict:
    steps = np.asarray(rec.steps)
    dt = step_seconds(rec)
    curves = []
    for path, label, colour in CURVES:
        y = rec.scalars.get(path)
        if y is None:
            continue
        y = np.asarray(y, np.float64)
        curves.append({"path": path, "label": label, "colour": colour, "y": y})
    return {
        "caption": caption(rec),
        "curves": curves,
        "steps": steps,
        "frame_steps": [int(s) for s in steps[rows]],
        "frame_times": [float((steps[r] - steps[rows[0]]) * dt) for r in rows],
        "step_seconds": dt,
        "on_periods": on_periods(rec),
        "camera": camera,
    }


SVG_W, SVG_H, PAD = 600, 150, 44


def curve_svg(curve: dict, steps: np.ndarray, on_periods: list[tuple[int, int]]) -> str:
    """One curve as inline SVG (x: agent step; the ON stretches shaded; a cursor line)."""
    y = curve["y"]
    x = np.asarray(steps, np.float64)
    ok = np.isfinite(y)
    x0, x1 = float(x[0]), float(max(x[-1], x[0] + 1))
    lo, hi = (float(np.min(y[ok])), float(np.max(y[ok]))) if ok.any() else (0.0, 1.0)
    if hi - lo < 1e-12:
        lo, hi = lo - 0.5, hi + 0.5
    w, h = SVG_W - PAD - 8, SVG_H - 28

    def sx(v):
        return PAD + (v - x0) / (x1 - x0) * w

    def sy(v):
        return 6 + (hi - v) / (hi - lo) * h

    # At most ~2 points per pixel: min and max of each pixel column keep the spikes.
    cols = np.clip(((x - x0) / (x1 - x0) * w).astype(int), 0, w)
    pts = []
    for c in np.unique(cols[ok]):
        sel = ok & (cols == c)
        xs = float(np.mean(x[sel]))
        pts += [(sx(xs), sy(float(np.max(y[sel])))), (sx(xs), sy(float(np.min(y[sel]))))]
    poly = " ".join(f"{a:.1f},{b:.1f}" for a, b in pts)
    shade = "".join(
        f'<rect x="{sx(a):.1f}" y="6" width="{max(1.0, sx(b) - sx(a)):.1f}" height="{h}" '
        f'fill="#f2c94c" opacity="0.25"/>'
        for a, b in on_periods
    )
    label = html.escape(curve["label"])
    return (
        f'<svg class="curve" data-path="{html.escape(curve["path"])}" viewBox="0 0 {SVG_W} '
        f'{SVG_H}" width="100%" role="img" aria-label="{label} against agent step">'
        f"{shade}"
        f'<rect x="{PAD}" y="6" width="{w}" height="{h}" fill="none" stroke="#999"/>'
        f'<polyline points="{poly}" fill="none" stroke="{curve["colour"]}" stroke-width="1.5"/>'
        f'<line class="cursor" x1="{PAD}" x2="{PAD}" y1="6" y2="{6 + h}" stroke="#333" '
        f'stroke-width="1.5"/>'
        f'<text x="2" y="14" font-size="11">{hi:.3g}</text>'
        f'<text x="2" y="{6 + h}" font-size="11">{lo:.3g}</text>'
        f'<text x="{PAD}" y="{SVG_H - 6}" font-size="12">step {int(x0)}</text>'
        f'<text x="{PAD + w}" y="{SVG_H - 6}" font-size="12" text-anchor="end">step '
        f"{int(x1)}</text>"
        f'<text x="{PAD + w / 2}" y="{SVG_H - 6}" font-size="13" text-anchor="middle" '
        f'fill="{curve["colour"]}">{label}</text></svg>'
    )


PAGE_STYLE = """
body { font-family: sans-serif; margin: 0.8em; color: #222; }
#viewer { width: 100%; height: 55vh; border: 1px solid #ccc; }
#curves { display: flex; flex-wrap: wrap; gap: 0.5em; }
#caption p { margin: 0.2em 0; }
#events { font-size: 0.85em; max-height: 6em; overflow: auto; margin: 0.2em 0; }
.curve { display: block; flex: 1 1 420px; max-width: 760px; }
"""

CURSOR_SCRIPT = """
(function () {
  const d = JSON.parse(document.getElementById("export-data").textContent);
  const stepText = document.getElementById("step");
  function playTime() {
    // The viewer's playback time, shown in its bar's number field (same origin).
    try {
      const doc = document.getElementById("viewer").contentDocument;
      const input = doc && doc.querySelector("input.mantine-NumberInput-input");
      return input ? parseFloat(input.value) : NaN;
    } catch (e) { return NaN; }
  }
  function stepAt(t) {
    let lo = 0, hi = d.frameTimes.length - 1;
    while (lo < hi) {
      const mid = (lo + hi + 1) >> 1;
      if (d.frameTimes[mid] <= t + 1e-6) lo = mid; else hi = mid - 1;
    }
    return d.frameSteps[lo];
  }
  function tick() {
    const t = playTime();
    if (Number.isFinite(t)) {
      const s = stepAt(t);
      stepText.textContent = "step " + s;
      stepText.dataset.step = s;
      const x = d.pad + (s - d.x0) / (d.x1 - d.x0) * d.width;
      for (const c of document.querySelectorAll("line.cursor")) {
        c.setAttribute("x1", x); c.setAttribute("x2", x);
      }
    }
  }
  setInterval(tick, 100);
})();
"""
"""The cursor: the viewer's playback time (its bar's number field, same origin) -> the step
drawn -> the cursor line in every curve and the step in the caption."""


PAGE_TEMPLATE = string.Template(
    """<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<title>$scene / $controller - rwm-lab</title>
<style>$style</style></head>
<body>
<div id="caption">
<h2 style="margin:0.2em 0">$scene</h2>
<p>$description</p>
<p><b>Controller:</b> <span id="controller">$controller</span> &middot;
<b>Perturbation:</b> <span id="perturbation">$perturbation</span> &middot;
<b>Seed:</b> $seed &middot; <b>Steps:</b> $steps</p>
<p>Drawn from the recorded physics state, at the simulated pace (the bar under the view: play,
pause, drag to a time, speed).$twin In the curves: shaded, the perturbation ON; the black
line, the step drawn now, <b id="step">step $first_step</b>.</p>
</div>
<iframe id="viewer" title="3D view of the run" src="viewer/index.html?$query"></iframe>
<div id="curves">
$svgs
</div>
<details><summary>Events</summary><ul id="events">$events</ul></details>
<script id="export-data" type="application/json">$data</script>
<script>$script</script>
</body></html>
"""
)
"""The exported page: the caption, the viewer, the curves and the cursor script."""


def page_html(info: dict) -> str:
    cap = info["caption"]
    steps = info["steps"]
    cam = info["camera"]
    query = (
        "playbackPath=run.viser"
        f"&initialCameraPosition={','.join(f'{v:g}' for v in cam['position'])}"
        f"&initialCameraLookAt={','.join(f'{v:g}' for v in cam['look_at'])}"
        "&initialCameraUp=0,0,1"
    )
    svgs = "\n".join(curve_svg(c, steps, info["on_periods"]) for c in info["curves"])
    events = "".join(f"<li>{html.escape(e)}</li>" for e in cap["events"])
    twin = " The grey ghost is the No-Adaptation twin." if cap["twin"] else ""
    data = {
        "frameTimes": info["frame_times"],
        "frameSteps": info["frame_steps"],
        "x0": int(steps[0]),
        "x1": int(max(steps[-1], steps[0] + 1)),
        "pad": PAD,
        "width": SVG_W - PAD - 8,
    }
    esc = html.escape
    return PAGE_TEMPLATE.substitute(
        scene=esc(cap["scene"]),
        controller=esc(cap["controller"]),
        style=PAGE_STYLE,
        description=esc(cap["description"]),
        perturbation=esc(cap["perturbation"]),
        seed=cap["seed"],
        steps=cap["steps"],
        twin=twin,
        first_step=data["frameSteps"][0],
        query=query,
        svgs=svgs,
        events=events,
        data=json.dumps(data),
        script=CURSOR_SCRIPT,
    )
