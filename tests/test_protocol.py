"""The dm_control step protocol: per-cycle normalised table, and the reuse of saved traces."""

import json

from rwm_lab.config.scene import load_scene
from rwm_lab.studies.protocol import run_step_protocol

SHORT = ["perturbation.offset_steps=60", "perturbation.on_steps=60", "perturbation.off_steps=60"]


def test_protocol_table_and_trace_reuse(tmp_path, capsys):
    scene = load_scene("walker-step", SHORT)
    assert run_step_protocol(scene, ["rwm"], [0], 300, tmp_path) == 0
    table = json.loads((tmp_path / "walker-step-protocol.json").read_text())["conditions"]
    assert set(table) == {"none", "rwm"}
    assert len(table["none"]["cycles"]) == 2  # ON 60-119 and 180-239, each followed by OFF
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
    assert "walker-step-seed0-rwm.npz was made with other scene settings" in out
    now = {p.name: p.stat().st_mtime_ns for p in tmp_path.glob("*.npz")}
    assert now["walker-step-seed0-none.npz"] == saved["walker-step-seed0-none.npz"]  # still valid
    assert now["walker-step-seed0-rwm.npz"] != saved["walker-step-seed0-rwm.npz"]  # rerun
