"""NumPy mirrors of small frozen networks for the per-step hot path.

RWM needs, every agent step, `zhat = F(z, a0)` and `g = dL/da0` for one sample. Through torch
that is a forward with a graph and an autograd backward of a few dozen tiny operators, each paying
torch's per-operator dispatch, which costs more than the arithmetic at these sizes. The same
forward and vector-Jacobian product written in NumPy on the same weights (shared memory, no copy)
took RWM's overhead on the walker from 1.48x to ~1.1x the time of No Adaptation (`rwm-lab bench`,
README "Speed"); that it equals autograd is a test. The mirror reads the torch parameters in
place, so an agent that keeps training (the online baseline) is mirrored as it changes.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from rwm_lab.core.simnorm import SimNorm

LN_EPS = 1e-5


def _np(t: torch.Tensor) -> np.ndarray:
    """A NumPy view of a CPU float32 tensor (no copy: later in-place changes show through)."""
    if t.device.type != "cpu" or t.dtype != torch.float32:
        raise ValueError(f"the NumPy mirror needs CPU float32 weights, got {t.dtype} on {t.device}")
    return t.detach().numpy()


class _Layer:
    """Linear, then optionally LayerNorm and an activation (silu, mish, simnorm or none)."""

    def __init__(self, layer: nn.Module):
        self.W, self.b = _np(layer.weight), _np(layer.bias)
        self.inv_n = np.float32(1.0 / self.W.shape[0])
        ln = getattr(layer, "ln", None)
        self.ln = None if ln is None else (_np(ln.weight), _np(ln.bias))
        if ln is not None and (ln.eps != LN_EPS or ln.weight.ndim != 1):
            raise ValueError("the NumPy mirror supports LayerNorm(eps=1e-5) over the last axis")
        act = getattr(layer, "act", None)
        if getattr(layer, "dropout", None) is not None and layer.training:
            raise ValueError("the NumPy mirror is for inference: put the network in eval mode")
        if act is None:
            self.act, self.group = "none", 0
        elif isinstance(act, nn.SiLU):
            self.act, self.group = "silu", 0
        elif isinstance(act, nn.Mish):
            self.act, self.group = "mish", 0
        elif isinstance(act, SimNorm):
            self.act, self.group = "simnorm", act.dim
        else:
            raise ValueError(
                f"the NumPy mirror has no activation {type(act).__name__}; "
                "accepted: SiLU, Mish, SimNorm"
            )

    def forward(self, x: np.ndarray) -> tuple[np.ndarray, tuple]:
        h = self.W @ x + self.b
        xh = rstd = None
        if self.ln is not None:  # sums and dots: ndarray.mean's Python wrapper costs ~10 us
            d = h - h.sum() * self.inv_n
            rstd = 1.0 / np.sqrt(np.dot(d, d) * self.inv_n + LN_EPS)
            xh = d * rstd
            h = xh * self.ln[0] + self.ln[1]
        if self.act == "silu":
            s = 1.0 / (1.0 + np.exp(-h))
            return h * s, (h, xh, rstd, s)
        if self.act == "mish":
            t = np.tanh(np.logaddexp(0.0, h))
            return h * t, (h, xh, rstd, t)
        if self.act == "simnorm":
            g = h.reshape(-1, self.group)
            e = np.exp(g - g.max(axis=1, keepdims=True))
            s = e / e.sum(axis=1, keepdims=True)
            return s.reshape(-1), (h, xh, rstd, s)
        return h, (h, xh, rstd, None)

    def tangent(self, T: np.ndarray, cache: tuple, cols: slice | None = None) -> np.ndarray:
        """d out = (d out / d x) T for the k tangent columns of T (in, k): (out, k); with
        `cols`, T is the identity's columns `cols` and is not formed."""
        h, xh, rstd, s = cache
        T = self.W[:, cols] if cols is not None else self.W @ T
        if self.ln is not None:
            T = rstd * (T - T.mean(axis=0) - xh[:, None] * (xh @ T) * self.inv_n)
            T = T * self.ln[0][:, None]
        if self.act == "silu":
            return T * (s * (1.0 + h * (1.0 - s)))[:, None]
        if self.act == "mish":
            sig = 1.0 / (1.0 + np.exp(-h))
            return T * (s + h * sig * (1.0 - s * s))[:, None]
        if self.act == "simnorm":
            Tg = T.reshape(-1, self.group, T.shape[1])
            sg = s[:, :, None]
            return (sg * (Tg - (Tg * sg).sum(axis=1, keepdims=True))).reshape(T.shape)
        return T

    def backward(self, v: np.ndarray, cache: tuple, cols: slice | None) -> np.ndarray:
        """v . d out / d x (only the input columns `cols`, when given)."""
        h, xh, rstd, s = cache
        if self.act == "silu":
            v = v * (s * (1.0 + h * (1.0 - s)))
        elif self.act == "mish":
            sig = 1.0 / (1.0 + np.exp(-h))
            v = v * (s + h * sig * (1.0 - s * s))
        elif self.act == "simnorm":
            vg = v.reshape(-1, self.group)
            v = (s * (vg - (vg * s).sum(axis=1, keepdims=True))).reshape(-1)
        if self.ln is not None:
            vy = v * self.ln[0]
            v = rstd * (vy - vy.sum() * self.inv_n - xh * (np.dot(vy, xh) * self.inv_n))
        W = self.W if cols is None else self.W[:, cols]
        return v @ W


class MLPMirror:
    """One-sample forward and vector-Jacobian product of a frozen `world_model.mlp`."""

    def __init__(self, net: nn.Sequential):
        self.layers = [_Layer(layer) for layer in net]
        self._caches: list[tuple] = []

    def forward(self, x: np.ndarray) -> np.ndarray:
        """(in,) -> (out,), keeping what `vjp` needs."""
        self._caches = []
        for layer in self.layers:
            x, cache = layer.forward(x)
            self._caches.append(cache)
        return x

    def jacobian(self, cols: slice) -> np.ndarray:
        """d out / d x[cols] at the last `forward` (forward mode: the k columns ride along):
        (out, k)."""
        T = self.layers[0].tangent(None, self._caches[0], cols)
        for layer, cache in zip(self.layers[1:], self._caches[1:], strict=True):
            T = layer.tangent(T, cache)
        return T

    def vjp(self, v: np.ndarray, cols: slice | None = None) -> np.ndarray:
        """v . d out / d x at the last `forward`, restricted to the input columns `cols`."""
        for i in range(len(self.layers) - 1, -1, -1):
            v = self.layers[i].backward(v, self._caches[i], cols if i == 0 else None)
        return v


class FastDynamics:
    """F(z, a) for one sample in NumPy: `predict` and then, for RWM, `action_grad` = dL/da of
    L = ||F(z, a) - z_next||^2 at that prediction.

    F(z, a) = W_out (u + mlp([u, a])) with u = W_in z: the residual and the two maps are optional
    (TD-MPC2's F is the bare mlp; the humanoid's state model uses all three)."""

    def __init__(
        self,
        net: nn.Sequential,
        latent_dim: int,
        action_dim: int,
        w_in: torch.Tensor | None = None,
        w_out: torch.Tensor | None = None,
        residual: bool = False,
    ):
        self.mlp = MLPMirror(net)
        self._cols = slice(latent_dim, latent_dim + action_dim)
        self._w_in = None if w_in is None else _np(w_in)
        self._w_out = None if w_out is None else _np(w_out)
        self._residual = residual
        self._zhat: np.ndarray | None = None

    @classmethod
    def from_model(cls, model) -> FastDynamics:
        """The mirror of a world model's F, from its `dynamics_parts()` (the keyword arguments
        of this constructor); ValueError if its weights are not CPU float32."""
        return cls(**model.dynamics_parts())

    def predict(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """zhat = F(z, a): (D,), (A,) -> (D,)."""
        u = z.numpy()
        if self._w_in is not None:
            u = u @ self._w_in
        y = self.mlp.forward(np.concatenate([u, a.numpy()]))
        if self._residual:
            y = u + y
        if self._w_out is not None:
            y = y @ self._w_out
        self._zhat = y
        return torch.from_numpy(y)

    def action_grad(self, z_next: torch.Tensor) -> torch.Tensor:
        """g = d ||zhat - z_next||^2 / da at the last `predict`: (A,)."""
        if self._zhat is None:
            raise RuntimeError("predict() must precede action_grad()")
        v = 2.0 * (self._zhat - z_next.numpy())
        if self._w_out is not None:
            v = self._w_out @ v
        return torch.from_numpy(self.mlp.vjp(v, self._cols))

    def action_jacobian(self) -> torch.Tensor:
        """dF/da at the last `predict`: (D, A)."""
        if self._zhat is None:
            raise RuntimeError("predict() must precede action_jacobian()")
        J = self.mlp.jacobian(self._cols)
        if self._w_out is not None:
            J = self._w_out.T @ J
        return torch.from_numpy(np.ascontiguousarray(J))
