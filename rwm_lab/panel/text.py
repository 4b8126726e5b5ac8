"""What the panel says in words: the status line, the messages, the theory gauge, the speeds.

Pure functions of plain values (no viser, no session), so each sentence can be tested as a
person reads it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

SPEED_CHOICES = ("0.1x", "0.25x", "0.5x", "1x", "2x", "5x", "10x", "max")
"""The `Speed` dropdown: times real time; `max` = as fast as the machine allows (unpaced)."""
SPEED_HINT = (
    "x real time; max = unpaced: the loop steps as fast as this machine allows (the status "
    "line shows the speed reached)"
)
SLOW_FRACTION = 0.9
"""A measured speed below this fraction of the one set (or of real time) is said in words."""


def speed_from_choice(choice: str) -> float:
    """'1x' -> 1.0, 'max' -> math.inf; ValueError for anything else."""
    if choice == "max":
        return math.inf
    if choice not in SPEED_CHOICES:
        raise ValueError(f"speed {choice!r}; accepted: {', '.join(SPEED_CHOICES)}")
    return float(choice[:-1])


def choice_from_speed(speed: float) -> str:
    """The dropdown entry nearest to `speed` (math.inf: 'max')."""
    if math.isinf(speed):
        return "max"
    finite = [c for c in SPEED_CHOICES if c != "max"]
    return min(finite, key=lambda c: abs(math.log(float(c[:-1]) / max(speed, 1e-9))))


def speed_text(
    set_speed: float, sim_speed: float | None, step_ms: float | None, control_dt: float
) -> str:
    """The status line's speed: measured x real time, in words when slower than asked.

    `sim_speed` None: not measured yet (just started or switched). `step_ms`: wall time one
    agent step takes to compute (None: unknown), `control_dt`: simulated seconds per step."""
    if sim_speed is None:
        return "sim speed: measuring..."
    sim_speed = max(sim_speed, 0.0)
    shown = f"{sim_speed:.2f}x" if sim_speed >= 0.01 else f"{sim_speed:.3f}x"
    steps = sim_speed / control_dt
    rate = f"{steps:.1f}" if steps < 10 else f"{steps:.0f}"
    text = f"sim speed {shown} real time ({rate} agent steps/s)"
    cost = ""
    if step_ms is not None and step_ms > 0.5e3 * control_dt:  # computing is what holds it back
        cost = (
            f" (one agent step takes {step_ms:.0f} ms to compute for "
            f"{1e3 * control_dt:.0f} ms of simulated time)"
        )
    if math.isinf(set_speed):
        text += ", set max: as fast as this machine allows"
        if sim_speed < SLOW_FRACTION:
            text += f", {_times(sim_speed)} slower than real time{cost}"
        return text
    text += f", set {set_speed:g}x"
    if sim_speed < SLOW_FRACTION * min(set_speed, 1.0):
        text += f": {_times(sim_speed)} slower than real time, this machine cannot keep up{cost}"
    elif sim_speed < SLOW_FRACTION * set_speed:
        text += f": slower than the set speed, this machine cannot keep up{cost}"
    return text


def _times(sim_speed: float) -> str:
    if sim_speed <= 0:
        return "far"
    k = 1.0 / sim_speed
    return f"{k:.0f}x" if k >= 10 else f"{k:.1f}x"


def perturbation_text(angle_deg: float, gains: Sequence[float], curl: float, manual: bool) -> str:
    """'rotation 45 deg (manual)', 'gains 0.40..0.80', 'off'."""
    if angle_deg:
        text = f"rotation {angle_deg:.0f} deg"
    elif curl:
        text = f"curl {curl:g} N s/m"
    elif len(gains) and not all(abs(g - 1.0) < 1e-9 for g in gains):
        text = f"gains {min(gains):.2f}..{max(gains):.2f}"
    else:
        text = "off"
    return text + (" (manual)" if manual and text != "off" else "")


WARNING_SIGN = "⚠"
GUARD_WORDS = ("divergence guard", "diverged")
SHOWN_MESSAGES = 6


def messages_text(messages: Sequence[tuple[str, bool]], scene: str) -> str:
    """The message area: the running scene named once, routine lines plain, warnings with a
    sign, divergence-guard events grouped into one line with their count (so they do not push
    the rest out), the newest `SHOWN_MESSAGES` others. `messages`: (text, warning), oldest
    first, each text `HH:MM:SS message`."""
    guards = [t for t, _ in messages if any(w in t for w in GUARD_WORDS)]
    rest = [(t, w) for t, w in messages if not any(g in t for g in GUARD_WORDS)]
    if not guards and not rest:
        return ""
    lines = [f"**Messages** ({scene})"]
    hidden = len(rest) - SHOWN_MESSAGES
    if hidden > 0:
        lines.append(f"({hidden} older not shown)")
    for text, warning in rest[-SHOWN_MESSAGES:]:
        lines.append(f"{WARNING_SIGN} {text}" if warning else text)
    if guards:
        n = len(guards)
        lines.append(
            f"{WARNING_SIGN} divergence guard: {n} event{'s' if n > 1 else ''}, the last: "
            f"{guards[-1]}"
        )
    return "\n\n".join(lines)


THEORY_NEEDS = (
    "needs, per step: F's action Jacobian (L, alpha), the perturbation's size P, and epsilon: "
    "the 95% quantile of the error on steps with no perturbation"
)


def theory_text(v: dict | None) -> str:
    """The gauge's line for its latest values (None: no step measured yet)."""
    if not v:
        return f"waiting for the first step; the gauge {THEORY_NEEDS}."
    L, alpha, P, eps = v["L"], v["alpha"], v["P"], v["epsilon"]
    head = f"L {L:.3g} &middot; alpha {alpha:.3g} &middot; P {P:.3g} &middot; " + (
        f"epsilon {eps:.3g}" if math.isfinite(eps) else "epsilon not known yet"
    )
    err = f"measured ||e|| {v['error_norm']:.3g}"
    if not math.isfinite(eps):
        bound = (
            "bound not known yet: epsilon needs steps with no perturbation, and every step "
            "since the gauge was ticked was perturbed (`Remove perturbation` for a few steps, "
            "or wait for the schedule's OFF period)"
        )
    elif not math.isfinite(v["bound"]):
        bound = "bound infinite: alpha = 0 (F's action Jacobian loses a direction here)"
    else:
        bound = f"bound {v['bound']:.3g}"
    holds = "holds" if v["assumption_holds"] else "fails"
    ratio = alpha / max(L, 1e-30)
    return f"{head}<br>{bound}; {err}; assumption alpha > L P **{holds}** (alpha / L = {ratio:.3g})"
