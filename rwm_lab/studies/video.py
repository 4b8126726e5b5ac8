"""`rwm-lab video FILE.rrd --out run.mp4`: a recording rendered offscreen into an H.264 video.

MuJoCo's own renderer draws each frame on the CPU (Mesa's EGL, else OSMesa: no display, no
GPU), from the physics state the recording kept per agent step, at 30 frames per second of
simulated time; an overlay names the step, the controller, whether RWM is on and the
actuator gains, and the No-Adaptation twin (when recorded) is drawn as a translucent grey
ghost. The encoder is the ffmpeg that ships inside the `imageio-ffmpeg` wheel.

The renderer is chosen before MuJoCo is first imported in the process (MuJoCo fixes its
OpenGL back end at import): `MUJOCO_GL` as set, else the first of egl, osmesa that starts in a
child process.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rwm_lab.config.options import UsageError

FPS = 30
"""Video frames per second of simulated time."""
BACKENDS = ("egl", "osmesa")
"""Tried in this order when MUJOCO_GL is unset."""
DEBIAN_PACKAGES = {"egl": "libegl1 libegl-mesa0 libgl1-mesa-dri", "osmesa": "libosmesa6"}
"""What each back end needs on Debian (scripts/setup.sh installs them)."""
GHOST_RGBA = (0.55, 0.55, 0.55, 0.3)
"""The twin's ghost: the panel's grey at its opacity (panel/view.py)."""
TWIN_OFFSET = np.array([0.0, 1.2, 0.0])
TWIN_SHOWN_GAP = 1.5
"""A walker / humanoid twin walks beside the body, at most this many metres ahead or behind
(as in the panel's view)."""
FOLLOW_GAIN = 0.3
"""Per frame, the camera moves this share of the way to the followed body (a jump of more
than half a simulated second snaps it there)."""
_OFF = ("disable", "disabled", "off", "false", "0", "")
_PROBE = (
    "import mujoco; m = mujoco.MjModel.from_xml_string('<mujoco/>'); "
    "r = mujoco.Renderer(m, 8, 8); r.render(); r.close()"
)


def _install_hint(backends=BACKENDS) -> str:
    pkgs = " ".join(DEBIAN_PACKAGES[b] for b in backends if b in DEBIAN_PACKAGES)
    return f"install Debian's Mesa packages: apt-get install {pkgs or DEBIAN_PACKAGES['egl']}"


def _starts(backend: str) -> bool:
    """True when MuJoCo's renderer starts on `backend` (tried in a child process: a back end
    that fails leaves PyOpenGL unusable in the process that tried it)."""
    env = {**os.environ, "MUJOCO_GL": backend, "PYOPENGL_PLATFORM": backend}
    try:
        done = subprocess.run(
            [sys.executable, "-c", _PROBE], env=env, capture_output=True, check=False, timeout=120
        )
    except (OSError, subprocess.TimeoutExpired):
        return False
    return done.returncode == 0


def choose_renderer() -> str:
    """The OpenGL back end frames are rendered on, set in `MUJOCO_GL` before MuJoCo is imported;
    UsageError (one line, naming the packages to install) when none starts."""
    asked = os.environ.get("MUJOCO_GL", "").strip().lower()
    if "mujoco" in sys.modules:  # the back end is fixed already: it must draw
        import mujoco

        try:
            with warnings.catch_warnings():  # glfw warns on stderr before it fails
                warnings.simplefilter("ignore")
                probe = mujoco.Renderer(mujoco.MjModel.from_xml_string("<mujoco/>"), 8, 8)
                probe.close()
        except Exception:  # noqa: BLE001 - any back end's failure to make a context
            raise UsageError(
                f"the video renderer cannot start: MuJoCo was imported with MUJOCO_GL="
                f"{asked or 'unset'}; run `rwm-lab video` in a fresh process, or set "
                f"MUJOCO_GL=egl (Debian's {DEBIAN_PACKAGES['egl']}) before it starts"
            ) from None
        return asked or "glfw"
    if asked not in _OFF and asked not in ("egl", "osmesa", "glx", "glfw"):
        raise UsageError(
            f"MUJOCO_GL={asked}: the video renderer cannot start on it; accepted: egl or "
            f"osmesa (or unset: the first that starts), which need Debian's "
            f"{DEBIAN_PACKAGES['egl']} or {DEBIAN_PACKAGES['osmesa']}"
        )
    candidates = BACKENDS if asked in _OFF else (asked,)
    for backend in candidates:
        if _starts(backend):
            os.environ["MUJOCO_GL"] = backend
            os.environ.setdefault("PYOPENGL_PLATFORM", backend)
            return backend
    tried = ", ".join(candidates)
    raise UsageError(
        f"the video renderer cannot start (tried MUJOCO_GL={tried}); {_install_hint(candidates)}"
    )


@dataclass(frozen=True)
class VideoSummary:
    frames: int
    """frames written"""
    seconds: float
    """simulated seconds the video covers"""
    render_fps: float
    """frames rendered, overlaid and encoded per second of wall time"""
    backend: str


def frame_rows(n_steps: int, control_dt: float) -> np.ndarray:
    """(frames,) the recording row each video frame shows: frame k at k / FPS simulated
    seconds, the last agent step at or before it (n_steps * control_dt * FPS frames)."""
    n = max(1, round(n_steps * control_dt * FPS))
    rows = np.floor(np.arange(n) / (FPS * control_dt) + 1e-9).astype(int)
    return np.minimum(rows, n_steps - 1)


def _put_state(env, state: np.ndarray) -> None:
    """The body where the recording had it (`set_state` computes the positions)."""
    env.set_state(state)


def _free_camera(look_at, position):
    """MuJoCo's free camera looking from `position` at `look_at`."""
    import mujoco

    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    d = np.asarray(position, float) - np.asarray(look_at, float)
    cam.distance = float(np.linalg.norm(d))
    cam.lookat[:] = look_at
    cam.azimuth = math.degrees(math.atan2(-d[1], -d[0]))
    cam.elevation = math.degrees(math.asin(-d[2] / cam.distance))
    return cam


class Overlay:
    """The text drawn into each frame: step, simulated time, controller, RWM on/off, the
    perturbation and the gains."""

    def __init__(self, rec, height: int):
        from PIL import ImageFont

        self.rec = rec
        self.font = ImageFont.load_default(size=max(10, height // 24))
        s = rec.scalars
        keys = [f"perturbation/gain/{a}" for a in rec.actuator_names]  # actuator order
        keys = [k for k in keys if k in s] or sorted(
            k for k in s if k.startswith("perturbation/gain")
        )
        self.gains = [s[k] for k in keys]
        self.on = s.get("perturbation/on")
        self.rotation = s.get("perturbation/rotation_deg")
        controller = rec.condition or "?"
        name = controller.split("[")[0].strip()
        self.rwm = (
            "on"
            if name.startswith("rwm")
            else "off (no adaptation)"
            if name == "none"
            else f"off ({name} adapts)"
        )
        self.controller = controller

    def lines(self, row: int, seconds: float) -> list[str]:
        rec = self.rec
        out = [f"step {int(rec.steps[row])}   t {seconds:6.2f} s   {rec.scene.name}"]
        out.append(f"controller {self.controller}   RWM {self.rwm}")
        pert = ""
        if self.on is not None and np.isfinite(self.on[row]):
            pert = "perturbation on" if self.on[row] > 0.5 else "perturbation off"
        g = np.array([v[row] for v in self.gains], float)
        rot = self.rotation[row] if self.rotation is not None else np.nan
        if np.isfinite(rot) and rot != 0:
            pert += f"   rotation {rot:.0f} deg"
        if len(g) and np.isfinite(g).all():
            if len(g) <= 6:
                pert += "   gains " + " ".join(f"{x:.2f}" for x in g)
            else:
                pert += f"   gains mean {g.mean():.2f} min {g.min():.2f} ({len(g)} actuators)"
        if pert:
            out.append(pert.strip())
        if rec.twin_state is not None:
            out.append("grey: No-Adaptation twin")
        return out

    def draw(self, frame: np.ndarray, row: int, seconds: float) -> np.ndarray:
        from PIL import Image, ImageDraw

        img = Image.fromarray(frame)
        draw = ImageDraw.Draw(img, "RGBA")
        text = "\n".join(self.lines(row, seconds))
        box = draw.multiline_textbbox((6, 4), text, font=self.font, spacing=2)
        draw.rectangle((0, 0, box[2] + 6, box[3] + 4), fill=(0, 0, 0, 140))
        draw.multiline_text((6, 4), text, font=self.font, fill=(255, 255, 255, 255), spacing=2)
        return np.asarray(img)


class SceneRenderer:
    """One recording's body (and twin) drawn with MuJoCo's renderer, frame by frame."""

    def __init__(self, rec, width: int, height: int):
        import mujoco

        from rwm_lab.envs.registry import build_env
        from rwm_lab.sim.families import family_of

        self.rec = rec
        self.env = env = build_env(rec.scene, rec.seed)
        model = env.model
        gl = model.vis.global_
        gl.offwidth, gl.offheight = max(gl.offwidth, width), max(gl.offheight, height)
        # On Mesa's CPU rasteriser, shadows and multisampling cost most of a frame; the
        # floor's reflection (which shows where a foot touches down) is kept.
        model.vis.quality.offsamples = 0
        self.renderer = mujoco.Renderer(model, height, width)
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        family = family_of(rec.scene)
        self.reaching = family.reaching
        self.camera = _free_camera(family.camera.look_at, family.camera.position)
        self.look_at = np.array(family.camera.look_at, float)
        self.follow = _follow_body(model)
        self.option = mujoco.MjvOption()
        self.twin_data = mujoco.MjData(model) if rec.twin_state is not None else None
        self._followed: np.ndarray | None = None
        self._row: int | None = None

    def render(self, row: int) -> np.ndarray:
        """(H, W, 3) uint8: the body after recording row `row`, the twin's ghost beside it."""
        import mujoco

        env, rec = self.env, self.rec
        twin = self.twin_data
        if twin is not None and not np.isfinite(rec.twin_state[row]).all():
            twin = None  # no twin on this row
        if twin is not None:  # the twin's pose through the env's own set_state, then copied
            _put_state(env, rec.twin_state[row])
            twin.qpos[:] = env.data.qpos
            mujoco.mj_kinematics(env.model, twin)
        _put_state(env, rec.state[row])
        body = np.array(env.data.xpos[self.follow][:2])
        if not self.reaching:  # follow the body along the ground, gliding as in the panel
            jump = self._row is None or abs(row - self._row) * self.env.control_dt > 0.5
            f = body if jump else self._followed + FOLLOW_GAIN * (body - self._followed)
            self._followed, self._row = f, row
            self.camera.lookat[:] = self.look_at + np.array([f[0], f[1], 0.0])
        self.renderer.update_scene(env.data, self.camera, self.option)
        if twin is not None:
            self._add_ghost(body)
        if self.reaching:
            self._add_task(row)
        return self.renderer.render()

    def _add_task(self, row: int) -> None:
        """The reaching task as the panel draws it: the targets (the current one red) and the
        puck's path over the last second."""
        scene = self.renderer.scene
        goal = self.rec.points.get("task/target")
        goal = goal[row] if goal is not None else np.full(2, np.nan)
        for x, y in self.env.targets:
            red = np.isfinite(goal).all() and np.hypot(goal[0] - x, goal[1] - y) < 1e-4
            rgba = (0.9, 0.24, 0.24, 1.0) if red else (0.78, 0.78, 0.78, 1.0)
            _extra_geom(scene, "cylinder", (0.008, 0.0005, 0.0), (x, y, 0.0005), rgba)
        path = self.rec.points.get("task/position")
        if path is None:
            return
        lo = max(0, row - round(1.0 / self.env.control_dt))
        for x, y in path[lo : row + 1 : 2]:
            if np.isfinite(x) and np.isfinite(y):
                _extra_geom(
                    scene, "sphere", (0.002, 0.0, 0.0), (x, y, 0.012), (0.16, 0.35, 0.86, 1.0)
                )

    def _add_ghost(self, body: np.ndarray) -> None:
        import mujoco

        scene, model, twin = self.renderer.scene, self.env.model, self.twin_data
        n0 = scene.ngeom
        mujoco.mjv_addGeoms(
            model, twin, self.option, mujoco.MjvPerturb(), mujoco.mjtCatBit.mjCAT_DYNAMIC, scene
        )
        shift = np.zeros(3)
        if not self.reaching:  # beside the body, at most TWIN_SHOWN_GAP ahead or behind
            other = np.array(twin.xpos[self.follow][:2])
            gap = float(np.clip(other[0] - body[0], -TWIN_SHOWN_GAP, TWIN_SHOWN_GAP))
            shift = np.array([body[0] - other[0] + gap, body[1] - other[1], 0.0]) + TWIN_OFFSET
        for i in range(n0, scene.ngeom):
            g = scene.geoms[i]
            g.rgba[:] = GHOST_RGBA
            g.pos[:] = g.pos + shift
            g.matid = -1


def _extra_geom(scene, kind: str, size, pos, rgba) -> None:
    """One decoration added to the renderer's scene (skipped when the scene is full)."""
    import mujoco

    if scene.ngeom >= scene.maxgeom:
        return
    gtype = {"sphere": mujoco.mjtGeom.mjGEOM_SPHERE, "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER}
    mujoco.mjv_initGeom(
        scene.geoms[scene.ngeom],
        gtype[kind],
        np.asarray(size, float),
        np.asarray(pos, float),
        np.eye(3).ravel(),
        np.asarray(rgba, np.float32),
    )
    scene.ngeom += 1


def _follow_body(model) -> int:
    """`torso` if there is one, else the first moving body (as the panel's camera)."""
    for b in range(1, model.nbody):
        if model.body(b).name == "torso":
            return b
    return 1 if model.nbody > 1 else 0


def write_video(rec, out: Path, width: int, height: int, progress: bool = True) -> VideoSummary:
    """Render `rec` into the H.264 file `out` (written beside it, then moved into place: a
    failed run leaves `out` as it was)."""
    import imageio_ffmpeg
    from tqdm import tqdm

    backend = os.environ.get("MUJOCO_GL", "")
    drawer = SceneRenderer(rec, width, height)
    overlay = Overlay(rec, height)
    dt = float(drawer.env.control_dt)
    rows = frame_rows(len(rec.steps), dt)
    tmp = out.with_name(f".{out.name}.part.mp4")
    # the file's own name says it is unfinished; a failed or interrupted run removes it
    writer = imageio_ffmpeg.write_frames(
        str(tmp),
        (width, height),
        fps=FPS,
        codec="libx264",
        pix_fmt_out="yuv420p",
        macro_block_size=1,
        ffmpeg_log_level="error",
        quality=7,
    )
    start = time.perf_counter()
    try:
        try:
            writer.send(None)
            bar = tqdm(rows, unit="frame", disable=not progress, desc="video")
            for k, row in enumerate(bar):
                frame = drawer.render(int(row))
                writer.send(np.ascontiguousarray(overlay.draw(frame, int(row), k / FPS)))
        finally:
            writer.close()  # ffmpeg finishes the file (or, after an error, is stopped)
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    wall = time.perf_counter() - start
    return VideoSummary(len(rows), len(rows) / FPS, len(rows) / wall, backend)


def video(opts) -> int:
    """The `video` subcommand: checks first (the file, --out, the renderer), then renders."""
    from rwm_lab.config.program import os_message
    from rwm_lab.sinks.files import check_destination

    if opts.width % 2 or opts.height % 2:
        raise UsageError(
            f"--width {opts.width} --height {opts.height}: accepted: even numbers "
            "(H.264's 4:2:0 colour)"
        )
    if opts.out.suffix.lower() != ".mp4":
        raise UsageError(f"--out {opts.out}: accepted: a .mp4 file")
    try:
        out = check_destination(opts.out, overwrite=opts.overwrite)
    except OSError as exc:
        raise UsageError(os_message(exc)) from None
    backend = choose_renderer()  # before anything imports MuJoCo
    from rwm_lab.sinks.readback import RecordingError, load_recording

    try:
        rec = load_recording(opts.recording)
    except (RecordingError, OSError) as exc:
        message = os_message(exc) if isinstance(exc, OSError) else str(exc)
        raise UsageError(message) from None
    from rwm_lab.config.process import configure_process

    configure_process()
    summary = write_video(rec, out, opts.width, opts.height, progress=not opts.no_progress)
    print(
        f"wrote {summary.frames} frames ({summary.seconds:.2f} s at {FPS} fps, "
        f"{opts.width}x{opts.height}) to {out}; rendered at {summary.render_fps:.1f} "
        f"frames/s on {backend}"
    )
    return 0
