"""The 3D scene and the View folder: the bodies (blended between agent steps), the camera that
follows them, the reaching task's targets, path and predicted path, and the No-Adaptation
twin's grey ghost."""

from __future__ import annotations

import math
import time
from dataclasses import replace as dc_replace

import numpy as np

from rwm_lab.panel.geometry import BodyNodes, GeomSpec, PoseBlend, follow_body
from rwm_lab.panel.page import Columns, Page
from rwm_lab.panel.runner import LabRunner
from rwm_lab.sim.families import family_of
from rwm_lab.sim.session import Session, StepRecord

TWIN_OPACITY = 0.3
TWIN_OFFSET = np.array([0.0, 1.2, 0.0])
"""Where a dm_control body's ghost walks: beside the adapted one (behind it, seen from the
side camera), each followed on its own so that both stay in view however far apart they walk
(the View folder says how far); the point mass's ghost shares the workspace (its path is what
differs)."""
TWIN_SHOWN_GAP = 1.5
"""metres: a walker / humanoid twin further ahead or behind than this is drawn this far."""
LEGEND = (
    "Point mass: blue = actual path; orange = the positions F predicted one step ahead, their "
    "error to the actual path magnified by the scale above; grey = the No-Adaptation twin's "
    "path (when ticked)."
)
PUCK_Z = 0.012
"""The puck's centre height: the path runs through it."""


def polyline(xy: np.ndarray, z: float) -> np.ndarray:
    """(N, 2) points -> (N - 1, 2, 3) float32 segments at height z."""
    p = np.concatenate([xy, np.full((len(xy), 1), z)], axis=1).astype(np.float32)
    return np.stack([p[:-1], p[1:]], axis=1)


class SceneView:
    """The MuJoCo model drawn in viser, and the View folder's settings."""

    def __init__(self, page: Page, on_plot_size):
        self.page = page
        gui = page.gui
        page.server.scene.set_up_direction("+z")
        with gui.add_folder("View", expand_by_default=True):
            self.large_plots = gui.add_checkbox("Large plots (projector)", False)
            self.follow = gui.add_checkbox("Follow agent", True)
            self.pred_gain = gui.add_slider("Prediction error scale", 1.0, 1000.0, 1.0, 100.0)
            self.legend_md = gui.add_markdown(LEGEND)
            self.twin_view_md = gui.add_markdown("", visible=False)
            """Walker / humanoid with a twin: where the ghost is drawn and how far apart the
            two bodies really are."""
        self.large_plots.on_update(lambda _: on_plot_size(bool(self.large_plots.value)))
        self.nodes: BodyNodes | None = None
        self.ghost: BodyNodes | None = None
        self.ghost_trail = None
        self.twin_gap = 0.0
        self.task_nodes: dict = {}
        self._serial = 0

    # ---- a new session ---------------------------------------------------------------------
    def install(self, session: Session, specs: list[GeomSpec]) -> None:
        """Replace the 3D nodes (call inside `server.atomic()`); the poses start afresh."""
        model = session.env.model
        self._serial += 1
        nodes = BodyNodes(self.page.server.scene, model, f"/mujoco{self._serial}", specs)
        if self.nodes is not None:
            self.nodes.remove()
        self.nodes = nodes
        self._add_task_nodes(session)
        self.reaching = family_of(session.scene).reaching
        self.pred_gain.visible = self.legend_md.visible = self.reaching
        self.follow_body = follow_body(model)
        self.blend, self.ghost_blend = PoseBlend(), PoseBlend()
        self._blend_session: Session | None = None
        self._drawn: dict[str, tuple] = {}
        self._follow = None
        n = self.page.window
        self.path = Columns(n, ("x", "y"))
        self.predicted = Columns(n, ("x", "y"))
        self.twin_path = Columns(n, ("x", "y"))
        self.remove_ghost()
        self.twin_view_md.visible = False

    def place_camera(self, session: Session) -> None:
        """The family's starting camera, for the page's next visitors and those here now."""
        camera = family_of(session.scene).camera
        look, pos = np.array(camera.look_at), np.array(camera.position)
        server = self.page.server
        server.initial_camera.look_at = look
        server.initial_camera.position = pos
        for client in server.get_clients().values():
            with client.atomic():
                client.camera.position = pos
                client.camera.look_at = look

    def _add_task_nodes(self, session: Session) -> None:
        scene, root = self.page.server.scene, self.nodes.root_name
        self.task_nodes = {}
        env = session.env
        if not hasattr(env, "targets"):
            return
        for i, (x, y) in enumerate(env.targets):
            self.task_nodes[f"target{i}"] = scene.add_cylinder(
                f"{root}/task/target{i}",
                radius=0.008,
                height=0.001,
                color=(200, 200, 200),
                position=(float(x), float(y), 0.0005),
                cast_shadow=False,
            )
        zero = np.zeros((1, 2, 3), np.float32)
        self.task_nodes["trail"] = scene.add_line_segments(
            f"{root}/task/trail", zero, (40, 90, 220), thickness=3.0, thickness_units="screen"
        )
        self.task_nodes["predicted"] = scene.add_line_segments(
            f"{root}/task/predicted", zero, (240, 140, 20), thickness=2.0, thickness_units="screen"
        )
        self._target_shown = None

    # ---- the twin's ghost ----------------------------------------------------------------------
    def add_ghost(self, session: Session, specs: list[GeomSpec]) -> None:
        """The twin's body, translucent grey (moving bodies only), and its path (point mass)."""
        self.remove_ghost()
        ghost = [
            dc_replace(g, rgba=np.array([0.55, 0.55, 0.55, TWIN_OPACITY], np.float32))
            for g in specs
            if g.body_id != 0
        ]
        root = f"{self.nodes.root_name}_twin"
        self.ghost_blend = PoseBlend()
        self._drawn.pop("ghost", None)
        server = self.page.server
        with server.atomic():
            self.ghost = BodyNodes(server.scene, session.env.model, root, ghost)
            if "trail" in self.task_nodes:
                self.ghost_trail = server.scene.add_line_segments(
                    f"{root}/trail",
                    np.zeros((1, 2, 3), np.float32),
                    (150, 150, 150),
                    thickness=3.0,
                    thickness_units="screen",
                )

    def remove_ghost(self) -> None:
        ghost = self.ghost
        self.ghost = self.ghost_trail = None
        if ghost is not None:
            ghost.remove()  # its trail hangs under its root

    # ---- frames (loop thread) ------------------------------------------------------------------
    def add(self, r: StepRecord) -> None:
        if "position" in r.task:
            x, y = np.asarray(r.task["position"], np.float64)[:2]
            self.path.append(x=x, y=y)
            self.predicted.append(x=float(r.zhat[0]), y=float(r.zhat[1]))

    def add_twin(self, r: StepRecord) -> None:
        if "position" in r.task:
            x, y = np.asarray(r.task["position"], np.float64)[:2]
            self.twin_path.append(x=x, y=y)

    def push_poses(self, runner: LabRunner, records: list[StepRecord]) -> None:
        """The newest poses of the body (and the ghost), the view moved after them."""
        s = runner.session
        restart = any(r.done for r in records) or s is not self._blend_session
        self._blend_session = s
        self.blend.push(s.sim_time, s.env.data.xpos, s.env.data.xquat, restart)
        if self.ghost is not None and runner.twin is not None:
            twin = runner.twin.env.data
            self.ghost_blend.push(s.sim_time, twin.xpos, twin.xquat, restart)
        self._update_follow(runner, records)
        self._update_task_nodes(s)

    def draw_bodies(self, runner: LabRunner) -> None:
        """The bodies at the paced display time, blended between the last two agent steps:
        every frame of paced play moves them, not only frames that follow a step."""
        t = runner.display_time(time.perf_counter())
        pairs = ((self.blend, self.nodes, "main"), (self.ghost_blend, self.ghost, "ghost"))
        for blend, nodes, key in pairs:
            pose = blend.at(t) if nodes is not None else None
            if pose is None:
                continue
            xpos, xquat, w = pose
            drawn = (blend.pushes, w)
            if self._drawn.get(key) == drawn:
                continue  # the same pose as last frame: nothing to send
            self._drawn[key] = drawn
            nodes.pose(xpos, xquat)
            self.page.changed = True

    def _update_follow(self, runner: LabRunner, records: list[StepRecord]) -> None:
        s = runner.session
        target = np.array(s.env.data.xpos[self.follow_body][:2], np.float64)
        if self._follow is None or not self.follow.value:
            self._follow = target if self.follow.value else np.zeros(2)
        else:  # low-pass over simulated time, so the view glides at any speed
            dt = len(records) * s.env.control_dt
            alpha = 1.0 - math.exp(-dt / 0.4)
            self._follow = self._follow + alpha * (target - self._follow)
        offset = np.array([-self._follow[0], -self._follow[1], 0.0])
        self.nodes.set_offset(offset)
        twin = runner.twin
        if self.ghost is None or twin is None:
            return
        if self.reaching:  # one workspace: the paths are what differ
            self.ghost.set_offset(offset)
            return
        # Beside the body, at most TWIN_SHOWN_GAP ahead or behind it: both stay in view
        # however far apart they walk; the View folder gives the real distance.
        own = np.array(s.env.data.xpos[self.follow_body][:2], np.float64)
        other = np.array(twin.env.data.xpos[self.follow_body][:2], np.float64)
        gap = float(other[0] - own[0])
        shown = float(np.clip(gap, -TWIN_SHOWN_GAP, TWIN_SHOWN_GAP))
        shift = np.array([own[0] - other[0] + shown, own[1] - other[1], 0.0])
        self.ghost.set_offset(offset + shift + TWIN_OFFSET)
        self.twin_gap = gap
        """metres the twin is ahead of (> 0) or behind the adapted body."""
        if runner.frames % 10 == 0 or not self.twin_view_md.visible:
            self._say_twin_gap(gap, shown)

    def _say_twin_gap(self, gap: float, shown: float) -> None:
        where = "ahead of" if gap > 0 else "behind"
        drawn = (
            f"drawn {abs(shown):.1f} m {where} it to stay in view"
            if abs(gap) > TWIN_SHOWN_GAP
            else "drawn where it is"
        )
        self.page.show(
            self.twin_view_md,
            f"No-Adaptation twin (grey ghost, beside the body): {abs(gap):.1f} m {where} "
            f"the adapted body ({drawn}).",
        )
        self.twin_view_md.visible = True

    def _update_task_nodes(self, s: Session) -> None:
        if "trail" not in self.task_nodes:
            return
        pos, pred = self.path.table(), self.predicted.table()
        if len(pos) >= 2:
            k = float(self.pred_gain.value)
            shown_pred = pos + k * (pred - pos)  # one-step prediction error, magnified
            self.task_nodes["trail"].points = polyline(pos, PUCK_Z)
            self.task_nodes["predicted"].points = polyline(shown_pred, PUCK_Z + 0.0005)
        twin_pos = self.twin_path.table()
        if self.ghost_trail is not None and len(twin_pos) >= 2:
            self.ghost_trail.points = polyline(twin_pos, 0.0115)
        i = s.env.target_index if s.env.reaching_out else -1
        if i != self._target_shown:
            for j in range(len(s.env.targets)):
                self.task_nodes[f"target{j}"].color = (230, 60, 60) if j == i else (200, 200, 200)
            self._target_shown = i
