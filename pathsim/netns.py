"""Network-namespace plumbing for kernel-level flows: one veth pair per flow between two namespaces.

The paper's m flows (Section II) become m separate links: a sender namespace holds end ``f<i>tx``
of flow i, a receiver namespace end ``f<i>rx``, addressed 169.254.<i>.1/24 and 169.254.<i>.2/24.
Those addresses exist only inside the two namespaces this module creates, so traffic between them
never reaches another network. Both ends are created directly inside their namespaces (no name
clashes with the host's interfaces), and deleting a namespace deletes its veth ends, so
:meth:`FlowLinks.close` (always run by the context manager) leaves nothing behind.
"""

from __future__ import annotations

import json
import os
import secrets
import select
import shutil
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from sdnloop.errors import SdnloopError

MAX_FLOWS = 254  # one /24 of 169.254.0.0/16 per flow
COMMAND_TIMEOUT_S = 10.0


class NetnsError(SdnloopError):
    """Namespaces or veth links could not be set up (not root, no ``ip netns``, a command failed)."""


def run(argv: Sequence[str], timeout: float = COMMAND_TIMEOUT_S, check: bool = True
        ) -> subprocess.CompletedProcess:
    """Run a command (no shell), capture its output; a failure becomes one :class:`NetnsError` line."""
    try:
        proc = subprocess.run(list(argv), capture_output=True, text=True, timeout=timeout, check=False)
    except FileNotFoundError:
        raise NetnsError(f"{argv[0]}: command not found") from None
    except subprocess.TimeoutExpired:
        raise NetnsError(f"{' '.join(argv)}: no answer within {timeout:g} s") from None
    if check and proc.returncode != 0:
        detail = (proc.stderr or proc.stdout).strip().splitlines()
        raise NetnsError(f"{' '.join(argv)}: {detail[0] if detail else f'exit code {proc.returncode}'}")
    return proc


def netns_unavailable_reason() -> str | None:
    """None when this process can create namespaces and veth pairs; otherwise why not, in one line."""
    if os.name != "posix" or not os.path.isdir("/proc/self/ns"):
        return "network namespaces need Linux"
    if os.geteuid() != 0:
        return f"creating network namespaces needs root (running as uid {os.geteuid()})"
    if shutil.which("ip") is None:
        return "the 'ip' command (iproute2) is not installed"
    try:
        run(["ip", "netns", "list"], timeout=5)
    except NetnsError as exc:
        return f"'ip netns' is unavailable: {exc}"
    return None


@dataclass(frozen=True)
class VethLink:
    """Flow ``flow``: sender end ``dev_tx`` in ``ns_tx`` at ``addr_tx``, receiver end in ``ns_rx``."""

    flow: int
    ns_tx: str
    ns_rx: str
    dev_tx: str
    dev_rx: str
    addr_tx: str
    addr_rx: str


def in_namespace(ns: str, argv: Sequence[str]) -> list[str]:
    """The argv that runs ``argv`` inside namespace ``ns``."""
    return ["ip", "netns", "exec", ns, *argv]


class FlowLinks:
    """Two fresh namespaces joined by ``m`` veth pairs, one per flow; removed on :meth:`close`.

    Use as a context manager. Names carry a random token, so concurrent runs never collide.
    """

    def __init__(self, m: int, prefix: str = "sdnl") -> None:
        if not 1 <= m <= MAX_FLOWS:
            raise NetnsError(f"flows: expected 1 to {MAX_FLOWS} flows, got {m}")
        token = secrets.token_hex(4)
        self.m = m
        self.ns_tx = f"{prefix}-{token}-tx"
        self.ns_rx = f"{prefix}-{token}-rx"
        self.links = [
            VethLink(i, self.ns_tx, self.ns_rx, f"f{i}tx", f"f{i}rx", f"169.254.{i}.1", f"169.254.{i}.2")
            for i in range(1, m + 1)
        ]
        self._created: list[str] = []

    def create(self) -> FlowLinks:
        reason = netns_unavailable_reason()
        if reason is not None:
            raise NetnsError(reason)
        try:
            for ns in (self.ns_tx, self.ns_rx):
                run(["ip", "netns", "add", ns])
                self._created.append(ns)
                run(in_namespace(ns, ["ip", "link", "set", "lo", "up"]))
            for link in self.links:
                run(["ip", "link", "add", link.dev_tx, "netns", link.ns_tx, "type", "veth",
                     "peer", "name", link.dev_rx, "netns", link.ns_rx])
                for ns, dev, addr in ((link.ns_tx, link.dev_tx, link.addr_tx),
                                      (link.ns_rx, link.dev_rx, link.addr_rx)):
                    run(in_namespace(ns, ["ip", "addr", "add", f"{addr}/24", "dev", dev]))
                    run(in_namespace(ns, ["ip", "link", "set", dev, "up"]))
        except BaseException:
            self.close()
            raise
        return self

    def link(self, flow: int) -> VethLink:
        return self.links[flow - 1]

    def close(self) -> None:
        """Delete both namespaces (and with them every veth end); safe to call twice."""
        while self._created:
            run(["ip", "netns", "del", self._created.pop()], check=False)

    def __enter__(self) -> FlowLinks:
        return self.create()

    def __exit__(self, *exc) -> None:
        self.close()


def existing_namespaces() -> set[str]:
    """Names of the network namespaces ``ip netns`` knows about."""
    out = run(["ip", "netns", "list"], timeout=5).stdout
    return {line.split()[0] for line in out.splitlines() if line.strip()}


def round_trips(link: VethLink, count: int = 100, interval_s: float = 0.002, timeout_s: float = 2.0
                ) -> list[float | None]:
    """Round trips of ``count`` paced UDP datagrams over ``link`` (tx -> rx -> tx); None = lost.

    The echo (:mod:`pathsim.udp_probe`) runs in the receiver namespace, the prober in the sender's,
    each as its own process; both are bounded in count and time and the echo is always reaped.
    """
    env = dict(os.environ)
    package_root = str(Path(__file__).resolve().parent.parent)  # so the children import pathsim
    env["PYTHONPATH"] = package_root + os.pathsep + env.get("PYTHONPATH", "")
    budget = count * interval_s + timeout_s + 5.0
    server = subprocess.Popen(
        in_namespace(link.ns_rx, [sys.executable, "-m", "pathsim.udp_probe", "serve", link.addr_rx,
                                  "--count", str(count), "--idle", str(timeout_s + 2.0),
                                  "--max-time", str(budget)]),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )
    assert server.stdout is not None and server.stderr is not None  # both are pipes
    try:
        ready, _, _ = select.select([server.stdout], [], [], COMMAND_TIMEOUT_S)
        line = server.stdout.readline().strip() if ready else ""
        if not line.isdigit():
            err = server.stderr.read() if server.poll() is not None else ""
            raise NetnsError(f"udp echo in {link.ns_rx} did not start: {err.strip()[:200] or 'no port line'}")
        proc = subprocess.run(
            in_namespace(link.ns_tx, [sys.executable, "-m", "pathsim.udp_probe", "probe", link.addr_rx, line,
                                      "--count", str(count), "--interval", str(interval_s),
                                      "--timeout", str(timeout_s)]),
            capture_output=True, text=True, env=env, timeout=budget, check=False,
        )
        if proc.returncode != 0:
            raise NetnsError(f"udp probe in {link.ns_tx} failed: {proc.stderr.strip()[:200]}")
        return json.loads(proc.stdout)["rtt"]
    except subprocess.TimeoutExpired:
        raise NetnsError(f"udp probe over flow {link.flow} gave no answer within {budget:g} s") from None
    finally:
        server.kill()
        server.wait(timeout=COMMAND_TIMEOUT_S)
        for stream in (server.stdout, server.stderr):
            stream.close()
