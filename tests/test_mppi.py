"""humanoid-walk-mppi: the MPPI base policy builds into a Session, is deterministic, walks."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rwm_lab.agents.mppi import MPPIAgent, interpolation
from rwm_lab.config.scene import SceneError, load_scene
from rwm_lab.envs.standing import FALL_HEAD_HEIGHT
from rwm_lab.sim.preflight import SessionBuildError, build_session

FAST = ["agent.mppi.samples=16", "agent.mppi.iterations=1", "perturbation.mode=off"]
"""A cheap planner for the mechanics (not enough to walk)."""


def _session(overrides=FAST, seed: int = 0):
    scene = load_scene("humanoid-walk-mppi", overrides)
    return build_session(scene, controller="none", perturbation=None, seed=seed)


def test_scene_builds_and_acts_within_the_bound() -> None:
    session = _session()
    assert isinstance(session.agent, MPPIAgent)
    assert session.env.control_dt == pytest.approx(0.025)  # one control step of 25 ms
    assert session.agent.planner.substeps == 2  # the planner's 12.5 ms steps per agent step
    for _ in range(3):
        record = session.step()
        assert record.a0.shape == (session.env.action_dim,)
        assert np.isfinite(record.a0).all()
        assert np.abs(record.a0).max() <= session.env.action_bound
        assert np.isfinite(record.zhat).all() and record.zhat.shape == record.z.shape
    z = session.agent.encode(torch.from_numpy(session.obs))
    assert session.agent.next(z, torch.zeros(session.env.action_dim)).shape == z.shape


def test_planner_is_deterministic_for_a_seed() -> None:
    def actions(seed: int) -> np.ndarray:
        session = _session(seed=seed)
        return np.stack([session.step().a0 for _ in range(3)])

    first = actions(0)
    np.testing.assert_array_equal(first, actions(0))
    assert not np.array_equal(first, actions(1))


def test_warm_start_restarts_on_a_new_episode(monkeypatch) -> None:
    session = _session()
    planner, restarts = session.agent.planner, []
    monkeypatch.setattr(planner, "reset", lambda: restarts.append(1))
    for _ in range(2):
        session.step()
    assert restarts == []  # a plan carried over from step to step
    jumped = session.obs.copy()
    jumped[0] += 1.0  # the root 1 m away: a new episode
    planner.act(jumped)
    assert restarts == [1]


def test_policy_knots_are_the_policys_own_plan() -> None:
    planner = _session().agent.planner
    obs = np.concatenate([planner.q_ref, np.zeros(planner.model.nv)])
    u = np.linspace(-0.5, 3.0, planner.model.nu)  # beyond the bound at the end
    knots = planner.policy_knots(obs, lambda o: u)
    np.testing.assert_allclose(knots, np.tile(np.clip(u, -2.0, 2.0), (planner.cfg.knots, 1)))
    assert planner.policy_knots(obs, lambda o: np.full_like(u, np.nan)) is None
    rng = planner.rng.bit_generator.state
    own = planner.act(obs)
    planner.reset()
    planner.rng.bit_generator.state = rng
    warmed = planner.act(obs, warm=knots)  # the same samples' noise about another plan
    assert np.abs(warmed).max() <= 2.0 and not np.allclose(own, warmed)
    with pytest.raises(ValueError, match="warm: knots of shape"):
        planner.act(obs, warm=u)  # one action is not a plan


def test_spline_interpolates_and_holds() -> None:
    B = interpolation(np.array([0.0, 0.5, 1.0, 3.0]), np.array([0.0, 1.0, 2.0]))
    np.testing.assert_allclose(B, [[1, 0, 0], [0.5, 0.5, 0], [0, 1, 0], [0, 0, 1]])


def test_settings_are_validated() -> None:
    with pytest.raises(SceneError, match=r"\[agent.mppi\] knots=29"):
        load_scene("humanoid-walk-mppi", ["agent.mppi.knots=29"])  # > the horizon, 28
    with pytest.raises(SceneError, match="kind=.mppi. needs world_model"):
        load_scene("humanoid-walk-mppi", ["agent.world_model="])
    with pytest.raises(SessionBuildError, match="mppi.timestep"):
        _session(["agent.mppi.timestep=0.03"])


@pytest.mark.slow
def test_walks_forward_upright() -> None:
    """80 agent steps (2 s) of the shipped planner: the head stays above the fall
    height and the centre of mass moves forward on average."""
    session = _session(["perturbation.mode=off"])
    heads, speeds = [], []
    for _ in range(80):
        record = session.step()
        assert not record.done
        heads.append(record.task["head_height"])
        speeds.append(record.task["forward_speed"])
    assert min(heads) > FALL_HEAD_HEIGHT
    assert np.mean(speeds) > 0.0
