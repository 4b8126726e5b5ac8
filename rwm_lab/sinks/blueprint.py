"""The recordings' layout in rerun's viewer: which view shows what, named with its units.

`blueprint(...)` is the file's default layout (sent when the file is opened, and again when it is
closed, with the density conditions that got data). `COLOURS` and `actuator_colours` are the
series' colours, one per quantity and per actuator; the No-Adaptation twin's series are grey
(`TWIN_COLOUR`) beside the main session's, in the same views.
"""

from __future__ import annotations

from dataclasses import dataclass

import rerun as rr
import rerun.blueprint as rrb

TWIN = " (No-Adaptation twin)"
"""Suffix of every twin series' name."""
TWIN_COLOUR = (128, 128, 128)
COLOURS: dict[str, tuple[int, int, int]] = {
    "metrics/latent_error": (214, 39, 40),
    "metrics/reward": (44, 160, 44),
    "controller/ac_norm": (148, 103, 189),
    "controller/resets": (140, 86, 75),
    "episode/return": (255, 127, 14),
    "episode/fell": (140, 86, 75),
    "reach/directional_error_deg": (31, 119, 180),
    "perturbation/rotation_deg": (227, 119, 194),
    "perturbation/on": (30, 30, 30),
    "task/forward_speed": (31, 119, 180),
    "task/head_height": (23, 160, 180),
    "task/path": (31, 119, 180),
    "task/target": (255, 127, 14),
    "theory/bound": (214, 39, 40),
    "theory/error_norm": (31, 119, 180),
    "theory/L": (44, 160, 44),
    "theory/alpha": (255, 127, 14),
    "theory/P": (148, 103, 189),
    "theory/epsilon": (188, 189, 34),
    "theory/assumption_holds": (30, 30, 30),
}
"""The main session's colour of each series (the twin's are TWIN_COLOUR)."""

_PALETTE = (
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (188, 189, 34), (23, 190, 207), (174, 199, 232),
    (255, 187, 120), (152, 223, 138), (255, 152, 150), (197, 176, 213), (196, 156, 148),
    (247, 182, 210), (219, 219, 141), (158, 218, 229), (0, 90, 50), (120, 0, 60),
    (0, 0, 128), (128, 64, 0),
)  # fmt: skip


def actuator_colours(n: int) -> list[tuple[int, int, int]]:
    """`n` distinct colours for per-actuator series (tab20 and two more; cycles past 22)."""
    return [_PALETTE[i % len(_PALETTE)] for i in range(n)]


@dataclass(frozen=True)
class Layout:
    """What a recording holds, as far as its layout depends on it."""

    planar: bool
    """Point mass (x-y workspace, reaches, rotation) rather than a dm_control body."""
    conditions: tuple[str, ...] = ("unperturbed",)
    """Density conditions, one tensor view each (only those that get data)."""
    extent: tuple[float, float, float, float] = (-1.0, 1.0, -1.0, 1.0)
    """Point mass: the workspace shown, x_min, x_max, y_min, y_max (m)."""
    twin: bool = False
    theory: bool = False
    fell: bool = False
    """Episodes can end in a fall (humanoid): a view of `episode/fell`."""
    body: str = "torso"
    """dm_control: the body whose height `task/head_height` is ("torso" or "head")."""
    trail_s: float = 2.0
    """Seconds of trajectory that `task/path` holds."""
    path_extent: tuple[float, float, float, float] = (-3.2, 0.6, -0.3, 1.8)
    """dm_control: the path view's x (relative to now) and height range (m)."""


def _whole_history() -> rrb.TimeAxis:
    """The time axis from the first step to the time cursor: every value so far, all reaches."""
    return rrb.TimeAxis(
        view_range=rr.TimeRange(
            start=rrb.TimeRangeBoundary.absolute(seq=0), end=rrb.TimeRangeBoundary.cursor_relative()
        )
    )


def _series(name: str, contents: list[str], legend: bool = True) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(
        origin="/",
        contents=contents,
        name=name,
        axis_x=_whole_history(),
        plot_legend=None if legend else rrb.PlotLegend(visible=False),
    )


def blueprint(layout: Layout) -> rrb.Blueprint:
    """Time series on the left, each quantity on its own plot with its units in the name (the
    latent error, ~1e-5 on the point mass, is not flattened by the reward's scale), the twin's
    series beside the main session's; on the right the trajectory as a path over the last
    `trail_s` seconds, one log-scaled density tensor per condition, and the reaches (point mass)
    or forward speed and height (dm_control). Time series show the whole history up to the
    time cursor."""
    right = [_path_view(layout), _density_tabs(layout), *_task_series(layout)]
    shares = [1.0, 1.4] + [1.0] * (len(right) - 2)  # the density image a little larger
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(*_left_series(layout)),
            rrb.Vertical(*right, row_shares=shares),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="step", state="collapsed"),
        collapse_panels=True,
    )


def _both(lay: Layout, path: str) -> list[str]:
    """`path` and, with a twin, the twin's."""
    return [path, f"/twin{path}"] if lay.twin else [path]


def _left_series(lay: Layout) -> list[rrb.TimeSeriesView]:
    """The time series: errors, reward, |a_c|, the perturbation, returns, Theorem 1."""
    left = [
        _series("latent error (mean squared, latent units)", _both(lay, "/metrics/latent_error")),
        _series("reward per agent step (task reward, unitless)", _both(lay, "/metrics/reward")),
        _series("controller |a_c| (action units)", _both(lay, "/controller/ac_norm")),
        _series(
            "perturbation: gains 1 + p (unitless) and ON (0/1)",
            ["/perturbation/gain/**", "/perturbation/on"],
        ),
    ]
    if lay.planar:
        left.append(_series("perturbation: rotation (deg)", ["/perturbation/rotation_deg"]))
    left.append(_series("episode return (sum of reward per step)", _both(lay, "/episode/return")))
    if lay.fell:
        left.append(
            _series("episode ended in a fall (1 = fell, 0 = stood)", _both(lay, "/episode/fell"))
        )
    if lay.theory:
        left += [
            _series(
                "Theorem 1: bound vs measured ||e|| (latent units)",
                ["/theory/bound", "/theory/error_norm"],
            ),
            _series(
                "Theorem 1: L, alpha, P, epsilon (unitless), alpha > L P (0/1)",
                [
                    "/theory/L",
                    "/theory/alpha",
                    "/theory/P",
                    "/theory/epsilon",
                    "/theory/assumption_holds",
                ],
            ),
        ]
    return left


def _path_view(lay: Layout) -> rrb.Spatial2DView:
    """The trajectory over the last `trail_s` seconds: the x-y workspace, or a body's path."""
    trail = f"{lay.trail_s:.2g} s"
    if lay.planar:
        x0, x1, y0, y1 = lay.extent
        return rrb.Spatial2DView(
            origin="/",
            contents=[
                "/task/path",
                "/task/position",
                "/task/target",
                "/task/targets",
                "/task/scale_bar",
                *(["/twin/task/path", "/twin/task/position"] if lay.twin else []),
            ],
            name=f"trajectory, last {trail}: x-y workspace (m), y up",
            # the path's frame is flipped (y up, `task` is logged with scale y = -1)
            visual_bounds=rrb.VisualBounds2D(x_range=[x0, x1], y_range=[-y1, -y0]),
        )
    x0, x1, h0, h1 = lay.path_extent
    return rrb.Spatial2DView(
        origin="/",
        contents=[
            "/task/path",
            "/task/body",
            "/task/ground",
            "/task/scale_bar",
            *(["/twin/task/path", "/twin/task/body"] if lay.twin else []),
        ],
        name=f"{lay.body} path, last {trail}: x relative to now, height (m)",
        visual_bounds=rrb.VisualBounds2D(x_range=[x0, x1], y_range=[-h1, -h0]),
    )


def _density_tabs(lay: Layout) -> rrb.Tabs:
    """One log-scaled density tensor per condition, as tabs."""
    return rrb.Tabs(
        *(
            rrb.TensorView(
                origin=f"/density/{cond}",
                contents=f"/density/{cond}",
                name=f"density {cond}: log(1+steps)",
                view_fit="FillKeepAspectRatio",
                # gamma 0.5: a path crossed once stays visible beside a bin dwelt in
                scalar_mapping=rrb.TensorScalarMapping(colormap="Viridis", gamma=0.5),
            )
            for cond in lay.conditions
        ),
        name="trajectory density",
    )


def _task_series(lay: Layout) -> list[rrb.TimeSeriesView]:
    """The reaches' directional error (point mass), or forward speed and height."""
    if lay.planar:
        # no legend: the baseline's reaches lie near 0, where a legend box would hide them
        twin = ", grey: No-Adaptation twin" if lay.twin else ""
        return [
            _series(
                f"reach directional error (deg){twin}",
                _both(lay, "/reach/directional_error_deg"),
                legend=False,
            )
        ]
    return [
        _series("forward speed (m/s)", _both(lay, "/task/forward_speed")),
        _series(f"{lay.body} height (m)", _both(lay, "/task/head_height")),
    ]
