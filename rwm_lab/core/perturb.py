"""Actuator perturbations, applied on the environment side (never seen by a controller).

`a_eff = G (a0 + ac)`: per-actuator gains `G = diag(1 + p)` (paper section 5.3) and, for planar
bodies, a rotation of the action by an angle or a curl force field (a force perpendicular to the
velocity, which the environment applies: `PerturbationState.curl`). Error-clamp trials
(`PerturbationState.clamp`) follow an ON period: the perturbation is off and the adaptation
update sees zero error, so what was learned can only decay (retention). The schedule is a function of the seed and the
step count alone, so runs with different controllers and the same seed meet the same
perturbation; a manual set/clear (the live panel) overrides the schedule while it is set.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rwm_lab.config.scene import PerturbationConfig


@dataclass(frozen=True)
class PerturbationState:
    gains: np.ndarray
    """(A,) factors 1 + p_j applied to each actuator."""
    angle_deg: float
    """Rotation of the 2-D action, degrees (0 when unused)."""
    on: bool
    """Whether a perturbation is active (scheduled ON period or manual)."""
    cycle: int
    """Index of the ON/OFF cycle (-1 before the first ON period)."""
    permutation: np.ndarray | None = None
    """(A,) actuator j receives command permutation[j] (a swap), or None."""
    curl: float = 0.0
    """Strength b of a curl force field f = b (-v_y, v_x), N s/m (0 when unused)."""
    clamp: bool = False
    """An error-clamp step: the adaptation update sees zero error."""


def apply_perturbation(action: np.ndarray, state: PerturbationState) -> np.ndarray:
    """(A,) executed action -> (A,) effective action `G R a`."""
    a = np.asarray(action, dtype=np.float64)
    if state.permutation is not None:
        a = a[state.permutation]
    if state.angle_deg != 0.0:
        th = np.deg2rad(state.angle_deg)
        c, s = np.cos(th), np.sin(th)
        a = a.copy()
        a[:2] = (c * a[0] - s * a[1], s * a[0] + c * a[1])
    return a * state.gains


class Perturbation:
    """A seeded schedule of gains/rotation plus a manual override."""

    def __init__(self, config: PerturbationConfig, actuator_names: tuple[str, ...], seed: int):
        if config.gains and len(config.gains) != len(actuator_names):
            raise ValueError(
                f"perturbation.gains has {len(config.gains)} factors; accepted: one per actuator "
                f"({', '.join(actuator_names)})"
            )
        unknown = [n for n in (*config.actuators, *config.swap) if n not in actuator_names]
        if unknown:
            raise ValueError(
                f"perturbation.actuators: unknown actuator(s) {unknown}; "
                f"accepted: {', '.join(actuator_names)}"
            )
        self.config = config
        self.actuator_names = actuator_names
        self.seed = seed
        n = len(actuator_names)
        self.mask = (
            np.array([name in config.actuators for name in actuator_names])
            if config.actuators
            else np.ones(n, bool)
        )
        self.permutation = None
        if config.swap:
            perm = np.arange(n)
            for a, b in zip(config.swap[::2], config.swap[1::2]):
                i, j = actuator_names.index(a), actuator_names.index(b)
                perm[i], perm[j] = perm[j], perm[i]
            self.permutation = perm
        self._manual: PerturbationState | None = None
        self._cycles: list[tuple[int, int, int]] = []  # (on_start, on_end, off_end)
        self._gains_config: PerturbationConfig | None = None
        self._gains_of: dict[int, np.ndarray] = {}
        self._drift = np.zeros(n)
        self._drift_smooth = np.zeros(n)
        self._drift_step = -1
        self._drift_rng = np.random.default_rng([seed, 7919])

    # ---- schedule -------------------------------------------------------------------------
    def _cycle_bounds(self, k: int) -> tuple[int, int, int]:
        """(on_start, on_end, off_end) of cycle k; lengths drawn from (seed, k) only."""
        cfg = self.config
        while len(self._cycles) <= k:
            i = len(self._cycles)
            start = self._cycles[-1][2] if self._cycles else cfg.offset_steps
            on = cfg.on_steps
            if cfg.on_steps_max > cfg.on_steps:
                on = int(
                    np.random.default_rng([self.seed, i, 1]).integers(
                        cfg.on_steps, cfg.on_steps_max + 1
                    )
                )
            off = cfg.off_steps or on
            self._cycles.append((start, start + on, start + on + off))
        return self._cycles[k]

    def cycle_at(self, step: int) -> tuple[int, bool]:
        """(cycle index, ON?) at agent step `step`; cycle -1 is the initial OFF offset."""
        if step < self.config.offset_steps:
            return -1, False
        k = 0
        while True:
            _, on_end, off_end = self._cycle_bounds(k)
            if step < off_end:
                limited = self.config.cycles and k >= self.config.cycles
                return k, (step < on_end) and not limited
            k += 1

    def cycle_gains(self, k: int) -> np.ndarray:
        """Gains 1 + p of ON period k, p ~ U[gain_low, gain_high] per actuator."""
        if self._gains_config is not self.config:  # drawn once per period and configuration
            self._gains_config, self._gains_of = self.config, {}
        gains = self._gains_of.get(k)
        if gains is None:
            if self.config.gains:
                gains = np.asarray(self.config.gains, dtype=np.float64)
            else:
                rng = np.random.default_rng([self.seed, k, 2])
                p = rng.uniform(self.config.gain_low, self.config.gain_high, size=len(self.mask))
                gains = self._gains_from(p)
            gains.setflags(write=False)  # shared by every step of the period
            self._gains_of[k] = gains
        return gains

    def _gains_from(self, p: np.ndarray) -> np.ndarray:
        return np.where(self.mask, np.maximum(1.0 + p, self.config.gain_min), 1.0)

    def _drift_at(self, step: int) -> np.ndarray:
        """Noise low-pass filtered twice (advanced once per step, in order) plus a sinusoid.

        Two cascaded first-order filters with time constant tau: the gain changes smoothly
        (no step-to-step jumps); scaled so its stationary std is `drift_sigma`.
        """
        cfg = self.config
        a = np.exp(-1.0 / cfg.drift_tau_steps)
        scale = (1 + a) / np.sqrt(1 + a * a)  # var of the second stage is (1+a^2)/(1+a)^2
        while self._drift_step < step:
            noise = self._drift_rng.standard_normal(len(self.mask))
            self._drift = a * self._drift + np.sqrt(1 - a * a) * noise
            self._drift_smooth = a * self._drift_smooth + (1 - a) * self._drift
            self._drift_step += 1
        phase = np.arange(len(self.mask)) * (2 * np.pi / max(len(self.mask), 1))
        sin = cfg.drift_sin_amp * np.sin(2 * np.pi * step / cfg.drift_sin_period_steps + phase)
        return self._gains_from(cfg.drift_mean + cfg.drift_sigma * scale * self._drift_smooth + sin)

    def state(self, step: int) -> PerturbationState:
        """The perturbation in force at agent step `step` (call with increasing steps)."""
        n = len(self.mask)
        if self._manual is not None:
            return self._manual
        mode = self.config.mode
        if mode == "drift":
            return PerturbationState(self._drift_at(step), 0.0, True, 0)
        if mode == "off":
            return PerturbationState(np.ones(n), 0.0, False, -1)
        k, on = self.cycle_at(step)
        if not on:
            return PerturbationState(np.ones(n), 0.0, False, k, clamp=self.clamped(step, k))
        if mode == "rotation":
            return PerturbationState(np.ones(n), self.config.rotation_deg, True, k)
        if mode == "curl":
            return PerturbationState(np.ones(n), 0.0, True, k, curl=self.config.curl)
        return PerturbationState(self.cycle_gains(k), 0.0, True, k, self.permutation)

    def clamped(self, step: int, k: int) -> bool:
        """Whether `step` (OFF, in cycle k) is an error-clamp trial: within `clamp_steps` of the
        end of a real ON period."""
        cfg = self.config
        if not cfg.clamp_steps or k < 0 or (cfg.cycles and k >= cfg.cycles):
            return False
        on_end = self._cycle_bounds(k)[1]
        return on_end <= step < on_end + cfg.clamp_steps

    # ---- manual override (live panel) ------------------------------------------------------
    def set_manual(
        self, gains: np.ndarray | None = None, angle_deg: float = 0.0, curl: float = 0.0
    ) -> None:
        """Hold `gains` (factors 1+p, (A,)), a rotation and/or a curl field until
        `clear_manual`."""
        g = np.ones(len(self.mask)) if gains is None else np.asarray(gains, dtype=np.float64)
        if g.shape != (len(self.mask),) or not np.all(np.isfinite(g)):
            raise ValueError(f"gains must be {len(self.mask)} finite numbers, got {g!r}")
        self._manual = PerturbationState(g, float(angle_deg), True, 0, curl=float(curl))

    def inject(self, magnitude: float, rng: np.random.Generator) -> np.ndarray:
        """Manual step perturbation: p ~ U[-magnitude, magnitude] per masked actuator."""
        return self.inject_range(-magnitude, magnitude, rng)

    def inject_range(self, low: float, high: float, rng: np.random.Generator) -> np.ndarray:
        """Manual step perturbation: p ~ U[low, high] per masked actuator; the gains."""
        p = rng.uniform(low, high, size=len(self.mask))
        gains = self._gains_from(p)
        self.set_manual(gains)
        return gains

    def clear_manual(self) -> None:
        self._manual = None

    def reconfigure(self, config: PerturbationConfig) -> None:
        """Another mode or pace (same actuators); cycle bounds and the drift's state carry on."""
        self.config = config

    @property
    def manual(self) -> bool:
        return self._manual is not None
