"""The session: command queue, NaN guard, bad checkpoints, step records."""

import numpy as np
import pytest
import torch

from rwm_lab.agents.checkpoint import CheckpointError
from rwm_lab.config.scene import load_scene
from rwm_lab.envs import SimulationDiverged
from rwm_lab.sim.commands import CommandQueue
from rwm_lab.sim.run import run
from rwm_lab.sim.session import Session


@pytest.fixture
def session():
    return Session(load_scene("pointmass-aftereffect"), controller="none")


def test_commands_are_validated_at_once_and_applied_between_steps(session):
    queue = CommandQueue(lambda: session, print)
    with pytest.raises(ValueError, match="accepted: none, rwm, jacobian"):
        queue.submit("set_controller", name="fancy")
    with pytest.raises(ValueError, match=r"lr=-1.0; accepted: a number in"):
        queue.submit("set_lr", lr=-1.0)
    with pytest.raises(ValueError, match="unknown command"):
        queue.submit("explode")
    with pytest.raises(ValueError, match="2 gain factors"):
        session.apply("set_gains", gains=[1.0, float("nan")])
    queue.submit("set_controller", name="rwm")
    queue.submit("set_gains", gains=[0.5, 1.5])
    assert session.controller.name == "none"  # nothing happens until the loop steps
    records = []
    run(session, 1, [records.append], commands=queue)
    r = records[0]
    assert r.controller == "rwm" and np.allclose(r.gains, [0.5, 1.5]) and r.perturbation_on
    session.apply("remove_perturbation")
    assert not session.step().perturbation_on


def test_step_record_fields(session):
    r = session.step()
    assert r.step == 0 and r.obs.shape == (6,) and r.z.shape == (6,) and r.zhat.shape == (6,)
    assert r.a0.shape == r.ac.shape == r.action.shape == (2,)
    assert np.isfinite(r.latent_error) and "position" in r.task and "target" in r.task
    assert session.step().sim_time > r.sim_time


def test_nan_from_the_simulation_is_reported_and_the_loop_goes_on(session, monkeypatch):
    for _ in range(5):
        session.step()
    real_step = session.env.step

    def broken(action):
        raise SimulationDiverged(
            "pointmass-reach: the simulation produced a non-finite observation"
        )

    monkeypatch.setattr(session.env, "step", broken)
    r = session.step()
    assert "diverged" in r.events and r.done and "non-finite" in session.messages[-1]
    monkeypatch.setattr(session.env, "step", real_step)
    r2 = session.step()
    assert np.isfinite(r2.latent_error) and r2.episode == r.episode + 1


def test_missing_and_corrupt_checkpoints_get_clear_errors(tmp_path):
    scene_file = tmp_path / "walker-broken.toml"
    scene_file.write_text(
        '[env]\nkind = "dmc"\n[agent]\nkind = "tdmpc2"\n'
        f'checkpoint = "{tmp_path / "missing.safetensors"}"\n'
    )
    with pytest.raises(CheckpointError, match="missing.safetensors.*does not exist"):
        Session(load_scene(scene_file))
    corrupt = tmp_path / "missing.safetensors"
    corrupt.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="cannot be read"):
        Session(load_scene(scene_file))


def test_a_non_finite_correction_never_reaches_the_physics(session):
    session.apply("set_controller", name="rwm")
    session.step()
    with torch.no_grad():
        session.controller.net[-1].bias.fill_(float("nan"))
    r = session.step()
    assert "controller_reset" in r.events and np.all(np.isfinite(r.action))
    assert np.isfinite(r.latent_error) and "non-finite correction" in session.messages[-1]
    assert torch.isfinite(session.controller.act(torch.from_numpy(session.obs))).all()
