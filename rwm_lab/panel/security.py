"""Who may reach the panel: the address it binds and the pages whose WebSocket it accepts.

`check_bind` refuses a bad host or port and a port in use before anything starts (viser itself
would move to the next free port). `start_server` starts viser on exactly that address and puts
an Origin check in front of its WebSocket handshakes, through websockets' public
`Server.process_request` hook: a page of another site (or one that rebinds its name to
127.0.0.1) gets 403 and never drives the lab. viser offers no public way to reach the websockets
server it runs, so `viser_websockets_server` - one function, tested against the installed viser
in tests/test_panel.py - is the only place that relies on how viser runs it.
"""

from __future__ import annotations

import asyncio
import errno
import gc
import ipaddress
import socket
from urllib.parse import urlsplit

import viser

LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")
ANY_HOSTS = ("0.0.0.0", "::")
REFUSED_BODY = b"cross-origin WebSocket refused\n"


def check_bind(host: str, port: int) -> None:
    """ValueError for an empty or unknown host or a port outside 0..65535; OSError (EADDRINUSE
    and friends) if (host, port) cannot be bound right now. Never moves to another port."""
    if not isinstance(host, str) or not host.strip():
        raise ValueError(
            "host is empty (that would bind every interface); accepted: an address or name, "
            "e.g. 127.0.0.1, or 0.0.0.0 to expose the panel on purpose"
        )
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise ValueError(f"port={port!r}; accepted: 0..65535 (0 picks a free port)")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except (socket.gaierror, UnicodeError) as exc:
        raise ValueError(
            f"host {host!r} cannot be resolved ({exc}); accepted: an address of this machine "
            "or a name resolving to one, e.g. 127.0.0.1"
        ) from None
    if port == 0:
        infos = infos[:1]
    for family, kind, proto, _, addr in infos:
        with socket.socket(family, kind, proto) as sock:
            if hasattr(socket, "SO_REUSEADDR"):  # as the server itself binds
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                sock.bind(addr)
            except OSError as exc:
                if exc.errno == errno.EADDRINUSE:
                    raise OSError(
                        errno.EADDRINUSE,
                        f"port {port} on {host} is in use; choose another --port, or --port 0 "
                        "for a free one",
                    ) from None
                raise OSError(
                    exc.errno, f"cannot listen on {host}:{port}: {exc.strerror}"
                ) from None


def origin_allowed(
    origin: str | None, request_host: str | None, bound_host: str, bound_port: int
) -> bool:
    """Whether a WebSocket handshake comes from the panel's own page: the Origin's scheme, host
    and port are the server's own (http, a host name this server answers to, the port it is
    bound to) and so is the Host header's; a page of another site, port or scheme - or one
    that rebinds its name to 127.0.0.1 - cannot drive the lab.

    The names this server answers to: the host it was bound to, 127.0.0.1, localhost, ::1 and
    this machine's name; bound to every interface (0.0.0.0, ::, on purpose), any name, as long
    as the Origin and the Host header name the same one. No Origin at all (not a browser:
    every browser sends one with a WebSocket handshake, so no page can leave it out) is
    allowed when the Host header is the server's own."""
    host = _host_and_port(request_host)
    if host is None or host[1] != bound_port:
        return False
    if origin is None:
        return bound_host in ANY_HOSTS or _answers_to(host[0], bound_host)
    try:
        o = urlsplit(origin)
        o_port = o.port or 80
    except ValueError:  # e.g. a port that is not a number
        return False
    if o.scheme != "http" or not o.hostname or o_port != bound_port:
        return False
    if o.username is not None or o.path or o.query or o.fragment:
        return False  # a browser sends scheme://host[:port] and nothing else
    if bound_host in ANY_HOSTS:
        return o.hostname == host[0]
    return _answers_to(o.hostname, bound_host) and _answers_to(host[0], bound_host)


def _host_and_port(header: str | None) -> tuple[str, int] | None:
    """(host name, port) of a Host header (port 80 if none), or None if it is not one."""
    if not header:
        return None
    try:
        req = urlsplit(f"//{header}")
        port = req.port or 80
    except ValueError:
        return None
    if not req.hostname or req.username is not None or req.path or req.query or req.fragment:
        return None
    return req.hostname, port


def _answers_to(hostname: str, bound_host: str) -> bool:
    """Whether `hostname` (lower case) names this server bound to `bound_host`."""
    allowed = {bound_host.strip("[]").lower(), "localhost", "127.0.0.1", "::1"}
    return hostname in allowed or _is_this_machine(hostname, bound_host)


def _is_this_machine(hostname: str, bound_host: str) -> bool:
    try:
        ipaddress.ip_address(hostname)
    except ValueError:
        return hostname.lower() in (socket.gethostname().lower(), socket.getfqdn().lower())
    return hostname == bound_host


def viser_websockets_server(server: viser.ViserServer):
    """The `websockets.asyncio.server.Server` that `server` listens with.

    The one place that relies on viser's insides: viser 1.1.1 runs a websockets asyncio server
    on its own event loop and keeps no public handle to it, so it is found among the live
    websockets servers by its event loop and port (websockets' public `loop` and `sockets`).
    RuntimeError if there is not exactly one (a viser that serves some other way)."""
    from websockets.asyncio.server import Server

    loop, port = server.get_event_loop(), server.get_port()
    found = [
        s
        for s in gc.get_referrers(Server)  # every instance refers to its class
        if type(s) is Server
        and s.loop is loop
        and any(sock.getsockname()[1] == port for sock in s.sockets)
    ]
    if len(found) != 1:
        raise RuntimeError(
            f"viser {viser.__version__}: found {len(found)} websockets servers on port {port} "
            "(expected 1); the panel's Origin check cannot be installed"
        )
    return found[0]


def guard_origin(server: viser.ViserServer, host: str) -> None:
    """Refuse (403) every WebSocket upgrade whose Origin is not the panel's own page, in front
    of viser's own request handler (which serves the page); a connection that opened before the
    guard and fails the check is closed (policy violation)."""
    from websockets.datastructures import Headers
    from websockets.http11 import Response

    ws = viser_websockets_server(server)
    viser_handler = ws.process_request
    port = server.get_port()

    def check(connection, request):
        headers = request.headers
        if headers.get("Upgrade", "").lower() == "websocket" and not origin_allowed(
            headers.get("Origin"), headers.get("Host"), host, port
        ):
            return Response(403, "Forbidden", Headers(), REFUSED_BODY)
        return viser_handler(connection, request) if viser_handler is not None else None

    ws.process_request = check
    for conn in list(ws.connections):  # opened in the moment before the guard
        headers = conn.request.headers if conn.request is not None else {}
        if not origin_allowed(headers.get("Origin"), headers.get("Host"), host, port):
            asyncio.run_coroutine_threadsafe(conn.close(1008, "cross-origin"), ws.loop)


def start_server(host: str, port: int) -> viser.ViserServer:
    """A viser server on exactly (host, port) (`port=0`: a free one), its handshakes guarded.
    OSError if the port was taken between `check_bind` and the bind (viser would have moved
    to another one)."""
    server = viser.ViserServer(host=host, port=port, verbose=False)
    try:
        if port != 0 and server.get_port() != port:
            raise OSError(
                errno.EADDRINUSE, f"port {port} on {host} is in use; choose another --port"
            )
        guard_origin(server, host)
    except BaseException:
        server.stop()
        raise
    return server
