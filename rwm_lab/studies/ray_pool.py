"""Running a sweep's tasks on Ray: a local instance on 127.0.0.1 only (or a given cluster),
each trace stored as it arrives, a progress bar fed by a small actor.

Ray has no public switch for "every server of a local instance on 127.0.0.1": its private
`ray._private.ray_constants.ENABLE_RAY_CLUSTER` is it. `ray_local_only` is the one place that
sets it, and tests/test_sweep.py fails when Ray moves or stops reading it.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from rwm_lab.config.program import (
    between_steps,
    reinstall_stop_signals,
    shielded,
    stop_requested,
)
from rwm_lab.studies.partial import disk_full
from rwm_lab.studies.traces import save_trace


class ProgressReporter:
    """A sink that tells the progress actor the steps done, at most every 0.5 s."""

    def __init__(self, actor, key: str):
        self.actor, self.key, self.n, self.last = actor, key, 0, time.monotonic()

    def __call__(self, record) -> None:
        self.n += 1
        now = time.monotonic()
        if now - self.last > 0.5:
            self.actor.report.remote(self.key, self.n)
            self.last = now


class _Progress:
    """Ray actor: steps done per task (a retried task overwrites its own count)."""

    def __init__(self):
        self.done: dict[str, int] = {}

    def report(self, key: str, n: int) -> None:
        self.done[key] = n

    def snapshot(self) -> dict[str, int]:
        return dict(self.done)


LOOPBACK_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
"""Ray resolves 127.0.0.1 to the machine's network address (and its servers listen there, the
GCS and raylet on every interface) unless clusters are off: then every Ray server of a local
instance, and the workers, use 127.0.0.1 only. Set before `import ray`; inherited by Ray's
processes."""


def ray_local_only() -> None:
    """Ray with clusters off, so that every server of a local instance, and its workers, use
    127.0.0.1 only: the environment variable for Ray's processes and for an `import ray` to
    come, and Ray's private constant, read at call time, for a Ray imported already."""
    os.environ.update(LOOPBACK_ENV)
    from ray._private import ray_constants

    ray_constants.ENABLE_RAY_CLUSTER = False


ADDRESS_TIMEOUT_S = 10.0
"""How long `--address` may take to answer a TCP connection (Ray itself retries for minutes)."""


def check_address(address: str, timeout: float = ADDRESS_TIMEOUT_S) -> None:
    """ValueError, naming the address, unless something listens at `address` (host:port or
    ray://host:port); "auto" and "local" are Ray's own and pass."""
    import socket

    if address in ("auto", "local"):
        return
    hostport = address.split("://", 1)[-1]
    host, sep, port = hostport.rpartition(":")
    accepted = "accepted: host:port of a running Ray head (`ray start --head` prints it)"
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"--address {address!r}: not host:port; {accepted}")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout):
            pass
    except OSError as exc:
        why = f"no answer in {timeout:g} s" if isinstance(exc, TimeoutError) else exc.strerror
        raise ValueError(
            f"--address {address}: nothing listens there ({why or exc}); {accepted}"
        ) from None


def _start_ray(address: str | None, workers: int | None, temp_dir: Path | None):
    """Connect to `address`, or start a local Ray listening on 127.0.0.1 only, `workers` CPUs."""
    import logging

    common = {"log_to_driver": False, "logging_level": logging.WARNING}
    if address:
        check_address(address)
        import ray

        host = address.removeprefix("ray://").rsplit(":", 1)[0]
        local = host in ("127.0.0.1", "localhost")
        ray.init(address=address, **common, **({"_node_ip_address": "127.0.0.1"} if local else {}))
        return
    ray_local_only()
    import ray

    ray.init(
        address="local",  # never join some other cluster found on this machine
        num_cpus=workers or os.cpu_count() or 1,
        include_dashboard=False,
        _node_ip_address="127.0.0.1",
        _temp_dir=str(temp_dir),
        **common,
    )


def _error_text(exc: BaseException) -> str:
    cause = getattr(exc, "cause", None)
    if isinstance(cause, BaseException):
        return f"{type(cause).__name__}: {cause}"
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"


def _store(path: Path, result: dict, spec, points: list, kept: int) -> None:
    try:
        save_trace(path, result, spec.key, spec.settings(points))
    except OSError as exc:
        raise disk_full(exc, path, f"the {kept} trace(s) stored before it in {path.parent}")


def run_on_ray(
    run_task: Callable,
    todo: list,
    points: list[dict[str, str]],
    traces_dir: Path,
    address: str | None,
    workers: int | None,
    ray_temp_dir: Path | None,
    progress: bool,
    on_stop: Callable[[], None] | None = None,
) -> tuple[dict[str, dict], list[dict]]:
    """Run `run_task(spec, progress_actor)` for each of `todo` (a sweep's `TaskSpec`s) on Ray, storing each trace as
    it arrives; (results by key, failures). A stop signal ends the wait between two arrivals:
    the unfinished tasks are cancelled, `on_stop()` says what is kept, KeyboardInterrupt goes
    on up."""
    import ray
    from ray.exceptions import RayError
    from tqdm import tqdm

    own_temp = None
    if not address and ray_temp_dir is None:  # a fresh folder, never /tmp/ray of someone else
        own_temp = Path(tempfile.mkdtemp(prefix="rwm-ray-"))
    try:
        _start_ray(address, workers, ray_temp_dir or own_temp)
    finally:  # Ray's init puts in its own SIGTERM handler (exit at once): the lab's again
        reinstall_stop_signals()
    results: dict[str, dict] = {}
    failures: list[dict] = []
    pending: list = []
    try:
        actor = ray.remote(num_cpus=0)(_Progress).remote()
        task = ray.remote(num_cpus=1, max_retries=1, retry_exceptions=False)(run_task)
        refs = {task.remote(spec, actor): spec for spec in todo}
        total = sum(s.steps for s in todo)
        bar = tqdm(total=total, unit="step", desc=f"sweep: {len(todo)} tasks", disable=not progress)
        finished: dict[str, int] = {}
        pending = list(refs)
        while pending:
            with between_steps():  # a stop signal ends the wait between two arrivals
                ready, pending = ray.wait(pending, num_returns=len(pending), timeout=0.5)
            if stop_requested():
                raise KeyboardInterrupt
            for ref in ready:
                spec = refs[ref]
                try:
                    result = ray.get(ref)
                except RayError as exc:  # raised in the task, or its worker died twice
                    failures.append({**spec.settings(points), "error": _error_text(exc)})
                    bar.write(f"task failed: {spec.settings(points)}: {_error_text(exc)}")
                else:
                    _store(traces_dir / f"{spec.key}.npz", result, spec, points, len(results))
                    results[spec.key] = result
                finished[spec.key] = spec.steps
            try:
                done = ray.get(actor.snapshot.remote(), timeout=5)
            except RayError:
                done = {}
            done.update(finished)
            bar.n = min(total, sum(done.values()))
            bar.set_postfix(done=len(finished), failed=len(failures), refresh=False)
            bar.refresh()
        bar.close()
    except KeyboardInterrupt:
        for ref in pending:  # the unfinished tasks end with the workers
            ray.cancel(ref, force=True)
        if on_stop is not None:  # what the caller keeps, said before Ray shuts down
            on_stop()
        raise
    finally:
        with shielded():
            ray.shutdown()
        if own_temp is not None:
            shutil.rmtree(own_temp, ignore_errors=True)
    return results, failures
