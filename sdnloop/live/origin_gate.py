"""The live view's front door: a browser's WebSocket from a page of another site is refused.

Browsers let any page open a WebSocket to any address, loopback included, with no preflight, and
the only sign of which site opened it is the handshake's ``Origin`` header. foxglove-sdk (0.30)
does not look at it, so the view's Foxglove server listens on a loopback port of its own and
:class:`OriginGate` listens where the user asked (``--foxglove HOST:PORT``): it reads each
connection's HTTP request, answers ``403 Forbidden`` to one whose ``Origin`` is not allowed, and
passes the others through to the server, the request and then the bytes both ways.

Allowed: no ``Origin`` (not a browser: a script, a native client), the gate's own origin
(``http://HOST:PORT``), and the origins the caller names (the view names Foxglove's web app and
those given with ``--foxglove-origin``). Only an exact origin is allowed; ``null`` (a sandboxed
page's) only if named.

The server's own port is one of the Fetch standard's "bad ports" (:data:`BROWSER_BLOCKED_PORTS`),
to which browsers refuse to connect at all: a page cannot reach the server around the gate.
"""

from __future__ import annotations

import contextlib
import re
import socket
import threading
from collections.abc import Callable, Iterable

from sdnloop.errors import InputError

#: Ports above 1023 that browsers never connect to (the Fetch standard's "bad ports",
#: https://fetch.spec.whatwg.org/#port-blocking): where the view's own server listens.
BROWSER_BLOCKED_PORTS = (10080, 6697, 6679, 6669, 6668, 6667, 6666, 6665, 6566, 4190, 4045, 3659,
                         1723, 1720, 1719, 5061, 5060, 6000, 2049)
#: The longest a request's head may be, and how long a client may take to send it.
MAX_HEAD_BYTES = 16384
HEAD_TIMEOUT_S = 10.0
_ORIGIN = re.compile(r"[a-z][a-z0-9+.-]*://[^\s/?#]+|null")


def parse_origin(text: str, flag: str = "--foxglove-origin") -> str:
    """An origin as browsers send it, ``SCHEME://HOST[:PORT]`` (lowercase, no path); one-line InputError."""
    origin = text.strip().lower().rstrip("/")
    if not _ORIGIN.fullmatch(origin):
        raise InputError(f"{flag}: expected an origin SCHEME://HOST[:PORT] such as https://app.foxglove.dev, "
                         f"got {text!r}")
    return origin


def own_origins(host: str, port: int) -> set[str]:
    """The origins of a page served from ``host:port`` itself (``http`` and ``https``)."""
    shown = f"[{host}]" if ":" in host else host
    return {f"{scheme}://{shown.lower()}:{port}" for scheme in ("http", "https")}


def origin_of(head: bytes) -> tuple[bool, str | None]:
    """``(one at most, the Origin header's value)`` of an HTTP request head; several Origin
    headers are ``(False, first)``."""
    values = []
    for line in head.split(b"\r\n")[1:]:
        name, sep, value = line.partition(b":")
        if sep and name.strip().lower() == b"origin":
            values.append(value.strip().decode("latin-1"))
    return len(values) <= 1, (values[0] if values else None)


class OriginGate:
    """Listens on ``host:port`` and passes each allowed connection to ``127.0.0.1:upstream_port``.

    ``on_refused(origin)`` is called (on the connection's thread) for each refused request.
    :meth:`close` stops listening and ends every connection still open.
    """

    def __init__(self, host: str, port: int, upstream_port: int, allowed: Iterable[str],
                 on_refused: Callable[[str | None], None] | None = None) -> None:
        self.upstream_port = upstream_port
        self.on_refused = on_refused
        self.refused = 0
        try:
            family = socket.AF_INET6 if ":" in host else socket.AF_INET
            self._sock = socket.create_server((host, port), family=family, backlog=16)
        except OSError as exc:  # the port is taken, the host does not resolve or is not ours
            raise InputError(f"--foxglove: cannot serve on {host}:{port} ({exc.strerror or exc})") from None
        self.host, self.port = host, self._sock.getsockname()[1]
        self.allowed = {parse_origin(o) for o in allowed} | own_origins(host, self.port)
        self._open: set[socket.socket] = set()
        self._lock = threading.Lock()
        self._closed = False
        self._thread = threading.Thread(target=self._accept, name="live-view-gate", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop listening and end every connection (idempotent)."""
        with self._lock:
            self._closed = True
            socks, self._open = [self._sock, *self._open], set()
        for s in socks:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)  # wakes a thread blocked in accept or recv on it
            s.close()
        self._thread.join(5)

    def _keep(self, *socks: socket.socket) -> bool:
        """Track ``socks`` so that :meth:`close` ends them; False (and closed) once closed."""
        with self._lock:
            if not self._closed:
                self._open.update(socks)
                return True
        for s in socks:
            s.close()
        return False

    def _forget(self, *socks: socket.socket) -> None:
        with self._lock:
            self._open.difference_update(socks)
        for s in socks:
            s.close()

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self._sock.accept()
            except OSError:  # closed
                return
            if self._keep(conn):  # a thread per client: a slow one holds up no other
                threading.Thread(target=self._serve, args=(conn,), name="live-view-client",
                                 daemon=True).start()

    def _serve(self, conn: socket.socket) -> None:
        upstream = None
        try:
            head = self._read_head(conn)
            if head is None:
                return
            single, origin = origin_of(head)
            if not single or (origin is not None and origin.lower() not in self.allowed):
                self._refuse(conn, origin)
                return
            upstream = socket.create_connection(("127.0.0.1", self.upstream_port), timeout=HEAD_TIMEOUT_S)
            if not self._keep(upstream):
                upstream = None
                return
            upstream.settimeout(None)
            conn.settimeout(None)
            upstream.sendall(head)
            back = threading.Thread(target=_pump, args=(upstream, conn), name="live-view-client", daemon=True)
            back.start()
            _pump(conn, upstream)
            back.join()
        except OSError:
            pass  # the client or the server went away: the connection ends, the gate goes on
        finally:
            self._forget(*(s for s in (conn, upstream) if s is not None))

    def _read_head(self, conn: socket.socket) -> bytes | None:
        """The request up to its blank line (and what came with it); None if it never came whole."""
        conn.settimeout(HEAD_TIMEOUT_S)
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = conn.recv(4096)
            if not chunk or len(head) + len(chunk) > MAX_HEAD_BYTES:
                return None
            head += chunk
        return head

    def _refuse(self, conn: socket.socket, origin: str | None) -> None:
        self.refused += 1
        body = f"origin not allowed: {origin}; let it in with --foxglove-origin {origin}\n".encode(
            "latin-1", "replace")
        conn.sendall(b"HTTP/1.1 403 Forbidden\r\nContent-Type: text/plain\r\nConnection: close\r\n"
                     b"Content-Length: %d\r\n\r\n%s" % (len(body), body))
        if self.on_refused is not None:
            self.on_refused(origin)


def _pump(src: socket.socket, dst: socket.socket) -> None:
    """Copy ``src`` to ``dst`` until ``src`` ends, then end ``dst``'s sending side."""
    try:
        while chunk := src.recv(65536):
            dst.sendall(chunk)
    except OSError:
        pass
    with contextlib.suppress(OSError):
        dst.shutdown(socket.SHUT_WR)
