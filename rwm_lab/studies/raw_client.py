"""A websocket client of the panel's viser server, as a browser tab is to it: it announces its
camera (only then does viser count it as a client) and counts the messages it receives. The
benchmarks' tab (`panel-bench`, its `--memory` connects)."""

from __future__ import annotations

import threading
import time

import msgspec
import viser
import websockets.sync.client
from viser import _messages


class RawClient:
    """A websocket client of the viser server that counts the messages it receives."""

    def __init__(self, port: int):
        self.ws = websockets.sync.client.connect(
            f"ws://127.0.0.1:{port}",
            subprotocols=[f"viser-v{viser.__version__}"],
            max_size=None,
            open_timeout=10,
        )
        self.times: list[float] = []
        # A browser announces its camera first; only then does viser count it as a client.
        self._send(
            _messages.ViewerCameraMessage(
                wxyz=(1.0, 0.0, 0.0, 0.0),
                position=(0.0, -1.0, 1.0),
                fov=1.0,
                near=0.01,
                far=100.0,
                image_height=720,
                image_width=1280,
                look_at=(0.0, 0.0, 0.0),
                up_direction=(0.0, 0.0, 1.0),
            )
        )
        self._thread = threading.Thread(target=self._recv, daemon=True)
        self._thread.start()

    def _recv(self) -> None:
        try:
            while True:
                self.ws.recv()
                self.times.append(time.perf_counter())
        except websockets.exceptions.ConnectionClosed:
            return

    def rate(self, t0: float, t1: float) -> float:
        return sum(t0 <= t < t1 for t in self.times) / (t1 - t0)

    def send_gui_value(self, uuid: str, value) -> None:
        self._send(_messages.GuiUpdateMessage(uuid, {"value": value}))

    def _send(self, msg) -> None:
        self.ws.send(msgspec.msgpack.encode(msg.as_serializable_dict()))

    def close(self) -> None:
        self.ws.close()
