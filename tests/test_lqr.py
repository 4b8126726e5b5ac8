"""The humanoid's LQR standing controller (rwm_lab/agents/lqr.py)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

from rwm_lab.agents import lqr
from rwm_lab.envs import standing
from rwm_lab.envs.dmc import DMCEnv


@pytest.fixture(scope="module")
def env() -> DMCEnv:
    return DMCEnv("humanoid", "stand", action_repeat=2, action_bound=2.0, seed=0, obs_mode="state")


@pytest.fixture(scope="module")
def controller(env: DMCEnv) -> lqr.LQRStandController:
    return lqr.compute_standing_lqr(env)


def test_shapes(env: DMCEnv, controller: lqr.LQRStandController) -> None:
    m = env.model
    assert controller.q_ref.shape == (m.nq,)
    assert controller.u_ref.shape == (m.nu,)
    assert controller.K.shape == (m.nu, 2 * m.nv)
    assert controller.A.shape == (2 * m.nv, 2 * m.nv)
    assert controller.B.shape == (2 * m.nv, m.nu)


def test_closed_loop_is_stable(controller: lqr.LQRStandController) -> None:
    assert controller.spectral_radius() < 1.0


def test_symmetry_directions_are_invariant(controller: lqr.LQRStandController) -> None:
    """A S = S (horizontal shifts and turns of a resting body stay at rest) and K ignores them."""
    S = controller.symmetry
    np.testing.assert_allclose(controller.A @ S, S, atol=1e-4)
    np.testing.assert_allclose(controller.K @ S, 0.0, atol=1e-9)


def test_linearisation_spans_one_agent_step(
    env: DMCEnv, controller: lqr.LQRStandController
) -> None:
    """A, B predict the simulated deviation after one agent step (action repeat x substeps)."""
    m, d, rng = env.model, mujoco.MjData(env.model), np.random.default_rng(2)
    dx, du = rng.normal(0.0, 1e-5, 2 * m.nv), rng.normal(0.0, 1e-3, m.nu)
    dx[[0, 1]] = 0.0
    d.qpos[:] = controller.q_ref
    mujoco.mj_integratePos(m, d.qpos, dx[: m.nv], 1.0)
    d.qvel[:] = dx[m.nv :]
    d.ctrl[:] = controller.u_ref + du
    for _ in range(round(env.control_dt / m.opt.timestep)):
        mujoco.mj_step(m, d)
    simulated = np.zeros(2 * m.nv)
    mujoco.mj_differentiatePos(m, simulated[: m.nv], 1.0, controller.q_ref, d.qpos)
    simulated[m.nv :] = d.qvel
    predicted = controller.A @ dx + controller.B @ du
    assert np.linalg.norm(predicted - simulated) < 0.02 * np.linalg.norm(simulated)


def test_pose_is_an_equilibrium_with_flat_feet(env: DMCEnv, controller: lqr.LQRStandController):
    m, d = env.model, mujoco.MjData(env.model)
    d.qpos[:] = controller.q_ref
    d.ctrl[:] = controller.u_ref
    mujoco.mj_forward(m, d)
    weight = m.body_subtreemass[1] * 9.81
    feet = [m.geom(n).id for n in standing.FOOT_GEOMS]
    assert np.abs(d.qacc).max() < 1e-2  # the holding controls hold it
    assert np.abs(d.geom_xmat[feet, 8]).max() < 1e-3  # capsules horizontal
    assert np.ptp(d.geom_xpos[feet, 2]) < 1e-4  # and at one height
    assert np.linalg.norm(d.subtree_com[1, :2] - d.geom_xpos[feet, :2].mean(0)) < 1e-3
    d.qacc[:] = 0.0
    mujoco.mj_inverse(m, d)
    assert np.abs(d.qfrc_inverse[:6]).max() < 1e-3 * weight  # no residual force on the root
    assert d.xpos[m.body("head").id, 2] > 1.4  # tall enough for the full stand reward


def test_stands_200_agent_steps(env: DMCEnv, controller: lqr.LQRStandController) -> None:
    obs = standing.reset_to_standing(env, seed=0, q_ref=controller.q_ref)
    heights, rewards = [], []
    for _ in range(200):
        obs, reward, _, _ = env.step(controller.act(obs))
        heights.append(env.physics.head_height())
        rewards.append(reward)
    assert min(heights) > standing.FALL_HEAD_HEIGHT
    assert min(heights) > 1.4
    assert np.mean(rewards) > 1.95  # out of 2 (two control steps per agent step)


def test_state_error_matches_mj_differentiate_pos(
    env: DMCEnv, controller: lqr.LQRStandController
) -> None:
    m, rng = env.model, np.random.default_rng(0)
    q = controller.q_ref.copy()
    q[2] += 0.01
    q[7:] += rng.normal(0.0, 0.1, m.nq - 7)
    v = rng.normal(0.0, 1.0, m.nv)
    expected = np.zeros(m.nv)
    mujoco.mj_differentiatePos(m, expected, 1.0, controller.q_ref, q)
    error = controller.state_error(np.concatenate([q, v]))
    np.testing.assert_allclose(error[: m.nv], expected, atol=1e-12)
    np.testing.assert_allclose(error[m.nv :], v)


def test_action_ignores_position_and_heading(
    env: DMCEnv, controller: lqr.LQRStandController
) -> None:
    m, rng = env.model, np.random.default_rng(1)
    q = controller.q_ref.copy()
    mujoco.mj_integratePos(m, q, rng.normal(0.0, 0.05, m.nv), 1.0)
    v = rng.normal(0.0, 0.5, m.nv)
    moved, turn = q.copy(), 2.0
    moved[:2] += (3.0, -1.0)
    moved[3:7] = lqr._quat_mul(lqr._yaw_quat(np.array(turn)), q[3:7])
    moved_v = v.copy()
    moved_v[:3] = lqr._rotate_z(v[:3], np.array(turn))
    np.testing.assert_allclose(
        controller.act(np.concatenate([moved, moved_v])),
        controller.act(np.concatenate([q, v])),
        atol=1e-9,
    )


def test_actions_are_clipped(env: DMCEnv, controller: lqr.LQRStandController) -> None:
    obs = np.concatenate([controller.q_ref, np.full(env.model.nv, 50.0)])
    a = controller.act(obs)
    assert np.abs(a).max() == pytest.approx(2.0)


def test_base_action_batched_torch(env: DMCEnv, controller: lqr.LQRStandController) -> None:
    obs = np.stack(
        [standing.reset_to_standing(env, seed=s, q_ref=controller.q_ref) for s in range(3)]
    )
    a = controller.base_action(torch.as_tensor(obs), torch.zeros(3, 8))
    assert a.shape == (3, env.action_dim) and a.dtype == torch.float32
    np.testing.assert_allclose(a.numpy(), controller.act(obs), atol=1e-6)
    np.testing.assert_allclose(a[1].numpy(), controller.act(obs[1]), atol=1e-6)


def test_deterministic(env: DMCEnv, controller: lqr.LQRStandController) -> None:
    n = round(env.control_dt / env.model.opt.timestep)  # computed afresh, past the cache
    again = lqr._compute_standing_lqr(env, env.model, lqr.LQRWeights(), n)
    assert again is not controller
    np.testing.assert_array_equal(again.q_ref, controller.q_ref)
    np.testing.assert_array_equal(again.K, controller.K)


def test_reset_to_standing_is_seeded(env: DMCEnv, controller: lqr.LQRStandController) -> None:
    a = standing.reset_to_standing(env, seed=5, q_ref=controller.q_ref)
    b = standing.reset_to_standing(env, seed=5, q_ref=controller.q_ref)
    c = standing.reset_to_standing(env, seed=6, q_ref=controller.q_ref)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert env.physics.head_height() > 1.4


def test_the_reused_state_error_is_the_one_computed_afresh(
    env: DMCEnv, controller: lqr.LQRStandController
) -> None:
    rng = np.random.default_rng(0)
    obs = [env.reset(seed=s).astype(np.float64) + rng.normal(0, 0.01, 55) for s in range(3)]
    for o in obs:  # a repeated observation reuses its error; a new one is computed
        fresh = controller._state_error(o)
        first, again = controller.state_error(o), controller.state_error(o.copy())
        assert np.array_equal(first, fresh) and np.array_equal(again, fresh)
        again[:] = 0.0  # a caller writing into its result cannot change the next one
        assert np.array_equal(controller.state_error(o), fresh)
    batch = np.stack(obs)
    assert np.array_equal(controller.state_error(batch), controller._state_error(batch))
