"""The one registry of named conditions: which controller a run uses, with which settings.

A condition is a controller (`none`, `rwm`, `jacobian`) with controller-field overrides on top
of the scene's `[controller]`, or the `online` baseline (the TD-MPC2 agent keeps training).
`experiment`, `bench`, the studies and the panel all name conditions from here, so "the paper's
setting" means one thing everywhere. A name may carry extra fields: `rwm[lr=0.01;leak=0.1]`.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass, field

from rwm_lab.agents.checkpoint import load_checked_path
from rwm_lab.config.scene import Scene
from rwm_lab.sim.session import Session

PAPER = {
    "hidden": (512, 512),
    "optimizer": "adam",
    "lr": 3e-4,
    "horizon": 1,
    "leak": 0.0,
    "update_every": 1,
    "init_gain": 1e-3,
    "precondition": "none",
}
"""The paper's controller (appendix A), with algorithm 1's per-step update (H = 1)."""


@dataclass(frozen=True)
class Condition:
    controller: str
    """`none`, `rwm`, `jacobian`, or `online` (No Adaptation on a learning agent)."""
    fields: dict = field(default_factory=dict)
    """Controller fields set on top of the scene's."""
    help: str = ""


CONDITIONS: dict[str, Condition] = {
    "none": Condition("none", help="No Adaptation: a_c = 0"),
    "rwm": Condition("rwm", help="RWM with the scene's controller settings"),
    "jacobian": Condition("jacobian", help="Theorem 1's law, a_c = -eta (dF/da)^T e"),
    "identify": Condition(
        "identify",
        help="F's Jacobian identifies a gain per actuator (recursive least squares); a_c = "
        "clip(a0) (1 / gain - 1) cancels it within the usable range",
    ),
    "oracle": Condition(
        "oracle",
        help="told the perturbation in force: a_c undoes it within the usable range (the "
        "ceiling of any correction within the action bound; no world model, nothing learned)",
    ),
    "jacobian-prop": Condition(
        "jacobian",
        {"jacobian_mode": "proportional"},
        "Theorem 1's law on the last error only (no memory)",
    ),
    "jacobian-gain": Condition(
        "jacobian",
        {"jacobian_mode": "gain", "eta": 0.1, "jacobian_leak": 0.001},
        "Gauss-Newton steps of Theorem 1's law kept as per-actuator gains, a_c = k * a0 "
        "(eta 0.1, leak 0.001: chosen on the walker's development seeds 100, 101)",
    ),
    "rwm-paper": Condition(
        "rwm", PAPER, "the paper's: 2x512, Adam 3e-4, H=1, no leak, plain gradient"
    ),
    "rwm-paper-h3": Condition("rwm", {**PAPER, "horizon": 3}, "the paper's with H=3"),
    "rwm-adam-1e-3": Condition("rwm", {**PAPER, "lr": 1e-3}, "the paper's with Adam 1e-3"),
    "rwm-leaky": Condition(
        "rwm",
        {"hidden": (64, 64), "optimizer": "sgd", "lr": 0.3, "leak": 0.01, "precondition": "none"},
        "2x64, plain SGD 0.3, leak 0.01 (the walker's)",
    ),
    "rwm-sgd": Condition(
        "rwm",
        {
            "hidden": (64, 64),
            "lr": 0.3,
            "optimizer": "sgd",
            "horizon": 1,
            "leak": 0.03,
            "precondition": "none",
        },
        "2x64, plain SGD 0.3, leak 0.03",
    ),
    "rwm-plain": Condition(
        "rwm",
        {"precondition": "none", "lr": 3e-5, "leak": 3.0},
        "the scene's with the plain gradient at its stable step",
    ),
    "online": Condition(
        "online", help="TD-MPC2 keeps training online (dm_control scenes with a TD-MPC2 agent)"
    ),
}


def parse_condition(text: str) -> tuple[Condition, str]:
    """'name' or 'name[key=value;...]' -> (the condition with those fields added, label)."""
    name, _, rest = text.strip().partition("[")
    if name not in CONDITIONS:
        raise ValueError(
            f"unknown condition {name!r}; accepted: {', '.join(CONDITIONS)} "
            "(optionally with [key=value;...])"
        )
    cond = CONDITIONS[name]
    if not rest:
        return cond, text.strip()
    if not rest.endswith("]"):
        raise ValueError(f"condition {text!r}: accepted form name[key=value;key=value]")
    fields = dict(cond.fields)
    for item in rest[:-1].split(";"):
        key, _, value = item.partition("=")
        try:
            v = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            raise ValueError(f"condition {text!r}: {value!r} is not a value") from None
        fields[key.strip()] = tuple(v) if isinstance(v, list) else v
    return Condition(cond.controller, fields, cond.help), text.strip()


def split_conditions(text: str) -> list[str]:
    """Comma-separated conditions; commas inside [...] belong to the condition."""
    return [v.strip() for v in re.split(r",(?![^\[]*\])", text) if v.strip()]


def condition_scene(scene: Scene, condition: Condition | str) -> Scene:
    """The scene with the condition's controller fields applied (validated)."""
    if isinstance(condition, str):
        condition = parse_condition(condition)[0]
    return scene.replace("controller", **condition.fields) if condition.fields else scene


def condition_session(scene: Scene, condition: Condition | str, seed: int) -> Session:
    """A session for one condition (the same scene and seed meet the same perturbation)."""
    if isinstance(condition, str):
        condition = parse_condition(condition)[0]
    if condition.controller == "online":
        from rwm_lab.agents.online import OnlineTDMPC2Agent

        if scene.agent.kind != "tdmpc2":
            raise ValueError(
                f"condition 'online' needs a TD-MPC2 agent; scene {scene.name!r} "
                f"has agent.kind = {scene.agent.kind!r}"
            )
        agent = OnlineTDMPC2Agent(load_checked_path(scene), seed=seed)
        return Session(scene, controller="none", seed=seed, agent=agent)
    return Session(condition_scene(scene, condition), controller=condition.controller, seed=seed)
