"""The 2-D path a recording draws in `task/path`: the last seconds of the trajectory."""

from __future__ import annotations

import math

import numpy as np

from rwm_lab.sim.session import StepRecord

TRAIL_POINTS = 24
"""Most points in one `task/path` strip (a longer window is thinned, the newest point kept):
~200 bytes a step, so that a full disk still leaves room for the last buffer and the footer."""


class Trail:
    """The last `seconds` of a body's 2-D trajectory, restarted at each episode.

    `relative`: x is the integral of the forward speed over the trail, shown relative to now
    (a dm_control body walks tens of metres an episode; the walker's observation holds no x);
    otherwise (x, y) as given. Each `add` returns the strip to log: every `stride`-th step's
    point (the same steps from one strip to the next, so the drawn path does not shimmer) and
    the newest, at most TRAIL_POINTS points (a recording's size grows with them every step)."""

    def __init__(self, seconds: float, relative: bool):
        self.seconds, self.relative = seconds, relative
        self.steps: list[int] = []
        self.t: list[float] = []
        self.xy: list[tuple[float, float]] = []
        self.episode = -1
        self.x = 0.0
        self.stride = 0

    def add(self, r: StepRecord, x: float | None, y: float) -> np.ndarray:
        if r.episode != self.episode:
            self.steps, self.t, self.xy, self.episode, self.x = [], [], [], r.episode, 0.0
        else:
            dt = r.sim_time - self.t[-1]
            if not self.stride and dt > 0:  # from the agent step's length, once
                self.stride = max(1, math.ceil(self.seconds / dt / (TRAIL_POINTS - 2)))
            if self.relative:
                self.x += float(r.task["forward_speed"]) * dt
        self.steps.append(r.step)
        self.t.append(r.sim_time)
        self.xy.append((self.x if x is None else float(x), float(y)))
        while self.t[0] < r.sim_time - self.seconds - 1e-9:
            del self.steps[0], self.t[0], self.xy[0]
        keep = np.asarray(self.steps) % max(self.stride, 1) == 0
        keep[-1] = True
        pts = np.asarray(self.xy, dtype=np.float32)[keep][-TRAIL_POINTS:]
        if self.relative:
            pts[:, 0] -= self.x
        return pts
