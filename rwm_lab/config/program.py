"""The one error boundary of every command line (`rwm-lab` and its aliases).

An anticipated failure (scene, checkpoint, file system, option values, a blow-up while building
a session) prints one line `rwm-lab: error: ...` and exits 2 for bad usage or input, 1 for a
runtime failure; `--debug` (anywhere on the line) shows the traceback. SIGTERM, SIGHUP and
SIGQUIT are handled like Ctrl-C; the exit status is 128 + the first signal's number (130 for
Ctrl-C, 143 for SIGTERM, 129 for SIGHUP, 131 for SIGQUIT), whatever follows it. A loop inside
`between_steps()` (every `sim.run.run`, a trainer's) stops at its next step boundary; a second
signal stops at once; the process ends `STOP_GRACE_S` after the first signal in any case.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable

from rwm_lab.config.options import Command, UsageError, parse, run_command
from rwm_lab.config.scene import SceneError
from rwm_lab.config.text import printable

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT)
"""The signals that stop a command (Ctrl-C, `timeout`/systemd/containers, a closed terminal,
Ctrl-\\): each exits 128 + its number after the command has kept what it made."""
signal_seen: list[int] = []
"""The stop signals received, in order (the exit status is 128 + the first)."""
_between_steps = [0]
"""How many loops of the main thread ask `stop_requested()` between their steps right now."""
STOP_GRACE_S = 30.0
"""After the first stop signal, the process ends within this many seconds whatever it is
doing (a write blocked on a full disk, a hung disconnect): `RWM_LAB_STOP_GRACE_S` changes it."""


_shielded = [0]
"""How many sections of the main thread that must not be cut (a file's footer) run now."""


def _on_stop_signal(signum, frame) -> None:
    signal_seen.append(signum)
    if _shielded[0] or (_between_steps[0] and len(signal_seen) == 1):
        return  # a loop asks stop_requested() before its next step and stops there
    raise KeyboardInterrupt


def stop_requested() -> bool:
    """Whether a stop signal arrived (a loop stops between two steps when it did)."""
    return bool(signal_seen)


@contextlib.contextmanager
def between_steps():
    """While inside (main thread only), the first stop signal only sets `stop_requested()`:
    the loop stops at its next step boundary, so no step, write or save is cut in half; a
    second signal raises KeyboardInterrupt at once. Outside, every stop signal raises it."""
    main = threading.current_thread() is threading.main_thread()
    _between_steps[0] += main
    try:
        yield
    finally:
        _between_steps[0] -= main


@contextlib.contextmanager
def shielded():
    """While inside (main thread only), no stop signal interrupts: what runs here (closing a
    file with its footer, writing a summary) ends first; the watchdog still bounds it."""
    main = threading.current_thread() is threading.main_thread()
    before = len(signal_seen)
    _shielded[0] += main
    try:
        yield
    finally:
        _shielded[0] -= main
    if main and len(signal_seen) > before and not _shielded[0] and not _between_steps[0]:
        raise KeyboardInterrupt  # a signal that came meanwhile and waited: honoured now


def finishing() -> None:
    """From here to the command's end no stop signal interrupts (main thread only): the
    command is writing up what it kept; the watchdog still bounds it."""
    if threading.current_thread() is threading.main_thread():
        _shielded[0] += 1


def stopped_signal() -> int:
    """The first stop signal received (SIGINT when a KeyboardInterrupt came without one)."""
    return int(signal_seen[0]) if signal_seen else int(signal.SIGINT)


def _watchdog(read_fd: int, grace_s: float) -> None:
    """Ends the process `grace_s` seconds after the first stop signal (at once on the third)
    when it is still running: Python runs a signal's handler only between bytecodes, so a main
    thread blocked in C (a write to a full disk) would otherwise never see it. The signal's
    C-level handler writes its number to the wakeup fd whatever the main thread is doing."""
    import select

    seen: list[int] = []
    deadline = None
    while True:
        wait = None if deadline is None else max(0.0, deadline - time.monotonic())
        ready, _, _ = select.select([read_fd], [], [], wait)
        if ready:
            try:
                data = os.read(read_fd, 64)
            except OSError:
                return
            if 0 in data:  # the command's boundary was left: what came before is done with
                seen, deadline = [], None
                data = data[data.rindex(0) + 1 :]
            seen += [b for b in data if b in {int(s) for s in STOP_SIGNALS}]
            if seen and deadline is None:
                deadline = time.monotonic() + grace_s
            if len(seen) < 3:
                continue
        elif deadline is None or time.monotonic() < deadline:
            continue
        if not seen:
            continue
        name = signal.Signals(seen[0]).name
        why = "a third signal" if len(seen) >= 3 else f"not stopped {grace_s:g} s after it"
        os.write(2, f"rwm-lab: {name}: {why} (a write or wait blocks); exiting now\n".encode())
        os._exit(128 + seen[0])


def _install_stop_signals() -> dict:
    """Every stop signal goes through `_on_stop_signal` (main thread only), and the watchdog
    thread is told of each one through the wakeup fd."""
    if threading.current_thread() is not threading.main_thread():
        return {}
    previous = {}
    for sig in STOP_SIGNALS:
        previous[sig] = signal.signal(sig, _on_stop_signal)
    if _wakeup[0] is None:
        read_fd, write_fd = os.pipe()
        os.set_blocking(write_fd, False)
        grace = float(os.environ.get("RWM_LAB_STOP_GRACE_S", STOP_GRACE_S))
        threading.Thread(
            target=_watchdog, args=(read_fd, grace), name="rwm-lab-stop-watchdog", daemon=True
        ).start()
        _wakeup[0] = write_fd
    previous["wakeup"] = signal.set_wakeup_fd(_wakeup[0], warn_on_full_buffer=False)
    return previous


_wakeup: list[int | None] = [None]
_guarding = [0]
"""How many `guarded` calls of the main thread run now (outside one, nothing is reinstalled)."""


def reinstall_stop_signals() -> None:
    """Put the lab's handlers back after a library replaced them (Ray's `init` installs its
    own SIGTERM handler, which exits at once)."""
    if threading.current_thread() is threading.main_thread() and _guarding[0]:
        for sig in STOP_SIGNALS:
            signal.signal(sig, _on_stop_signal)
        if _wakeup[0] is not None:
            signal.set_wakeup_fd(_wakeup[0], warn_on_full_buffer=False)


def error(message: str) -> None:
    """One line on stderr, without the control characters a quoted value may hold."""
    print(f"rwm-lab: error: {printable(message, visible=True)}", file=sys.stderr, flush=True)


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
    _between_steps[0] = _shielded[0] = 0
    previous = _install_stop_signals()
    _guarding[0] += bool(previous)
    try:
        code = work()
        sys.stdout.flush()
        return code
    except KeyboardInterrupt:
        sig = stopped_signal()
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
        _between_steps[0] = _shielded[0] = 0
        _guarding[0] -= bool(previous)
        if previous.get("wakeup") is not None and _wakeup[0] is not None:
            with contextlib.suppress(OSError):
                os.write(_wakeup[0], b"\0")  # the watchdog forgets this command's signals
        for sig, handler in previous.items():
            if sig == "wakeup":
                signal.set_wakeup_fd(handler)
            else:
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
