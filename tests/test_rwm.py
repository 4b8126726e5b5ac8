"""The controllers on a linear plant z' = A z + B G a with a weakened actuator gain G = 0.5."""

import numpy as np
import pytest
import torch

from rwm_lab.core.controllers import (
    JacobianController,
    RWMConfig,
    RWMController,
    Transition,
    gauss_newton,
)


def linear_plant(seed: int = 0, weak: float | None = None):
    """A 2-D oscillator (the reference drive) plus a 2-D controlled state; `weak`: the second
    actuator moves the state only this much (an ill-conditioned dF/da)."""
    rng = np.random.default_rng(seed)
    th = 2 * np.pi / 50
    A = np.zeros((4, 4))
    A[:2, :2] = [[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]]
    A[2:, 2:] = 0.8 * np.eye(2)
    B = np.zeros((4, 2))
    B[2:, :] = rng.normal(size=(2, 2)) * 0.5 + np.eye(2) if weak is None else np.diag([1, weak])
    K = np.concatenate([np.eye(2), -0.3 * np.eye(2)], axis=1)  # a0 = drive - feedback
    return (
        torch.tensor(A, dtype=torch.float32),
        torch.tensor(B, dtype=torch.float32),
        torch.tensor(K, dtype=torch.float32),
    )


def run_linear(
    controller,
    steps: int,
    flip: bool = False,
    gain: float = 0.5,
    seed: int = 0,
    weak: float | None = None,
):
    """Latent error ||z' - F(z, a0)||^2 per step under gain G; `flip` inverts RWM's sign."""
    A, B, K = linear_plant(seed, weak)
    F = lambda z, a: z @ A.T + a @ B.T
    z = torch.tensor([1.0, 0.0, 0.0, 0.0])
    errors = []
    for _ in range(steps):
        a0 = K @ z
        ac = controller.act(z)
        z_next = A @ z + B @ (gain * (a0 + ac))
        a = a0.clone().requires_grad_(True)
        zhat = F(z, a)
        loss = ((zhat - z_next) ** 2).sum()
        (g,) = torch.autograd.grad(loss, a)
        e = (z_next - zhat).detach()
        controller.update(Transition(z, a0, z_next, -g if flip else g, B, e, False))
        errors.append(float((e**2).mean()))
        z = z_next
    return np.array(errors)


def start_end(errors: np.ndarray, n: int = 100) -> tuple[float, float]:
    return errors[:n].mean(), errors[-n:].mean()


def make_rwm(horizon=1, optimizer="sgd", lr=0.3, hidden=(64, 64), weak=None, **kw):
    A, B, _ = linear_plant(weak=weak)
    F = lambda z, a: z @ A.T + a @ B.T
    cfg = RWMConfig(4, 2, hidden=hidden, lr=lr, optimizer=optimizer, horizon=horizon, **kw)
    return RWMController(cfg, F)


def test_rwm_drives_latent_error_down_on_weakened_plant():
    start, end = start_end(run_linear(make_rwm(), 3000))
    assert end < 0.05 * start, (start, end)


@pytest.mark.filterwarnings("ignore:overflow:RuntimeWarning")  # it diverges, as it should
def test_rwm_with_flipped_sign_does_not():
    start, end = start_end(run_linear(make_rwm(), 3000, flip=True))
    assert not end < 0.05 * start, (start, end)


def test_rwm_paper_setting_adapts():
    """Adam 3e-4 as in the paper: it adapts, but its steps do not shrink with the error, so it
    hovers at a few percent of the start instead of converging (see README)."""
    start, end = start_end(run_linear(make_rwm(optimizer="adam", lr=3e-4, hidden=(512, 512)), 3000))
    assert end < 0.15 * start, (start, end)


def test_rwm_horizon_three_also_adapts():
    """H = 3 with Adam 3e-4 (the paper's appendix A). Plain SGD at H = 3 diverges at the step
    size that suits H = 1: the window pushes three steps' errors into each a_c."""
    start, end = start_end(run_linear(make_rwm(horizon=3, optimizer="adam", lr=3e-4), 3000))
    assert end < 0.1 * start, (start, end)


@pytest.mark.parametrize(
    "mode,bound", [("integral", 0.1), ("proportional", 0.3), ("gauss-newton", 0.1)]
)
def test_jacobian_law_reduces_error(mode, bound):
    """Theorem 1's law: the integral form nearly cancels the gain, the proportional one only
    partly (it has no memory of the perturbation)."""
    errors = run_linear(JacobianController(2, eta=0.5, mode=mode, leak=0.0), 1000)
    assert errors[-100:].mean() < bound * errors[0], (errors[0], errors[-100:].mean())


def test_reset_restores_initial_weights():
    c = make_rwm()
    before = [p.detach().clone() for p in c.net.parameters()]
    run_linear(c, 200)
    assert any(not torch.equal(b, p) for b, p in zip(before, c.net.parameters()))
    c.reset()
    assert all(torch.equal(b, p) for b, p in zip(before, c.net.parameters()))


def test_last_layer_starts_near_zero():
    c = make_rwm()
    ac = c.act(torch.randn(4))
    assert float(ac.abs().max()) < 1e-2


@pytest.mark.parametrize("controller", ["rwm", "jacobian"])
def test_frozen_world_model_unchanged_by_adaptation(controller):
    from rwm_lab.config.scene import load_scene
    from rwm_lab.sim.session import Session

    scene = load_scene("pointmass-aftereffect", ["perturbation.offset_steps=0"])
    s = Session(scene, controller=controller)
    frozen = [p.detach().clone() for m in s.agent.frozen_modules() for p in m.parameters()]
    for _ in range(300):
        s.step()
    after = [p.detach() for m in s.agent.frozen_modules() for p in m.parameters()]
    assert all(torch.equal(a, b) for a, b in zip(frozen, after))
    assert not all(p.requires_grad for m in s.agent.frozen_modules() for p in m.parameters())
    assert np.linalg.norm(s.controller.act(torch.from_numpy(s.obs)).numpy()) > 0


def test_hand_written_backward_matches_autograd():
    c = make_rwm(hidden=(32, 16))
    z, v = torch.randn(4), torch.randn(2)
    ac = c.act(z)
    torch.testing.assert_close(ac, c.net(z).detach())  # the NumPy forward is the net's
    _, acts = c._last
    c.fast_mlp.grads(acts, v.numpy())
    manual = [p.grad.clone() for p in c.net.parameters()]
    c.net.zero_grad(set_to_none=True)
    c.net(z).backward(v)
    assert all(torch.allclose(m, p.grad, atol=1e-6) for m, p in zip(manual, c.net.parameters()))


def test_sgd_fast_path_equals_the_optimiser_step():
    fast, slow = make_rwm(hidden=(16, 16)), make_rwm(hidden=(16, 16))
    z, v = torch.randn(4), torch.randn(2)
    fast.act(z)
    fast.fast_mlp.sgd_step(fast._last[1], v.numpy(), 0.1)
    slow.act(z)
    slow.fast_mlp.grads(slow._last[1], v.numpy())
    with torch.no_grad():
        for p in slow.net.parameters():
            p -= 0.1 * p.grad
    assert all(
        torch.allclose(a, b, atol=1e-6)
        for a, b in zip(fast.net.parameters(), slow.net.parameters())
    )


@pytest.mark.parametrize(
    "kw",
    [
        {"optimizer": "adam", "lr": 3e-4, "hidden": (512, 512)},  # the paper's setting
        {"optimizer": "sgd", "lr": 0.3, "leak": 0.01},
        {"optimizer": "adam", "lr": 1e-3, "max_step": 0.5},
    ],
    ids=["adam-2x512", "sgd-leak", "adam-trust-region"],
)
def test_the_fast_path_equals_the_autograd_reference(kw):
    """The same 300 updates (the same latents and gradients, from the linear plant) through the
    NumPy forward/backward and the direct fused-Adam call (fast) and through net(z), backward
    and optimizer.step() (the reference): the same a_c and the same weights, to float32
    rounding."""
    fast, ref = make_rwm(**kw), make_rwm(fast=False, **kw)
    assert fast.fast_mlp is not None and ref.fast_mlp is None
    A, B, K = linear_plant()
    z = torch.tensor([1.0, 0.0, 0.0, 0.0])
    for _ in range(300):  # the reference's trajectory, the gradient g = dL/da0 through F
        a0 = K @ z
        ac_fast, ac_ref = fast.act(z), ref.act(z)
        torch.testing.assert_close(ac_fast, ac_ref, rtol=1e-4, atol=1e-6)
        z_next = A @ z + B @ (0.5 * (a0 + ac_ref))
        e = z_next - (A @ z + B @ a0)
        grad = -2.0 * (B.T @ e)
        for c in (fast, ref):
            c.update(Transition(z, a0, z_next, grad, B, e, False))
        z = z_next
    for a, b in zip(fast.net.parameters(), ref.net.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)
    moved = [not torch.equal(a, b) for a, b in zip(fast.net.parameters(), fast._initial.values())]
    assert all(moved)


def test_finite_difference_jacobian_matches_autograd():
    from rwm_lab.core.dynamics import fd_action_jacobian

    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(7, 32), torch.nn.Tanh(), torch.nn.Linear(32, 5))
    F = lambda z, a: net(torch.cat([z, a], -1))
    z, a = torch.randn(5), torch.randn(2)
    exact = torch.autograd.functional.jacobian(lambda x: F(z, x), a)
    assert torch.allclose(fd_action_jacobian(F, z, a), exact, atol=1e-3)


def test_gauss_newton_solves_the_damped_normal_equations():
    rng = np.random.default_rng(0)
    J, g = rng.normal(size=(6, 3)).astype(np.float32), rng.normal(size=3).astype(np.float32)
    x = gauss_newton(J, g, 0.1)
    s2 = np.linalg.norm(J, 2) ** 2
    np.testing.assert_allclose((J.T @ J + 0.1 * s2 * np.eye(3)) @ x, g, rtol=1e-4, atol=1e-5)
    assert x.dtype == np.float32


def test_gauss_newton_adapts_the_weak_actuator_faster():
    """dF/da with singular values 1 and 0.1: the plain gradient corrects the weak direction
    ~100x more slowly; preconditioned, both directions adapt alike."""
    steps = 1500
    plain = run_linear(make_rwm(lr=0.3, weak=0.1), steps, weak=0.1)
    gn = run_linear(
        make_rwm(lr=0.03, weak=0.1, precondition="gauss-newton", damping=0.01), steps, weak=0.1
    )
    assert gn[-100:].mean() < 0.2 * plain[-100:].mean(), (plain[-100:].mean(), gn[-100:].mean())


def test_gauss_newton_needs_one_step_windows():
    from rwm_lab.config.scene import SceneError, load_scene

    with pytest.raises(SceneError, match="horizon = 1"):
        load_scene("walker-step", ["controller.precondition=gauss-newton", "controller.horizon=3"])


def _gain_plant_errors(g: np.ndarray, steps: int, bound: float | None = None, seed: int = 0):
    """The gain law on a linear plant z' = z + J (g * a): per step the base action a0 is new
    (random), a = a0 + a_c, e = z' - F(z, a0) = J (g * a - a0). Returns the controller and the
    relative error per step."""
    from rwm_lab.core.controllers import BoundedController

    rng = np.random.default_rng(seed)
    D, A = 8, len(g)
    J = torch.from_numpy(rng.normal(size=(D, A)).astype(np.float32))
    inner = JacobianController(A, eta=0.5, mode="gain", leak=0.0, damping=0.01)
    ctrl = BoundedController(inner, bound if bound is not None else 1e9)
    rel = []
    z = torch.zeros(D)
    for _ in range(steps):
        a0 = torch.from_numpy(rng.uniform(-1, 1, A).astype(np.float32))
        ac = ctrl.act(z, a0)
        a = a0 + ac
        err = J @ (torch.from_numpy(g.astype(np.float32)) * a - a0)
        rel.append(float(err.norm() / (J @ a0).norm()))
        ctrl.update(Transition(z, a0, z + J @ a0 + err, None, J, err, False))
    return inner, np.array(rel)


def test_the_gain_law_learns_each_actuators_inverse_gain():
    g = np.array([0.5, 0.8, 0.4])
    inner, rel = _gain_plant_errors(g, 400)
    np.testing.assert_allclose(inner.k.numpy(), 1 / g - 1, rtol=0.05)  # k -> 1/g - 1
    assert rel[-50:].mean() < 0.05 * rel[:5].mean()  # the error is gone, whatever a0 is


def test_the_gain_law_does_not_wind_up_where_the_action_saturates():
    g = np.array([0.2, 0.8])  # the first needs a_c = 4 a0: beyond the bound for |a0| > 0.4
    inner, _ = _gain_plant_errors(g, 400, bound=1.0)
    k = inner.k.numpy()
    # learned from the actions it can still correct, not pushed around by the saturated ones
    # (without the anti-windup k[0] ends near 0.7 here)
    np.testing.assert_allclose(k[0], 1 / 0.2 - 1, rtol=0.1)
    np.testing.assert_allclose(k[1], 1 / 0.8 - 1, atol=0.1)
