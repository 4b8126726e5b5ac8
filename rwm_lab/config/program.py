"""The one error boundary of every command line (`rwm-lab` and its aliases).

An anticipated failure (scene, checkpoint, file system, option values, a blow-up while building
a session) prints one line `rwm-lab: error: ...` and exits 2 for bad usage or input, 1 for a
runtime failure; `--debug` (anywhere on the line) shows the traceback. SIGTERM and SIGHUP are
handled like Ctrl-C; the exit status is 128 + the signal's number (130 for Ctrl-C, 143 for
SIGTERM, 129 for SIGHUP).
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import traceback
from collections.abc import Callable

from rwm_lab.config.options import Command, UsageError, parse, run_command
from rwm_lab.config.scene import SceneError

signal_seen: list[int] = []
"""The stop signals received, in order (the exit status is 128 + the first)."""


def _on_stop_signal(signum, frame) -> None:
    signal_seen.append(signum)
    raise KeyboardInterrupt


def _install_stop_signals() -> dict:
    """SIGTERM and SIGHUP raise KeyboardInterrupt, as Ctrl-C does (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        return {}
    previous = {}
    for sig in (signal.SIGTERM, signal.SIGHUP):
        previous[sig] = signal.signal(sig, _on_stop_signal)
    return previous


def error(message: str) -> None:
    print(f"rwm-lab: error: {message}", file=sys.stderr, flush=True)


def os_message(exc: OSError) -> str:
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
        ("rwm_lab.sim.conditions", "ConditionError"),
    ):
        if module in sys.modules:
            kinds.append(getattr(sys.modules[module], name))
    return tuple(kinds)


def guarded(work: Callable[[], int], debug: bool) -> int:
    """`work()`'s exit status, with every failure turned into one line on stderr."""
    signal_seen.clear()
    previous = _install_stop_signals()
    try:
        code = work()
        sys.stdout.flush()
        return code
    except KeyboardInterrupt:
        sig = signal_seen[0] if signal_seen else signal.SIGINT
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
        return _report(exc, debug)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _report(exc: Exception, debug: bool) -> int:
    if debug:
        traceback.print_exc()
    if isinstance(exc, _input_errors()):
        error(str(exc))
        return 2
    if isinstance(exc, OSError):
        error(os_message(exc))
        return 1
    if isinstance(exc, MemoryError):
        error("out of memory")
        return 1
    error(
        f"{type(exc).__name__}: {exc}" + ("" if debug else " (run with --debug for the traceback)")
    )
    return 1


def run_program(prog: str, root: Command, argv: list[str] | None = None) -> int:
    """Parse `argv` against the command table `root` and run the command it names, inside the
    error boundary (a bad option: argparse's one line and exit 2)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    argv = [a for a in argv if a != "--debug"]

    def work() -> int:
        cmd, opts = parse(prog, root, argv)
        return run_command(cmd, opts)

    return guarded(work, debug)
