"""The dm_control step protocol: per-cycle normalised table, and the reuse of saved traces."""

import json
from unittest import mock

from rwm_lab.config.scene import load_scene
from rwm_lab.studies.protocol import run_step_protocol

SHORT = ["perturbation.offset_steps=60", "perturbation.on_steps=60", "perturbation.off_steps=60"]


def test_protocol_table_and_trace_reuse(tmp_path, capsys):
    scene = load_scene("walker-step", SHORT)
    assert run_step_protocol(scene, ["rwm"], [0], 300, tmp_path) == 0
    table = json.loads((tmp_path / "walker-step-protocol.json").read_text())["conditions"]
    assert set(table) == {"none", "rwm"}
    # ON 60-119 and 180-239, each followed by OFF; a cycle whose No Adaptation drop is below
    # the threshold fixed beforehand is listed and left out
    excluded = table["none"]["excluded_cycles"]
    assert len(table["none"]["cycles"]) + len(excluded) == 2
    assert all(x["none_drop"] < table["none"]["min_drop"] for x in excluded)
    assert all(r["none_drop"] >= table["none"]["min_drop"] for r in table["none"]["cycles"])
    assert set(table["rwm"]["per_seed_reward_median"]) <= {"0"}  # per-seed medians (JSON keys)
    # none defines the scale: 0 while ON (its own ON mean), so its median is 0 exactly
    assert abs(table["none"]["reward"][0]) < 1e-9
    saved = {p.name: p.stat().st_mtime_ns for p in tmp_path.glob("*.npz")}
    assert set(saved) == {"walker-step-seed0-none.npz", "walker-step-seed0-rwm.npz"}

    capsys.readouterr()
    assert run_step_protocol(scene, ["rwm"], [0], 300, tmp_path, reuse="yes") == 0
    assert {p.name: p.stat().st_mtime_ns for p in tmp_path.glob("*.npz")} == saved  # reused

    other = load_scene("walker-step", [*SHORT, "controller.lr=0.1"])
    assert run_step_protocol(other, ["rwm"], [0], 300, tmp_path, reuse="yes") == 0
    out = capsys.readouterr().out
    assert "walker-step-seed0-rwm.npz was made with other settings" in out
    now = {p.name: p.stat().st_mtime_ns for p in tmp_path.glob("*.npz")}
    assert now["walker-step-seed0-none.npz"] == saved["walker-step-seed0-none.npz"]  # still valid
    assert now["walker-step-seed0-rwm.npz"] != saved["walker-step-seed0-rwm.npz"]  # rerun
    interval = json.loads((tmp_path / "walker-step-protocol.json").read_text())["interval"]
    assert interval.startswith("seed bootstrap, two stages")  # what the medians' CIs are


def test_one_fingerprint_for_sweep_and_protocol_traces():
    """The fingerprint covers the checkpoint files and the code (the protocol's once did not);
    No Adaptation's ignores the controller settings, every other condition's does not."""
    from rwm_lab.studies import sweep, traces

    assert sweep.fingerprint is traces.fingerprint
    scene = load_scene("walker-step", SHORT)
    other = load_scene("walker-step", [*SHORT, "controller.lr=0.1"])
    assert traces.fingerprint(scene, "none", 0, 300) == traces.fingerprint(other, "none", 0, 300)
    assert traces.fingerprint(scene, "rwm", 0, 300) != traces.fingerprint(other, "rwm", 0, 300)
    assert traces.fingerprint(scene, "rwm", 0, 300) != traces.fingerprint(scene, "rwm", 1, 300)
    before = traces.fingerprint(scene, "rwm", 0, 300)
    with mock.patch.object(traces, "code_hash", lambda: "other code"):
        assert traces.fingerprint(scene, "rwm", 0, 300) != before
    with mock.patch.object(traces, "_file_hash", lambda path: "other checkpoint"):
        assert traces.fingerprint(scene, "rwm", 0, 300) != before
