"""Theorem 1 of the paper, measured live: its constants at each step and the bound they give.

The theorem (section 4, appendix) assumes `||dF/da|| <= L`, `sigma_min(dF/da) >= alpha > L P`,
`||F - f|| <= epsilon` and `||p(t)|| <= P`, and bounds the control error of the law
`a_c = -eta (dF/da)^T e` by `gamma^t ||e(0)|| + sqrt(epsilon^2 + P^2 / alpha^2)`. Here, per step:

- `L`, `alpha`: the largest and smallest singular values of F's action Jacobian at (z_t, a0);
- `epsilon`: F's one-step error while nothing is perturbed, a running high quantile of
  `||e||` over the unperturbed steps seen so far (a window of the latest ones);
- `P`: the perturbation's size in action space, `||a_eff - a||` (gains, swaps or rotation);
- `bound = sqrt(epsilon^2 + P^2 / alpha^2)` against the measured `error_norm = ||e||`;
- `assumption_holds`: whether `alpha > L P` at this step.
"""

from __future__ import annotations

import bisect
import math
from collections import deque

import numpy as np

KEYS = ("L", "alpha", "epsilon", "P", "bound", "error_norm", "assumption_holds")
"""The values of one step, in the order they are recorded (`theory/<key>`)."""


class TheoryGauge:
    """Running estimates of Theorem 1's constants from one step's Jacobian, error and actions."""

    def __init__(self, quantile: float = 0.95, window: int = 5000):
        if not 0.0 < quantile <= 1.0 or window < 1:
            raise ValueError(
                f"quantile={quantile}, window={window}: accepted: quantile in (0, 1], window >= 1"
            )
        self.quantile, self.window = quantile, window
        self._recent: deque[float] = deque()
        self._sorted: list[float] = []

    def epsilon(self) -> float:
        """The running `quantile` of the unperturbed errors (NaN before the first)."""
        if not self._sorted:
            return math.nan
        k = min(len(self._sorted) - 1, math.ceil(self.quantile * len(self._sorted)) - 1)
        return self._sorted[max(k, 0)]

    def _observe_unperturbed(self, error_norm: float) -> None:
        self._recent.append(error_norm)
        bisect.insort(self._sorted, error_norm)
        if len(self._recent) > self.window:
            old = self._recent.popleft()
            del self._sorted[bisect.bisect_left(self._sorted, old)]

    def update(
        self,
        jacobian: np.ndarray,
        error: np.ndarray,
        action: np.ndarray,
        effective_action: np.ndarray,
    ) -> dict[str, float]:
        """One step: J = dF/da (D, A) at (z_t, a0), e = z_{t+1} - zhat, the executed and the
        effective action. A step whose perturbation is the identity feeds epsilon."""
        s = np.linalg.svd(np.asarray(jacobian, dtype=np.float64), compute_uv=False)
        L, alpha = float(s[0]), float(s[-1]) if len(s) >= jacobian.shape[1] else 0.0
        P = float(np.linalg.norm(np.asarray(effective_action, np.float64) - action))
        error_norm = float(np.linalg.norm(error))
        if P == 0.0 and math.isfinite(error_norm):
            self._observe_unperturbed(error_norm)
        eps = self.epsilon()
        bound = math.sqrt(eps**2 + P**2 / alpha**2) if alpha > 0 else math.inf
        return {
            "L": L,
            "alpha": alpha,
            "epsilon": eps,
            "P": P,
            "bound": bound,
            "error_norm": error_norm,
            "assumption_holds": float(alpha > L * P),
        }
