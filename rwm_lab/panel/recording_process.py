"""The panel's recordings are written by a child process, one per recording.

rerun's recording streams keep memory after they are closed (about 2.4 MB per recording of a
point mass, measured with `python -m rwm_lab.studies.panel_memory`): a server that records
and stops a hundred times would grow by a quarter of a gigabyte. A child that writes one
recording and exits gives all of it back. The loop thread only puts each step's record on a
queue; the child builds the same `RerunRecorder` as `rwm-lab record` and feeds it.

Children fork from a server process of their own (multiprocessing's forkserver, with the
recorder's modules imported once), so a recording starts in well under a second after the
first. A child ignores SIGINT (Ctrl-C in the terminal reaches the whole process group: the
server closes the recording itself) and exits when the server is gone.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import signal
from pathlib import Path

CLOSE_TIMEOUT_S = 60.0
"""How long `close` waits for the child to flush and finish the file."""
_ctx = None


def _context():
    global _ctx
    if _ctx is None:
        _ctx = mp.get_context("forkserver")
        _ctx.set_forkserver_preload(["rwm_lab.sinks.record"])
    return _ctx


def _server_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
        return True
    except OSError:
        return False


def _write(path, scene, actuator_names, condition, run_identity, records, results, server):
    """Child: one recording, fed from `records` until None (or the server's end)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from rwm_lab.sinks.record import RerunRecorder

    recorder = None
    try:
        recorder = RerunRecorder(
            path, scene, actuator_names, condition=condition, run_identity=run_identity
        )
        while True:
            try:
                record = records.get(timeout=2.0)
            except queue.Empty:
                if not _server_alive(server):
                    break
                continue
            if record is None:
                break
            recorder(record)
    except Exception as exc:  # noqa: BLE001 - said by the server; the file is closed below
        results.put(("failed", f"{type(exc).__name__}: {exc}"))
    finally:
        if recorder is not None:
            try:
                recorder.close()
                results.put(("closed", recorder.steps_written))
            except Exception as exc:  # noqa: BLE001
                results.put(("failed", f"closing: {type(exc).__name__}: {exc}"))


class RecordingProcess:
    """A recording written by a child process: call it with each record, then `close()`."""

    def __init__(self, path: Path, session, condition: str):
        from rwm_lab.sinks.readback import identity

        self.path = Path(path)
        ctx = _context()
        self._records = ctx.Queue()
        self._results = ctx.Queue()
        scene, names = session.scene, tuple(session.env.actuator_names)
        run_identity = identity(scene, condition, session.env, names)
        self._child = ctx.Process(
            target=_write,
            args=(
                self.path,
                scene,
                names,
                condition,
                run_identity,
                self._records,
                self._results,
                os.getpid(),
            ),
            name=f"rwm-lab-recording-{self.path.stem}",
            daemon=True,
        )
        self._child.start()
        self.failed: str | None = None
        """Why the child stopped writing (a full disk, ...), once it said so."""
        self.steps_written: int | None = None

    def __call__(self, record) -> None:
        """Loop thread: hand the step's record to the child; OSError once the child failed."""
        self._poll()
        if self.failed is None and self._child is not None and self._child.exitcode is not None:
            self._poll()
            self.failed = self.failed or f"the writer of {self.path} ended ({self._child.exitcode})"
        if self.failed is not None:
            raise OSError(self.failed)
        self._records.put(record)

    def _poll(self) -> None:
        try:
            while True:
                kind, value = self._results.get_nowait()
                if kind == "failed":
                    self.failed = value
                else:
                    self.steps_written = value
        except queue.Empty:
            pass

    def close(self) -> None:
        """Let the child finish the file (safe to call twice); OSError if it could not."""
        if self._child is None:
            return
        self._records.put(None)
        self._child.join(CLOSE_TIMEOUT_S)
        if self._child.is_alive():
            self._child.terminate()
            self._child.join(5.0)
            self.failed = self.failed or f"the writer did not finish within {CLOSE_TIMEOUT_S:g} s"
        self._poll()
        self._child = None
        # records the child never read (it failed) are dropped, not waited on
        self._records.cancel_join_thread()
        for q in (self._records, self._results):
            q.close()
        if self.failed is not None:
            raise OSError(self.failed)
