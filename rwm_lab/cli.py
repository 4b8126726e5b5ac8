"""`rwm-lab`: the lab's command line (argparse; every option has help text).

One error boundary (`main`): an anticipated failure (scene, checkpoint, file system, option
values, a blow-up while building a session) prints one line `rwm-lab: error: ...` and exits
2 for bad usage or input, 1 for a runtime failure; `--debug` (anywhere on the line) shows the
traceback. SIGTERM and SIGHUP are handled like Ctrl-C: `record` closes its file with its
footer, `serve` stops and closes an open recording, other commands stop; the exit status is
128 + the signal's number (130 for Ctrl-C, 143 for SIGTERM, 129 for SIGHUP).
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import traceback
from pathlib import Path

from rwm_lab.config.scene import (
    PROJECT_DIR,
    SEED_MAX,
    SceneError,
    available_scenes,
    load_scene,
)

DEFAULT_SCENE = "pointmass-aftereffect"
BENCH_SCENES = ("pointmass-aftereffect", "walker-step", "humanoid-stand", "humanoid-walk")
BENCH_UNTRAINED = "walker-untrained"
"""`bench` only: walker-step with an untrained network of the walker's sizes (not a scene)."""


def _count(low: int):
    """argparse type: an integer >= low (refused with a message otherwise, never clipped)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"{value} is below the accepted minimum {low}")
        return value

    return parse


def _seed(text: str) -> int:
    """argparse type: a seed in 0..2^32-1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not an integer; accepted: 0..{SEED_MAX}"
        ) from None
    if not 0 <= value <= SEED_MAX:
        raise argparse.ArgumentTypeError(f"{value} is out of range; accepted: 0..{SEED_MAX}")
    return value


def _seed_list(text: str) -> list[int]:
    """argparse type: comma-separated seeds or ranges (`0,1,2`, `100-107`, `0-3,9`), each in
    0..2^32-1."""
    seeds: list[int] = []
    for part in (x.strip() for x in text.split(",")):
        if not part:
            continue
        low, dash, high = part.partition("-")
        if dash and low.strip() and high.strip():
            a, b = _seed(low.strip()), _seed(high.strip())
            if b < a or b - a >= 10_000:
                raise argparse.ArgumentTypeError(
                    f"{part!r}: accepted: a range low-high with low <= high, at most 10,000 seeds"
                )
            seeds += range(a, b + 1)
        else:
            seeds.append(_seed(part))
    if not seeds:
        raise argparse.ArgumentTypeError(
            f"{text!r}: accepted: comma-separated seeds or ranges, e.g. 0,1,2 or 100-107"
        )
    return seeds


def _port(text: str) -> int:
    """argparse type: a TCP port, 0..65535 (0: a free one)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port; accepted: 0..65535") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(
            f"{value} is out of range; accepted: 0..65535 (0 picks a free port)"
        )
    return value


def _host(text: str) -> str:
    """argparse type: a non-empty address to bind."""
    if not text.strip():
        raise argparse.ArgumentTypeError(
            "an empty host would bind every interface; accepted: an address or name, e.g. "
            "127.0.0.1 (or 0.0.0.0 to expose the panel on purpose)"
        )
    return text.strip()


RECORDINGS_DIR = PROJECT_DIR / "recordings"


def _conditions_of(text: str | None) -> list[str] | None:
    """The conditions a --controller / --controllers value names, each checked (name, fields,
    the form of their values); UsageError (one line) otherwise. None stays None."""
    if text is None:
        return None
    from rwm_lab.sim.conditions import check_conditions

    try:
        return check_conditions(text)
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def _on_scene(scene, labels: list[str] | str | None) -> list[str] | None:
    """The conditions `labels` names (a --controller / --controllers value or a list), checked
    on `scene` with their values; UsageError (one line) before any work otherwise."""
    from rwm_lab.sim.conditions import check_condition

    if isinstance(labels, str):
        labels = _conditions_of(labels)
    if labels is None:
        return None
    try:
        for label in labels:
            check_condition(label, scene)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    return labels


def _names_help() -> str:
    from rwm_lab.sim.conditions import CONDITIONS

    return ", ".join(CONDITIONS)


def _registry_help() -> str:
    """Every condition with what it is (the experiment's --help)."""
    from rwm_lab.sim.conditions import CONDITIONS

    return "; ".join(f"{n} ({c.help})" for n, c in CONDITIONS.items()).replace("%", "%%")


CONDITION_FORM = (
    "`name[field=value;...]` sets [controller] fields on top, e.g. rwm[lr=1e-3;hidden=[64,64]]"
)


def _add_scene_args(p: argparse.ArgumentParser, default: str | None = None) -> None:
    if default is None:
        p.add_argument(
            "scene",
            metavar="SCENE",
            help="scene name (see `rwm-lab scenes`) or path to a scene .toml file",
        )
    else:
        p.add_argument(
            "scene",
            metavar="SCENE",
            nargs="?",
            default=default,
            help=f"scene name or path to a scene .toml file (default: {default})",
        )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scene value, e.g. --set controller.lr=1e-3 (repeatable; "
        "validated like the scene file)",
    )
    p.add_argument(
        "--seed",
        type=_seed,
        default=None,
        help="seed of env, perturbation schedule and controller, 0..2^32-1 (default: the scene's)",
    )


def _add_run_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--steps",
        type=_count(1),
        default=None,
        help="agent steps to run (default: the scene's run.steps)",
    )
    _add_controller_arg(p)
    p.add_argument(
        "--perturbation",
        choices=("scene", "off", "step", "drift", "rotation", "curl"),
        default="scene",
        help="perturbation mode (rotation and curl: point mass); `scene` keeps the scene's "
        "schedule",
    )


def _add_controller_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--controller",
        default=None,
        metavar="CONDITION",
        help=f"a condition of `rwm-lab conditions`: {_names_help()}; {CONDITION_FORM} "
        "(default: the scene's [controller])",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rwm-lab",
        description="Reflexive World Models lab: run scenes with RWM on or off, perturb the "
        "actuators, record, serve a live panel, reproduce the paper's experiments.",
    )
    parser.add_argument(
        "--debug",
        action="store_true",
        help="show the Python traceback of an error (accepted anywhere on the line)",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    sub.add_parser(
        "scenes",
        help="list the scenes with a one-line description each",
        description="List the scenes shipped in scenes/.",
    )
    sub.add_parser(
        "conditions",
        help="list the conditions (--controller, --controllers) with a one-line description each",
        description="List the conditions of rwm_lab/sim/conditions.py that every command's "
        "--controller / --controllers accepts, and the scenes that cannot run one.",
    )

    p = sub.add_parser(
        "serve",
        help="serve the live browser lab (viser) over a running scene",
        description="Start the simulation loop on SCENE and serve the viser "
        "control panel. Binds 127.0.0.1 unless --host says otherwise. Ctrl-C "
        "stops the server and closes any open recording.",
    )
    _add_scene_args(p, default=DEFAULT_SCENE)
    p.add_argument(
        "--host",
        type=_host,
        default="127.0.0.1",
        help="address to bind (default 127.0.0.1; another address exposes the panel, "
        "which has no authentication, to the network)",
    )
    p.add_argument(
        "--port",
        type=_port,
        default=8080,
        help="port, 0..65535 (default 8080; a port in use is an error; 0 picks a free one)",
    )
    _add_controller_arg(p)

    p = sub.add_parser(
        "record",
        help="run a scene headless and write a rerun .rrd recording",
        description="Run a scene headless with a progress bar and write an .rrd "
        "(open it with `rerun FILE.rrd`). Ctrl-C closes the file cleanly.",
    )
    _add_scene_args(p)
    _add_run_args(p)
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="output .rrd path (default: recordings/<scene>-<time>.rrd); an existing file "
        "is refused unless --overwrite",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing --out file (and its .reaches.png)",
    )
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.add_argument(
        "--twin",
        action="store_true",
        help="also run a No-Adaptation twin (same scene, seed and perturbation, controller "
        "none) in lockstep; its entities go under twin/ (twin/metrics/reward, ...)",
    )

    p = sub.add_parser(
        "experiment",
        help="reproduce an experiment and write its figures",
        description="Point-mass scenes: the after-effect protocol (baseline -> "
        "perturbation -> washout), a learning-curve PNG and a JSON summary. "
        "dm_control scenes: the step protocol of the paper's section 5.3, "
        "per-cycle normalised ON reward and control error with bootstrapped 95% "
        "intervals, a per-cycle figure and a JSON summary.",
    )
    _add_scene_args(p, default=DEFAULT_SCENE)
    p.add_argument(
        "--controllers",
        default=None,
        metavar="CONDITIONS",
        help=f"comma-separated conditions to compare: {_registry_help()}. {CONDITION_FORM}. "
        "Default: rwm,none,jacobian (point mass) or none,rwm,rwm-paper,online (online only "
        "with a TD-MPC2 agent)",
    )
    p.add_argument(
        "--steps",
        type=_count(1),
        default=None,
        help="agent steps per condition (default: the scene's run.steps)",
    )
    p.add_argument(
        "--reuse",
        choices=("no", "yes", "only"),
        default="no",
        help="dm_control scenes: reuse traces already in --out-dir (yes: run the "
        "missing ones; only: report what exists, e.g. runs of several processes)",
    )
    p.add_argument(
        "--unperturbed-steps",
        type=_count(0),
        default=0,
        help="dm_control scenes: also run each condition this many agent steps with "
        "the perturbation off and report its reward relative to none (default 0: no)",
    )
    p.add_argument(
        "--seeds",
        type=_seed_list,
        default=None,
        help="comma-separated seeds; cycles of all seeds are pooled (default: --seed "
        "or the scene's)",
    )
    p.add_argument(
        "--out-dir",
        type=Path,
        default=RECORDINGS_DIR,
        help="where the figure and summary go (default: recordings/)",
    )

    p = sub.add_parser(
        "density",
        help="trajectory density unperturbed / perturbed / perturbed "
        "with adaptation (the paper's figure 4B)",
        description="Run No Adaptation and each controller on the scene's "
        "perturbation schedule (same seed) and histogram the scene's density "
        "axes: OFF steps of No Adaptation = unperturbed, ON steps = "
        "perturbed-<controller>. Writes a figure and a JSON summary with each "
        "condition's Bhattacharyya overlap with the unperturbed density.",
    )
    _add_scene_args(p, default=DEFAULT_SCENE)
    p.add_argument(
        "--controllers",
        default="rwm",
        metavar="CONDITIONS",
        help=f"comma-separated conditions besides none (`rwm-lab conditions`): {_names_help()}; "
        f"{CONDITION_FORM} (default rwm)",
    )
    p.add_argument(
        "--steps",
        type=_count(1),
        default=None,
        help="agent steps per controller (default: the scene's run.steps)",
    )
    p.add_argument(
        "--out-dir",
        type=Path,
        default=RECORDINGS_DIR,
        help="where the figure and summary go (default: recordings/)",
    )

    p = sub.add_parser(
        "sweep",
        help="conditions x seeds x grid points on Ray (local, or a cluster with --address)",
        description="One Ray task per (condition, seed, grid point), each one Session through "
        "the lab's loop; the experiment's tables per grid point with 95% intervals over "
        "seeds (a bootstrap that resamples seeds), written as <scene>-sweep.json and "
        "<scene>-sweep.png. Each finished trace is stored in --out-dir/traces under a "
        "fingerprint of its settings and the lab's code: it is never rerun, and a killed "
        "sweep resumes. A task whose worker dies is retried once; a task that fails is "
        "reported with its settings and the rest goes on (exit status 1).",
    )
    _add_scene_args(p, default=DEFAULT_SCENE)
    p.add_argument(
        "--controllers",
        default=None,
        metavar="CONDITIONS",
        help=f"comma-separated conditions (`rwm-lab conditions`): {_names_help()}; "
        f"{CONDITION_FORM}; default: rwm,none,jacobian (point mass) or none,rwm (none is "
        "always added for dm_control)",
    )
    p.add_argument(
        "--seeds",
        default=None,
        help="seeds: a list with ranges, e.g. 0-3,7 (default: --seed or the scene's)",
    )
    p.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="SECTION.KEY=V1,V2,...",
        help="a grid axis, e.g. --grid controller.lr=1e-3,3e-4 (repeatable: the product of "
        "all axes; values validated like --set; commas inside [...] belong to a value)",
    )
    p.add_argument(
        "--steps",
        type=_count(1),
        default=None,
        help="agent steps per task (default: the scene's run.steps)",
    )
    p.add_argument(
        "--out-dir",
        type=Path,
        default=RECORDINGS_DIR / "sweep",
        help="where traces, summary and figure go (default: recordings/sweep/)",
    )
    p.add_argument(
        "--address",
        default=None,
        help="an existing Ray cluster, e.g. 10.0.0.5:6379 (default: a local Ray on "
        "127.0.0.1 for this run)",
    )
    p.add_argument(
        "--workers",
        type=_count(1),
        default=None,
        help="local Ray only: worker processes (default: one per core)",
    )
    p.add_argument(
        "--ray-temp-dir",
        type=Path,
        default=None,
        help="local Ray only: its session folder (default: a fresh temporary one, removed)",
    )
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")

    p = sub.add_parser(
        "bench",
        help="measure agent steps per second per controller",
        description="Agent steps/s per condition (by default none, rwm variants, jacobian and, "
        "on walker-step, online), side by side in interleaved rounds, with ratios to none.",
    )
    p.add_argument("--steps", type=_count(1), default=2000, help="agent steps per measurement")
    p.add_argument(
        "--repeats",
        type=_count(1),
        default=3,
        help="interleaved repeats per controller (the best is reported)",
    )
    p.add_argument(
        "--scenes",
        default=",".join(BENCH_SCENES),
        help=f"comma-separated scenes of `rwm-lab scenes` (default {','.join(BENCH_SCENES)}); "
        f"also {BENCH_UNTRAINED!r}, not a scene: walker-step's body with an untrained "
        "network of the walker's sizes (no checkpoint needed)",
    )
    p.add_argument(
        "--controllers",
        default=None,
        metavar="CONDITIONS",
        help=f"comma-separated conditions to measure instead of the default set (none is "
        f"always added): {_names_help()}; {CONDITION_FORM}",
    )
    p.add_argument(
        "--breakdown",
        action="store_true",
        help="instead: microseconds per agent step in each stage of the loop (environment, "
        "encoder, policy, F, controller, record, the rest), none and rwm, beside the bare loop",
    )
    p.add_argument(
        "--update-times",
        action="store_true",
        help="instead: the walker's TD-MPC2 pre-training update (batch 128, horizon "
        "3) in fp32/bf16 with SiLU/Mish, ms per update",
    )

    p = sub.add_parser(
        "train",
        help="train an agent or world model (reproduces checkpoints)",
        description="rwm-lab train walker | world-model SCENE | humanoid-walk "
        "[options]: see `rwm-lab train TARGET --help`.",
        add_help=True,
    )
    p.add_argument("what", choices=TRAINERS, help="what to train")
    p.add_argument("args", nargs=argparse.REMAINDER, help="options of that trainer")
    return parser


class UsageError(ValueError):
    """A bad combination of options or values (exit 2)."""


_signal_seen: list[int] = []
"""The stop signals received, in order (the exit status is 128 + the first)."""


def _on_stop_signal(signum, frame) -> None:
    _signal_seen.append(signum)
    raise KeyboardInterrupt


def _install_stop_signals() -> dict:
    """SIGTERM and SIGHUP raise KeyboardInterrupt, as Ctrl-C does (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        return {}
    previous = {}
    for sig in (signal.SIGTERM, signal.SIGHUP):
        previous[sig] = signal.signal(sig, _on_stop_signal)
    return previous


def _error(message: str) -> None:
    print(f"rwm-lab: error: {message}", file=sys.stderr, flush=True)


def _os_message(exc: OSError) -> str:
    name = exc.filename if exc.filename is not None else ""
    text = exc.strerror or str(exc)
    return f"{name}: {text}" if name else text


def _input_errors() -> tuple[type[BaseException], ...]:
    """Anticipated input failures (exit 2); everything else is a runtime failure (exit 1).
    Only the modules already imported can have raised theirs."""
    kinds: list[type[BaseException]] = [SceneError, UsageError]
    for module, name in (
        ("rwm_lab.agents.checkpoint", "CheckpointError"),
        ("rwm_lab.sim.preflight", "SessionBuildError"),
    ):
        if module in sys.modules:
            kinds.append(getattr(sys.modules[module], name))
    return tuple(kinds)


def main(argv: list[str] | None = None) -> int:
    from rwm_lab.config.process import configure_process

    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    argv = [a for a in argv if a != "--debug"]
    _signal_seen.clear()
    previous = _install_stop_signals()
    try:
        if len(argv) >= 2 and argv[0] == "train" and argv[1] in TRAINERS:  # own options
            configure_process()
            code = _train(argv[1], argv[2:])
        else:
            args = build_parser().parse_args(argv)
            code = COMMANDS[args.command](args)  # each calls configure_process() when it
            # has checked its input (_load): a bad option or scene costs no torch import
        sys.stdout.flush()
        return code
    except KeyboardInterrupt:
        sig = _signal_seen[0] if _signal_seen else signal.SIGINT
        if debug:
            traceback.print_exc()
        print(f"rwm-lab: interrupted ({signal.Signals(sig).name})", file=sys.stderr, flush=True)
        return 128 + int(sig)
    except BrokenPipeError:  # `rwm-lab scenes | head`: the reader left; nothing to report
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141
    except SystemExit:
        raise
    except Exception as exc:  # noqa: BLE001 - the one error boundary
        if debug:
            traceback.print_exc()
        if isinstance(exc, _input_errors()):
            _error(str(exc))
            return 2
        if isinstance(exc, OSError):
            _error(_os_message(exc))
            return 1
        if isinstance(exc, MemoryError):
            _error("out of memory")
            return 1
        _error(
            f"{type(exc).__name__}: {exc}"
            + ("" if debug else " (run with --debug for the traceback)")
        )
        return 1
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _serve(args) -> int:
    overrides = list(args.overrides)
    if args.controller is not None:  # checked on the scene before the port or the loop
        from rwm_lab.sim.conditions import condition_names, condition_overrides

        labels = _conditions_of(args.controller)
        if len(labels) != 1:
            raise UsageError(f"--controller {args.controller!r}: accepted: one condition")
        scene = load_scene(args.scene, overrides)
        (cond,) = _on_scene(scene, labels)
        if cond.split("[")[0].strip() == "online":
            live = [n for n in condition_names(scene) if n != "online"]
            raise UsageError(
                "--controller online: the panel starts on a fixed agent; pick 'online' in its "
                f"Controller list once it runs; accepted by serve: {', '.join(live)}"
            )
        overrides += condition_overrides(cond)
    from rwm_lab.panel import serve
    from rwm_lab.panel.app import check_bind

    try:  # a bad host or port fails at once, before the scene is built
        check_bind(args.host, args.port)
    except OSError:
        raise
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    from rwm_lab.config.process import configure_process

    configure_process()
    serve(
        args.scene,
        host=args.host,
        port=args.port,
        overrides=overrides,
        seed=args.seed,
        condition=cond if args.controller is not None else None,
    )
    return 128 + _signal_seen[0] if _signal_seen else 0


def _scenes(args) -> int:
    for name, path in available_scenes().items():
        try:
            desc = load_scene(path).description
        except SceneError as exc:
            desc = f"(invalid: {exc})"
        print(f"{name:28s} {desc}")
    return 0


def _list_conditions(args) -> int:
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
    print(f"\n{CONDITION_FORM.replace('`', '')}")
    return 0


def _load(args):
    from rwm_lab.config.process import configure_process

    scene = load_scene(args.scene, args.overrides)
    configure_process()
    return scene


def _record(args) -> int:
    labels = _conditions_of(args.controller)
    if labels is not None and len(labels) != 1:
        raise UsageError(f"--controller {args.controller!r}: accepted: one condition")
    scene = _load(args)  # first: a bad scene costs no heavy import
    _on_scene(scene, labels)
    args.controller = labels[0] if labels else None
    from rwm_lab.sim.preflight import build_session
    from rwm_lab.sim.run import run, run_lockstep
    from rwm_lab.sinks.progress import ProgressBar
    from rwm_lab.sinks.record import RerunRecorder, check_destination, default_recording_path

    try:  # refuse an unusable place before any work
        if args.out is not None:
            out = check_destination(args.out, overwrite=args.overwrite)
            if scene.env.kind == "pointmass":
                check_destination(out.with_suffix(".reaches.png"), overwrite=args.overwrite)
        else:
            out = check_destination(default_recording_path(RECORDINGS_DIR, scene.name))
    except OSError as exc:
        raise UsageError(_os_message(exc)) from None
    twin = None
    if args.twin:  # built first: the main session then starts from the same torch seed state
        twin = build_session(
            scene, controller="none", perturbation=args.perturbation, seed=args.seed
        )
    session = _condition_build(scene, args.controller, args.perturbation, args.seed)
    label = args.controller or session.controller.name
    stop: list[int] = []

    def on_signal(signum, frame):  # stop between steps, so every written step is whole
        if stop:  # a second signal: stop now
            raise KeyboardInterrupt
        stop.append(signum)

    # installed before the file is opened: a signal from here on stops the run between steps
    main_thread = threading.current_thread() is threading.main_thread()
    stop_signals = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
    previous = {s: signal.signal(s, on_signal) for s in stop_signals} if main_thread else {}
    steps = args.steps or scene.run.steps
    recorder = bar = reaches = twin_reaches = None
    done = 0
    failure: OSError | None = None
    try:
        recorder = RerunRecorder(
            out, session.scene, session.env.actuator_names, twin=twin is not None
        )
        planar = scene.env.kind == "pointmass"
        reaches = _ReachFigureSink() if planar else None
        twin_reaches = _ReachFigureSink() if planar and twin is not None else None
        twin_sinks = [recorder.record_twin, *([twin_reaches] if twin_reaches else [])]
        bar = ProgressBar(steps, disable=args.no_progress)
        theory = []
        if session.scene.run.theory:  # Theorem 1's gauge fills in each record before it is written
            from rwm_lab.sinks.theory import TheorySink

            theory = [TheorySink(session)]
        sinks = [*theory, recorder, *([reaches] if reaches else []), bar]
        if twin is None:
            done = run(session, steps, sinks, stop=lambda: bool(stop))
        else:
            done = run_lockstep(session, twin, steps, sinks, twin_sinks, stop=lambda: bool(stop))
    except KeyboardInterrupt:
        stop.append(stop[0] if stop else signal.SIGINT)
        done = recorder.steps_seen if recorder is not None else 0
    except OSError as exc:  # RecordingWriteError: a full disk, an I/O error
        failure = exc
        done = recorder.steps_written if recorder is not None else 0
    finally:
        try:
            if bar is not None:
                bar.close()
        finally:
            try:
                if recorder is not None:
                    recorder.close()
            finally:
                for sig, handler in previous.items():
                    signal.signal(sig, handler)
    if failure is not None:
        raise failure
    interrupted = bool(stop)
    if reaches is not None and reaches.collector.errors:
        png = out.with_suffix(".reaches.png")
        extra = [(twin_reaches, "none (twin)")] if twin_reaches is not None else []
        reaches.write(png, label, scene.name, extra)
        print(f"reach learning curve: {png}")
    for message in session.messages:
        print(f"note: {message}", file=sys.stderr)
    if interrupted:
        name = signal.Signals(stop[0]).name
        print(f"interrupted after {done} steps to {out} ({name}; the file is closed)")
        return 128 + int(stop[0])
    print(f"wrote {done} steps to {out}")
    return 0


def _condition_build(scene, label: str | None, perturbation: str, seed: int | None):
    """A checked session of `scene` running the condition `label` (None: the scene's own)."""
    from rwm_lab.sim.conditions import condition_scene, condition_session, parse_condition
    from rwm_lab.sim.preflight import build_session, check_agent, check_env

    if label is None:
        return build_session(scene, perturbation=perturbation, seed=seed)
    cond = parse_condition(label)[0]
    if cond.controller != "online":
        return build_session(
            condition_scene(scene, cond), cond.controller, perturbation=perturbation, seed=seed
        )
    if perturbation not in (None, "scene"):
        scene = scene.replace("perturbation", mode=perturbation)
    check_env(scene, seed)
    session = condition_session(scene, cond, scene.run.seed if seed is None else seed)
    check_agent(session)
    return session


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


def _check_out_dir(path: Path) -> None:
    """OSError unless `path` is (or can be made) a folder we can write in."""
    from rwm_lab.sinks.record import check_destination

    try:
        if path.exists() and not path.is_dir():
            raise NotADirectoryError(20, "is not a folder; accepted: a results folder", str(path))
        check_destination(path / "probe.tmp", overwrite=True)
    except OSError as exc:
        raise UsageError(_os_message(exc)) from None


def _preflight(scene, seeds: list[int]) -> None:
    """Seeds, lists against the environment and (dm_control) the checkpoint, before a study."""
    from rwm_lab.config.scene import check_seed
    from rwm_lab.sim.preflight import build_session, check_env

    for seed in seeds:
        check_seed(seed)
    if scene.env.kind == "pointmass":
        check_env(scene, seeds[0])
    else:
        build_session(scene, seed=seeds[0])


def _experiment(args) -> int:
    labels = _conditions_of(args.controllers)
    scene = _load(args)
    from rwm_lab.sim.conditions import condition_names

    if labels is not None:
        conditions = _on_scene(scene, labels)
    elif scene.env.kind == "pointmass":
        conditions = ["rwm", "none", "jacobian"]
    else:
        runnable = condition_names(scene)
        conditions = [c for c in ("none", "rwm", "rwm-paper", "online") if c in runnable]
    from rwm_lab.studies.aftereffect import run_experiment

    _check_out_dir(args.out_dir)
    seeds = args.seeds or [args.seed if args.seed is not None else scene.run.seed]
    _preflight(scene, seeds)
    if scene.env.kind != "pointmass":
        from rwm_lab.studies.protocol import run_step_protocol

        return run_step_protocol(
            scene,
            conditions,
            seeds,
            args.steps or scene.run.steps,
            args.out_dir,
            args.reuse,
            args.unperturbed_steps,
        )
    run_experiment(scene, conditions, args.seed, args.out_dir)
    return 0


def _density(args) -> int:
    labels = _conditions_of(args.controllers)
    scene = _load(args)
    conditions = _on_scene(scene, labels)
    from rwm_lab.studies.density import run_density

    seed = args.seed if args.seed is not None else scene.run.seed
    _check_out_dir(args.out_dir)
    _preflight(scene, [seed])
    try:
        run_density(scene, conditions, args.steps or scene.run.steps, seed, args.out_dir)
    except ValueError as exc:
        print(f"rwm-lab: error: {exc}", file=sys.stderr)
        return 2
    return 0


def _sweep(args) -> int:
    from rwm_lab.studies.sweep import parse_seeds, run_sweep

    labels = _conditions_of(args.controllers)
    scene = _load(args)
    default = ["rwm", "none", "jacobian"] if scene.env.kind == "pointmass" else ["none", "rwm"]
    conditions = _on_scene(scene, labels or default)
    try:
        seeds = (
            parse_seeds(args.seeds)
            if args.seeds
            else [args.seed if args.seed is not None else scene.run.seed]
        )
        return run_sweep(
            args.scene,
            args.overrides,
            conditions,
            seeds,
            args.grid,
            args.steps,
            args.out_dir,
            address=args.address,
            workers=args.workers,
            ray_temp_dir=args.ray_temp_dir,
            progress=not args.no_progress,
        )
    except ValueError as exc:  # SceneError, an unknown condition, a bad --seeds or --grid
        print(f"rwm-lab: error: {exc}", file=sys.stderr)
        return 2


def _bench(args) -> int:
    labels = _conditions_of(args.controllers)
    scenes = [s.strip() for s in args.scenes.split(",") if s.strip()]
    known = available_scenes()
    for name in scenes:  # before any torch import or session
        if name != BENCH_UNTRAINED and name not in known:
            raise UsageError(
                f"--scenes: unknown scene {name!r}; accepted: {', '.join(known)} "
                f"(or {BENCH_UNTRAINED})"
            )
        if labels is not None:
            _on_scene(load_scene(known.get(name, known["walker-step"])), labels)
            if name == BENCH_UNTRAINED and "online" in labels:
                raise UsageError(f"condition 'online' needs a trained agent, not {name}")
    if not scenes:
        raise UsageError(f"--scenes: no scene; accepted: {', '.join(known)}")
    from rwm_lab.config.process import configure_process

    configure_process()
    from rwm_lab.studies.bench import run_bench, run_breakdown, update_times

    if args.update_times:
        update_times(args.repeats)
        return 0
    if args.breakdown:
        run_breakdown(scenes, args.steps, args.repeats)
        return 0
    run_bench(scenes, args.steps, args.repeats, labels)
    return 0


TRAINERS = ("walker", "world-model", "humanoid-walk")


def _train(what: str, rest: list[str]) -> int:
    import importlib

    modules = {
        "walker": "rwm_lab.training.walker",
        "world-model": "rwm_lab.training.fit_world_model",
        "humanoid-walk": "rwm_lab.training.humanoid_walk",
    }
    if what not in modules:
        print(
            f"rwm-lab: error: unknown training target {what!r}; accepted: {', '.join(TRAINERS)}",
            file=sys.stderr,
        )
        return 2
    return importlib.import_module(modules[what]).cli(rest)


COMMANDS = {
    "serve": _serve,
    "scenes": _scenes,
    "conditions": _list_conditions,
    "record": _record,
    "experiment": _experiment,
    "density": _density,
    "sweep": _sweep,
    "bench": _bench,
}

if __name__ == "__main__":
    sys.exit(main())
