"""The NumPy F of the hot path equals the torch F and its autograd gradient."""

import pytest
import torch

from rwm_lab.agents.world_models import LatentWorldModel, StateWorldModel
from rwm_lab.core.fastmlp import FastDynamics
from rwm_lab.core.world_model import WorldModel


def _autograd(model, z, a, z_next):
    a = a.clone().requires_grad_(True)
    zhat = model.next(z, a)
    (g,) = torch.autograd.grad(((zhat - z_next) ** 2).sum(), a)
    return zhat.detach(), g


def _randomise(model, gen):
    with torch.no_grad():  # away from the zero-initialised heads, so every layer matters
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * 0.3)


def _check_against_autograd(model, gen, obs_dim: int, action_dim: int, atol: float) -> None:
    """The NumPy F's prediction, gradient and Jacobian equal torch's at a random point."""
    z = model.encode(torch.randn(obs_dim, generator=gen)).detach()
    z_next = model.encode(torch.randn(obs_dim, generator=gen)).detach()
    a = torch.rand(action_dim, generator=gen) * 2 - 1
    fast = FastDynamics.from_model(model)
    zhat, g = _autograd(model, z, a, z_next)
    torch.testing.assert_close(fast.predict(z, a), zhat, rtol=1e-5, atol=atol)
    torch.testing.assert_close(fast.action_grad(z_next), g, rtol=1e-4, atol=atol)
    assert g.abs().max() > 1e-3  # a real gradient, not two zeros agreeing
    J = torch.func.jacrev(model.next, argnums=1)(z, a)
    torch.testing.assert_close(fast.action_jacobian(), J, rtol=1e-4, atol=atol)
    assert J.abs().max() > 1e-3


@pytest.mark.parametrize("act", ["silu", "mish"])
def test_tdmpc2_dynamics(act):
    gen = torch.Generator().manual_seed(0)
    model = WorldModel(24, 6, latent_dim=32, hidden_dim=64, enc_dim=64, act=act).eval()
    _randomise(model, gen)
    _check_against_autograd(model, gen, 24, 6, atol=1e-6)


def test_latent_and_whitened_state_models():
    gen = torch.Generator().manual_seed(1)
    latent = LatentWorldModel(20, 5, latent_dim=16, hidden_dim=32, enc_dim=32)
    state = StateWorldModel(20, 5, hidden_dim=32)
    for model in (latent, state):
        _randomise(model, gen)
    q, _ = torch.linalg.qr(torch.randn(20, 20, generator=gen))
    scale = torch.rand(20, generator=gen) + 0.5
    state.whiten.copy_(q @ torch.diag(scale) @ q.T)
    state.unwhiten.copy_(q @ torch.diag(1 / scale) @ q.T)
    for model in (latent, state):
        _check_against_autograd(model, gen, 20, 5, atol=1e-5)


def test_the_mirror_follows_in_place_weight_changes():
    model = WorldModel(8, 2, latent_dim=16, hidden_dim=16, enc_dim=16).eval()
    fast = FastDynamics.from_model(model)
    z, a = model.encode(torch.randn(8)).detach(), torch.zeros(2)
    before = fast.predict(z, a).clone()
    with torch.no_grad():
        model._dynamics[0].weight.add_(torch.randn_like(model._dynamics[0].weight))  # a step
    after = fast.predict(z, a)
    torch.testing.assert_close(after, model.next(z, a).detach(), rtol=1e-5, atol=1e-6)
    assert not torch.allclose(before, after)


def test_refuses_what_it_cannot_mirror():
    with pytest.raises(ValueError, match="Tanh"):
        FastDynamics(torch.nn.Sequential(_TanhLayer()), 2, 1)
    model = WorldModel(8, 2, latent_dim=16, hidden_dim=16, enc_dim=16).to(torch.float64)
    with pytest.raises(ValueError, match="float32"):
        FastDynamics.from_model(model)
    with pytest.raises(RuntimeError, match="predict"):
        FastDynamics.from_model(
            WorldModel(8, 2, latent_dim=16, hidden_dim=16, enc_dim=16)
        ).action_grad(torch.zeros(16))


class _TanhLayer(torch.nn.Linear):
    def __init__(self):
        super().__init__(3, 2)
        self.act = torch.nn.Tanh()


def test_numpy_blas_runs_one_thread_and_threads_do_not_change_the_jacobian():
    import numpy as np
    from threadpoolctl import threadpool_info, threadpool_limits

    import rwm_lab  # noqa: F401  (sets the limit)

    blas = [i for i in threadpool_info() if i["user_api"] == "blas"]
    assert blas and all(i["num_threads"] == 1 for i in blas)
    gen = torch.Generator().manual_seed(2)
    model = StateWorldModel(60, 21, hidden_dim=256)  # the humanoid's sizes
    _randomise(model, gen)
    z, a = model.encode(torch.randn(60, generator=gen)).detach(), torch.rand(21, generator=gen)
    fast = FastDynamics.from_model(model)
    fast.predict(z, a)
    one = fast.action_jacobian().numpy().copy()
    with threadpool_limits(2, user_api="blas"):
        fast.predict(z, a)
        two = fast.action_jacobian().numpy()
    # Equal to float32 rounding: some BLAS builds (OpenBLAS's kernels for AMD's Zen, measured:
    # 7e-8 apart) split a product over threads in another order; the lab runs one thread.
    np.testing.assert_allclose(one, two, rtol=1e-5, atol=1e-6)
