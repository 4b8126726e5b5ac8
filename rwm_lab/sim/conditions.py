"""The one registry of named conditions: which controller a run uses, with which settings.

A condition is a controller (`none`, `rwm`, `jacobian`) with controller-field overrides on top
of the scene's `[controller]`, or the `online` baseline (the TD-MPC2 agent keeps training).
`experiment`, `bench`, the studies and the panel all name conditions from here, so "the paper's
setting" means one thing everywhere. A name may carry extra fields: `rwm[lr=0.01;leak=0.1]`.

`check_condition` is the one door: the name, each field and its value (typed and validated like
a scene file's `[controller]`), and whether the scene can run it (`online` needs a TD-MPC2
agent); `condition_names(scene)` lists what a scene can run (the panel's choices). The registry
imports no torch, so a command line refuses a bad name before any heavy import.
"""

from __future__ import annotations

import dataclasses
import re
import tomllib
import typing
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from rwm_lab.config.check import check_value
from rwm_lab.config.scene import (
    SECTIONS,
    ControllerConfig,
    Scene,
    SceneError,
    _coerce,
    scene_from_dict,
)

if TYPE_CHECKING:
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
    "input_norm": "none",  # z as it is: the paper's own latent is normalised already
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


class ConditionError(ValueError):
    """A condition the registry does not accept: its name, a field, a value, or the scene."""


FIELDS: tuple[str, ...] = tuple(
    f.name for f in dataclasses.fields(ControllerConfig) if f.name != "name"
)
"""The controller fields a condition may set (`[controller]` of a scene file)."""
_FIELDS = {f.name: f for f in dataclasses.fields(ControllerConfig)}
_HINTS = typing.get_type_hints(ControllerConfig)


def _default(key: str):
    return getattr(ControllerConfig(), key)


FORM = "name or name[field=value;...]"


def _needs(condition: Condition, scene: Scene) -> str | None:
    """What `scene` lacks to run `condition`, or None."""
    if condition.controller == "online" and scene.agent.kind != "tdmpc2":
        return "needs a TD-MPC2 agent, agent.kind = 'tdmpc2'"
    return None


def condition_names(scene: Scene | None = None) -> tuple[str, ...]:
    """The registry's names in order; with `scene`, only those it can run (the panel's list)."""
    return tuple(n for n, c in CONDITIONS.items() if scene is None or _needs(c, scene) is None)


def accepted(scene: Scene | None = None) -> str:
    """What a condition may be, in one line: the names (those `scene` cannot run said apart)."""
    names = condition_names(scene)
    text = f"accepted: {', '.join(names)} (as {FORM})"
    left = [n for n in CONDITIONS if n not in names]
    if left and scene is not None:
        text += f"; not on scene {scene.name!r}: " + ", ".join(
            f"{n} ({_needs(CONDITIONS[n], scene)})" for n in left
        )
    return text


def parse_condition(text: str, scene: Scene | None = None) -> tuple[Condition, str]:
    """'name' or 'name[key=value;...]' -> (the condition with those fields added, label).
    ConditionError for an unknown name (listing those `scene` can run), a malformed form or an
    unknown field."""
    label = text.strip()
    name, bracket, rest = label.partition("[")
    name = name.strip()
    if name not in CONDITIONS:
        raise ConditionError(f"unknown condition {name or label!r}; {accepted(scene)}")
    cond = CONDITIONS[name]
    if not bracket:
        return cond, label
    if not rest.endswith("]"):
        raise ConditionError(f"condition {label!r}: accepted form {FORM}")
    if cond.controller == "online":
        raise ConditionError(f"condition {label!r}: 'online' takes no fields")
    fields = dict(cond.fields)
    for item in rest[:-1].split(";"):
        key, eq, value = (part.strip() for part in item.partition("="))
        if key not in FIELDS:
            raise ConditionError(
                f"condition {label!r}: unknown field {key!r}; accepted: {', '.join(FIELDS)}"
            )
        fields[key] = _field_value(label, key, value if eq else None)
    return Condition(cond.controller, fields, cond.help), label


def _field_value(label: str, key: str, text: str | None):
    """A condition field's value, typed and ranged against `ControllerConfig`'s field `key`
    (its type hint and its range metadata, as a scene file's `[controller]` is): a bare word
    is a choice of a `Literal` field (`optimizer=sgd`). ConditionError naming the condition,
    the field and what is accepted otherwise."""
    hint = _HINTS[key]
    try:
        v = tomllib.loads(f"v = {text}")["v"] if text is not None else None
    except tomllib.TOMLDecodeError:
        v = text.strip() if typing.get_origin(hint) is typing.Literal and text.strip() else None
    if v is None:
        raise ConditionError(
            f"condition {label!r}: {key} = {text!r} is not a value; accepted: a number, "
            "true/false, a quoted string or a list, e.g. lr=1e-3 or hidden=[64,64]"
        )
    try:
        v = _coerce(v, hint, key)
        meta = _FIELDS[key].metadata
        if "range" in meta:
            check_value(key, v, meta, isinstance(_default(key), int))
    except (SceneError, ValueError) as exc:
        raise ConditionError(f"condition {label!r}: [controller] {exc}") from None
    return v


def split_conditions(text: str) -> list[str]:
    """Comma-separated conditions; commas inside [...] belong to the condition."""
    return [v.strip() for v in re.split(r",(?![^\[]*\])", text) if v.strip()]


def condition_scene(scene: Scene, condition: Condition | str) -> Scene:
    """The scene with the condition's controller fields applied, typed and validated like the
    scene file's `[controller]` (SceneError naming the field otherwise)."""
    if isinstance(condition, str):
        condition = parse_condition(condition)[0]
    if not condition.fields:
        return scene
    data = {"name": scene.name, "description": scene.description}
    data |= {k: dataclasses.asdict(getattr(scene, k)) for k in SECTIONS}
    data["controller"] |= {
        k: list(v) if isinstance(v, tuple) else v for k, v in condition.fields.items()
    }
    return scene_from_dict(data, scene.path)


def check_condition(text: str, scene: Scene | None = None) -> Condition:
    """The condition `text` names, checked whole before anything is built: its name and fields
    (parse_condition), and with `scene` their values and whether the scene can run it.
    ConditionError with one line saying what is wrong and what is accepted."""
    cond, label = parse_condition(text, scene)
    if scene is None:
        return cond
    why = _needs(cond, scene)
    if why:
        raise ConditionError(
            f"condition {label!r} {why}; scene {scene.name!r} has agent.kind = "
            f"{scene.agent.kind!r}; accepted on it: {', '.join(condition_names(scene))}"
        )
    try:
        condition_scene(scene, cond)
    except SceneError as exc:
        where = str(exc).removeprefix(f"{scene.path}: ")
        raise ConditionError(f"condition {label!r}: {where}") from None
    return cond


def check_conditions(text: str, scene: Scene | None = None) -> list[str]:
    """Comma-separated conditions (see `split_conditions`), each checked; their labels."""
    labels = split_conditions(text)
    if not labels:
        raise ConditionError(f"no condition in {text!r}; {accepted(scene)}")
    twice = [label for i, label in enumerate(labels) if label in labels[:i]]
    if twice:
        raise ConditionError(
            f"condition {twice[0]!r} is named twice in {text!r}; accepted: each condition once"
        )
    for label in labels:
        check_condition(label, scene)
    return labels


def condition_overrides(condition: Condition | str) -> list[str]:
    """The condition as `--set` overrides of a scene (`controller.name=...`, one per field):
    how a command that loads the scene itself (the panel) starts on it. Not for `online`."""
    if isinstance(condition, str):
        condition = parse_condition(condition)[0]
    if condition.controller == "online":
        raise ConditionError("condition 'online' has no scene form (it replaces the agent)")

    def toml(v) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, tuple | list):
            return "[" + ", ".join(toml(x) for x in v) + "]"
        return repr(v)

    items = [f"controller.name={condition.controller}"]
    return items + [f"controller.{k}={toml(v)}" for k, v in condition.fields.items()]


def condition_session(scene: Scene, condition: Condition | str, seed: int) -> Session:
    """A session for one condition (the same scene and seed meet the same perturbation)."""
    from rwm_lab.sim.session import Session

    if isinstance(condition, str):
        condition = parse_condition(condition)[0]
    if condition.controller == "online":
        from rwm_lab.agents.checkpoint import load_checked_path
        from rwm_lab.agents.online import OnlineTDMPC2Agent

        if scene.agent.kind != "tdmpc2":
            raise ValueError(
                f"condition 'online' needs a TD-MPC2 agent; scene {scene.name!r} "
                f"has agent.kind = {scene.agent.kind!r}"
            )
        agent = OnlineTDMPC2Agent(load_checked_path(scene), seed=seed)
        return Session(scene, controller="none", seed=seed, agent=agent)
    return Session(condition_scene(scene, condition), controller=condition.controller, seed=seed)


class Conditions(str):
    """Comma-separated conditions of the registry (`rwm,none`, `rwm[lr=1e-3]`): the one type
    of every `--controllers` (names, fields and the form of their values checked as parsed);
    the text as written, its conditions in `labels`."""

    METAVAR = "CONDITIONS"

    @classmethod
    def parse(cls, text: str) -> Conditions:
        check_conditions(text)
        return cls(text)

    @property
    def labels(self) -> list[str]:
        return split_conditions(self)


class OneCondition(str):
    """One condition of the registry (`--controller`), checked as parsed."""

    METAVAR = "CONDITION"

    @classmethod
    def parse(cls, text: str) -> OneCondition:
        labels = check_conditions(text)
        if len(labels) != 1:
            raise ConditionError(f"{text!r}: accepted: one condition")
        return cls(labels[0])


def on_scene(scene: Scene, labels) -> list[str] | None:
    """The conditions `labels` names (a list, a `Conditions` or one label), each checked on
    `scene` with its values (ConditionError, one line, before any work otherwise); None stays
    None."""
    if labels is None:
        return None
    if isinstance(labels, Conditions):
        labels = labels.labels
    labels = [labels] if isinstance(labels, str) else list(labels)
    for label in labels:
        check_condition(label, scene)
    return labels


HELP = {
    "names": ", ".join(CONDITIONS),
    "registry": "; ".join(f"{n} ({c.help})" for n, c in CONDITIONS.items()),
    "form": "`name[field=value;...]` sets [controller] fields on top, e.g. "
    "rwm[lr=1e-3;hidden=[64,64]]",
}
"""What option help texts say of conditions: {names}, {registry} and {form} in a docstring."""
