"""RWM's per-step fast path, fenced off from the math it speeds up.

`RWMController` (rwm_lab.core.controllers.rwm) is written against autograd: with `fast=False`
it runs `net(z)`, `backward` and `optimizer.step()`, the reference. With `fast=True` (the
default) it runs the same arithmetic through this module:

- `NumpyMLP`: one sample through the small ReLU MLP pi_c in NumPy, on the parameters' own
  memory (views, no copy: torch's per-operator dispatch costs more than the arithmetic at these
  sizes), keeping the activations; the backward is a few outer products written out here, into
  the parameters' `.grad` or, for plain SGD, applied in place.
- `FusedAdam`: `optimizer.step()` of a fused torch Adam, calling the fused kernel directly once
  the optimiser's state exists (torch.optim's wrapper costs ~0.2-0.3 ms around a ~0.2 ms
  kernel). The kernel is torch's private `torch._fused_adam_`: `fused_adam_` is the one place
  that calls it, and tests/test_fast_update.py fails when its schema or its result changes.
- `flushed_denormals`: the kernel runs with denormals flushed to zero (see there).

tests/test_rwm.py holds the fast path equal to the reference (weights after many updates).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import torch
from torch import nn

FUSED_ADAM_SCHEMA = (
    "aten::_fused_adam_(Tensor(a!)[] self, Tensor(b!)[] grads, Tensor(c!)[] exp_avgs, "
    "Tensor(d!)[] exp_avg_sqs, Tensor(e!)[] max_exp_avg_sqs, Tensor[] state_steps, *, "
    "float lr, float beta1, float beta2, float weight_decay, float eps, bool amsgrad, "
    "bool maximize, Tensor? grad_scale=None, Tensor? found_inf=None) -> ()"
)
"""The schema of torch's private kernel that `fused_adam_` is written against."""

_TINY = np.array([1 << 20], np.uint32).view(np.float32)  # a subnormal float32 (~1.5e-39),
# made from its bits: a conversion from 1e-39 would give 0 where denormals are flushed
_ONE = np.array([1.0], np.float32)


def denormals_flushed() -> bool:
    """Whether this thread flushes denormal floats to zero (torch.set_flush_denormal has no
    getter: a subnormal times one is zero only then; ~1 us)."""
    return float(np.multiply(_TINY, _ONE)[0]) == 0.0


@contextmanager
def flushed_denormals() -> Iterator[None]:
    """Denormals flushed to zero inside, and this thread's setting as it was afterwards.

    Adam's moments of a weight whose gradient stays 0 (a dead ReLU unit) decay into subnormal
    floats, which x86 computes ~100x slower (with synthetic gradients that do this, the kernel
    took 570 us a step instead of 190 on the paper's 2x512 controller). A moment below 1.2e-38
    moves no weight (lr * m / eps < 1e-33), so the weights are the same, bit for bit. A process
    set up by `configure_process` already flushes them: then nothing is switched."""
    if denormals_flushed():
        yield
        return
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(False)


def fused_adam_(
    params: list[torch.Tensor],
    grads: list[torch.Tensor],
    exp_avgs: list[torch.Tensor],
    exp_avg_sqs: list[torch.Tensor],
    steps: list[torch.Tensor],
    group: dict,
) -> None:
    """One Adam step in place by torch's fused kernel, with the hyper-parameters of an
    optimiser's param group (`lr`, `betas`, `weight_decay`, `eps`, `amsgrad`, `maximize`;
    no amsgrad state is passed). `steps` are the per-parameter step counts, already advanced."""
    beta1, beta2 = group["betas"]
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


class FusedAdam:
    """`opt.step()` for a `torch.optim.Adam(fused=True)`, the same kernel on the same tensors
    called directly once the optimiser's state exists: the same arithmetic, bit for bit."""

    def __init__(self):
        self._cache: tuple | None = None

    def step(self, opt: torch.optim.Optimizer) -> None:
        params = opt.param_groups[0]["params"]
        cache = self._cache
        if (
            cache is None
            or cache[0] is not opt
            or any(p.grad is not g for p, g in zip(params, cache[1], strict=True))
        ):
            with flushed_denormals():
                opt.step()
            self._cache = self._state_of(opt, params)
            return
        _, grads, exp_avgs, exp_avg_sqs, steps = cache
        for step in steps:  # torch's _foreach_add_ costs ~40 us on these six scalars
            step.add_(1)
        with flushed_denormals():
            fused_adam_(params, grads, exp_avgs, exp_avg_sqs, steps, opt.param_groups[0])

    @staticmethod
    def _state_of(opt: torch.optim.Optimizer, params: list[torch.Tensor]) -> tuple | None:
        """The tensors the kernel works on, once `opt` holds them (None: keep calling step)."""
        state = [opt.state.get(p, {}) for p in params]
        if (
            len(opt.param_groups) != 1
            or not opt.defaults.get("fused")
            or opt.defaults.get("amsgrad")
            or not all("exp_avg" in s for s in state)
        ):
            return None
        return (
            opt,
            [p.grad for p in params],
            [s["exp_avg"] for s in state],
            [s["exp_avg_sq"] for s in state],
            [s["step"] for s in state],
        )


class NumpyMLP:
    """One-sample forward of a ReLU MLP of `nn.Linear` layers in NumPy, on the parameters' own
    memory, and its hand-written backward (`grads`, or `sgd_step` applied in place)."""

    def __init__(self, net: nn.Sequential):
        self.linears = [m for m in net if isinstance(m, nn.Linear)]
        # NumPy views of the parameters (shared memory: optimiser steps and load_state_dict,
        # which copy in place, show through; so do the in-place SGD steps made here)
        self.params = [(m.weight.detach().numpy(), m.bias.detach().numpy()) for m in self.linears]
        self._gw: dict[int, torch.Tensor] = {}

    def forward(self, x: np.ndarray) -> list[np.ndarray]:
        """(in,) -> the activations: acts[i] is layer i's input (after the ReLU), acts[-1] the
        output."""
        acts = [x]
        last = len(self.params) - 1
        for i, (W, b) in enumerate(self.params):
            x = W @ x + b
            if i < last:
                x = np.maximum(x, 0.0)
            acts.append(x)
        return acts

    def grads(self, acts: list[np.ndarray], v: np.ndarray) -> None:
        """d(v . out) / dp for every parameter at the activations `acts`, into p.grad."""
        self._backward(acts, v, None)

    def sgd_step(self, acts: list[np.ndarray], v: np.ndarray, lr: float) -> None:
        """p -= lr * d(v . out) / dp for every parameter, in place."""
        self._backward(acts, v, lr)

    def _backward(self, acts: list[np.ndarray], v: np.ndarray, sgd_lr: float | None) -> None:
        for i in range(len(self.params) - 1, -1, -1):
            W, b = self.params[i]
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
        m = self.linears[i]
        for p in (m.weight, m.bias):
            if p.grad is None or p.grad.shape != p.shape or p.grad.stride() != p.stride():
                p.grad = torch.zeros_like(p)
        self._gw[i] = m.weight.grad
        return m.weight.grad.numpy(), m.bias.grad.numpy()
