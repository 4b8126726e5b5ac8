"""Command-line options generated from dataclasses: one option per field, its docstring (the
string literal right after the field) as the help, its default, its type, and its metadata.

Every entry point of the lab (`rwm-lab` and its subcommands, the trainers, the
`python -m rwm_lab.studies.X` aliases) declares its options as a frozen dataclass and gets its
parser from `add_options`; `Command` names the dataclass and the function that runs it, and
`build_parser` turns a table of commands into one argparse parser with subcommands.

Field metadata understood here (and by `config.check` for ranges):
- `range`: (low, high), either None for no bound, with `above` (a strict low end) and
  `multiple_of`: an integer or number outside is refused with a message naming what is accepted
  (the same metadata `check()` reads in a scene file; `config.check.ranged` declares it); every
  number option is finite, a tuple option's items are checked one by one;
- `flag`: the option's name where it is not `--field-name` (`--set` for `overrides`);
- `positional`: the field is a positional argument (`nargs="?"` where it has a default, `"+"`
  for a tuple, `...` with `remainder`); `metavar`; `append`: a repeatable option (a tuple);
- `nonempty`: a path option that refuses an empty value;
- `only`: the kinds of scene the option applies to (`refuse_unused` refuses it elsewhere).
A field whose type has a `parse(text)` classmethod (`Seeds`, `Conditions`) is parsed by it.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import itertools
import re
import sys
import textwrap
import types
import typing
from collections.abc import Callable
from pathlib import Path

from rwm_lab.config.check import SEED_MAX, accepted, value_problem

MAX_RANGE_SEEDS = 10_000
"""The most seeds one range `low-high` of a seed list may name."""
MAX_SEEDS = 10_000
"""The most seeds a seed list may name in all (every command: one run per seed)."""


class UsageError(ValueError):
    """A bad combination of options or values (exit 2)."""


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """Each field's docstring (whitespace collapsed) from the class source, base classes first."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        body = ast.parse(textwrap.dedent(inspect.getsource(klass))).body[0].body
        for stmt, nxt in itertools.pairwise(body):
            if (
                isinstance(stmt, ast.AnnAssign)
                and isinstance(stmt.target, ast.Name)
                and isinstance(nxt, ast.Expr)
                and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)
            ):
                docs[stmt.target.id] = " ".join(nxt.value.value.split())
    return docs


def flag(name: str) -> str:
    """The option of a field: `--seed-steps` for `seed_steps`."""
    return "--" + name.replace("_", "-")


# ---- shared value types -----------------------------------------------------------------------


def parse_seed(text: str | int) -> int:
    """One seed, an integer in 0..2^32-1; ValueError naming the accepted range otherwise."""
    try:
        value = int(text)
    except (TypeError, ValueError):
        raise ValueError(f"{str(text)!r} is not an integer; accepted: 0..{SEED_MAX}") from None
    if not 0 <= value <= SEED_MAX:
        raise ValueError(f"{value} is out of range; accepted: 0..{SEED_MAX}")
    return value


def parse_seeds(text) -> list[int]:
    """'0-3,7' -> [0, 1, 2, 3, 7]: comma-separated seeds and inclusive ranges low-high, each
    seed in 0..2^32-1, a range at most 10,000 seeds, duplicates dropped (order kept). A list of
    integers is checked the same way. ValueError saying what is accepted otherwise."""
    if not isinstance(text, str):
        return list(dict.fromkeys(parse_seed(s) for s in text)) or parse_seeds("")
    seeds: list[int] = []
    for part in (x.strip() for x in text.split(",")):
        if not part:
            continue
        low, dash, high = part.partition("-")
        if dash and low.strip() and high.strip():
            a, b = parse_seed(low.strip()), parse_seed(high.strip())
            if b < a or b - a >= MAX_RANGE_SEEDS:
                raise ValueError(
                    f"{part!r}: accepted: a range low-high with low <= high, at most "
                    f"{MAX_RANGE_SEEDS:,} seeds"
                )
            seeds += range(a, b + 1)
        else:
            seeds.append(parse_seed(part))
    if not seeds:
        raise ValueError(
            f"{text!r}: accepted: comma-separated seeds or ranges, e.g. 0,1,2 or 100-107"
        )
    seeds = list(dict.fromkeys(seeds))
    if len(seeds) > MAX_SEEDS:
        raise ValueError(f"{len(seeds):,} seeds: accepted: at most {MAX_SEEDS:,} seeds in all")
    return seeds


class Seeds(tuple):
    """A seed list (`0-3,7`): the one parser of seed lists on every command line."""

    METAVAR = "SEEDS"

    @classmethod
    def parse(cls, text: str) -> Seeds:
        return cls(parse_seeds(text))


class Host(str):
    """A non-empty address to bind."""

    METAVAR = "HOST"

    @classmethod
    def parse(cls, text: str) -> Host:
        if not text.strip():
            raise ValueError(
                "an empty host would bind every interface; accepted: an address or name, e.g. "
                "127.0.0.1 (or 0.0.0.0 to expose the panel on purpose)"
            )
        return cls(text.strip())


# ---- fields -> argparse -----------------------------------------------------------------------


def _bounded(kind: type, meta: dict) -> Callable[[str], object]:
    """An argparse type: a finite `kind` that meets the field metadata `meta` (its range, a
    strict low end, a divisor), refused (never clipped) with a message naming what is
    accepted; a float as this process computes with it (a subnormal one is flushed to 0)."""
    name = "an integer" if kind is int else "a number"

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{text!r} is not {name}; accepted: {accepted(meta, name)}"
            ) from None
        why = value_problem(value, meta, kind is int)
        mantissa = text.lower().partition("e")[0]
        if why and value == 0 and kind is float and any(c in mantissa for c in "123456789"):
            why += " (it is below the smallest normal number 2.2e-308: read as 0)"
        if why:
            raise argparse.ArgumentTypeError(f"{text}: {why}")
        return value

    parse.__name__ = kind.__name__
    return parse


def _nonempty(kind: type) -> Callable[[str], object]:
    """An argparse type: a path or name that is not empty (an empty path would be the current
    folder)."""

    def parse(text: str):
        if not text.strip():
            raise argparse.ArgumentTypeError("empty; accepted: a path")
        return kind(text)

    parse.__name__ = kind.__name__
    return parse


def _parsed_by(kind: type) -> Callable[[str], object]:
    def parse(text: str):
        try:
            return kind.parse(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    parse.__name__ = kind.__name__
    return parse


def _tuple_of(item: type, meta: dict):
    one = _bounded(item, meta) if item in (int, float) else item

    def parse(text: str) -> tuple:
        return tuple(one(x) for x in text.split(","))

    parse.__name__ = f"comma-separated {item.__name__}"  # argparse's "invalid ... value"
    return parse


def show(value) -> str:
    """A default as the help shows it."""
    if isinstance(value, tuple):
        return ",".join(f"{x:g}" if isinstance(x, float) else str(x) for x in value)
    return f"{value:g}" if isinstance(value, float) else str(value)


def _unwrap(kind):
    """`X | None` -> X."""
    if typing.get_origin(kind) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(kind) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return kind


def _argument(kind, default, meta) -> dict:
    """argparse keywords for a field of type `kind`."""
    kind = _unwrap(kind)
    if meta.get("nonempty"):
        return {"type": _nonempty(kind)}
    if isinstance(kind, type) and hasattr(kind, "parse"):
        return {"type": _parsed_by(kind), "metavar": getattr(kind, "METAVAR", None)}
    if kind is bool:
        if default:
            return {"action": argparse.BooleanOptionalAction}
        return {"action": "store_true"}
    if typing.get_origin(kind) is typing.Literal:
        choices = typing.get_args(kind)
        return {"type": type(choices[0]), "choices": choices}
    if typing.get_origin(kind) is tuple:
        item, rest = typing.get_args(kind)[0], typing.get_args(kind)[1:]
        if rest != (Ellipsis,):
            raise TypeError(f"only tuple[X, ...] fields become options, got {kind}")
        if meta.get("append") or meta.get("positional"):
            return {"type": item}
        return {"type": _tuple_of(item, meta), "metavar": f"{item.__name__.upper()},..."}
    if kind in (int, float):  # finite, and within the field's range where it declares one
        return {"type": _bounded(kind, meta)}
    if kind in (str, Path):
        return {"type": kind}
    raise TypeError(f"no command-line form for a field of type {kind}")


def _help(doc: str, cls: type, default, fmt: dict) -> str:
    """A docstring as argparse help: `field` names become their options, {names} are filled
    from `fmt`, the default is added unless the text says it, % is escaped."""
    for f in dataclasses.fields(cls):
        doc = doc.replace(f"`{f.name}`", flag(f.name))
    if fmt:
        doc = doc.format(**fmt)
    if "default" not in doc and default not in (None, False, (), dataclasses.MISSING, ""):
        doc += f" (default: {show(default)})"
    return doc.replace("%", "%%")


def _default_of(f: dataclasses.Field):
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def add_options(
    parser: argparse.ArgumentParser,
    cls: type,
    defaults: dict | None = None,
    *,
    unset: bool = False,
    fmt: dict | None = None,
    group: bool = True,
):
    """One option per field of dataclass `cls` (in a group titled by its docstring's first
    line unless `group` is False).

    `defaults` replaces the dataclass's default of some fields (shown in the help); with `unset`
    every option parses to None when not given (see `given`); `fmt` fills {names} in the
    docstrings (help computed at run time)."""
    defaults = defaults or {}
    docs, hints = field_docs(cls), typing.get_type_hints(cls, vars(sys.modules[cls.__module__]))
    target = (
        parser.add_argument_group(cls.__name__, (cls.__doc__ or "").split("\n")[0])
        if group
        else parser
    )
    for f in dataclasses.fields(cls):
        if f.name not in docs:
            raise TypeError(f"{cls.__name__}.{f.name} has no docstring to be its --help")
        meta = dict(f.metadata)
        default = defaults.get(f.name, _default_of(f))
        kw = _argument(hints[f.name], default, meta)
        kw["help"] = _help(docs[f.name], cls, default, fmt or {})
        if meta.get("required"):
            kw["required"] = True
        if "metavar" in meta:
            kw["metavar"] = meta["metavar"]
        if kw.get("metavar") is None:
            kw.pop("metavar", None)
        if meta.get("positional"):
            _positional(target, f, _unwrap(hints[f.name]), kw, default)
            continue
        if meta.get("append"):
            kw["action"] = "append"
        value = None if unset else default
        if value is dataclasses.MISSING:
            kw["required"], value = True, None
        if meta.get("append") and not unset:
            value = []
        target.add_argument(meta.get("flag", flag(f.name)), dest=f.name, default=value, **kw)
    return target


def _positional(target, f: dataclasses.Field, kind, kw: dict, default) -> None:
    kw.setdefault("metavar", f.name.upper())
    if f.metadata.get("remainder"):
        kw.pop("type", None)
        kw["nargs"] = argparse.REMAINDER
    elif typing.get_origin(kind) is tuple:
        kw["nargs"] = "+"
    elif default is not dataclasses.MISSING:
        kw["nargs"], kw["default"] = "?", default
    target.add_argument(f.name, **kw)


def given(args: argparse.Namespace, cls: type) -> dict:
    """The fields of `cls` whose options were given on the command line (`unset` options)."""
    return {
        f.name: getattr(args, f.name)
        for f in dataclasses.fields(cls)
        if getattr(args, f.name, None) is not None
    }


def with_flags(message: str, *classes: type) -> str:
    """A config's check message in the command line's words: each field name of `classes`
    that has an underscore, or opens the message (`lr=inf: ...`), becomes its option."""
    for cls in classes:
        for f in dataclasses.fields(cls):
            if "_" in f.name:
                message = re.sub(rf"(?<![\w-]){f.name}\b", flag(f.name), message)
            elif message.startswith(f"{f.name}="):
                message = flag(f.name) + " " + message[len(f.name) + 1 :]
    return message


def refuse_unused(opts, kind: str, why: str) -> None:
    """UsageError for the first option of `opts` given (not its default) whose field declares
    `only` (the kinds of scene it applies to) without `kind`: the command would ignore it, so
    it is refused, saying `why` and where it applies."""
    for f in dataclasses.fields(opts):
        only = f.metadata.get("only")
        if only is None or kind in only:
            continue
        if getattr(opts, f.name) != _default_of(f):
            shown = getattr(opts, f.name)
            shown = ",".join(map(str, shown)) if isinstance(shown, tuple) else shown
            raise UsageError(
                f"{f.metadata.get('flag', flag(f.name))} {shown}: not used on {why}; accepted "
                f"only on {' or '.join(only)} scenes"
            )


def options_of(cls: type, args: argparse.Namespace):
    """The dataclass `cls` from the parsed `args` (a list from a repeatable option becomes a
    tuple, as the field's type says)."""
    values = {}
    for f in dataclasses.fields(cls):
        v = getattr(args, f.name)
        values[f.name] = tuple(v) if isinstance(v, list) else v
    return cls(**values)


# ---- commands ---------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Command:
    """One (sub)command: its options dataclass and the function that runs it."""

    help: str
    """One line in the list of commands."""
    run: str = ""
    """`module:function` taking the options and returning the exit status (imported when the
    command runs: parsing costs no heavy import)."""
    options: type | None = None
    """The dataclass of its options (None: it takes none)."""
    description: str = ""
    """The text of its --help (default: `help`)."""
    sub: dict[str, Command] | None = None
    """Subcommands instead of `run`."""
    raw_description: bool = False
    """Keep the description's line breaks."""
    fmt: dict = dataclasses.field(default_factory=dict)
    """Values of the {names} in its options' docstrings."""


class Parser(argparse.ArgumentParser):
    """argparse with its errors as UsageError: one line through the error boundary; a negative
    number in any form (`-1e-3`, `-inf`) is a value, not an option, so that its check can name
    what is accepted."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = re.compile(
            r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$|^-(inf|infinity|nan)$", re.IGNORECASE
        )

    def error(self, message: str):
        raise UsageError(f"{message} (see `{self.prog} --help`)")


def _fill(parser: argparse.ArgumentParser, cmd: Command) -> None:
    if cmd.options is not None:
        add_options(parser, cmd.options, group=False, fmt=cmd.fmt)
    if cmd.sub:
        sub = parser.add_subparsers(dest="_command_" + parser.prog.replace(" ", "_"),
                                    required=True, metavar="COMMAND")  # fmt: skip
        for name, child in cmd.sub.items():
            p = sub.add_parser(
                name,
                help=child.help,
                description=child.description or child.help,
                formatter_class=argparse.RawDescriptionHelpFormatter
                if child.raw_description
                else argparse.HelpFormatter,
            )
            p.set_defaults(_command=child)
            _fill(p, child)


def build_parser(prog: str, root: Command) -> argparse.ArgumentParser:
    """The parser of `root` and every subcommand under it."""
    parser = Parser(prog=prog, description=root.description or root.help)
    _fill(parser, root)
    return parser


def parse(prog: str, root: Command, argv: list[str]) -> tuple[Command, object]:
    """(the command `argv` names, its options dataclass); UsageError with argparse's message
    otherwise."""
    args = build_parser(prog, root).parse_args(argv)
    cmd = getattr(args, "_command", root)
    return cmd, (options_of(cmd.options, args) if cmd.options is not None else None)


def run_command(cmd: Command, opts) -> int:
    """Import and call the command's function on its options."""
    import importlib

    module, _, name = cmd.run.partition(":")
    return getattr(importlib.import_module(module), name)(opts)
