"""Scene files -> typed, frozen configuration. The one place that validates user input.

A scene is a TOML file in `scenes/` (or any path) with the sections `[env]`, `[agent]` (and
its `[agent.mppi]` table), `[controller]`, `[perturbation]` and `[run]`; each loads into the
frozen dataclass of the same name in `config.sections`. `--set section.key=value` overrides from the CLI go through the same checks, so a
bad value gets the same message wherever it comes from: the file, the key, the value, and what
is accepted.
"""

from __future__ import annotations

import dataclasses
import re
import sys
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, get_args, get_origin

from rwm_lab.config.check import MAX_STEPS, SceneError, check_seed, field_range  # noqa: F401
from rwm_lab.config.options import SEED_MAX  # noqa: F401
from rwm_lab.config.sections import (  # noqa: F401 - the sections, where users import them
    CONTROLLERS,
    MAX_HIDDEN,
    MAX_LAYERS,
    MPPI_WEIGHTS,
    PERTURBATION_MODES,
    AgentConfig,
    ControllerConfig,
    EnvConfig,
    MPPIConfig,
    PerturbationConfig,
    RunConfig,
    dmc_tasks,
)
from rwm_lab.config.text import printable

SCENES_DIR = Path(__file__).resolve().parents[2] / "scenes"
PROJECT_DIR = SCENES_DIR.parent


NAME_RULE = "1 to 64 characters from A-Z a-z 0-9 . _ -, starting with a letter or digit"
_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
MAX_SCENE_BYTES = 1 << 20
"""A scene file is a small text file; anything larger is refused unread."""


def check_scene_name(name: str, where: str = "name") -> str:
    """`name` if it keeps to the safe character set (it names recording files), else SceneError."""
    if not isinstance(name, str) or not _NAME_RE.fullmatch(name) or name in (".", ".."):
        raise SceneError(f"{where} = {name!r}; accepted: {NAME_RULE}")
    return name


def safe_name(text: str) -> str:
    """`text` reduced to the safe character set (for default names taken from file names)."""
    cleaned = re.sub(r"[^A-Za-z0-9._-]+", "-", str(text)).strip(".-_")[:64]
    return cleaned or "scene"


@dataclass(frozen=True)
class Scene:
    name: str
    description: str
    path: Path
    env: EnvConfig = field(default_factory=EnvConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    perturbation: PerturbationConfig = field(default_factory=PerturbationConfig)
    run: RunConfig = field(default_factory=RunConfig)

    def checkpoint_path(self) -> Path:
        """The agent's checkpoint, resolved against the project directory."""
        p = Path(self.agent.checkpoint)
        return p if p.is_absolute() else PROJECT_DIR / p

    def world_model_path(self) -> Path:
        """The `sac` or `mppi` agent's world model, resolved against the project directory."""
        p = Path(self.agent.world_model)
        return p if p.is_absolute() else PROJECT_DIR / p

    def replace(self, section: str, **changes) -> Scene:
        """A copy with fields of one section changed (validated again)."""
        sub = dataclasses.replace(getattr(self, section), **changes)
        _check(sub, section, self.path)
        return dataclasses.replace(self, **{section: sub})


SECTIONS: dict[str, type] = {
    "env": EnvConfig,
    "agent": AgentConfig,
    "controller": ControllerConfig,
    "perturbation": PerturbationConfig,
    "run": RunConfig,
}


def available_scenes() -> dict[str, Path]:
    """Scene name -> file, for the files shipped in `scenes/`."""
    return {p.stem: p for p in sorted(SCENES_DIR.glob("*.toml"))}


def resolve_scene_path(scene: str | Path) -> Path:
    """A scene name or a path to a scene file -> the file, or a SceneError listing the names."""
    p = Path(scene)
    if str(scene) == "":
        raise SceneError(
            "empty scene name; accepted: a scene name (see `rwm-lab scenes`) or a path"
        )
    if p.suffix == ".toml" or p.exists():
        if p.is_dir():
            raise SceneError(f"scene file {str(p)!r} is a directory; accepted: a .toml file")
        if not p.exists():
            raise SceneError(f"scene file {str(p)!r} does not exist")
        if not p.is_file():
            raise SceneError(f"scene file {str(p)!r} is not a regular file; accepted: a .toml file")
        return p
    scenes = available_scenes()
    if str(scene) not in scenes:
        raise SceneError(
            f"unknown scene {str(scene)!r}; available scenes: {', '.join(scenes)} "
            "(or pass a path to a .toml scene file)"
        )
    return scenes[str(scene)]


def load_scene(scene: str | Path, overrides: typing.Sequence[str] = ()) -> Scene:
    """Load and validate a scene by name or path; `overrides` are "section.key=value" strings."""
    path = resolve_scene_path(scene)
    data = _read_scene_file(path)
    for item in overrides:
        section, key, value = _parse_override(item, path)
        table = data.setdefault(section, {})
        *tables, key = key.split(".")  # agent.mppi.samples: the [agent.mppi] table
        for name in tables:
            table = table.setdefault(name, {}) if isinstance(table, dict) else table
        if not isinstance(table, dict):
            raise SceneError(f"--set {item!r}: {'.'.join(tables)} is not a table")
        table[key] = value
    return scene_from_dict(data, path)


def _read_scene_file(path: Path) -> dict:
    """The parsed scene file, or a SceneError saying what the file is instead."""
    try:
        size = path.stat().st_size
        if size > MAX_SCENE_BYTES:
            raise SceneError(
                f"{path}: {size} bytes; accepted: a scene file of at most {MAX_SCENE_BYTES} bytes"
            )
        raw = path.read_bytes()
    except OSError as exc:
        raise SceneError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    if b"\0" in raw:
        raise SceneError(f"{path}: is a binary file, not a TOML scene file")
    try:
        text = raw.decode("utf-8-sig")  # a byte-order mark (some editors write one) is dropped
    except UnicodeDecodeError:
        raise SceneError(
            f"{path}: is not UTF-8 text (a binary file?); accepted: a TOML file"
        ) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"{path}: not valid TOML: {exc}") from None
    if not data:
        raise SceneError(
            f"{path}: is empty; accepted: a TOML file with the sections "
            f"{', '.join(f'[{k}]' for k in SECTIONS)} (see scenes/)"
        )
    return data


def scene_from_dict(data: dict, path: Path) -> Scene:
    """Validate a parsed scene table into a Scene."""
    known = set(SECTIONS) | {"name", "description"}
    for key in data:
        if key not in known:
            raise SceneError(f"{path}: unknown key {key!r}; accepted: {', '.join(sorted(known))}")
    sections = {}
    for section, cls in SECTIONS.items():
        table = data.get(section, {})
        if not isinstance(table, dict):
            raise SceneError(f"{path}: [{section}] must be a table, got {table!r}")
        sections[section] = _build(cls, table, section, path)
    try:
        _check_kinds(sections["env"], sections["agent"])
    except ValueError as exc:
        raise SceneError(f"{path}: {exc}") from None
    name = data.get("name", safe_name(path.stem))
    description = data.get("description", "")
    if not isinstance(name, str) or not isinstance(description, str):
        raise SceneError(f"{path}: 'name' and 'description' must be strings")
    check_scene_name(name, f"{path}: name")
    if len(description) > 10_000:
        raise SceneError(f"{path}: description: accepted: at most 10000 characters")
    description = printable(description, keep_newlines=True)  # no terminal escapes
    return Scene(name=name, description=description, path=path, **sections)


def _parse_override(item: str, path: Path) -> tuple[str, str, object]:
    if "=" not in item or "." not in item.split("=", 1)[0]:
        raise SceneError(
            f"--set {item!r}: accepted form is section.key=value, e.g. controller.lr=1e-3 "
            f"(sections: {', '.join(SECTIONS)})"
        )
    lhs, raw = item.split("=", 1)
    section, key = lhs.strip().split(".", 1)
    if section not in SECTIONS:
        raise SceneError(
            f"--set {item!r}: unknown section {section!r}; accepted: {', '.join(SECTIONS)}"
        )
    try:  # a TOML value (number, bool, array, quoted string) or else a bare string
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return section, key, value


def _build(cls: type, table: dict, section: str, path: Path):
    hints = typing.get_type_hints(cls, vars(sys.modules[cls.__module__]))
    names = [f.name for f in dataclasses.fields(cls)]
    kwargs = {}
    for key, value in table.items():
        if key not in names:
            raise SceneError(f"{path}: [{section}] {_unknown_key(cls, key, names)}")
        if dataclasses.is_dataclass(hints[key]):  # a table of its own: [agent.mppi]
            if not isinstance(value, dict):
                raise SceneError(f"{path}: [{section}.{key}] must be a table, got {value!r}")
            kwargs[key] = _build(hints[key], value, f"{section}.{key}", path)
            continue
        kwargs[key] = _coerce(value, hints[key], f"{path}: [{section}] {key}")
    obj = cls(**kwargs)
    _check(obj, section, path)
    return obj


def _unknown_key(cls: type, key: str, names: list[str]) -> str:
    """Why `key` is not a key of `cls`'s table: it moved to a table of its own (the flat
    `mppi_samples` of [agent] is `samples` of [agent.mppi]), or it is unknown."""
    hints = typing.get_type_hints(cls, vars(sys.modules[cls.__module__]))
    for name in names:
        sub = hints[name]
        prefix = f"{name}_"
        if dataclasses.is_dataclass(sub) and key.startswith(prefix):
            new = key.removeprefix(prefix)
            if new in {f.name for f in dataclasses.fields(sub)}:
                return f"{key} moved to its own table: {new} = ... under [{_table(cls)}.{name}]"
    return f"unknown key {key!r}; accepted keys: {', '.join(names)}"


def _table(cls: type) -> str:
    return next(k for k, v in SECTIONS.items() if v is cls)


def _check(obj, section: str, path: Path) -> None:
    try:
        obj.check()
    except ValueError as exc:
        raise SceneError(f"{path}: [{section}] {exc}") from None


def _coerce(value, hint, where: str):
    """Check `value` against a field's type hint; ints are accepted where floats are."""
    origin = get_origin(hint)
    if origin is Literal:
        choices = get_args(hint)
        if value not in choices:
            raise SceneError(f"{where} = {value!r}; accepted: {', '.join(map(repr, choices))}")
        return value
    if origin is tuple:
        args = get_args(hint)
        if not isinstance(value, list | tuple):
            raise SceneError(f"{where} = {value!r}; accepted: a list of {_type_name(args[0])}")
        if args[-1] is not Ellipsis and len(value) != len(args):
            raise SceneError(f"{where} = {value!r}; accepted: a list of {len(args)} values")
        item = args[0]
        return tuple(_coerce(v, item, where) for v in value)
    if origin in (typing.Union, types.UnionType):
        raise TypeError(f"unsupported field type {hint}")
    if hint is float and isinstance(value, int | float) and not isinstance(value, bool):
        return float(value)
    if (
        hint in (int, str, bool)
        and isinstance(value, hint)
        and not (hint is int and isinstance(value, bool))
    ):
        return value
    raise SceneError(f"{where} = {value!r}; accepted: {_type_name(hint)}")


def _type_name(hint) -> str:
    return {int: "an integer", float: "a number", str: "a string", bool: "true or false"}.get(
        hint, str(hint)
    )


AGENT_ENVS = {
    "pd": ("pointmass",), "tdmpc2": ("dmc",), "lqr": ("dmc",), "sac": ("dmc",), "mppi": ("dmc",),
    "bc": ("dmc",),
}  # fmt: skip
"""Which environments each agent kind can drive."""


def _check_kinds(env: EnvConfig, agent: AgentConfig) -> None:
    """Env and agent kinds that fit together (checked once all sections are built)."""
    if env.kind not in AGENT_ENVS[agent.kind]:
        fits = ", ".join(f"{a} -> {'/'.join(e)}" for a, e in AGENT_ENVS.items())
        raise ValueError(
            f"agent.kind={agent.kind!r} cannot drive env.kind={env.kind!r}; accepted: {fits}"
        )
    if agent.kind in ("lqr", "sac", "mppi", "bc") and (
        env.domain != "humanoid" or env.obs_mode != "state"
    ):
        raise ValueError(
            f"agent.kind={agent.kind!r} needs env.domain='humanoid' and env.obs_mode='state'; "
            f"got {env.domain!r} and {env.obs_mode!r}"
        )


def check_fits(scene: Scene, obs_dim: int, actuator_names: typing.Sequence[str]) -> None:
    """The scene's lists and indices against the environment it runs on (known only once the
    environment is built): one gain per actuator, actuator names that exist, density indices
    inside the observation. SceneError naming the key otherwise."""
    p, run = scene.perturbation, scene.run
    n = len(actuator_names)
    where = f"{scene.path}:"
    if p.gains and len(p.gains) != n:
        raise SceneError(
            f"{where} [perturbation] gains has {len(p.gains)} factors; accepted: exactly one "
            f"per actuator, {n} ({', '.join(actuator_names)})"
        )
    for key in ("actuators", "swap"):
        unknown = [a for a in getattr(p, key) if a not in actuator_names]
        if unknown:
            raise SceneError(
                f"{where} [perturbation] {key}: unknown actuator(s) {unknown}; accepted: "
                + ", ".join(actuator_names)
            )
    if run.density_axes == "obs" and max(run.density_pair) >= obs_dim:
        raise SceneError(
            f"{where} [run] density_pair={list(run.density_pair)}: accepted: indices in "
            f"[0, {obs_dim - 1}] (the observation has {obs_dim} components)"
        )
