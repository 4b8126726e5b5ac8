"""The panel's Origin check (`panel.security.origin_allowed`): a WebSocket handshake is accepted
only from the panel's own page - the Origin's scheme, host and port the server's own (http, a
name it answers to, its bound port) and the Host header's the same - and the look-alikes that a
page of another site can send are refused, through the real server too."""

from __future__ import annotations

import http.client

import pytest
import viser

from rwm_lab.panel.security import origin_allowed, start_server

P = 8080  # the bound port of the table's server
OWN = f"127.0.0.1:{P}"

CASES = [
    # (Origin, Host header, bound host, accepted, what the case is)
    (f"http://127.0.0.1:{P}", OWN, "127.0.0.1", True, "the panel's own page"),
    (f"http://localhost:{P}", f"localhost:{P}", "127.0.0.1", True, "its page by name"),
    (f"http://[::1]:{P}", f"[::1]:{P}", "127.0.0.1", True, "its page over IPv6 loopback"),
    (f"http://LOCALHOST:{P}", f"LocalHost:{P}", "127.0.0.1", True, "names are case-blind"),
    (None, OWN, "127.0.0.1", True, "no Origin: not a browser"),
    ("https://127.0.0.1", "127.0.0.1:443", "127.0.0.1", False, "other scheme and port"),
    (f"https://127.0.0.1:{P}", OWN, "127.0.0.1", False, "other scheme, same port"),
    (f"ws://127.0.0.1:{P}", OWN, "127.0.0.1", False, "not an http page"),
    (f"http://127.0.0.1:{P + 1}", f"127.0.0.1:{P + 1}", "127.0.0.1", False, "another port"),
    (f"http://127.0.0.1:{P + 1}", OWN, "127.0.0.1", False, "Origin of another port"),
    (f"http://127.0.0.1:{P}", f"127.0.0.1:{P + 1}", "127.0.0.1", False, "Host of another port"),
    ("http://127.0.0.1", "127.0.0.1", "127.0.0.1", False, "port 80 is not the bound port"),
    ("null", OWN, "127.0.0.1", False, "an opaque origin (sandboxed page, file://)"),
    ("", OWN, "127.0.0.1", False, "an empty Origin"),
    ("http://evil.example", OWN, "127.0.0.1", False, "another site"),
    (f"http://evil.example:{P}", OWN, "127.0.0.1", False, "another site on our port"),
    (f"http://127.0.0.1.evil.com:{P}", OWN, "127.0.0.1", False, "a host suffix"),
    (f"http://localhost.evil.com:{P}", OWN, "127.0.0.1", False, "a name suffix"),
    (f"http://evil.com:{P}", f"evil.com:{P}", "127.0.0.1", False, "DNS rebinding"),
    (f"http://127.0.0.1:{P}", f"evil.com:{P}", "127.0.0.1", False, "rebinding: Host only"),
    (None, f"evil.com:{P}", "127.0.0.1", False, "no Origin, a foreign Host"),
    (None, None, "127.0.0.1", False, "no Host header"),
    (f"http://127.0.0.1:{P}", None, "127.0.0.1", False, "an Origin, no Host header"),
    (f"http://user@127.0.0.1:{P}", OWN, "127.0.0.1", False, "user info in the Origin"),
    (f"http://127.0.0.1:{P}/page", OWN, "127.0.0.1", False, "a path in the Origin"),
    ("http://127.0.0.1:notaport", OWN, "127.0.0.1", False, "a port that is no number"),
    (f"http://127.0.0.1:{P}", "127.0.0.1:x", "127.0.0.1", False, "a Host port no number"),
    (f"http://127.0.0.1:{P}", f"a@127.0.0.1:{P}", "127.0.0.1", False, "user info in Host"),
    # bound to a LAN address: its own name and the loopback names
    (f"http://10.1.2.3:{P}", f"10.1.2.3:{P}", "10.1.2.3", True, "the bound address"),
    (f"http://10.1.2.4:{P}", f"10.1.2.4:{P}", "10.1.2.3", False, "a neighbour's address"),
    # bound to every interface on purpose: any name, the Origin's and the Host's the same
    (f"http://10.1.2.3:{P}", f"10.1.2.3:{P}", "0.0.0.0", True, "exposed: a LAN address"),
    (f"http://10.1.2.3:{P}", f"10.9.9.9:{P}", "0.0.0.0", False, "exposed: names differ"),
    (f"https://10.1.2.3:{P}", f"10.1.2.3:{P}", "0.0.0.0", False, "exposed: other scheme"),
    (f"http://10.1.2.3:{P + 1}", f"10.1.2.3:{P}", "0.0.0.0", False, "exposed: other port"),
    ("null", f"10.1.2.3:{P}", "0.0.0.0", False, "exposed: null"),
]


@pytest.mark.parametrize(
    ("origin", "host", "bound", "accepted"),
    [c[:4] for c in CASES],
    ids=[c[4] for c in CASES],
)
def test_origin_check_table(origin, host, bound, accepted) -> None:
    assert origin_allowed(origin, host, bound, P) is accepted


def _upgrade(port: int, origin: str | None, host: str | None = None) -> int:
    """The status of a raw WebSocket upgrade with these Origin and Host headers (101: open)."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=20)
    headers = {
        "Upgrade": "websocket",
        "Connection": "Upgrade",
        "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ==",
        "Sec-WebSocket-Version": "13",
        "Sec-WebSocket-Protocol": f"viser-v{viser.__version__}",
        "Host": host or f"127.0.0.1:{port}",
    }
    if origin is not None:
        headers["Origin"] = origin
    try:
        conn.request("GET", "/", headers=headers)
        return conn.getresponse().status
    finally:
        conn.close()


def test_the_server_refuses_the_look_alikes_and_opens_for_its_page() -> None:
    server = start_server("127.0.0.1", 0)
    try:
        port = server.get_port()
        assert _upgrade(port, "https://127.0.0.1", "127.0.0.1:443") == 403  # the probe's case
        assert _upgrade(port, f"https://127.0.0.1:{port}") == 403
        assert _upgrade(port, f"http://127.0.0.1:{port + 1}") == 403
        assert _upgrade(port, "null") == 403
        assert _upgrade(port, f"http://127.0.0.1.evil.com:{port}") == 403
        assert _upgrade(port, f"http://evil.com:{port}", f"evil.com:{port}") == 403
        assert _upgrade(port, None, f"evil.com:{port}") == 403
        assert _upgrade(port, f"http://127.0.0.1:{port}") == 101  # its own page
        assert _upgrade(port, f"http://localhost:{port}", f"localhost:{port}") == 101
        assert _upgrade(port, None) == 101  # not a browser
    finally:
        server.stop()
