"""What a recording logs once, when it opens: every series' name with its units and its colour,
the 2-D path view's frame and the references it is read against, and the scene's text."""

from __future__ import annotations

import rerun as rr

from rwm_lab.config.scene import Scene
from rwm_lab.sinks.blueprint import COLOURS, TWIN, TWIN_COLOUR, Layout, actuator_colours

THEORY_KEYS = ("bound", "error_norm", "L", "alpha", "P", "epsilon", "assumption_holds")
"""Theorem 1's series (`theory/<key>`), in the order they are styled."""


def log_static(
    rec: rr.RecordingStream,
    scene: Scene,
    lay: Layout,
    actuator_names: tuple[str, ...],
    prefixes: tuple[str, ...],
) -> None:
    """Series names (with units) and colours, the path views' frame and references, the
    scene's name and description; the twin's series (prefix `twin/`) grey beside the main's."""
    for p in prefixes:
        _log_series_styles(rec, lay, p)
    _log_perturbation_styles(rec, lay, actuator_names)
    if scene.run.theory:
        for key in THEORY_KEYS:
            rec.log(
                f"theory/{key}",
                rr.SeriesLines(names=key, colors=[COLOURS[f"theory/{key}"]]),
                static=True,
            )
    log_references(rec, scene, lay)
    rec.log(
        "scene",
        rr.TextDocument(f"scene {scene.name}: {scene.description}\nfile: {scene.path}"),
        static=True,
    )


def _log_series_styles(rec: rr.RecordingStream, lay: Layout, p: str) -> None:
    """One session's series (the main one's, or the twin's under `p` = "twin/")."""
    names = {
        "metrics/latent_error": "latent error",
        "metrics/reward": "reward",
        "controller/ac_norm": "|a_c|",
        "controller/resets": "divergence-guard events",
    }
    if not lay.planar:
        names["task/forward_speed"] = "forward speed (m/s)"
        names["task/head_height"] = f"{lay.body} height (m)"
    if lay.fell:
        names["episode/fell"] = "fell (0/1)"
    points = {"episode/return": "episode return"}
    if lay.planar:
        points["reach/directional_error_deg"] = "directional error (deg)"
    tag = TWIN if p else ""

    def colour(key):
        return TWIN_COLOUR if p else COLOURS[key]

    for key, name in names.items():
        rec.log(
            f"{p}{key}",
            rr.SeriesLines(names=name + tag, colors=[colour(key)], widths=1.0 if p else 2.5),
            static=True,
        )
    for key, name in points.items():
        rec.log(
            f"{p}{key}",
            rr.SeriesPoints(names=name + tag, colors=[colour(key)], marker_sizes=3 if p else 4),
            static=True,
        )
    # 2-D views draw y downwards: the task's frame is flipped so that y (or height) is up
    rec.log(f"{p}task", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
    rec.log(
        f"{p}task/path",
        rr.LineStrips2D.from_fields(
            colors=[colour("task/path")], radii=[0.0012 if lay.planar else 0.012]
        ),
        static=True,
    )
    if not lay.planar:
        rec.log(
            f"{p}task/body",
            rr.Points2D.from_fields(colors=[colour("task/path")], radii=[0.04]),
            static=True,
        )


def _log_perturbation_styles(
    rec: rr.RecordingStream, lay: Layout, actuator_names: tuple[str, ...]
) -> None:
    colours = actuator_colours(len(actuator_names))
    for name, rgb in zip(actuator_names, colours, strict=True):
        rec.log(
            f"perturbation/gain/{name}",
            rr.SeriesLines(names=f"gain {name}", colors=[rgb]),
            static=True,
        )
    rec.log(
        "perturbation/on",
        rr.SeriesLines(names="ON (0/1)", colors=[COLOURS["perturbation/on"]], widths=2),
        static=True,
    )
    if lay.planar:
        rec.log(
            "perturbation/rotation_deg",
            rr.SeriesLines(
                names="rotation (deg)", colors=[COLOURS["perturbation/rotation_deg"]], widths=2
            ),
            static=True,
        )


def log_references(rec: rr.RecordingStream, scene: Scene, lay: Layout) -> None:
    """What the 2-D path view is read against: the point mass's 8 targets and a 5 cm bar;
    a dm_control body's ground line and a 1 m bar."""
    if lay.planar:
        from rwm_lab.envs.pointmass import target_positions

        targets = target_positions(scene.env.target_radius)
        rec.log(
            "task/targets", rr.Points2D(targets, radii=0.005, colors=[[200, 200, 200]]), static=True
        )
        x0, _, y0, _ = scene.run.density_extent
        bx, by = x0 + 0.03, y0 + 0.04
        rec.log(
            "task/scale_bar",
            rr.LineStrips2D(
                [[[bx, by], [bx + 0.05, by]]],
                radii=0.0008,
                colors=[[60, 60, 60]],
                labels=["5 cm"],
                show_labels=True,
            ),
            static=True,
        )
        return
    x0, x1, _, _ = Layout(planar=False).path_extent
    rec.log(
        "task/ground",
        rr.LineStrips2D(
            [[[x0, 0.0], [x1, 0.0]]],
            radii=0.01,
            colors=[[120, 90, 60]],
            labels=["ground (height 0)"],
            show_labels=True,
        ),
        static=True,
    )
    rec.log(
        "task/scale_bar",
        rr.LineStrips2D(
            [[[x1 - 0.25, 0.0], [x1 - 0.25, 1.0]]],
            radii=0.008,
            colors=[[60, 60, 60]],
            labels=["1 m"],
            show_labels=True,
        ),
        static=True,
    )
