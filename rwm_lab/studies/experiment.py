"""The paper's step-perturbation protocol (section 5.3): per-cycle normalised metrics.

Every condition runs the same scene and seed, so it meets the same perturbation schedule. For
each cycle k, No Adaptation's mean reward while ON maps to 0 and while OFF (the OFF period that
follows) to 1; its control error ON maps to 1 and OFF to 0. Medians over cycles come with
bootstrapped 95% intervals. The runs' per-step traces are `rwm_lab.studies.traces`.
"""

from __future__ import annotations

import numpy as np

from rwm_lab.core.metrics import median_ci, normalise_error, normalise_reward
from rwm_lab.studies.traces import Trace


def cycle_means(t: Trace, k: int) -> dict[str, float]:
    """Mean reward / control error / |ac| in the ON and OFF halves of cycle k."""
    on = (t.cycle == k) & t.on
    off = (t.cycle == k) & ~t.on
    return {
        "reward_on": float(t.reward[on].mean()),
        "reward_off": float(t.reward[off].mean()),
        "error_on": float(np.nanmean(t.latent_error[on])),
        "error_off": float(np.nanmean(t.latent_error[off])),
        "ac_on": float(t.ac_norm[on].mean()),
        "ac_off_end": float(t.ac_norm[off][-50:].mean()),
    }


def complete_cycles(t: Trace) -> list[int]:
    """Cycles whose ON and OFF halves both ran."""
    ks = sorted({int(k) for k in t.cycle if k >= 0})
    return [k for k in ks if ((t.cycle == k) & t.on).any() and ((t.cycle == k) & ~t.on).sum() > 50]


def normalised_table(traces: dict[str, Trace], baseline: str = "none") -> dict[str, dict]:
    """Per condition: per-cycle normalised ON reward and control error, medians with CIs."""
    base = traces[baseline]
    cycles = complete_cycles(base)
    out: dict[str, dict] = {}
    for name, t in traces.items():
        rew, err, rows = [], [], []
        for k in [k for k in cycles if k in complete_cycles(t)]:  # a shorter run has fewer
            b, m = cycle_means(base, k), cycle_means(t, k)
            rew.append(normalise_reward(m["reward_on"], b["reward_on"], b["reward_off"]))
            err.append(normalise_error(m["error_on"], b["error_on"], b["error_off"]))
            rows.append({"cycle": k, **m, "norm_reward_on": rew[-1], "norm_error_on": err[-1]})
        out[name] = {
            "cycles": rows,
            "reward": median_ci(np.array(rew)),
            "control_error": median_ci(np.array(err)),
            "off_reward_vs_none": float(
                np.mean([r["reward_off"] for r in rows])
                / np.mean([cycle_means(base, r["cycle"])["reward_off"] for r in rows])
            ),
            "wall_s": t.wall_s,
        }
    return out


def half_recovery_steps(
    adapted: Trace, baseline: Trace, cycles: list[int], window: int = 50
) -> list[float]:
    """Per cycle: agent steps after ON onset until `adapted`'s smoothed reward first recovers
    half of No Adaptation's drop (baseline ON mean -> OFF mean); nan if never."""
    kernel = np.ones(window) / window
    smooth = np.convolve(adapted.reward, kernel, mode="full")[: len(adapted.reward)]
    out = []
    for k in cycles:
        b = cycle_means(baseline, k)
        half = b["reward_on"] + 0.5 * (b["reward_off"] - b["reward_on"])
        on_idx = np.flatnonzero((adapted.cycle == k) & adapted.on)
        hit = np.flatnonzero(smooth[on_idx[window:]] >= half)
        out.append(float(hit[0] + window) if hit.size else float("nan"))
    return out
