"""`rwm-lab`: the lab's command line. Every subcommand's options are a dataclass (here for
`serve`, `record` and `train`, in `studies.options` for the studies), parsed by
`config.options`; every subcommand runs inside the one error boundary of `config.program`.

A user error (scene, checkpoint, file system, option values, a blow-up while building a
session) prints one line `rwm-lab: error: ...` and exits 2; a runtime failure exits 1;
`--debug` (anywhere on the line) shows the traceback. SIGTERM, SIGHUP and SIGQUIT are handled
like Ctrl-C: `record` closes its file with its footer, `serve` stops and closes an open
recording, other commands stop between steps and keep what they finished; the exit status is
128 + the first signal's number (130 for Ctrl-C, 143 for SIGTERM, 129 for SIGHUP, 131 for
SIGQUIT).
"""

from __future__ import annotations

import errno
import signal
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from rwm_lab.config.options import Command, Host, UsageError
from rwm_lab.config.program import (
    between_steps,
    finishing,
    guarded,
    os_message,
    run_program,
    shielded,
    signal_seen,
    stop_requested,
    stopped_signal,
)
from rwm_lab.config.scene import PERTURBATION_MODES, SceneError, available_scenes, load_scene
from rwm_lab.config.text import printable
from rwm_lab.sim.conditions import HELP, OneCondition, on_scene
from rwm_lab.sim.families import family_of
from rwm_lab.studies.options import (
    BENCH_SCENES,
    BENCH_UNTRAINED,
    DEFAULT_SCENE,
    RECORDINGS_DIR,
    STEPS,
    STUDIES,
    SceneOptions,
)

__all__ = ["BENCH_SCENES", "BENCH_UNTRAINED", "COMMANDS", "DEFAULT_SCENE", "TRAINERS", "main"]

LOCALHOST = Host("127.0.0.1")
PerturbationChoice = Literal[("scene", *PERTURBATION_MODES)]
TRAINER_MODULES = {
    "walker": "rwm_lab.training.walker",
    "world-model": "rwm_lab.training.fit_world_model",
    "humanoid-walk": "rwm_lab.training.humanoid_walk",
}
"""`rwm-lab train TARGET`: the module whose `cli` trains it."""
TRAINERS = tuple(TRAINER_MODULES)
Trainer = Literal[TRAINERS]


@dataclass(frozen=True)
class GlobalOptions:
    debug: bool = False
    """show the Python traceback of an error (accepted anywhere on the line)"""


@dataclass(frozen=True)
class ServeOptions(SceneOptions):
    host: Host = LOCALHOST
    """address to bind (default 127.0.0.1; another address exposes the panel, which has no
    authentication, to the network)"""
    port: int = field(default=8080, metadata={"range": (0, 65535)})
    """port, 0..65535 (default 8080; a port in use is an error; 0 picks a free one)"""
    controller: OneCondition | None = None
    """a condition of `rwm-lab conditions`: {names}; {form} (default: the scene's
    [controller])"""
    replay: Path | None = field(default=None, metadata={"metavar": "FILE.rrd"})
    """a recording (.rrd) that `rwm-lab record` or the panel wrote: open it in the Replay
    folder at once, on the scene it was recorded on (SCENE, --set and --controller are then
    not used)"""


@dataclass(frozen=True)
class RecordOptions(SceneOptions):
    scene: str = field(metadata={"positional": True, "metavar": "SCENE"})
    """scene name (see `rwm-lab scenes`) or path to a scene .toml file"""
    steps: int | None = field(default=None, metadata=STEPS)
    """agent steps to run (default: the scene's run.steps)"""
    controller: OneCondition | None = None
    """a condition of `rwm-lab conditions`: {names}; {form} (default: the scene's
    [controller])"""
    perturbation: PerturbationChoice = "scene"
    """perturbation mode (rotation and curl: point mass); `scene` keeps the scene's schedule"""
    out: Path | None = None
    """output .rrd path (default: recordings/<scene>-<time>.rrd); an existing file is refused
    unless --overwrite"""
    overwrite: bool = False
    """replace an existing --out file (and its .reaches.png)"""
    no_progress: bool = False
    """hide the progress bar"""
    twin: bool = False
    """also run a No-Adaptation twin (same scene, seed and perturbation, controller none) in
    lockstep; its entities go under twin/ (twin/metrics/reward, ...)"""
    no_state: bool = False
    """leave out the physics state per step (replay/state): a smaller file that replay, export
    and video refuse"""


@dataclass(frozen=True)
class TrainOptions:
    what: Trainer = field(metadata={"positional": True, "metavar": "TARGET"})
    """what to train: walker, world-model or humanoid-walk"""
    args: tuple[str, ...] = field(default=(), metadata={"positional": True, "remainder": True})
    """options of that trainer (`rwm-lab train TARGET --help`)"""


def _serve(opts: ServeOptions) -> int:
    overrides, cond = list(opts.overrides), None
    if opts.replay is not None:
        return _serve_replay(opts)
    if opts.controller is not None:  # checked on the scene before the port or the loop
        from rwm_lab.sim.conditions import condition_names, condition_overrides

        scene = load_scene(opts.scene, overrides)
        (cond,) = on_scene(scene, opts.controller)
        if cond.split("[")[0].strip() == "online":
            live = [n for n in condition_names(scene) if n != "online"]
            raise UsageError(
                "--controller online: the panel starts on a fixed agent; pick 'online' in its "
                f"Controller list once it runs; accepted by serve: {', '.join(live)}"
            )
        overrides += condition_overrides(cond)
    from rwm_lab.panel import serve
    from rwm_lab.panel.security import check_bind

    try:  # a bad host or port fails at once, before the scene is built
        check_bind(opts.host, opts.port)
    except OSError:
        raise
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    from rwm_lab.config.process import configure_process

    configure_process()
    serve(opts.scene, host=opts.host, port=opts.port, overrides=overrides, seed=opts.seed,
          condition=cond)  # fmt: skip
    return 128 + signal_seen[0] if signal_seen else 0


def _serve_replay(opts: ServeOptions) -> int:
    """`serve --replay FILE`: the recording checked before the port is taken."""
    from rwm_lab.panel import serve
    from rwm_lab.panel.replay import check_replayable
    from rwm_lab.panel.security import check_bind

    try:
        check_bind(opts.host, opts.port)
        check_replayable(opts.replay)
    except OSError:
        raise
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    from rwm_lab.config.process import configure_process

    configure_process()
    serve(host=opts.host, port=opts.port, seed=opts.seed, replay=opts.replay)
    return 128 + signal_seen[0] if signal_seen else 0


def _scenes(opts) -> int:
    for name, path in available_scenes().items():
        try:
            desc = load_scene(path).description
        except SceneError as exc:
            desc = f"(invalid: {exc})"
        print(printable(f"{name:28s} {desc}"))  # one line, no terminal escapes
    return 0


def _list_conditions(opts) -> int:
    from rwm_lab.sim.conditions import CONDITIONS, condition_names

    scenes = {}
    for name, path in available_scenes().items():
        try:
            scenes[name] = load_scene(path)
        except SceneError:
            continue
    for name, cond in CONDITIONS.items():
        cannot = [n for n, sc in scenes.items() if name not in condition_names(sc)]
        note = f" (not on: {', '.join(cannot)})" if cannot else ""
        print(f"{name:16s} {cond.help}{note}")
    print(f"\n{HELP['form'].replace('`', '')}")
    return 0


def _destination(opts: RecordOptions, scene) -> Path:
    """Where `record` writes, refused (UsageError) before any work when unusable."""
    from rwm_lab.sinks.files import claim
    from rwm_lab.sinks.record import check_destination, default_recording_path

    try:
        if opts.out is None:  # a default name another run claimed meanwhile: the next one
            for _ in range(100):
                out = check_destination(default_recording_path(RECORDINGS_DIR, scene.name))
                try:
                    claim(out)  # this process's alone until it exits
                    return out
                except FileExistsError:
                    continue
            raise FileExistsError(errno.EEXIST, "every default name is taken", str(out))
        out = check_destination(opts.out, overwrite=opts.overwrite)
        claim(out)  # a second writer to the same file is refused at once
        if family_of(scene).reaching:
            check_destination(out.with_suffix(".reaches.png"), overwrite=opts.overwrite)
        return out
    except OSError as exc:
        raise UsageError(os_message(exc)) from None


def _record(opts: RecordOptions) -> int:
    from rwm_lab.config.process import configure_process

    scene = load_scene(opts.scene, opts.overrides)  # first: a bad scene costs no heavy import
    configure_process()
    on_scene(scene, opts.controller)
    from rwm_lab.sim.preflight import build_condition_session, build_session

    out = _destination(opts, scene)
    twin = None
    if opts.twin:  # built first: the main session then starts from the same torch seed state
        twin = build_session(
            scene, controller="none", perturbation=opts.perturbation, seed=opts.seed
        )
    session = build_condition_session(scene, opts.controller, opts.perturbation, opts.seed)
    label = opts.controller or session.controller.name
    # a stop signal from here on (the file opening included) stops the run between steps
    done, reaches, twin_reaches = _record_run(opts, session, twin, out)
    finishing()  # the file is closed: a further signal no longer cuts the report short
    if reaches is not None and reaches.collector.errors:
        png = out.with_suffix(".reaches.png")
        extra = [(twin_reaches, "none (twin)")] if twin_reaches is not None else []
        reaches.write(png, label, scene.name, extra)
        print(f"reach learning curve: {png}")
    for message in session.messages:
        print(f"note: {printable(message, visible=True)}", file=sys.stderr)
    if signal_seen:
        name = signal.Signals(stopped_signal()).name
        said = f"interrupted after {done} steps to {out} ({name}; the file is closed)"
        print(printable(said, visible=True))
        return 128 + stopped_signal()
    print(printable(f"wrote {done} steps to {out}", visible=True))
    return 0


def _record_run(opts: RecordOptions, session, twin, out: Path) -> tuple:
    """Run the session (and its twin) into the recording at `out`, the file closed with its
    footer whatever happens; (steps done, the reach sinks or None)."""
    steps = opts.steps or session.scene.run.steps
    with between_steps():
        return _record_steps(opts, session, twin, out, steps)


def _record_steps(opts: RecordOptions, session, twin, out: Path, steps: int) -> tuple:
    from rwm_lab.sim.run import run, run_lockstep
    from rwm_lab.sinks.progress import ProgressBar
    from rwm_lab.sinks.record import RerunRecorder

    recorder = bar = reaches = twin_reaches = None
    done, failure = 0, None
    try:
        recorder = RerunRecorder(out, session.scene, session.env.actuator_names,
                                 twin=twin is not None, env=session.env,
                                 condition=opts.controller or session.controller.name,
                                 state=not opts.no_state)  # fmt: skip
        planar = family_of(session.scene).reaching
        reaches = _ReachFigureSink() if planar else None
        twin_reaches = _ReachFigureSink() if planar and twin is not None else None
        twin_sinks = [recorder.record_twin, *([twin_reaches] if twin_reaches else [])]
        bar = ProgressBar(steps, disable=opts.no_progress)
        theory = []
        if session.scene.run.theory:  # Theorem 1's gauge fills in each record before it is written
            from rwm_lab.sinks.theorem1_gauge import TheorySink

            theory = [TheorySink(session)]
        sinks = [*theory, recorder, *([reaches] if reaches else []), bar]
        if twin is None:
            done = run(session, steps, sinks, stop=stop_requested)
        else:
            done = run_lockstep(session, twin, steps, sinks, twin_sinks, stop=stop_requested)
    except KeyboardInterrupt:  # a second signal: stop now (the file is still closed)
        done = recorder.steps_seen if recorder is not None else 0
    except OSError as exc:  # RecordingWriteError: a full disk, an I/O error
        failure = exc
        done = recorder.steps_written if recorder is not None else 0
    finally:
        with shielded():  # a further signal waits for the footer (the watchdog bounds it)
            try:
                if bar is not None:
                    bar.close()
            finally:
                if recorder is not None:
                    recorder.close()
    if failure is not None:
        raise failure
    return done, reaches, twin_reaches


class _ReachFigureSink:
    def __init__(self):
        from rwm_lab.sinks.reaches import ReachCollector

        self.collector = ReachCollector()

    def __call__(self, record) -> None:
        self.collector(record)

    def write(self, path: Path, controller: str, title: str, extra=()) -> None:
        """The learning curve of `controller`, and of each (sink, label) in `extra` beside it."""
        from rwm_lab.studies.aftereffect import plot_learning_curves

        series = [self.collector.series(controller)]
        series += [s.collector.series(label) for s, label in extra if s.collector.errors]
        plot_learning_curves(series, path, title)


def _train(opts: TrainOptions) -> int:
    import importlib

    from rwm_lab.config.process import configure_process

    configure_process()
    return importlib.import_module(TRAINER_MODULES[opts.what]).cli(list(opts.args))


COMMANDS: dict[str, Command] = {
    "serve": Command(
        "serve the live browser lab (viser) over a running scene",
        "rwm_lab.cli:_serve",
        ServeOptions,
        "Start the simulation loop on SCENE and serve the viser control panel. Binds 127.0.0.1 "
        "unless --host says otherwise. Ctrl-C stops the server and closes any open recording.",
        fmt=HELP,
    ),
    "scenes": Command(
        "list the scenes with a one-line description each",
        "rwm_lab.cli:_scenes",
        description="List the scenes shipped in scenes/.",
    ),
    "conditions": Command(
        "list the conditions (--controller, --controllers) with a one-line description each",
        "rwm_lab.cli:_list_conditions",
        description="List the conditions of rwm_lab/sim/conditions.py that every command's "
        "--controller / --controllers accepts, and the scenes that cannot run one.",
    ),
    "record": Command(
        "run a scene headless and write a rerun .rrd recording",
        "rwm_lab.cli:_record",
        RecordOptions,
        "Run a scene headless with a progress bar and write an .rrd (open it with `rerun "
        "FILE.rrd`). Ctrl-C closes the file cleanly.",
        fmt=HELP,
    ),
    **STUDIES,
}
"""Every subcommand but `train` (whose targets parse their own options)."""

ROOT = Command(
    "",
    options=GlobalOptions,
    description="Reflexive World Models lab: run scenes with RWM on or off, perturb the "
    "actuators, record, serve a live panel, reproduce the paper's experiments, run the studies.",
    sub={
        **COMMANDS,
        "train": Command(
            "train an agent or world model (reproduces checkpoints)",
            "rwm_lab.cli:_train",
            TrainOptions,
            "rwm-lab train walker | world-model SCENE | humanoid-walk [options]: see `rwm-lab "
            "train TARGET --help`.",
        ),
    },
)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if len(argv) >= 2 and argv[0] == "train" and argv[1] in TRAINERS:  # the trainer's options
        debug = "--debug" in argv
        opts = TrainOptions(argv[1], tuple(a for a in argv[2:] if a != "--debug"))
        return guarded(lambda: _train(opts), debug)
    return run_program("rwm-lab", ROOT, argv)


if __name__ == "__main__":
    sys.exit(main())
