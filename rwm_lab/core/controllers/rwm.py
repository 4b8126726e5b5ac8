"""RWM's pi_c (paper section 3.3, algorithm 1): a_c = pi_c(z), updated online with the
inverted gradient of the latent error.

With `L = ||F(z_t, a0) - z_{t+1}||^2` and `g = dL/da0` (through the frozen F, z_{t+1} fixed),
RWM updates its parameters by back-propagating `-g` from `a_c` (the sign inversion: actions
move so that observations match predictions): `theta <- theta - lr * (-g) * d a_c / d theta`.

The code here is written against autograd (`RWMConfig.fast = False` runs exactly that, the
reference); the default fast path runs algorithm 1's per-step update through
`rwm_lab.core.fast_update` (NumPy forward and backward, the fused Adam kernel called directly),
held equal to the reference by tests/test_rwm.py.
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import nn

from rwm_lab.core.controllers.base import Dynamics, Transition, anti_windup, gauss_newton
from rwm_lab.core.fast_update import FusedAdam, NumpyMLP


@dataclass(frozen=True)
class RWMConfig:
    """pi_c's sizes and its update rule."""

    latent_dim: int
    """D, the latent's size (pi_c's input)."""
    action_dim: int
    """A, the action's size (pi_c's output)."""
    hidden: tuple[int, ...] = (512, 512)
    """Hidden layer widths (ReLU)."""
    lr: float = 3e-4
    """Learning rate."""
    optimizer: Literal["adam", "sgd"] = "adam"
    """Adam (eps 1e-8) or plain SGD."""
    horizon: int = 1
    """H: F rolled over the last H transitions (1: algorithm 1 exactly)."""
    rho: float = 0.5
    """Weight rho^(i-1) of the i-th step of an H-step window."""
    leak: float = 0.0
    """`leak * |a_c|^2` added to the controller's objective."""
    init_gain: float = 1e-3
    """Xavier gain of the last layer (a_c starts near zero)."""
    update_every: int = 1
    """Update once every this many steps, on the steps since (batched)."""
    seed: int = 0
    """Seed of the initial weights."""
    precondition: Literal["none", "gauss-newton"] = "none"
    """`gauss-newton`: g replaced by (J^T J + damping ||J||^2 I)^-1 g (H = 1)."""
    damping: float = 0.1
    """Gauss-Newton damping, relative to ||J||_2^2."""
    windup_gain: float = 0.0
    """Back-calculation gain pulling a raw a_c beyond the usable range back (`anti_windup`)."""
    max_step: float = 0.0
    """A trust region on the gradient at a_c (0: none)."""
    fast: bool = True
    """H = 1 per-step updates through `rwm_lab.core.fast_update` (False: autograd only)."""
    input_mean: tuple[float, ...] = ()
    """Subtracted from z before pi_c sees it (empty: nothing)."""
    input_std: tuple[float, ...] = ()
    """z divided by this (after `input_mean`) before pi_c sees it (empty: z as it is). With the
    latent's own statistics every input dimension has a comparable scale, as the paper's
    normalised latent has (see `controller.input_norm`)."""

    def __post_init__(self):
        for name in ("input_mean", "input_std"):
            v = getattr(self, name)
            if v and len(v) != self.latent_dim:
                raise ValueError(
                    f"{name} has {len(v)} values; accepted: none or latent_dim = {self.latent_dim}"
                )
        if any(not (x > 0 and math.isfinite(x)) for x in self.input_std):
            raise ValueError(f"input_std={self.input_std}; accepted: positive finite values")
        if self.precondition not in ("none", "gauss-newton"):
            raise ValueError(
                f"precondition={self.precondition!r}; accepted: 'none', 'gauss-newton'"
            )
        if self.optimizer not in ("adam", "sgd"):
            raise ValueError(f"optimizer={self.optimizer!r}; accepted: 'adam', 'sgd'")


def controller_mlp(
    latent_dim: int,
    hidden: tuple[int, ...],
    action_dim: int,
    init_gain: float,
    generator: torch.Generator,
) -> nn.Sequential:
    """ReLU MLP whose last layer is Xavier-initialised with a tiny gain and a zero bias."""
    layers: list[nn.Module] = []
    dims = (latent_dim, *hidden)
    for i, o in itertools.pairwise(dims):
        lin = nn.Linear(i, o)
        bound = 1 / math.sqrt(i)
        with torch.no_grad():
            lin.weight.uniform_(-bound, bound, generator=generator)
            lin.bias.uniform_(-bound, bound, generator=generator)
        layers += [lin, nn.ReLU()]
    last = nn.Linear(dims[-1], action_dim)
    with torch.no_grad():
        std = init_gain * math.sqrt(2.0 / (dims[-1] + action_dim))
        last.weight.normal_(0.0, std, generator=generator)
        last.bias.zero_()
    return nn.Sequential(*layers, last)


class RWMController:
    """pi_c: a_c = pi_c(z), updated online with the inverted gradient of the latent error.

    horizon H = 1 is algorithm 1 exactly: each step, `-g_t` is back-propagated from `a_c,t`.
    For H > 1 the window holds the last H transitions (cut at boundaries): F (`dynamics`) is
    rolled H steps from the window's first latent with the recorded base actions, the loss is
    `sum_i rho^(i-1) ||zhat_{k+i} - z_{k+i}||^2 / H`, its gradient w.r.t. every a0 in the window
    is taken, and each `-g_k` is back-propagated from `pi_c(z_k)` (recomputed with the current
    weights) in one batch. `leak > 0` adds `leak * |a_c|^2` to the controller's objective.
    """

    name = "rwm"

    def __init__(self, cfg: RWMConfig, dynamics: Dynamics | None = None):
        if cfg.horizon > 1 and dynamics is None:
            raise ValueError(f"horizon={cfg.horizon} rolls F: accepted: a dynamics function")
        self.cfg, self.dynamics = cfg, dynamics
        gen = torch.Generator().manual_seed(cfg.seed)
        self.net = controller_mlp(cfg.latent_dim, cfg.hidden, cfg.action_dim, cfg.init_gain, gen)
        self._initial = {k: v.clone() for k, v in self.net.state_dict().items()}
        self.lr = cfg.lr
        self._shift = torch.tensor(cfg.input_mean or [0.0] * cfg.latent_dim)
        self._scale = torch.tensor([1.0 / s for s in cfg.input_std] or [1.0] * cfg.latent_dim)
        self._normalise = bool(cfg.input_mean or cfg.input_std)
        self.needs_grad = cfg.horizon == 1
        self.needs_jacobian = cfg.precondition == "gauss-newton"
        self._window: deque[Transition] = deque(maxlen=max(cfg.horizon, cfg.update_every))
        self._last: tuple[torch.Tensor, list[np.ndarray] | None] | None = None  # (z, acts)
        self._pending = 0
        self.fast_mlp = NumpyMLP(self.net) if cfg.fast else None
        self._fused = FusedAdam()
        self.opt = self._make_optimizer()

    def _make_optimizer(self) -> torch.optim.Optimizer:
        if self.cfg.optimizer == "sgd":
            return torch.optim.SGD(self.net.parameters(), lr=self.lr)
        return torch.optim.Adam(self.net.parameters(), lr=self.lr, fused=True)

    def set_lr(self, lr: float) -> None:
        self.lr = lr
        for group in self.opt.param_groups:
            group["lr"] = lr

    def inputs(self, z: torch.Tensor) -> torch.Tensor:
        """What pi_c sees of z (one latent or a batch): `(z - input_mean) / input_std`."""
        if not self._normalise:
            return z
        return ((z - self._shift) * self._scale).to(z.dtype)

    def act(self, z: torch.Tensor) -> torch.Tensor:
        z = self.inputs(z)
        if self.fast_mlp is None:
            with torch.no_grad():
                out = self.net(z)
            self._last = (z, None)
            return out
        acts = self.fast_mlp.forward(z.detach().numpy())
        self._last = (z, acts)  # the H = 1 update back-propagates through them
        return torch.from_numpy(acts[-1])

    def update(self, tr: Transition) -> None:
        cfg = self.cfg
        self._window.append(tr)
        self._pending += 1
        if self._pending >= cfg.update_every:
            self._pending = 0
            if cfg.horizon == 1 and cfg.update_every == 1:
                self._step_last(tr)
            elif cfg.horizon == 1:
                self._step_batch(list(self._window)[-cfg.update_every :])
            else:
                self._step_window()
        if tr.boundary:
            self._window.clear()
            self._pending = 0
        self._last = None

    def _step_last(self, tr: Transition) -> None:
        """Algorithm 1: back-propagate -g (+ the leak's gradient) from this step's a_c."""
        assert self._last is not None, "act() must precede update()"
        cfg = self.cfg
        z, acts = self._last
        if acts is None:  # the reference: autograd from a_c recomputed (the same weights)
            with torch.enable_grad():
                ac = self.net(z)
            raw = ac.detach().numpy()
        else:
            raw = acts[-1]
        g = tr.grad.numpy()
        if cfg.precondition == "gauss-newton":
            g = gauss_newton(tr.jacobian.numpy(), g, cfg.damping)
        v = -g + (2.0 * cfg.leak) * raw if cfg.leak else -g
        v = anti_windup(v, raw, tr.low, tr.high, cfg.windup_gain)
        if cfg.max_step:  # a trust region on the gradient at a_c (action units for GN)
            v = np.clip(v, -cfg.max_step, cfg.max_step)
        if acts is None:
            self.opt.zero_grad(set_to_none=True)
            ac.backward(gradient=torch.from_numpy(np.ascontiguousarray(v, dtype=np.float32)))
            self.opt.step()
        elif cfg.optimizer == "sgd":  # plain SGD: no optimiser object in the hot path
            self.fast_mlp.sgd_step(acts, v, self.lr)
        else:
            self.fast_mlp.grads(acts, v)
            with torch.no_grad():
                self._fused.step(self.opt)

    def _ac_gradient(
        self, g: torch.Tensor, ac: torch.Tensor, trs: list[Transition]
    ) -> torch.Tensor:
        cfg = self.cfg
        v = -g + 2.0 * cfg.leak * ac if cfg.leak else -g
        if cfg.max_step:
            v = torch.clamp(v, -cfg.max_step, cfg.max_step)
        if any(t.low is None for t in trs):
            return v
        low, high = np.stack([t.low for t in trs]), np.stack([t.high for t in trs])
        out = anti_windup(v.numpy(), ac.numpy(), low, high, cfg.windup_gain)
        return torch.from_numpy(np.ascontiguousarray(out, dtype=np.float32))

    def _step_batch(self, trs: list[Transition]) -> None:
        z = self.inputs(torch.stack([t.z for t in trs]))
        g = torch.stack([t.grad for t in trs])
        ac = self.net(z)
        self.opt.zero_grad(set_to_none=True)
        ac.backward(gradient=self._ac_gradient(g, ac.detach(), trs) / len(trs))
        self.opt.step()

    def _step_window(self) -> None:
        trs = list(self._window)[-self.cfg.horizon :]
        a0 = torch.stack([t.a0 for t in trs]).requires_grad_(True)
        targets = torch.stack([t.z_next for t in trs])
        with torch.enable_grad():
            zhat, loss = trs[0].z, 0.0
            for i in range(len(trs)):
                zhat = self.dynamics(zhat, a0[i])
                loss = loss + self.cfg.rho**i * ((zhat - targets[i]) ** 2).sum()
            (g,) = torch.autograd.grad(loss / len(trs), a0)
        z = self.inputs(torch.stack([t.z for t in trs]))
        ac = self.net(z)
        self.opt.zero_grad(set_to_none=True)
        ac.backward(gradient=self._ac_gradient(g, ac.detach(), trs))
        self.opt.step()

    def reset(self) -> None:
        self.load_state(self._initial)

    def state(self) -> dict[str, torch.Tensor]:
        """A copy of the weights (what `load_state` restores)."""
        return {k: v.detach().clone() for k, v in self.net.state_dict().items()}

    def load_state(self, state: dict[str, torch.Tensor]) -> None:
        """Weights back to `state` (in place: the NumPy views stay valid); the optimiser's
        moments and the transient state (window, pending batch) start afresh."""
        self.net.load_state_dict(state)
        self.opt = self._make_optimizer()
        self._window.clear()
        self._last = None
        self._pending = 0
