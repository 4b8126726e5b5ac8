"""The adaptive controllers: none, RWM's pi_c (paper section 3.3, algorithm 1) and
Theorem 1's Jacobian law. Pure math: tensors in, tensors out.

Both adaptive controllers see only the latent, the base action and the latent error of the
frozen world model `F`; neither knows the true perturbation. With `L = ||F(z_t, a0) - z_{t+1}||^2`
and `g = dL/da0` (through the frozen F, z_{t+1} fixed), RWM updates its parameters by
back-propagating `-g` from `a_c` (the sign inversion: actions move so that observations match
predictions): `theta <- theta - lr * (-g) * d a_c / d theta`.

`BoundedController` wraps every controller the session uses, so each of them is bounded by
construction: its output is projected onto the corrections the executed action
`clip(a0 + a_c, -b, b)` can use (never beyond `2 b` in any component), a component whose
projection is active stops integrating outwards (anti-windup, in the controller's own update),
and a divergence guard restores the last good controller state and counts the event.
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch
from torch import nn

Dynamics = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass
class Transition:
    z: torch.Tensor
    """(D,) latent z_t."""
    a0: torch.Tensor
    """(A,) base action a0 = pi0(z_t)."""
    z_next: torch.Tensor
    """(D,) observed latent z_{t+1} (what F could have predicted; see PointMassReach.step)."""
    grad: torch.Tensor | None
    """(A,) g = dL/da0 at this transition, when the controller asked for it."""
    jacobian: torch.Tensor | None
    """(D, A) dF/da at (z_t, a0), when the controller asked for it."""
    error: torch.Tensor
    """(D,) e_t = z_{t+1} - zhat_{t+1}."""
    boundary: bool
    """The episode ended or the goal switched: the next transition does not follow this one."""
    low: np.ndarray | None = None
    """(A,) lowest usable a_c at this step (`usable_range`); None: unbounded."""
    high: np.ndarray | None = None
    """(A,) highest usable a_c at this step; None: unbounded."""


def usable_range(a0: np.ndarray, bound: float) -> tuple[np.ndarray, np.ndarray]:
    """The corrections the executed action `clip(a0, -bound, bound) + a_c` can use: those that
    keep it within the bound. Each component's range lies within [-2 bound, 2 bound], and every
    a_c in it gives a different executed action (no dead zone where a_c moves but nothing
    does)."""
    a0c = np.clip(a0, -bound, bound)
    return -bound - a0c, bound - a0c


def anti_windup(
    v: np.ndarray, raw: np.ndarray, low: np.ndarray | None, high: np.ndarray | None, gain: float
) -> np.ndarray:
    """The gradient `v` back-propagated from a_c (a_c moves along -v), made windup-free: where
    the raw output is at or beyond the usable range (the executed action saturates, or a_c is at
    its cap) the component does not integrate further outwards (the saturated action cannot
    correct that error), and a raw output beyond the range is pulled back to it
    (back-calculation: the gradient of `gain / 2 * |raw - clip(raw)|^2`). v, raw: (A,) or (N, A)."""
    if low is None or high is None:
        return v
    outward = ((raw >= high) & (v < 0)) | ((raw <= low) & (v > 0))
    v = np.where(outward, np.zeros_like(v), v)
    if gain:
        v = v + gain * (raw - np.clip(raw, low, high)).astype(v.dtype, copy=False)
    return v


class Controller(Protocol):
    name: str
    needs_grad: bool
    """Whether the session must compute g = dL/da0 for `update`."""
    needs_jacobian: bool

    def act(self, z: torch.Tensor) -> torch.Tensor:
        """(D,) latent -> (A,) correction a_c."""
        ...

    def update(self, tr: Transition) -> None:
        """Adapt after a step."""
        ...

    def reset(self) -> None:
        """Back to the initial state (weights, a_c = 0)."""
        ...


class _Stateless:
    """A controller that learns nothing: no update, no state to keep or restore."""

    def update(self, tr: Transition) -> None:
        pass

    def reset(self) -> None:
        pass

    def state(self) -> None:
        return None

    def load_state(self, state) -> None:
        pass


class NoController(_Stateless):
    """No Adaptation: a_c = 0."""

    name = "none"
    needs_grad = False
    needs_jacobian = False

    def __init__(self, action_dim: int):
        self._zero = torch.zeros(action_dim)

    def act(self, z: torch.Tensor) -> torch.Tensor:
        return self._zero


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
    For H > 1 the window holds the last H transitions (cut at boundaries): F is rolled H steps
    from the window's first latent with the recorded base actions, the loss is
    `sum_i rho^(i-1) ||zhat_{k+i} - z_{k+i}||^2 / H`, its gradient w.r.t. every a0 in the window
    is taken, and each `-g_k` is back-propagated from `pi_c(z_k)` (recomputed with the current
    weights) in one batch. `leak > 0` adds `leak * |a_c|^2` to the controller's objective.
    """

    name = "rwm"

    def __init__(
        self,
        latent_dim: int,
        action_dim: int,
        dynamics: Dynamics,
        hidden: tuple[int, ...] = (512, 512),
        lr: float = 3e-4,
        optimizer: str = "adam",
        horizon: int = 1,
        rho: float = 0.5,
        leak: float = 0.0,
        init_gain: float = 1e-3,
        update_every: int = 1,
        seed: int = 0,
        precondition: str = "none",
        damping: float = 0.1,
        windup_gain: float = 0.0,
        max_step: float = 0.0,
    ):
        gen = torch.Generator().manual_seed(seed)
        self.net = controller_mlp(latent_dim, hidden, action_dim, init_gain, gen)
        self._linears = [m for m in self.net if isinstance(m, nn.Linear)]
        # NumPy views of the parameters (shared memory: optimiser steps and load_state_dict,
        # which copy in place, show through; so do the in-place SGD steps made here)
        self._np = [(m.weight.detach().numpy(), m.bias.detach().numpy()) for m in self._linears]
        self._initial = {k: v.clone() for k, v in self.net.state_dict().items()}
        self.dynamics = dynamics
        self.optimizer_name, self.lr = optimizer, lr
        self.horizon, self.rho, self.leak, self.update_every = horizon, rho, leak, update_every
        self.needs_grad = horizon == 1
        if precondition not in ("none", "gauss-newton"):
            raise ValueError(f"precondition={precondition!r}; accepted: 'none', 'gauss-newton'")
        self.precondition, self.damping = precondition, damping
        self.windup_gain, self.max_step = windup_gain, max_step
        self.needs_jacobian = precondition == "gauss-newton"
        self._window: deque[Transition] = deque(maxlen=max(horizon, update_every))
        self._last: tuple[torch.Tensor, list[np.ndarray]] | None = None  # (z, activations)
        self._pending = 0
        self.opt = self._make_optimizer()

    def _make_optimizer(self) -> torch.optim.Optimizer:
        if self.optimizer_name == "sgd":
            return torch.optim.SGD(self.net.parameters(), lr=self.lr)
        return torch.optim.Adam(self.net.parameters(), lr=self.lr, fused=True)

    def set_lr(self, lr: float) -> None:
        self.lr = lr
        for group in self.opt.param_groups:
            group["lr"] = lr

    def act(self, z: torch.Tensor) -> torch.Tensor:
        # One sample through a small ReLU MLP: NumPy on the parameters' own memory (views, no
        # copy) costs a few microseconds per operator where torch's dispatch costs ~5-10. The
        # activations are kept: the H = 1 update back-propagates through them, so a step costs
        # one controller forward, and its backward is a few outer products written out here.
        x = z.detach().numpy()
        acts = [x]
        for i, (W, b) in enumerate(self._np):
            x = W @ x + b
            if i < len(self._np) - 1:
                x = np.maximum(x, 0.0)
            acts.append(x)
        self._last = (z, acts)
        return torch.from_numpy(x)

    def _manual_grads(
        self, acts: list[np.ndarray], v: np.ndarray, sgd_lr: float | None = None
    ) -> None:
        """d(v . pi_c(z)) / dp for every layer, given the cached activations (acts[i] is layer
        i's input, after the ReLU): stored in p.grad, or, with `sgd_lr`, applied at once as a
        plain SGD step (p -= lr * grad) on the parameters' memory."""
        for i in range(len(self._np) - 1, -1, -1):
            W, b = self._np[i]
            x, v_out = acts[i], v
            if i > 0:
                v = (v @ W) * (x > 0)  # back through the old weights, before the step
            if sgd_lr is None:  # into the persistent grad buffers: no 1 MB allocation a step
                gw, gb = self._grad_buffer(i)
                # torch's outer writes the same products 4x faster than NumPy's broadcast
                # multiply on 512 x 512 (one rounding each either way: bit for bit)
                if v_out.dtype == x.dtype == gw.dtype:
                    torch.outer(torch.from_numpy(v_out), torch.from_numpy(x), out=self._gw[i])
                else:
                    np.multiply(v_out[:, None], x[None, :], out=gw)
                gb[:] = v_out
            else:
                W -= sgd_lr * np.outer(v_out, x)
                b -= sgd_lr * v_out

    def _grad_buffer(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """NumPy views of layer i's .grad tensors, (re)attached if an optimiser's zero_grad
        or a backward pass replaced them."""
        m = self._linears[i]
        for p in (m.weight, m.bias):
            if p.grad is None or p.grad.shape != p.shape or p.grad.stride() != p.stride():
                p.grad = torch.zeros_like(p)
        if not hasattr(self, "_gw"):
            self._gw: dict[int, torch.Tensor] = {}
        self._gw[i] = m.weight.grad
        return m.weight.grad.numpy(), m.bias.grad.numpy()

    def _adam_step(self) -> None:
        """`self.opt.step()`, the same fused kernel called directly once the optimiser's state
        exists (torch.optim's wrapper costs ~0.2-0.3 ms a step around a ~0.2 ms kernel); the
        same tensors, the same arithmetic, bit for bit."""
        opt, cache = self.opt, getattr(self, "_adam_cache", None)
        params = opt.param_groups[0]["params"]
        if (
            cache is None
            or cache[0] is not opt
            or any(p.grad is not g for p, g in zip(params, cache[2]))
            or self.optimizer_name != "adam"
            or len(opt.param_groups) != 1
        ):
            opt.step()
            state = [opt.state.get(p, {}) for p in params]
            if all("exp_avg" in s for s in state) and opt.defaults.get("fused"):
                self._adam_cache = (
                    opt,
                    params,
                    [p.grad for p in params],
                    [s["exp_avg"] for s in state],
                    [s["exp_avg_sq"] for s in state],
                    [s["step"] for s in state],
                )
            return
        _, params, grads, exp_avgs, exp_avg_sqs, steps = cache
        group = opt.param_groups[0]
        beta1, beta2 = group["betas"]
        for step in steps:  # torch's _foreach_add_ costs ~40 us on these six scalars
            step.add_(1)
        # Adam's moments of a weight whose gradient stays 0 (a dead ReLU unit) decay into
        # subnormal floats, which x86 computes ~100x slower (with synthetic gradients that do
        # this, the kernel took 570 us a step instead of 190 on the paper's 2x512 controller).
        # Flushed to zero for the kernel only (this thread's FTZ/DAZ): a moment below 1.2e-38
        # moves no weight (lr * m / eps < 1e-33), so the weights are the same, bit for bit.
        # Afterwards it is switched off, not restored: torch has no getter, and only the
        # trainers, which step no controller, turn it on for a whole process.
        torch.set_flush_denormal(True)
        try:
            torch._fused_adam_(
                params,
                grads,
                exp_avgs,
                exp_avg_sqs,
                [],
                steps,
                amsgrad=group["amsgrad"],
                lr=group["lr"],
                beta1=beta1,
                beta2=beta2,
                weight_decay=group["weight_decay"],
                eps=group["eps"],
                maximize=group["maximize"],
                grad_scale=None,
                found_inf=None,
            )
        finally:
            torch.set_flush_denormal(False)

    def update(self, tr: Transition) -> None:
        self._window.append(tr)
        self._pending += 1
        if self._pending >= self.update_every:
            self._pending = 0
            if self.horizon == 1 and self.update_every == 1:
                self._step_last(tr)
            elif self.horizon == 1:
                self._step_batch(list(self._window)[-self.update_every :])
            else:
                self._step_window()
        if tr.boundary:
            self._window.clear()
            self._pending = 0
        self._last = None

    def _step_last(self, tr: Transition) -> None:
        """Algorithm 1: back-propagate -g (+ the leak's gradient) from this step's a_c."""
        assert self._last is not None, "act() must precede update()"
        _, acts = self._last
        g = tr.grad.numpy()
        if self.precondition == "gauss-newton":
            g = gauss_newton(tr.jacobian.numpy(), g, self.damping)
        v = -g + (2.0 * self.leak) * acts[-1] if self.leak else -g
        v = anti_windup(v, acts[-1], tr.low, tr.high, self.windup_gain)
        if self.max_step:  # a trust region on the gradient at a_c (action units for GN)
            v = np.clip(v, -self.max_step, self.max_step)
        if self.optimizer_name == "sgd":  # plain SGD: no optimiser object in the hot path
            self._manual_grads(acts, v, sgd_lr=self.lr)
            return
        self._manual_grads(acts, v)
        with torch.no_grad():
            self._adam_step()

    def _ac_gradient(
        self, g: torch.Tensor, ac: torch.Tensor, trs: list[Transition]
    ) -> torch.Tensor:
        v = -g + 2.0 * self.leak * ac if self.leak else -g
        if self.max_step:
            v = torch.clamp(v, -self.max_step, self.max_step)
        if any(t.low is None for t in trs):
            return v
        low, high = np.stack([t.low for t in trs]), np.stack([t.high for t in trs])
        out = anti_windup(v.numpy(), ac.numpy(), low, high, self.windup_gain)
        return torch.from_numpy(np.ascontiguousarray(out, dtype=np.float32))

    def _step_batch(self, trs: list[Transition]) -> None:
        z = torch.stack([t.z for t in trs])
        g = torch.stack([t.grad for t in trs])
        ac = self.net(z)
        self.opt.zero_grad(set_to_none=True)
        ac.backward(gradient=self._ac_gradient(g, ac.detach(), trs) / len(trs))
        self.opt.step()

    def _step_window(self) -> None:
        trs = list(self._window)[-self.horizon :]
        a0 = torch.stack([t.a0 for t in trs]).requires_grad_(True)
        targets = torch.stack([t.z_next for t in trs])
        with torch.enable_grad():
            zhat, loss = trs[0].z, 0.0
            for i in range(len(trs)):
                zhat = self.dynamics(zhat, a0[i])
                loss = loss + self.rho**i * ((zhat - targets[i]) ** 2).sum()
            (g,) = torch.autograd.grad(loss / len(trs), a0)
        z = torch.stack([t.z for t in trs])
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


def gauss_newton(J: np.ndarray, g: np.ndarray, damping: float) -> np.ndarray:
    """(J^T J + damping ||J||_2^2 I)^-1 g for J (D, A): the action step that would cancel the
    error if F were linear, damped in the directions the actuators barely move."""
    JtJ = J.T @ J
    scale = float(np.linalg.eigvalsh(JtJ)[-1])
    x = np.linalg.solve(JtJ + damping * max(scale, 1e-12) * np.eye(len(g), dtype=J.dtype), g)
    return x.astype(J.dtype, copy=False)


MODES = ("integral", "proportional", "gauss-newton", "gain")
"""The Jacobian controller's laws (see `JacobianController`)."""
GAIN_FLOOR = 0.1
"""`gain` mode: |a0| below this explains little of a step (normalised least squares)."""
GAIN_LIMIT = 9.0
"""`gain` mode: |k| at most this (a gain of 0.1 needs k = 9)."""


class JacobianController:
    """Theorem 1's law a_c = -eta (dF/da)^T e, with eta = eta_frac / ||dF/da||_2^2.

    The theorem needs eta < 1/L^2 (L bounds ||dF/da||); the bound is taken at each step from
    the current Jacobian. `integral` accumulates the law over steps, `a_c <- (1 - leak) a_c -
    eta J^T e` (a discrete gradient flow on ||e||^2 that cancels a persistent perturbation);
    `proportional` applies it to the last error only (partial compensation, no memory);
    `gauss-newton` accumulates `-eta (J^T J + damping ||J||^2 I)^-1 J^T e` instead, which moves
    every action direction at the same rate (the plain law corrects a direction in proportion to
    its squared singular value, so weak actuators adapt slowly); `gain` takes the same
    Gauss-Newton step in action space but keeps it as one gain per actuator, `a_c = k * a0`,
    moving `k_i` by the normalised least-squares share of the step that `a0_i` explains
    (`eta dA_i a0_i / (a0_i^2 + gain_floor^2)`): a weakened actuator's `1 / g - 1` is learned
    once and applies to every action the base policy takes, large or small.
    """

    name = "jacobian"
    needs_grad = False
    needs_jacobian = True

    def __init__(
        self,
        action_dim: int,
        eta: float = 0.5,
        mode: str = "integral",
        leak: float = 0.01,
        damping: float = 0.1,
    ):
        if mode not in MODES:
            raise ValueError(f"mode={mode!r}; accepted: {', '.join(map(repr, MODES))}")
        self.eta_frac, self.mode, self.leak, self.damping = eta, mode, leak, damping
        self.acts_on_a0 = mode == "gain"
        """`act` is given a0 (BoundedController passes it)."""
        self.ac = torch.zeros(action_dim)
        self.k = torch.zeros(action_dim)
        """`gain` mode: a_c = k * a0."""
        self._a0: torch.Tensor | None = None

    def act(self, z: torch.Tensor, a0: torch.Tensor | None = None) -> torch.Tensor:
        """`a0`: the base action as executed (`BoundedController` clips it to the bound)."""
        if self.mode == "gain":
            self._a0 = a0 if a0 is not None else torch.zeros_like(self.k)
            return self.k * self._a0
        return self.ac

    def _update_gain(self, tr: Transition) -> None:
        """One Gauss-Newton step in action space, kept as per-actuator gains (anti-windup: a
        gain does not grow where its correction is already at the usable range's end)."""
        J = tr.jacobian.numpy()
        step = -self.eta_frac * gauss_newton(J, J.T @ tr.error.numpy(), self.damping)
        a0 = (self._a0 if self._a0 is not None else tr.a0).numpy()  # what the gain multiplied
        dk = step * a0 / (a0 * a0 + GAIN_FLOOR**2)
        k = self.k.numpy()
        if tr.low is not None:
            ac = k * a0
            outward = ((ac >= tr.high) & (dk * a0 > 0)) | ((ac <= tr.low) & (dk * a0 < 0))
            dk = np.where(outward, 0.0, dk)
        k = (1.0 - self.leak) * k + dk
        self.k = torch.from_numpy(np.clip(k, -GAIN_LIMIT, GAIN_LIMIT).astype(np.float32))

    def update(self, tr: Transition) -> None:
        if self.mode == "gain":
            self._update_gain(tr)
            return
        J = tr.jacobian
        if self.mode == "gauss-newton":
            Jn, gte = J.numpy(), (J.T @ tr.error).numpy()
            step = torch.from_numpy(-self.eta_frac * gauss_newton(Jn, gte, self.damping))
        else:
            norm2 = float(torch.linalg.matrix_norm(J, ord=2)) ** 2
            step = -(self.eta_frac / max(norm2, 1e-12)) * (J.T @ tr.error)
        if tr.low is not None:  # anti-windup: the state is the usable a_c, and it does not
            # integrate outwards where that is at the range's end (the action saturates)
            low, high = torch.from_numpy(tr.low), torch.from_numpy(tr.high)
            ac = torch.minimum(torch.maximum(self.ac, low), high)
            outward = ((ac >= high) & (step > 0)) | ((ac <= low) & (step < 0))
            step = torch.where(outward, torch.zeros_like(step), step)
        else:
            ac = self.ac
        if self.mode in ("integral", "gauss-newton"):
            self.ac = (1.0 - self.leak) * ac + step
        else:
            self.ac = step
        if tr.low is not None:  # the state never leaves the usable range (a tiny dF/da makes
            self.ac = torch.minimum(torch.maximum(self.ac, low), high)  # eta / |J|^2 huge)
        if tr.boundary and self.mode == "proportional":
            self.ac = torch.zeros_like(self.ac)

    def reset(self) -> None:
        self.ac = torch.zeros_like(self.ac)
        self.k = torch.zeros_like(self.k)

    def state(self) -> torch.Tensor:
        return torch.cat([self.ac, self.k])

    def load_state(self, state: torch.Tensor) -> None:
        n = len(self.ac)
        self.ac, self.k = state[:n].clone(), state[n:].clone()


class IdentifyController:
    """Indirect adaptation: the world model identifies the weakness, the correction cancels it.

    Under per-actuator gains G the body receives `G a` for the executed action `a = clip(a0) +
    a_c`, so to first order `z' - F(z, a0) = J (G a - clip(a0))` with `J = dF/da`. Each step adds
    that equation, `(J diag(a)) G = e + J clip(a0)`, to a least squares over the steps so far,
    forgetting older ones by `forgetting` per step and pulled towards G = 1 by `ridge`; the
    identified gains (at least `gain_floor`) give `a_c = clip(a0) (1 / G - 1)`, which the usable
    range then caps. Nothing integrates the error, so nothing winds up; the identified gains are
    the adapted state and carry across episodes."""

    name = "identify"
    needs_grad = False
    needs_jacobian = True
    acts_on_a0 = True

    def __init__(
        self,
        action_dim: int,
        bound: float,
        forgetting: float = 0.98,
        ridge: float = 0.01,
        gain_floor: float = 0.15,
    ):
        self.n, self.bound = action_dim, float(bound)
        self.forgetting, self.ridge, self.gain_floor = forgetting, ridge, gain_floor
        self.reset()

    @property
    def gains(self) -> np.ndarray:
        """The identified gains, (A,)."""
        return self._g.copy()

    def act(self, z: torch.Tensor, a0: torch.Tensor | None = None) -> torch.Tensor:
        a0c = np.zeros(self.n) if a0 is None else a0.numpy().astype(np.float64)
        executed = np.clip(a0c / self._g, -self.bound, self.bound)  # within the usable range
        self._acted = (a0c, executed)
        return torch.from_numpy((executed - a0c).astype(np.float32))

    def update(self, tr: Transition) -> None:
        if self._acted is None:
            return
        a0c, a = self._acted
        self._acted = None
        J = tr.jacobian.numpy().astype(np.float64)
        M = J * a[None, :]
        y = tr.error.numpy().astype(np.float64) + J @ a0c
        f = self.forgetting
        self._A = f * self._A + M.T @ M
        self._b = f * self._b + M.T @ y
        d = self.ridge * float(np.trace(self._A)) / self.n + 1e-12
        g = np.linalg.solve(self._A + d * np.eye(self.n), self._b + d)
        if np.all(np.isfinite(g)):
            self._g = np.clip(g, self.gain_floor, 1.0 / self.gain_floor)

    def reset(self) -> None:
        self._A = np.zeros((self.n, self.n))
        self._b = np.zeros(self.n)
        self._g = np.ones(self.n)
        self._acted: tuple[np.ndarray, np.ndarray] | None = None

    def state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self._A.copy(), self._b.copy(), self._g.copy()

    def load_state(self, state) -> None:
        A, b, g = state
        self._A, self._b, self._g = A.copy(), b.copy(), g.copy()
        self._acted = None


def undo_perturbation(action: np.ndarray, state) -> np.ndarray:
    """The executed action whose perturbed effect `apply_perturbation(., state)` is `action`:
    the gains divided out, the rotation and the swap undone (a curl field is not undone: it
    acts on the velocity, not the command). (A,) -> (A,) float64."""
    u = np.asarray(action, dtype=np.float64)
    g = state.gains
    # a dead actuator (gain 0, as the panel's sliders allow): all it can get, none if unused
    dead = np.where(u == 0.0, 0.0, np.copysign(np.inf, u))
    u = np.divide(u, g, out=dead, where=g > 1e-9)
    if state.angle_deg != 0.0:
        th = -np.deg2rad(state.angle_deg)
        c, s = np.cos(th), np.sin(th)
        u = u.copy()
        u[:2] = (c * u[0] - s * u[1], s * u[0] + c * u[1])
    if state.permutation is not None:
        a = np.empty_like(u)
        a[state.permutation] = u
        u = a
    return u


class OracleController(_Stateless):
    """The ceiling: a controller told the perturbation in force (no world model, nothing
    learned). a_c = undo(clip(a0)) - clip(a0), so that the perturbed body receives exactly the
    base action; `BoundedController` then keeps it within the usable range, which is the best
    any correction of the executed action can do within the action bound. A weakness too deep
    for the bound (gain 0.2 needs 5x the command) stays uncorrected, as it would for every
    adaptive controller."""

    name = "oracle"
    needs_grad = False
    needs_jacobian = False
    acts_on_a0 = True

    def __init__(self, action_dim: int, bound: float, perturbation_now: Callable[[], object]):
        self.bound = float(bound)
        self._now = perturbation_now
        """The `PerturbationState` of the step being acted on (the session's)."""
        self._zero = torch.zeros(action_dim)

    def act(self, z: torch.Tensor, a0: torch.Tensor | None = None) -> torch.Tensor:
        if a0 is None:
            return self._zero
        a = a0.numpy().astype(np.float64)  # already clipped to the bound by BoundedController
        executed = np.clip(undo_perturbation(a, self._now()), -self.bound, self.bound)
        return torch.from_numpy((executed - a).astype(np.float32))


class BoundedController:
    """Any controller, bounded by construction: the one form in which the session uses them.

    - `act(z, a0)` projects the inner controller's raw output onto `usable_range(a0, bound)`:
      every component of a_c stays within `2 bound`, and none leaves what the executed action
      `clip(a0, -bound, bound) + a_c` can use.
    - `update` hands the inner controller that range (`Transition.low/high`), which its own
      update uses against windup (`anti_windup`; the Jacobian law clips its state to it).
    - The divergence guard: a raw output that is non-finite or beyond `guard * bound` restores
      the last good state (one that ran `good_after` updates without an event since it was
      taken; the initial state at first), never zeros, and counts the event in `resets`.

    What an episode end does is the session's rule (see `rwm_lab.sim.session`): nothing here
    but the inner controller's transient state, through `Transition.boundary`.
    """

    def __init__(self, inner: Controller, bound: float, guard: float = 5.0, good_after: int = 200):
        self.inner, self.bound = inner, float(bound)
        self.limit = guard * self.bound
        self.good_after = good_after
        self.resets = 0
        """Divergence-guard events so far."""
        self.event: str | None = None
        """Why the guard acted in the last `act` or `restore`, else None."""
        self._good = self._candidate = inner.state()
        self._clean = 0
        self._low = self._high = None
        self._zero = inner.act(None) if isinstance(inner, NoController) else None
        """No Adaptation's a_c (a constant zero: nothing to bound, nothing to guard)."""

    def __getattr__(self, name: str):  # the inner controller's own attributes (net, set_lr, ...)
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)

    @property
    def name(self) -> str:
        return self.inner.name

    @property
    def needs_grad(self) -> bool:
        return self.inner.needs_grad

    @property
    def needs_jacobian(self) -> bool:
        return self.inner.needs_jacobian

    def _healthy(self, raw: np.ndarray) -> bool:
        return bool(np.abs(raw).max(initial=0.0) <= self.limit)  # False for a NaN or inf

    def act(self, z: torch.Tensor, a0: torch.Tensor | None = None) -> torch.Tensor:
        self.event = None
        if self._zero is not None:  # No Adaptation: a_c = 0 lies in every usable range
            return self._zero
        args = (z,)
        if getattr(self.inner, "acts_on_a0", False):  # a correction proportional to a0
            args = (z, None if a0 is None else a0.clamp(-self.bound, self.bound))
        raw = self.inner.act(*args).numpy()
        if not self._healthy(raw):
            what = "non-finite" if not np.isfinite(raw).all() else "runaway"
            self.restore(f"{what} correction a_c (max |a_c| {np.abs(raw).max():.3g})")
            raw = self.inner.act(*args).numpy()
            if not self._healthy(raw):  # the saved state fails too: back to the initial one
                self.inner.reset()
                self._good = self._candidate = self.inner.state()
                raw = self.inner.act(*args).numpy()
        a0n = np.zeros_like(raw) if a0 is None else a0.numpy()
        self._low, self._high = usable_range(a0n, self.bound)
        ac = np.clip(raw, self._low, self._high).astype(raw.dtype, copy=False)
        return torch.from_numpy(ac)

    def update(self, tr: Transition) -> None:
        if self._low is not None:
            tr.low, tr.high = self._low, self._high
        self.inner.update(tr)
        self._clean += 1
        if self._clean >= self.good_after:  # the candidate ran clean: it is the last good one
            self._good, self._candidate, self._clean = self._candidate, self.inner.state(), 0

    def restore(self, reason: str) -> None:
        """The divergence guard: the last good state back, the event counted."""
        self.inner.load_state(self._good)
        self._candidate, self._clean = self._good, 0
        self.resets += 1
        self.event = reason

    def reset(self) -> None:
        """Back to the initial state (a user's reset: not a guard event)."""
        self.inner.reset()
        self._good = self._candidate = self.inner.state()
        self._clean = 0
