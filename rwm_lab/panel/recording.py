"""The Recording folder: `Start recording` opens recordings/<scene>-<time>.rrd and feeds it every
step's record until `Stop recording`, a scene switch, a failed write or the server's stop (a
child process writes it: `rwm_lab.panel.recording_process`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from rwm_lab.panel.page import Page
from rwm_lab.panel.recording_process import RecordingProcess
from rwm_lab.sim.session import StepRecord


@dataclass
class OpenRecording:
    recorder: object
    path: Path
    sink: object = None


def _size(p: Path) -> str:
    n = p.stat().st_size if p.exists() else 0
    return f"{n / 1024:.1f} kB" if n < 1 << 20 else f"{n / (1 << 20):.2f} MB"


class RecordingControls:
    """Start / stop a rerun recording of the running session; says where it goes."""

    def __init__(self, page: Page, recordings_dir: Path):
        self.page = page
        self.recordings_dir = Path(recordings_dir)
        self.recording: OpenRecording | None = None
        self.last: Path | None = None
        gui = page.gui
        with gui.add_folder("Recording"):
            self.start_btn = gui.add_button("Start recording")
            self.stop_btn = gui.add_button("Stop recording")
            self.md = gui.add_markdown("not recording")
        r = page.runner
        self.start_btn.on_click(lambda _: r.call(lambda _: self.start()))
        self.stop_btn.on_click(lambda _: r.call(lambda _: self.stop("stopped")))

    def start(self) -> None:
        """Loop thread: open recordings/<scene>-<time>.rrd and feed it every record."""
        from rwm_lab.sinks.record import check_destination, default_recording_path

        runner = self.page.runner
        if self.recording is not None:
            self.page.note(f"already recording to {self.recording.path.name}")
            return
        s = runner.session
        try:  # a sanitised scene name, always inside the recordings folder
            path = check_destination(default_recording_path(self.recordings_dir, s.scene.name))
            recorder = RecordingProcess(path, s, s.controller.name)
        except (OSError, ValueError) as exc:
            self.page.note(f"recording refused: {exc}")
            return
        self.recording = OpenRecording(recorder, path)

        def sink(record: StepRecord) -> None:  # a failed write closes the file at once
            try:
                recorder(record)
            except Exception as exc:  # noqa: BLE001 - reported; the loop goes on
                self.stop(f"write failed: {exc}")

        self.recording.sink = sink
        runner.sinks.append(sink)

    def stop(self, reason: str) -> None:
        """Close the open recording (if any); `reason` other than "stopped" is said."""
        rec, runner = self.recording, self.page.runner
        if rec is None:
            return
        for sink in (rec.recorder, rec.sink):
            if sink in runner.sinks:
                runner.sinks.remove(sink)
        try:
            rec.recorder.close()
        except Exception as exc:  # noqa: BLE001 - report it; the panel goes on
            self.page.note(f"closing {rec.path.name} failed: {exc}")
        self.last = rec.path
        self.recording = None
        if reason != "stopped":
            self.page.note(f"recording {rec.path.name} closed: {reason}")

    def text(self) -> str:
        if self.recording is not None:
            p = self.recording.path
            return f"recording `{p.name}` ({_size(p)}) in `{p.parent}`"
        if self.last is not None:
            return f"saved `{self.last.name}` ({_size(self.last)}) in `{self.last.parent}`"
        return "not recording"

    def draw(self) -> None:
        self.page.show(self.md, self.text())
