"""The one way a rollout steps a body: an environment seen through an actuator perturbation.

`PerturbedEnv(env, perturbation)` hands each executed action to `core.perturb` before the
physics: `a_eff = G R a` (per-actuator gains, a rotation of the planar action, an actuator swap)
and, for a body that has one, the curl force field (`env.curl`). The perturbation is a schedule
(`core.perturb.Perturbation`, read at the wrapper's own agent-step count), a fixed
`PerturbationState` (`hold`, `set_gains`), or none (the identity: the action as it is).

The session, every trainer, the world-model collection and the point mass's fit of F step
their bodies through it (`tests/test_rollout_path.py`), so "the body executes a with gains g"
means one thing everywhere. Every attribute it does not define is the wrapped env's.
"""

from __future__ import annotations

import numpy as np

from rwm_lab.core.perturb import Perturbation, PerturbationState, apply_perturbation


def fixed_state(gains, angle_deg: float = 0.0, curl: float = 0.0) -> PerturbationState:
    """A perturbation held fixed: gains (A,) factors 1 + p, a rotation and a curl field."""
    g = np.asarray(gains, dtype=np.float64)
    on = bool(np.any(g != 1.0) or angle_deg != 0.0 or curl != 0.0)
    return PerturbationState(g, float(angle_deg), on, 0 if on else -1, curl=float(curl))


def identity_state(action_dim: int) -> PerturbationState:
    """No perturbation: unit gains, no rotation, no field."""
    return PerturbationState(np.ones(action_dim), 0.0, False, -1)


class PerturbedEnv:
    """`env` whose every step passes the action through a perturbation (module docstring)."""

    def __init__(self, env, perturbation: Perturbation | PerturbationState | None = None):
        if isinstance(env, PerturbedEnv):
            raise TypeError("PerturbedEnv: the env is wrapped already; accepted: a bare env")
        self.env = env
        self.steps = 0
        """Agent steps made through the wrapper: the schedule's clock."""
        self.effective_action: np.ndarray | None = None
        """What the actuators received at the last step (after the perturbation)."""
        self._schedule: Perturbation | None = None
        self._fixed = identity_state(env.action_dim)
        if isinstance(perturbation, Perturbation):
            self._schedule = perturbation
        elif perturbation is not None:
            self.hold(perturbation)

    def __getattr__(self, name: str):
        if name == "env":  # not set yet (unpickling, a failed __init__): no recursion
            raise AttributeError(name)
        return getattr(self.env, name)

    # ---- the perturbation ------------------------------------------------------------------
    def perturbation_now(self) -> PerturbationState:
        """The perturbation the next step applies."""
        if self._schedule is not None:
            return self._schedule.state(self.steps)
        return self._fixed

    def hold(self, state: PerturbationState | None) -> None:
        """Hold `state` (None: the identity) from the next step on, in place of any schedule."""
        if state is not None and np.shape(state.gains) != (self.env.action_dim,):
            raise ValueError(
                f"perturbation gains of shape {np.shape(state.gains)}; accepted: "
                f"({self.env.action_dim},), one per actuator"
            )
        self._schedule = None
        self._fixed = identity_state(self.env.action_dim) if state is None else state

    def set_gains(self, gains: np.ndarray | None) -> None:
        """Hold per-actuator gains (factors 1 + p; None: all 1) from the next step on."""
        self.hold(None if gains is None else fixed_state(gains))

    # ---- the Env interface -----------------------------------------------------------------
    def reset(self, seed: int | None = None) -> np.ndarray:
        """The wrapped env's reset (the perturbation and its clock carry on)."""
        return self.env.reset(seed)

    def step(
        self, action: np.ndarray, state: PerturbationState | None = None
    ) -> tuple[np.ndarray, float, bool, dict]:
        """Execute `action` perturbed by `state` (default: `perturbation_now()`), one agent step.

        The session passes the state it drew before its controller acted (the oracle is told
        it); everyone else lets the wrapper read its own. The clock advances even if the
        physics diverges (`SimulationDiverged` goes up unchanged)."""
        if state is None:
            state = self.perturbation_now()
        effective = apply_perturbation(action, state)
        self.effective_action = effective
        if hasattr(self.env, "curl"):  # a velocity-dependent force field, applied by the body
            self.env.curl = state.curl
        self.steps += 1
        return self.env.step(effective)

    def physics_step(self, action: np.ndarray, state: PerturbationState | None = None):
        """`env.physics_step` (raw MuJoCo, no task) of the perturbed action; the state after."""
        effective = apply_perturbation(action, self.perturbation_now() if state is None else state)
        self.effective_action = effective
        return self.env.physics_step(effective)


def as_perturbed(env) -> PerturbedEnv:
    """`env` seen through the rollout wrapper, without a perturbation (itself if wrapped)."""
    return env if isinstance(env, PerturbedEnv) else PerturbedEnv(env)
