"""The two-state model of motor adaptation (Smith, Ghazizadeh & Shadmehr 2006), fitted to a
learning curve of per-reach errors.

Two processes adapt to the same error: a fast one that learns quickly and forgets quickly, a
slow one that learns slowly and retains. With the perturbation f(n) (in the units of the
measured error), the adaptation x(n) = x_f(n) + x_s(n) and the error e(n) = f(n) - x(n):

    x_f(n + 1) = A_f x_f(n) + B_f e(n)        x_s(n + 1) = A_s x_s(n) + B_s e(n)

with A_f < A_s < 1 and B_f > B_s > 0. In an error-clamp trial the movement's error is held at
zero, so both processes only decay (e(n) = 0 enters the update) while the measured reach shows
-x(n). Here f(n) = F on perturbed reaches and 0 elsewhere; F, the error a perturbed reach makes
before any adaptation, is fitted with the four rates. Intervals: percentiles of a residual
bootstrap (the model's curve plus resampled residuals, refitted).
"""

from __future__ import annotations

import numpy as np

HUMAN = {"Af": 0.92, "Bf": 0.03, "As": 0.996, "Bs": 0.004}
"""Smith et al. 2006's values for human reaching (trial-by-trial, force-field adaptation)."""

PARAMS = ("Af", "Bf", "As", "Bs")


def simulate(
    params: np.ndarray, drive: np.ndarray, clamp: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Af, Bf, As, Bs) and the perturbation per reach (R,) -> (error, x_fast, x_slow), each (R,).

    `clamp` (R,) bool: error-clamp reaches, whose update sees zero error."""
    af, bf, as_, bs = (float(v) for v in params)
    n = len(drive)
    clamp = np.zeros(n, bool) if clamp is None else np.asarray(clamp, bool)
    xf = np.zeros(n)
    xs = np.zeros(n)
    err = np.zeros(n)
    f_, s_ = 0.0, 0.0
    for i in range(n):
        xf[i], xs[i] = f_, s_
        e = float(drive[i]) - (f_ + s_)
        err[i] = e
        seen = 0.0 if clamp[i] else e
        f_ = af * f_ + bf * seen
        s_ = as_ * s_ + bs * seen
    return err, xf, xs


def _unpack(theta: np.ndarray) -> tuple[np.ndarray, float]:
    """Unconstrained theta -> (Af, Bf, As, Bs) with 0 < Af < As < 1, 0 < Bs < Bf < 1, and F."""
    from scipy.special import expit

    sig = expit(theta[:4])
    a_s = sig[0]
    a_f = a_s * sig[1]
    b_f = sig[2]
    b_s = b_f * sig[3]
    return np.array([a_f, b_f, a_s, b_s]), float(theta[4])


def _pack(params: np.ndarray, force: float) -> np.ndarray:
    a_f, b_f, a_s, b_s = np.clip(params, 1e-6, 1 - 1e-6)
    a_f, b_s = min(a_f, a_s * (1 - 1e-6)), min(b_s, b_f * (1 - 1e-6))

    def logit(p: float) -> float:
        p = float(np.clip(p, 1e-6, 1 - 1e-6))
        return float(np.log(p / (1 - p)))

    return np.array([logit(a_s), logit(a_f / a_s), logit(b_f), logit(b_s / b_f), force])


def _fit_once(
    errors: np.ndarray, on: np.ndarray, clamp: np.ndarray, starts: list[np.ndarray]
) -> tuple[np.ndarray, float, float]:
    from scipy.optimize import least_squares

    def residual(theta: np.ndarray) -> np.ndarray:
        params, force = _unpack(theta)
        return simulate(params, force * on, clamp)[0] - errors

    best = None
    for start in starts:
        sol = least_squares(residual, start, method="trf", x_scale="jac", max_nfev=400)
        if best is None or sol.cost < best.cost:
            best = sol
    params, force = _unpack(best.x)
    rmse = float(np.sqrt(np.mean(best.fun**2)))
    return params, force, rmse


def fit_two_state(
    errors: np.ndarray,
    phases: np.ndarray,
    n_boot: int = 100,
    seed: int = 0,
    confidence: float = 0.95,
) -> dict:
    """Fit the two-state model to per-reach signed errors (degrees) and their phases
    ("baseline", "perturbed", "washout", "clamp").

    Errors are taken relative to the baseline mean. Returns the summary JSON's `two_state`
    object: Af, Bf, As, Bs, F (deg), `<name>_ci` ([low, high]), `rmse_deg` (the fit's root mean
    square error), `r2`, `reaches`, `human` (Smith et al. 2006) and the fitted curve
    `curve_deg` (the model's error per reach, baseline mean added back).
    """
    errors = np.asarray(errors, np.float64)
    phases = np.asarray(phases)
    base = errors[phases == "baseline"]
    offset = float(base.mean()) if base.size else 0.0
    y = errors - offset
    on = (phases == "perturbed").astype(np.float64)
    clamp = phases == "clamp"
    if not on.any() or len(y) < 6:
        return {"error": "no perturbed reaches to fit", "human": HUMAN}
    f0 = float(np.mean(y[on > 0][:3]))
    starts = [
        _pack(np.array([0.92, 0.03, 0.996, 0.004]), f0),
        _pack(np.array([0.5, 0.3, 0.99, 0.05]), f0),
        _pack(np.array([0.8, 0.1, 0.999, 0.01]), f0),
    ]
    params, force, rmse = _fit_once(y, on, clamp, starts)
    curve = simulate(params, force * on, clamp)[0]
    resid = y - curve
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    r2 = 1.0 - float(np.sum(resid**2)) / ss_tot if ss_tot > 0 else float("nan")
    rng = np.random.default_rng(seed)
    boots = []
    start = [_pack(params, force)]
    for _ in range(n_boot):
        yb = curve + rng.choice(resid, size=len(resid), replace=True)
        p, f, _ = _fit_once(yb, on, clamp, start)
        boots.append([*p, f])
    b = np.array(boots).reshape(-1, 5)
    lo, hi = (1 - confidence) / 2 * 100, (1 + confidence) / 2 * 100
    out: dict = {}
    for i, name in enumerate((*PARAMS, "F")):
        value = params[i] if i < 4 else force
        out[name] = float(value)
        out[f"{name}_ci"] = (
            [float(np.percentile(b[:, i], lo)), float(np.percentile(b[:, i], hi))]
            if len(b)
            else None  # n_boot=0: no interval (the live panel's quick fit)
        )
    out.update(
        {
            "rmse_deg": rmse,
            "r2": r2,
            "reaches": len(y),
            "confidence": confidence,
            "bootstrap": n_boot,
            "human": HUMAN,
            "curve_deg": [float(v) for v in curve + offset],
        }
    )
    return out
