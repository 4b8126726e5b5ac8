"""What the lab relies on in rerun's file format and reader (`rwm_lab/sinks/rrd.py`), pinned on a
small recording written the way `sinks/record.py` writes one: a rerun upgrade that changes any of
it fails here, by name, before replay, export or video notice."""

import uuid

import numpy as np
import pytest
import rerun as rr

from rwm_lab.sinks.rrd import MAGIC, RrdReadError, read_rrd

STEPS = 50


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """Scalars with a step and a sim_time timeline, a state row per step as AnyValues, points, a
    static text; written in 5 chunks of 10 steps each, then closed (the footer)."""
    path = tmp_path_factory.mktemp("rrd") / "small.rrd"
    rec = rr.RecordingStream("rwm_lab", recording_id=str(uuid.uuid4()))
    rec.save(str(path))
    rec.log("replay/identity", rr.AnyValues(identity='{"format": "x"}'), static=True)
    for k in range(0, STEPS, 10):
        steps = np.arange(k, k + 10)
        idx = [
            rr.TimeColumn("step", sequence=steps),
            rr.TimeColumn("sim_time", duration=steps * 0.025),
        ]
        rec.send_columns(
            "metrics/reward", indexes=idx, columns=rr.Scalars.columns(scalars=steps * 1.0)
        )
        state = np.repeat(steps[:, None] * 1.0, 4, axis=1).ravel()
        rec.send_columns("replay/state", idx, rr.AnyValues.columns(state=state).partition([4] * 10))
        rec.send_columns("task/position", idx, rr.Points2D.columns(positions=np.ones((10, 2))))
        rec.flush(timeout_sec=10)
    rec.disconnect()
    return path


def _column(chunks, name):
    out = []
    for c in chunks:
        if not c.is_static:
            out.extend(c.to_record_batch().column(name).to_pylist())
    return out


def test_a_whole_file_reads_with_its_footer(small):
    assert small.read_bytes()[:4] == MAGIC
    got = read_rrd(small)
    assert got.footer
    assert {"replay/identity", "metrics/reward", "replay/state", "task/position"} <= set(
        got.entities
    )


def test_the_columns_readback_reads_are_named_as_it_expects(small):
    ents = read_rrd(small).entities
    assert all(c.is_static for c in ents["replay/identity"])
    rb = ents["replay/identity"][0].to_record_batch()
    assert "identity" in rb.schema.names  # AnyValues: the field's own name
    assert rb.column("identity")[0].as_py() in ('{"format": "x"}', ['{"format": "x"}'])
    rb = ents["metrics/reward"][0].to_record_batch()
    assert {"step", "sim_time", "Scalars:scalars"} <= set(rb.schema.names)
    assert _column(ents["metrics/reward"], "step") == list(range(STEPS))
    assert _column(ents["metrics/reward"], "Scalars:scalars") == [[float(k)] for k in range(STEPS)]
    sim_ns = rb.column("sim_time").cast("int64").to_pylist()  # a duration, in nanoseconds
    assert sim_ns[:3] == [0, 25_000_000, 50_000_000]
    rows = _column(ents["replay/state"], "state")
    assert np.asarray(rows, float).reshape(STEPS, 4)[7].tolist() == [7.0] * 4
    assert "Points2D:positions" in ents["task/position"][0].to_record_batch().schema.names


def test_a_file_without_its_footer_reads_what_was_written(small, tmp_path):
    data = small.read_bytes()
    cut = tmp_path / "killed.rrd"
    cut.write_bytes(data[:-10])  # the footer's last bytes gone
    got = read_rrd(cut)
    assert not got.footer
    assert _column(got.entities["metrics/reward"], "step") == list(range(STEPS))


def test_a_file_cut_inside_a_message_reads_up_to_its_last_whole_message(small, tmp_path):
    """rerun >= 0.42: the half message at the end is skipped (0.41 refused the whole file)."""
    data = small.read_bytes()
    cut = tmp_path / "half.rrd"
    cut.write_bytes(data[: len(data) // 2])
    got = read_rrd(cut)
    assert not got.footer
    steps = _column(got.entities.get("metrics/reward", []), "step")
    assert 0 < len(steps) < STEPS and steps == list(range(len(steps)))


def test_a_damaged_file_raises_one_line(small, tmp_path):
    data = small.read_bytes()
    bad = tmp_path / "damaged.rrd"
    mid = len(data) // 2
    bad.write_bytes(data[:mid] + bytes(2000) + data[mid + 2000 :])
    with pytest.raises(RrdReadError) as err:
        read_rrd(bad)
    assert str(err.value) and "\n" not in str(err.value)
