"""The panel's recordings are written by a child process (rerun keeps memory after a stream
closes, the child gives it back): the file holds every step handed to it, reads back like one
of `rwm-lab record`, and a failed write is said instead of lost."""

from __future__ import annotations

import numpy as np
import pytest

from rwm_lab.config.scene import load_scene
from rwm_lab.panel.recording_process import RecordingProcess
from rwm_lab.sim.run import run
from rwm_lab.sim.session import Session
from rwm_lab.sinks.readback import load_recording
from rwm_lab.studies.panel_memory import measure

SMALL = ["controller.hidden=[64,64]", "agent.fit_steps=1000"]


def test_the_child_writes_every_step_it_is_given(tmp_path):
    session = Session(load_scene("pointmass-aftereffect", SMALL), seed=2)
    run(session, 10, [])
    path = tmp_path / "panel.rrd"
    writer = RecordingProcess(path, session, "rwm")
    run(session, 50, [writer])
    writer.close()
    writer.close()  # twice is harmless
    rec = load_recording(path)
    np.testing.assert_array_equal(rec.steps, np.arange(10, 60))
    assert rec.condition == "rwm" and rec.seed == 2
    assert writer.steps_written == 50


def test_a_writer_that_cannot_write_says_why(tmp_path):
    session = Session(load_scene("pointmass-aftereffect", SMALL))
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    writer = RecordingProcess(blocked / "x.rrd", session, "rwm")
    with pytest.raises(OSError) as err:
        for _ in range(200):
            writer(session.step())
        writer.close()
    assert "x.rrd" in str(err.value) or "file" in str(err.value), err.value


@pytest.mark.slow
def test_the_memory_benchmark_reports_each_kind():
    r = measure("recordings", 3)
    assert r["kind"] == "recordings" and r["cycles"] == 3
    assert r["rss_end_mb"] > 100 and abs(r["growth"]) < 0.5
