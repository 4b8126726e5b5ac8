"""The ceiling: a controller told the perturbation in force."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from rwm_lab.core.controllers.base import Stateless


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


class OracleController(Stateless):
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
