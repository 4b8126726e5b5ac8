"""What a person reads in rerun's viewer, checked from the recording and its final blueprint:
view names with units, the trajectory as a path, readable density tensors (named axes, log
scale, no empty tab), the reach curve whole, distinct colours, the twin in its views."""

from __future__ import annotations

import re

import numpy as np
import pytest
from rerun.chunk import RrdReader

from rwm_lab.config.scene import load_scene
from rwm_lab.sim.run import run, run_lockstep
from rwm_lab.sim.session import Session
from rwm_lab.sinks.record import POINTMASS_DT, TRAIL_POINTS, RerunRecorder, trail_seconds

PM = ["agent.fit_steps=400", "run.density_every=50", "perturbation.offset_steps=60"]
WALKER = ["perturbation.offset_steps=40", "run.density_every=40"]


def _cell(rb, column: str):
    if column not in rb.schema.names:
        return None
    v = rb.column(column).to_pylist()[-1]
    while isinstance(v, list) and len(v) == 1:
        v = v[0]
    return v


def read_views(path) -> dict[str, dict]:
    """display name -> {kind, origin, contents, bounds, time_axis} of every view in the file's
    last blueprint (the one `close` writes, which the viewer shows)."""
    reader = RrdReader(path)
    views: dict[str, dict] = {}
    for c in reader.stream(store=reader.blueprints()[-1]).to_chunks():
        parts = str(c.entity_path).strip("/").split("/")
        if parts[0] != "view":
            continue
        v = views.setdefault(parts[1], {})
        rb = c.to_record_batch()
        if len(parts) == 2:
            v["kind"] = _cell(rb, "ViewBlueprint:class_identifier")
            v["name"] = _cell(rb, "ViewBlueprint:display_name")
        elif parts[2] == "ViewContents":
            q = rb.column("ViewContents:query").to_pylist()[-1]
            v["contents"] = [str(x).split()[-1] for x in (q if isinstance(q, list) else [q])]
        elif parts[2] == "VisualBounds2D":
            v["bounds"] = _cell(rb, "VisualBounds2D:range")
        elif parts[2] == "TimeAxis":
            v["time_axis"] = _time_range(rb.column("TimeAxis:view_range"))
    return {v["name"]: v for v in views.values()}


def _time_range(column) -> dict[str, tuple[str, int]]:
    """A blueprint TimeRange as {"start": (kind, time), "end": (kind, time)}."""
    ranges = column.flatten()  # the one row's list -> its struct
    out = {}
    for side in ("start", "end"):
        u = ranges.field(side)
        code = u.type_codes[-1].as_py()
        k = list(u.type.type_codes).index(code)
        value = u.field(k)[u.offsets[-1].as_py()].as_py() if u.field(k).type.id else None
        out[side] = (u.type.field(k).name, value)
    return out


def static_value(path, entity: str, column: str):
    for c in RrdReader(str(path)).stream().filter(content=entity).to_chunks():
        if c.is_static and column in c.to_record_batch().schema.names:
            return _cell(c.to_record_batch(), column)
    return None


def temporal_column(path, entity: str, column: str) -> list:
    out = []
    for c in RrdReader(str(path)).stream().filter(content=entity).to_chunks():
        rb = c.to_record_batch()
        if not c.is_static and column in rb.schema.names:
            out += rb.column(column).to_pylist()
    return out


def entities(path) -> set[str]:
    return {str(c.entity_path) for c in RrdReader(str(path)).stream().to_chunks()}


def _record(scene, steps: int, path, twin: bool):
    main = Session(scene, seed=0)
    rec = RerunRecorder(path, main.scene, main.env.actuator_names, twin=twin)
    if twin:
        run_lockstep(
            main, Session(scene, controller="none", seed=0), steps, [rec], [rec.record_twin]
        )
    else:
        run(main, steps, [rec])
    rec.close()
    return path


@pytest.fixture(scope="module")
def pm(tmp_path_factory):
    scene = load_scene("pointmass-aftereffect", PM)
    return _record(scene, 420, tmp_path_factory.mktemp("pm") / "pm.rrd", twin=True), scene


@pytest.fixture(scope="module")
def pm_alone(tmp_path_factory):
    scene = load_scene("pointmass-aftereffect", PM)
    return _record(scene, 200, tmp_path_factory.mktemp("pm1") / "pm1.rrd", twin=False)


@pytest.fixture(scope="module")
def pm_theory(tmp_path_factory):
    from rwm_lab.sinks.theorem1_gauge import TheorySink

    scene = load_scene("pointmass-aftereffect", [*PM, "run.theory=true"])
    main = Session(scene, seed=0)
    path = tmp_path_factory.mktemp("th") / "th.rrd"
    rec = RerunRecorder(path, main.scene, main.env.actuator_names)
    run(main, 80, [TheorySink(main), rec])
    rec.close()
    return path, scene


@pytest.fixture(scope="module")
def walker(tmp_path_factory):
    scene = load_scene("walker-step", WALKER)
    return _record(scene, 100, tmp_path_factory.mktemp("w") / "w.rrd", twin=True), scene


UNITS = ("m", "m/s", "deg", "unitless", "0/1", "latent units", "action units", "1 = fell")
"""What a view's parenthesis may name: a unit, or what the number counts."""


def names_a_unit(name: str) -> bool:
    for group in re.findall(r"\(([^()]*)\)", name):
        parts = {p.strip() for p in re.split(r"[,;]", group)}
        if parts & set(UNITS) or group.startswith(("sum of", "1 = fell")):
            return True
    return False


@pytest.mark.parametrize("which", ["pm", "walker", "pm_theory"])
def test_every_view_names_its_units(which, request):
    path, _ = request.getfixturevalue(which)
    views = read_views(path)
    for name, v in views.items():
        if v["kind"] == "Tensor":
            assert "log(1+steps)" in name, name
        else:
            assert names_a_unit(name), f"no unit in view {name!r}"
    assert not names_a_unit("episodes") and not names_a_unit("task (x)")
    if which == "walker":
        assert {"forward speed (m/s)", "torso height (m)"} <= set(views)


def test_the_trajectory_is_a_path_over_the_last_trial(pm):
    path, scene = pm
    strips = temporal_column(path, "/task/path", "LineStrips2D:strips")
    positions = temporal_column(path, "/task/position", "Points2D:positions")
    assert len(strips) == len(positions) == 420
    last = np.asarray(strips[-1][0])
    assert last.shape[0] > 2  # a line, not dots
    np.testing.assert_allclose(last[-1], positions[-1][0], atol=1e-6)  # it ends at the puck
    # one trial (1.6 s, steps 259..419): every 8th step's point and the newest
    assert last.shape[0] == len(range(264, 419, 8)) + 1 <= TRAIL_POINTS
    np.testing.assert_allclose(last[0], positions[264][0], atol=1e-6)
    assert trail_seconds(scene) == pytest.approx(scene.env.trial_steps * POINTMASS_DT)
    (traj,) = [v for v in read_views(path).values() if v["kind"] == "2D"]
    assert "/task/path" in traj["contents"] and "/twin/task/path" in traj["contents"]
    assert "(m)" in traj["name"] and "1.6 s" in traj["name"]
    x0, x1, y0, y1 = scene.run.density_extent  # the workspace, y up (the frame is flipped)
    b = traj["bounds"]
    np.testing.assert_allclose([*b["x_range"], *b["y_range"]], [x0, x1, -y1, -y0], atol=1e-6)
    assert static_value(path, "/task", "Transform3D:scale") == pytest.approx([1, -1, 1])


def test_the_pointmass_clock_matches_its_trail():
    from rwm_lab.envs.pointmass import PointMassReach

    assert PointMassReach().control_dt == pytest.approx(POINTMASS_DT)


def test_a_walker_path_is_its_torso_in_x_and_height(walker):
    path, _ = walker
    strips = temporal_column(path, "/task/path", "LineStrips2D:strips")
    heights = temporal_column(path, "/task/head_height", "Scalars:scalars")
    speeds = temporal_column(path, "/task/forward_speed", "Scalars:scalars")
    last = np.asarray(strips[-1][0])
    # 2 s of 50 ms steps (59..99): every 2nd step's point and the newest, x relative to now
    assert last.shape[0] == len(range(60, 99, 2)) + 1
    assert last[-1, 0] == 0.0 and last[-1, 1] == pytest.approx(heights[-1][0])
    v = np.asarray(speeds)[:, 0]
    assert last[0, 0] == pytest.approx(-v[61:100].sum() * 0.05, abs=1e-4)  # x integrated
    assert last[0, 1] == pytest.approx(heights[60][0])
    (view,) = [v for v in read_views(path).values() if v["kind"] == "2D"]
    assert {"/task/path", "/twin/task/path", "/task/body"} <= set(view["contents"])
    assert "torso path" in view["name"]


def test_density_views_one_log_tensor_each_with_named_axes_and_none_empty(pm, pm_alone):
    path, scene = pm
    views = read_views(path)
    dens = {v["contents"][0]: v for v in views.values() if v["kind"] == "Tensor"}
    have = {e for e in entities(path) if e.startswith("/density/") and e != "/density/axes"}
    assert (
        set(dens)
        == have
        == {
            "/density/unperturbed",
            "/density/perturbed-rwm",
            "/density/perturbed-none",  # the twin's perturbed steps
        }
    )
    (x0, x1, y0, y1), (xl, yl) = scene.run.density_extent, scene.run.density_labels
    bins, m = scene.run.density_bins, 12  # 48 bins, 12 empty ones around (under the labels)
    dx, dy = (x1 - x0) * m / bins, (y1 - y0) * m / bins
    for e in have:
        (t,) = temporal_column(path, e, "Tensor:data")[-1:]
        t = t[0] if isinstance(t, list) else t
        assert t["names"] == [
            f"{yl}: {y1 + dy:.3g} to {y0 - dy:.3g}",  # e.g. "y position (m): 0.21 to -0.21"
            f"{xl}: {x0 - dx:.3g} to {x1 + dx:.3g}",
        ]
        assert t["shape"] == [bins + 2 * m, bins + 2 * m]
        counts = np.expm1(np.asarray(t["buffer"], np.float64)).reshape(t["shape"])
        np.testing.assert_allclose(counts, np.round(counts), atol=1e-3)  # log(1 + counts)
        assert counts.max() > 1 and counts[:m].sum() == counts[:, :m].sum() == 0
    # the axes' note names them as the tensors do (the scene's run.density_labels, not obs[i])
    (text,) = temporal_column(path, "/density/axes", "TextDocument:text")[-1:]
    text = text[0] if isinstance(text, list) else text
    assert text.startswith(f"x: {xl}, {x0:.3g} to {x1:.3g}; y: {yl}, "), text
    alone = {v["contents"][0] for v in read_views(pm_alone).values() if v["kind"] == "Tensor"}
    assert alone == {"/density/unperturbed", "/density/perturbed-rwm"}  # no empty tab


def test_the_reach_view_covers_every_reach(pm):
    path, _ = pm
    steps = temporal_column(path, "/reach/directional_error_deg", "step")
    assert len(steps) >= 2
    (reach,) = [v for n, v in read_views(path).items() if n.startswith("reach directional")]
    assert reach["name"] == "reach directional error (deg), grey: No-Adaptation twin"
    assert {"/reach/directional_error_deg", "/twin/reach/directional_error_deg"} <= set(
        reach["contents"]
    )
    ax = reach["time_axis"]  # from step 0 to the time cursor: every reach so far
    assert ax["start"][0] == "Absolute" and ax["start"][1] <= min(steps)
    assert ax["end"] == ("CursorRelative", 0)
    for name, v in read_views(path).items():  # every time series: the whole history so far
        if v["kind"] == "TimeSeries":
            assert v["time_axis"] == {"start": ("Absolute", 0), "end": ("CursorRelative", 0)}, name


def _colours(path, view) -> list[int]:
    out = []
    for e in view["contents"]:
        if "*" in e:
            matched = sorted(x for x in entities(path) if x.startswith(e.rstrip("*/")))
        else:
            matched = [e]
        for m in matched:
            for col in ("SeriesLines:colors", "SeriesPoints:colors"):
                c = static_value(path, m, col)
                if c is not None:
                    out.append(c)
    return out


def test_theory_views_have_distinct_colours(pm_theory):
    path, _ = pm_theory
    theory = [v for n, v in read_views(path).items() if n.startswith("Theorem 1")]
    assert len(theory) == 2
    for v in theory:
        colours = _colours(path, v)
        assert len(colours) == len(v["contents"]) == len(set(colours)), v["name"]


@pytest.mark.parametrize("which", ["pm", "walker"])
def test_series_in_a_view_have_distinct_colours_and_the_twin_is_beside_them(which, request):
    path, _ = request.getfixturevalue(which)
    views = read_views(path)
    series = {n: v for n, v in views.items() if v["kind"] == "TimeSeries"}
    twin_views = 0
    for name, v in series.items():
        colours = _colours(path, v)
        assert colours, f"{name}: no series colours"
        assert len(colours) == len(set(colours)), f"{name}: colours repeat"
        twin_views += any(c.startswith("/twin/") for c in v["contents"])
    # latent error, reward, |a_c|, episode return, and reach (pm) or speed, height (walker)
    assert twin_views >= (5 if which == "pm" else 6)
    for q in ("metrics/latent_error", "metrics/reward", "episode/return"):
        (v,) = [v for v in series.values() if f"/{q}" in v["contents"]]
        assert f"/twin/{q}" in v["contents"]
    present = entities(path)
    for v in views.values():
        for e in v["contents"]:
            if e.startswith("/twin/") and "*" not in e and "episode" not in e:
                assert e in present, f"{e} is in a view but not in the recording"
