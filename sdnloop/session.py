"""Opening the Zenoh session every service of the loop talks through.

The paper's loop (Fig. 1-2) has three parties joined by networks: the sensor/decision-maker, the
SDN flows and the actuator. Here each is a process with its own Zenoh session. By default a session
is a *peer* with multicast scouting off: it reaches exactly the endpoints it is given
(``--listen tcp/127.0.0.1:7447``, ``--connect tcp/127.0.0.1:7448``), and without ``--listen``, when
it connects to this host only, it listens on loopback alone (a port the OS picks), so runs on one
machine never leak onto the LAN.
Across hosts, services connect to each other or to a router (``sdnloop router --listen
tcp/0.0.0.0:7447``); ``--zenoh-config FILE.json5`` supplies anything else (TLS, authentication,
access control), and the explicit flags are applied on top of it.

Control data is published reliably with ``CongestionControl.BLOCK`` (never dropped by a full queue)
at ``Priority.REAL_TIME``, see :func:`control_publisher`.
"""

from __future__ import annotations

import argparse
import json
import socket
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from sdnloop.errors import InputError

MODES = ("peer", "router", "client")
#: Where a peer listens when no --listen is given: loopback, a port the OS picks.
LOOPBACK_LISTEN = "tcp/127.0.0.1:0"


@dataclass
class SessionOptions:
    """Where a service's session listens and connects, in which mode, from which base config."""

    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    config_file: str | None = None
    mode: str = "peer"
    multicast_scouting: bool = False

    @classmethod
    def from_args(cls, args: argparse.Namespace, mode: str = "peer") -> SessionOptions:
        return cls(listen=list(args.listen or []), connect=list(args.connect or []),
                   config_file=args.zenoh_config, mode=mode)


def add_session_arguments(parser: argparse.ArgumentParser) -> None:
    """The options every service shares: ``--listen``, ``--connect``, ``--zenoh-config``."""
    g = parser.add_argument_group("Zenoh session")
    g.add_argument("--listen", action="append", metavar="EP",
                   help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("--connect", action="append", metavar="EP",
                   help="endpoint of a peer or router to connect to (repeatable)")
    g.add_argument("--zenoh-config", metavar="FILE.json5",
                   help="base Zenoh configuration (TLS, authentication, access control...)")


def zenoh_config(opts: SessionOptions) -> zenoh.Config:
    """The :class:`zenoh.Config` for ``opts``; bad files or endpoints raise :class:`InputError`."""
    if opts.mode not in MODES:
        raise InputError(f"mode: expected one of {', '.join(MODES)}, got {opts.mode!r}")
    for ep in [*opts.listen, *opts.connect]:
        _check_endpoint(ep)
    if opts.config_file:
        path = Path(opts.config_file)
        if not path.is_file():
            raise InputError(f"--zenoh-config: no such file {str(path)!r}")
        try:
            conf = zenoh.Config.from_file(str(path))
        except Exception as exc:  # zenoh raises its own ZError with the parser's message
            raise InputError(f"--zenoh-config: {path}: {_one_line(exc)}") from None
    else:
        conf = zenoh.Config()
        conf.insert_json5("scouting/multicast/enabled", json.dumps(opts.multicast_scouting))
    try:
        if not opts.config_file or opts.mode != "peer":  # a given file keeps its own mode for peers
            conf.insert_json5("mode", json.dumps(opts.mode))
        if opts.listen:
            conf.insert_json5("listen/endpoints", json.dumps(opts.listen))
        elif not opts.config_file and opts.mode == "peer" and all(map(_is_loopback, opts.connect)):
            # Zenoh's own default for a peer is every interface (tcp/[::]:0); a service that only
            # connects to this host stays reachable from this host alone (gossip then advertises
            # that). One that connects elsewhere keeps the default: peers there must reach it.
            conf.insert_json5("listen/endpoints", json.dumps([LOOPBACK_LISTEN]))
        if opts.connect:
            conf.insert_json5("connect/endpoints", json.dumps(opts.connect))
    except Exception as exc:
        raise InputError(f"zenoh config: {_one_line(exc)}") from None
    return conf


def open_session(opts: SessionOptions) -> zenoh.Session:
    """Open the session; a refused endpoint (port in use, bad address) is an :class:`InputError`."""
    conf = zenoh_config(opts)
    try:
        return zenoh.open(conf)
    except Exception as exc:
        raise InputError(f"zenoh: cannot open a {opts.mode} session "
                         f"(listen={opts.listen}, connect={opts.connect}): {_one_line(exc)}") from None


def control_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher for data that must not be dropped: reliable, BLOCK, real-time priority.

    Not ``express``: an express put writes to the socket on the calling Python thread (on loopback
    that includes the receiver's TCP processing), ~100 us per copy in a busy service, and the m
    copies of a command queue behind each other. A plain put only enqueues (~5 us) and Zenoh's
    transmit thread sends at once when nothing is queued (batching waits only under back-pressure),
    several copies to one peer in one write (bench_live: per-hop figures).
    """
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                     reliability=zenoh.Reliability.RELIABLE, express=False,
                                     priority=zenoh.Priority.REAL_TIME)


def _is_loopback(ep: str) -> bool:
    """``tcp/127.0.0.1:7447``, ``tcp/localhost:7447``, ``tcp/[::1]:7447`` and the like."""
    host = str(ep).partition("/")[2].rpartition(":")[0].strip("[]")
    return host.startswith("127.") or host in ("localhost", "::1")


def _check_endpoint(ep: str) -> None:
    proto, sep, rest = str(ep).partition("/")
    if not sep or not proto or not rest:
        raise InputError(f"endpoint: expected PROTO/ADDRESS like tcp/127.0.0.1:7447, got {ep!r}")


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now (for a loopback endpoint)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
