"""The trainers' command lines: options generated from config dataclasses (one `--field-name`
per field, its docstring, the string literal right after the field, as the help, the dataclass's
default) and `TrainerCommand`, the command of a trainer with a run folder.

Every generated option parses to None when it is not given, so that a trainer can tell the
options given on the command line (`given`) from the defaults (`build`); `--resume` uses that to
change only what was asked for.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import itertools
import sys
import textwrap
import typing
from collections.abc import Iterable
from pathlib import Path

import torch

from rwm_lab.training.runfolder import RunFolder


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


def _tuple_of(item: type):
    def parse(text: str) -> tuple:
        return tuple(item(x) for x in text.split(","))

    parse.__name__ = f"comma-separated {item.__name__}"  # argparse's "invalid ... value"
    return parse


def _show(value) -> str:
    if isinstance(value, tuple):
        return ",".join(f"{x:g}" if isinstance(x, float) else str(x) for x in value)
    return f"{value:g}" if isinstance(value, float) else str(value)


def _argument(kind, default) -> dict:
    """argparse keywords for a field of type `kind`."""
    if kind is bool:
        return (
            {"action": "store_true"} if not default else {"action": argparse.BooleanOptionalAction}
        )
    if typing.get_origin(kind) is typing.Literal:
        choices = typing.get_args(kind)
        return {"type": type(choices[0]), "choices": choices}
    if typing.get_origin(kind) is tuple:
        item, rest = typing.get_args(kind)[0], typing.get_args(kind)[1:]
        if rest != (Ellipsis,):
            raise TypeError(f"only tuple[X, ...] fields become options, got {kind}")
        return {"type": _tuple_of(item), "metavar": f"{item.__name__.upper()},..."}
    if kind in (int, float, str):
        return {"type": kind}
    raise TypeError(f"no command-line form for a field of type {kind}")


def _help(doc: str, cls: type) -> str:
    """A docstring as argparse help: `field` names become their options, % is escaped."""
    for f in dataclasses.fields(cls):
        doc = doc.replace(f"`{f.name}`", flag(f.name))
    return doc.replace("%", "%%")


def add_options(
    parser: argparse.ArgumentParser, cls: type, defaults: dict | None = None
) -> argparse._ArgumentGroup:
    """One option per field of dataclass `cls`, in a group titled by its docstring's first line.

    `defaults` replaces the dataclass's default of some fields (shown in the help, used by
    `build`)."""
    defaults = defaults or {}
    docs, hints = field_docs(cls), typing.get_type_hints(cls, vars(sys.modules[cls.__module__]))
    group = parser.add_argument_group(cls.__name__, (cls.__doc__ or "").split("\n")[0])
    for f in dataclasses.fields(cls):
        if f.name not in docs:
            raise TypeError(f"{cls.__name__}.{f.name} has no docstring to be its --help")
        default = defaults.get(f.name, f.default)
        help = _help(docs[f.name], cls) + f" (default: {_show(default)})"
        group.add_argument(
            flag(f.name), dest=f.name, default=None, help=help, **_argument(hints[f.name], default)
        )
    return group


def given(args: argparse.Namespace, cls: type) -> dict:
    """The fields of `cls` whose options were given on the command line."""
    return {
        f.name: getattr(args, f.name)
        for f in dataclasses.fields(cls)
        if getattr(args, f.name, None) is not None
    }


def build(cls: type, args: argparse.Namespace, defaults: dict | None = None, **overrides):
    """`cls` from `overrides`, else the options given, else `defaults` (those of `cls`'s fields),
    else the dataclass's defaults."""
    names = {f.name for f in dataclasses.fields(cls)}
    own = {k: v for k, v in (defaults or {}).items() if k in names}
    return cls(**{**own, **given(args, cls), **overrides})


def resumed(stored, args: argparse.Namespace, changeable: Iterable[str], command: str):
    """The stored config with the given options among `changeable` applied; a given option
    outside them that differs from the stored value is named on stderr and not applied."""
    new = given(args, type(stored))
    for name, value in new.items():
        if name not in changeable and value != getattr(stored, name):
            print(
                f"{command}: {flag(name)} {_show(value)} ignored on --resume: the run keeps "
                f"{_show(getattr(stored, name))}",
                file=sys.stderr,
            )
    return dataclasses.replace(stored, **{k: v for k, v in new.items() if k in changeable})


def add_run_options(
    parser: argparse.ArgumentParser, out: str, export_to: str, resumable: Iterable[str]
) -> None:
    """The options of a trainer's run folder (not config fields): --out, --resume, --threads
    and the export's."""
    p = parser
    p.add_argument("--out", default=out, help="run folder (checkpoints, logs)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue from the run folder's latest checkpoint with its stored settings "
        f"({', '.join(flag(f) for f in resumable)} may change)",
    )
    # One thread: on 2 shared cores, 2 threads ran 10x slower whenever another job was busy.
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument(
        "--export-only", action="store_true", help="export from the run folder, no training"
    )
    p.add_argument(
        "--export-to",
        default=None,
        help="write weights + manifest here after training or with --export-only "
        f"(default {export_to} with --export-only)",
    )
    p.add_argument(
        "--export-which", choices=["best", "latest"], default="best", help="which weights to export"
    )


@dataclasses.dataclass(frozen=True)
class TrainerCommand:
    """The command line of a trainer with a run folder (`rwm-lab train walker`, ...): the run's
    options, then one per field of each config dataclass."""

    prog: str
    description: str
    out: str
    """The default run folder."""
    export_to: str
    """Where `--export-only` writes without `--export-to`."""
    configs: dict[str, type]
    """The config dataclasses, by their key in the run's `state.json`; `train` takes them in
    this order."""
    resumable: tuple[str, ...]
    """The settings that `--resume` may change; the others are the run's."""
    smoke: dict[type, dict]
    """`--smoke`'s settings (a test); `--steps` still applies."""
    smoke_help: str
    defaults: dict = dataclasses.field(default_factory=dict)
    """The trainer's defaults where they differ from the dataclasses'."""

    def parser(self) -> argparse.ArgumentParser:
        p = argparse.ArgumentParser(prog=self.prog, description=self.description)
        add_run_options(p, self.out, self.export_to, self.resumable)
        p.add_argument("--smoke", action="store_true", help=self.smoke_help)
        for cls in self.configs.values():
            add_options(p, cls, self.defaults)
        return p

    def settings(self, args: argparse.Namespace, stored: dict | None = None) -> tuple:
        """The run's configs: with `stored` (a resumed run's state), its settings with the
        `resumable` options given; else the options given (`--smoke`'s first), else the
        defaults."""
        if stored is not None:
            return tuple(
                resumed(cls(**stored[key]), args, self.resumable, self.prog)
                for key, cls in self.configs.items()
            )
        steps = {"steps": args.steps} if getattr(args, "steps", None) else {}
        out = []
        for cls in self.configs.values():
            fixed = self.smoke.get(cls, {}) if args.smoke else {}
            if "steps" in {f.name for f in dataclasses.fields(cls)}:
                fixed = {**fixed, **steps}
            out.append(build(cls, args, self.defaults, **fixed))
        return tuple(out)

    def main(self, argv: list[str] | None, train, export, exported) -> int:
        """Parse `argv`, then export (`--export-only`) or train and maybe export.

        `train(run, *configs, resume, command)` returns the final loop state, `export(run,
        dest, which)` the manifest, which `exported(manifest)` describes in a few words."""
        args = self.parser().parse_args(argv)
        torch.set_num_threads(args.threads)
        torch.set_flush_denormal(True)
        run = Path(args.out)
        if args.export_only:
            dest = Path(args.export_to or self.export_to)
            print(f"exported {dest} ({exported(export(run, dest, args.export_which))})")
            return 0
        stored = RunFolder(run).stored_state() if args.resume else None
        try:
            configs = self.settings(args, stored)
        except ValueError as exc:  # a config's own check of its values: a usage error
            self.parser().error(str(exc))
        command = [*self.prog.split(), *(sys.argv[1:] if argv is None else argv)]
        state = train(run, *configs, args.resume, command)
        if args.export_to:
            export(run, Path(args.export_to), args.export_which)
        print(f"done: {state['step']} agent steps, best eval {state['best_return']:.1f}")
        return 0
