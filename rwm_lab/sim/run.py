"""`run`: the only loop that steps a Session. Recordings, studies, benchmarks and the panel all
step through it, so they measure exactly the same thing.

`run_lockstep` steps a second session (the No-Adaptation twin: same scene, same seed, same
perturbation schedule, controller `none`) one step after each step of the main one, both
through `run`, so the twin meets exactly what the adapted body meets, step for step."""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable
from typing import Protocol

from rwm_lab.config.program import between_steps, stop_requested
from rwm_lab.sim.commands import CommandQueue
from rwm_lab.sim.session import Session, StepRecord


class Sink(Protocol):
    def __call__(self, record: StepRecord) -> None:
        """Consume one step's record (a sink that raises stops the run)."""
        ...


def run(
    session: Session,
    steps: int,
    sinks: Iterable[Sink] = (),
    stop: Callable[[], bool] | None = None,
    commands: CommandQueue | None = None,
    guard: Callable[[Callable[[], None]], None] | None = None,
) -> int:
    """Step `session` up to `steps` agent steps, handing each record to every sink in order.

    Before each step the queued `commands` are applied (each inside `guard`, by default run as
    is) and `stop()` is asked; True ends the run between two steps, so every record a sink
    received is whole. Returns the number of steps made. A stop signal (`config.program`)
    raises KeyboardInterrupt between two steps as well (the caller keeps what it finished).
    """
    sinks = tuple(sinks)
    call = guard or (lambda fn: fn())
    main = threading.current_thread() is threading.main_thread()  # the panel's loop is not
    with between_steps():
        for done in range(steps):
            if commands is not None:
                commands.drain(call)
            if stop is not None and stop():
                return done
            if main and stop_requested():
                raise KeyboardInterrupt
            record = session.step()
            for sink in sinks:
                sink(record)
    return steps


def run_lockstep(
    session: Session,
    twin: Session,
    steps: int,
    sinks: Iterable[Sink] = (),
    twin_sinks: Iterable[Sink] = (),
    stop: Callable[[], bool] | None = None,
    commands: CommandQueue | None = None,
    guard: Callable[[Callable[[], None]], None] | None = None,
) -> int:
    """`run(session, ...)`, and after each of its steps one step of `twin` (`run(twin, 1,
    twin_sinks)`): `sinks` get the main session's records, `twin_sinks` the twin's, in step
    order (main step k, twin step k, main step k + 1, ...). Stops like `run`; a twin sink that
    raises stops both. Returns the number of main steps made (the twin made as many)."""
    twin_sinks = tuple(twin_sinks)

    def step_twin(record: StepRecord) -> None:
        run(twin, 1, twin_sinks)

    return run(session, steps, (*sinks, step_twin), stop, commands, guard)


def run_episode(session: Session, max_steps: int, sinks: Iterable[Sink] = ()) -> list[StepRecord]:
    """`run` until the session's current episode ends (or `max_steps`); the records."""
    records: list[StepRecord] = []
    run(
        session,
        max_steps,
        (records.append, *sinks),
        stop=lambda: bool(records) and records[-1].done,
    )
    return records
