"""``--foxglove [HOST:PORT]``: the live view's flag, shared by ``record``, ``demo`` and ``replay``.

Light on purpose (argparse and a regular expression): a command adds the flag when its parser is
built, and only a command given the flag imports the view itself (:mod:`sdnloop.live.live_view`)
and ``foxglove-sdk``, the optional ``live`` extra.
"""

from __future__ import annotations

import argparse
import re

from sdnloop.errors import InputError
from sdnloop.live.origin_gate import parse_origin

#: What a bare ``--foxglove`` serves on: Foxglove's default port, on loopback only.
DEFAULT_ENDPOINT = "127.0.0.1:8765"
LIVE_EXTRA_HINT = "pip install 'sdnloop[live]'"
_ENDPOINT = re.compile(r"\[([0-9A-Fa-f:.]+)\]:([0-9]{1,5})|([A-Za-z0-9_.-]+):([0-9]{1,5})")


def add_live_argument(parser: argparse.ArgumentParser) -> None:
    """``--foxglove [HOST:PORT]`` (bare: :data:`DEFAULT_ENDPOINT`) and ``--foxglove-origin ORIGIN``."""
    parser.add_argument("--foxglove", nargs="?", const=DEFAULT_ENDPOINT, default=None, metavar="HOST:PORT",
                        help="serve every record live to Foxglove over its WebSocket protocol, with the "
                             f"derived /live/* series (bare: {DEFAULT_ENDPOINT}, this host only; every "
                             "interface: 0.0.0.0:8765; needs the live extra)")
    parser.add_argument("--foxglove-origin", action="append", metavar="ORIGIN",
                        help="let a browser whose page comes from ORIGIN connect to --foxglove, e.g. "
                             "https://viewer.example (repeatable); by default only Foxglove's web app and "
                             "clients that send no Origin do: other browsers get HTTP 403")


def check_live_flags(args: argparse.Namespace) -> None:
    """``--foxglove`` and ``--foxglove-origin`` checked, and the extra there, before anything starts."""
    if args.foxglove is None:
        if args.foxglove_origin:
            raise InputError("--foxglove-origin: needs --foxglove")
        return
    parse_endpoint(args.foxglove)
    for origin in args.foxglove_origin or ():
        parse_origin(origin)
    require_live_extra()


def parse_endpoint(text: str, flag: str = "--foxglove") -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:8765`` for an IPv6 address) as ``(host, port)``; one-line InputError."""
    expected = f"{flag}: expected HOST:PORT with a port 1-65535 (e.g. {DEFAULT_ENDPOINT}), got {text!r}"
    match = _ENDPOINT.fullmatch(text.strip())
    if match is None:
        raise InputError(expected)
    host = match.group(1) or match.group(3)
    port = int(match.group(2) or match.group(4))
    if not 1 <= port <= 65535:
        raise InputError(expected)
    return host, port


def require_live_extra(flag: str = "--foxglove") -> None:
    """InputError (one line, naming the extra) unless ``foxglove-sdk`` can be imported."""
    try:
        import foxglove  # noqa: F401
    except ImportError:
        raise InputError(f"{flag}: the live view needs the optional 'live' extra (foxglove-sdk): "
                         f"{LIVE_EXTRA_HINT}") from None


def url_of(host: str, port: int) -> str:
    """The address a Foxglove client opens: ``ws://HOST:PORT``."""
    return f"ws://[{host}]:{port}" if ":" in host else f"ws://{host}:{port}"
