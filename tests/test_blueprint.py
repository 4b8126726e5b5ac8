"""The recordings' blueprint, read back from a recording: what each view holds."""

import numpy as np
import pytest
from rerun.chunk import RrdReader

from rwm_lab.config.scene import load_scene
from rwm_lab.sim.run import run
from rwm_lab.sim.session import Session
from rwm_lab.sinks.record import RerunRecorder


def _cell(rb, column: str):
    if column not in rb.schema.names:
        return None
    v = rb.column(column).to_pylist()[-1]
    while isinstance(v, list) and len(v) == 1:
        v = v[0]
    return v


def read_views(path) -> dict[str, dict]:
    """display name -> {kind, origin, contents, bounds} of every view in the file's last
    blueprint (the one written at `close`, which the viewer shows)."""
    reader = RrdReader(path)
    chunks = reader.stream(store=reader.blueprints()[-1]).to_chunks()
    views: dict[str, dict] = {}
    for c in chunks:
        parts = str(c.entity_path).strip("/").split("/")
        if parts[0] != "view":
            continue
        v = views.setdefault(parts[1], {})
        rb = c.to_record_batch()
        if len(parts) == 2:
            v["kind"] = _cell(rb, "ViewBlueprint:class_identifier")
            v["name"] = _cell(rb, "ViewBlueprint:display_name")
            v["origin"] = _cell(rb, "ViewBlueprint:space_origin")
        elif parts[2] == "ViewContents":
            q = rb.column("ViewContents:query").to_pylist()[-1]
            v["contents"] = [str(x) for x in (q if isinstance(q, list) else [q])]
        elif parts[2] == "VisualBounds2D":
            v["bounds"] = _cell(rb, "VisualBounds2D:range")
    return {v["name"]: v for v in views.values()}


def tensor_entities(path) -> set[str]:
    reader = RrdReader(path)
    out = set()
    for c in reader.stream().to_chunks():
        if any("Tensor:data" in n for n in c.to_record_batch().schema.names):
            out.add(str(c.entity_path))
    return out


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    scene = load_scene(
        "pointmass-aftereffect",
        ["agent.fit_steps=400", "run.density_every=50", "perturbation.offset_steps=60"],
    )
    session = Session(scene, seed=0)
    path = tmp_path_factory.mktemp("bp") / "bp.rrd"
    rec = RerunRecorder(path, session.scene, session.env.actuator_names)
    run(session, 160, [rec])
    rec.close()
    return path, scene


def test_every_density_view_holds_one_tensor(recording):
    path, _ = recording
    views = read_views(path)
    tensors = tensor_entities(path)
    assert {"/density/unperturbed", "/density/perturbed-rwm"} <= tensors
    density_views = [v for v in views.values() if v["kind"] == "Tensor"]
    assert len(density_views) >= 2
    for v in density_views:
        (query,) = v["contents"]
        shown = {t for t in tensors if query.endswith(t)}
        assert len(shown) <= 1, (v["name"], shown)  # "Can only show one tensor at a time"
        assert v["origin"] == query.split()[-1]
    names = {v["origin"] for v in density_views}
    assert {"/density/unperturbed", "/density/perturbed-rwm"} <= names


def test_latent_error_has_its_own_plot_and_the_trajectory_is_framed(recording):
    path, scene = recording
    views = read_views(path)
    series = {n: v for n, v in views.items() if v["kind"] == "TimeSeries"}
    latent = [v for v in series.values() if any("latent_error" in q for q in v["contents"])]
    assert len(latent) == 1
    assert not any("reward" in q for q in latent[0]["contents"])  # not on the reward's axis
    reward = [v for v in series.values() if any("metrics/reward" in q for q in v["contents"])]
    assert reward and reward[0] is not latent[0]
    (traj,) = [v for v in views.values() if v["kind"] == "2D"]
    x0, x1, y0, y1 = scene.run.density_extent
    b = traj["bounds"]
    # the task's frame is flipped (y up in rerun's y-down 2-D view)
    np.testing.assert_allclose([*b["x_range"], *b["y_range"]], [x0, x1, -y1, -y0], atol=1e-6)
    assert any("/task/" in q for q in traj["contents"])


def test_the_rotation_is_not_on_the_gains_axis(recording):
    path, _ = recording
    series = {n: v for n, v in read_views(path).items() if v["kind"] == "TimeSeries"}
    rotation = [v for v in series.values() if any("rotation_deg" in q for q in v["contents"])]
    gains = [v for v in series.values() if any("perturbation/gain" in q for q in v["contents"])]
    assert len(rotation) == 1 and len(gains) == 1 and rotation[0] is not gains[0]
