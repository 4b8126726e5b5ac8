"""Push with the mouse: drag a body part in the 3D view and a spring pulls the grabbed point
towards the pointer for as long as the drag lasts.

Every geom of a moving body answers viser's per-node drag (start / update / end). The drag's
grabbed point and the pointer, both in the page's world coordinates, are taken back to the
simulation's (the view's follow offset removed) and sent as the `push` command
(`rwm_lab.sim.commands`), which the loop applies between steps (`Session.start_push`: the
force is computed by `rwm_lab.envs.push`). One push at a time: while one tab pushes, a drag
in another is refused with a message; a push while the loop is paused is refused too (it could
not move anything). A line from the grabbed point to the pointer shows the pull while it lasts;
each finished push is said in the messages (body, duration, peak force).
"""

from __future__ import annotations

import numpy as np

from rwm_lab.panel.geometry import BodyNodes, GeomSpec
from rwm_lab.panel.page import Page
from rwm_lab.sim.session import Session, StepRecord

LINE_COLOUR = (230, 60, 60)


class MousePush:
    """The drag callbacks on the body's geoms and the one push in progress."""

    def __init__(self, page: Page):
        self.page = page
        self.owner: int | None = None
        """The client id of the tab whose drag is the push in progress, or None."""
        self.body: int | None = None
        self.nodes: BodyNodes | None = None
        self._line = None
        self.pushes = 0
        """Pushes sent since the page started (refused ones not counted)."""

    def install(self, session: Session, nodes: BodyNodes, specs: list[GeomSpec]) -> None:
        """Make every geom of a moving body draggable (a new session's nodes)."""
        self.nodes = nodes
        self.owner = self.body = None
        self._remove_line()
        for spec in specs:
            handle = nodes.geoms.get(spec.geom_id)
            if spec.body_id == 0 or handle is None or not hasattr(handle, "on_drag"):
                continue
            handle.on_drag(self._callback(spec.body_id))

    def _callback(self, body: int):
        async def on_drag(event) -> None:  # async: viser runs the phases in order
            self.drag(body, event.client_id, event.phase, event.start_position, event.end_position)

        return on_drag

    def drag(self, body: int, client: int, phase: str, grabbed, pointer) -> None:
        """One drag event (page world coordinates) -> a `push` command, or a refusal."""
        runner = self.page.runner
        if phase == "start":
            if self.owner is not None and self.owner != client:
                self.page.note("refused: another tab is pushing the body; one push at a time", True)
                return
            if not runner.playing:
                self.page.note("refused: the loop is paused; press Play to push the body", True)
                return
            if self.owner is not None:  # the same tab: a new segment of its drag
                self.page.submit("push", phase="end")
            offset = self._offset()
            if self.page.submit(
                "push",
                phase="start",
                body=int(body),
                point=(np.asarray(grabbed, np.float64) - offset).tolist(),
                target=(np.asarray(pointer, np.float64) - offset).tolist(),
            ):
                self.owner, self.body = client, body
                self.pushes += 1
                self._show_line(grabbed, pointer)
            return
        if self.owner != client:
            return  # the refused tab's drag goes on without a push
        if phase == "update":
            target = (np.asarray(pointer, np.float64) - self._offset()).tolist()
            self.page.submit("push", phase="update", target=target)
            self._show_line(grabbed, pointer)
        else:
            self.page.submit("push", phase="end")
            self.owner = self.body = None
            self._remove_line()

    def add(self, r: StepRecord) -> None:
        """A record of the loop: a finished push is said in the messages."""
        if r.push is not None:
            self.page.note(f"pushed {r.push.text()}")

    def _offset(self) -> np.ndarray:
        """The view's follow offset: page world = simulation world + offset."""
        if self.nodes is None:
            return np.zeros(3)
        return np.asarray(self.nodes.root.position, np.float64)

    def _show_line(self, grabbed, pointer) -> None:
        pts = np.asarray([[grabbed, pointer]], np.float32)
        if not np.all(np.isfinite(pts)):
            return
        if self._line is None:
            self._line = self.page.server.scene.add_line_segments(
                "/push_line", pts, LINE_COLOUR, thickness=3.0, thickness_units="screen"
            )
        else:
            self._line.points = pts

    def _remove_line(self) -> None:
        line, self._line = self._line, None
        if line is not None:
            line.remove()
