"""The trainers' command lines: options generated from config dataclasses by
`config.options` (one `--field-name` per field, its docstring as the help, the dataclass's
default), the run folder's own `RunOptions`, and `TrainerCommand`, the command of a trainer
with a run folder.

Every generated option parses to None when it is not given, so that a trainer can tell the
options given on the command line (`given`) from the defaults (`build`); `--resume` uses that to
change only what was asked for.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import typing
from collections.abc import Iterable
from pathlib import Path

import torch

from rwm_lab.config import options
from rwm_lab.config.options import field_docs, flag, given, show  # noqa: F401 - the trainers' names
from rwm_lab.config.program import guarded
from rwm_lab.training.artefacts import check_destination, export_destination
from rwm_lab.training.runfolder import RunFolder


def add_options(
    parser: argparse.ArgumentParser, cls: type, defaults: dict | None = None
) -> argparse._ArgumentGroup:
    """One option per field of dataclass `cls` (`config.options.add_options`), each parsing to
    None when not given (see `given`); `defaults` replaces some fields' defaults."""
    return options.add_options(parser, cls, defaults, unset=True)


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
                f"{command}: {flag(name)} {show(value)} ignored on --resume: the run keeps "
                f"{show(getattr(stored, name))}",
                file=sys.stderr,
            )
    return dataclasses.replace(stored, **{k: v for k, v in new.items() if k in changeable})


@dataclasses.dataclass(frozen=True)
class RunOptions:
    """The options of a trainer's run folder (not config fields)."""

    out: str = dataclasses.field(default="", metadata={"nonempty": True})
    """run folder (checkpoints, logs) (default: {out})"""
    resume: bool = False
    """continue from the run folder's latest checkpoint with its stored settings ({resumable}
    may change)"""
    threads: int = dataclasses.field(default=1, metadata={"range": (1, 1024)})
    """torch CPU threads (default 1: on 2 shared cores, 2 threads ran 10x slower whenever
    another job was busy)"""
    export_only: bool = False
    """export from the run folder, no training"""
    export_to: str | None = dataclasses.field(default=None, metadata={"nonempty": True})
    """write weights + manifest here after training or with --export-only (default with
    --export-only: {export_to} inside the run folder)"""
    export_which: typing.Literal["best", "latest"] = "best"
    """which weights to export"""
    overwrite: bool = False
    """replace an export file (and its manifest) that exists"""
    smoke: bool = False
    """{smoke}"""


def add_run_options(
    parser: argparse.ArgumentParser, out: str, export_to: str, resumable: Iterable[str], smoke=""
) -> None:
    """The options of a trainer's run folder (`RunOptions`): --out, --resume, --threads, the
    export's and --smoke."""
    fmt = {"out": out, "export_to": export_to, "smoke": smoke or "a tiny run (a test)"}
    fmt["resumable"] = ", ".join(flag(f) for f in resumable)
    options.add_options(parser, RunOptions, {"out": out}, fmt=fmt, group=False)


@dataclasses.dataclass(frozen=True)
class TrainerCommand:
    """The command line of a trainer with a run folder (`rwm-lab train walker`, ...): the run's
    options, then one per field of each config dataclass."""

    prog: str
    description: str
    out: str
    """The default run folder."""
    export_to: str
    """The file name `--export-only` writes inside the run folder without `--export-to`."""
    configs: dict[str, type]
    """The config dataclasses, by their key in the run's `state.json`; `train` takes them in
    this order."""
    resumable: tuple[str, ...]
    """The settings that `--resume` may change; the others are the run's."""
    smoke: dict[type, dict]
    """`--smoke`'s settings (a test); an option given on the command line still applies."""
    smoke_help: str
    defaults: dict = dataclasses.field(default_factory=dict)
    """The trainer's defaults where they differ from the dataclasses'."""

    def parser(self) -> argparse.ArgumentParser:
        p = options.Parser(prog=self.prog, description=self.description)
        add_run_options(p, self.out, self.export_to, self.resumable, self.smoke_help)
        for cls in self.configs.values():
            add_options(p, cls, self.defaults)
        return p

    def settings(self, args: argparse.Namespace, stored: dict | None = None) -> tuple:
        """The run's configs: with `stored` (a resumed run's state), its settings with the
        `resumable` options given; else the options given, else `--smoke`'s settings, else
        the defaults."""
        if stored is not None:
            return tuple(
                resumed(cls(**stored[key]), args, self.resumable, self.prog)
                for key, cls in self.configs.items()
            )
        out = []
        for cls in self.configs.values():  # an option given wins over --smoke's, as over defaults
            smoke = self.smoke.get(cls, {}) if args.smoke else {}
            out.append(build(cls, args, {**self.defaults, **smoke}))
        return tuple(out)

    def main(self, argv: list[str] | None, train, export, exported) -> int:
        """Parse `argv`, then export (`--export-only`) or train and maybe export, inside the
        command line's error boundary (a user error: one line on stderr, exit 2).

        `train(run, *configs, resume, command)` returns the final loop state, `export(run,
        dest, which)` the manifest, which `exported(manifest)` describes in a few words."""
        argv = list(sys.argv[1:] if argv is None else argv)
        debug = "--debug" in argv
        argv = [a for a in argv if a != "--debug"]
        return guarded(lambda: self._main(argv, train, export, exported), debug)

    def _main(self, argv: list[str], train, export, exported) -> int:
        args = self.parser().parse_args(argv)
        torch.set_num_threads(args.threads)
        torch.set_flush_denormal(True)
        run = Path(args.out)
        if args.export_only:  # checked first: a refused file costs no work (training.artefacts)
            dest = export_destination(run, args.export_to, self.export_to, args.overwrite)
            print(f"exported {dest} ({exported(export(run, dest, args.export_which))})")
            return 0
        if args.export_to:
            check_destination(args.export_to, args.overwrite, named=True)
        stored = RunFolder(run).stored_state() if args.resume else None
        try:
            configs = self.settings(args, stored)
        except ValueError as exc:  # a config's own check of its values: a usage error
            message = options.with_flags(str(exc), *self.configs.values())
            raise options.UsageError(f"{self.prog}: {message}") from None
        command = [*self.prog.split(), *argv]
        try:
            state = train(run, *configs, args.resume, command)
        except KeyboardInterrupt:  # stopped at a step boundary: say what the folder keeps
            print(f"interrupted: kept {RunFolder(run).kept()}", flush=True)
            raise
        if args.export_to:
            export(run, Path(args.export_to), args.export_which)
        print(f"done: {state['step']} agent steps, best eval {state['best_return']:.1f}")
        return 0
