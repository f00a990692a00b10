"""The demo's children: the five services as OS processes, each with its own Zenoh peer on loopback.

Each child listens on its own loopback port and connects to the ones started before it; the plant,
started last, picks ``t0 = now + start delay`` and answers the others' requests for it on the start
key (:mod:`sdnloop.service.start`). Ctrl-C stops every child (the recorder last, so the log is
finalised); a child that dies is named.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from sdnloop.errors import SdnloopError
from sdnloop.session import free_port, is_listening
from sdnloop.wire import KEYS_ENV_VAR, new_keys

#: Start order: the recorder first (nothing is lost), the plant last (it fixes t0).
ORDER = ("record", "controller", "pathsim", "actuator", "plant")


class Launcher:
    """Start the five services in :data:`ORDER`, each listening on a fresh loopback port."""

    def __init__(self, common: list[str], extra: dict[str, list[str]]) -> None:
        self.common = common
        self.extra = extra
        self.ports: dict[str, int] = {}
        self.procs: dict[str, subprocess.Popen] = {}
        self.errfiles: dict[str, Path] = {}
        self.summaries: dict[str, dict] = {}
        self._tmp = tempfile.TemporaryDirectory(prefix="sdnloop-demo-")
        self.env = dict(os.environ)
        keys = Path(self._tmp.name) / "keys"  # a fresh key per role and run, never logged
        new_keys(keys)
        self.env[KEYS_ENV_VAR] = str(keys)
        self.env.setdefault("RUST_LOG", "error")

    def start_all(self) -> None:
        for name in ORDER:
            port = free_port()
            cmd = [sys.executable, "-m", "sdnloop", name, "--json", *self.common, *self.extra[name],
                   "--listen", f"tcp/127.0.0.1:{port}"]
            for earlier in self.ports.values():
                cmd += ["--connect", f"tcp/127.0.0.1:{earlier}"]
            err = Path(self._tmp.name) / f"{name}.err"
            self.errfiles[name] = err
            self.procs[name] = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err.open("wb"),
                                                env=self.env, start_new_session=True)
            self.ports[name] = port
            self._wait_listening(name, port, timeout_s=60.0)

    def _wait_listening(self, name: str, port: int, timeout_s: float) -> None:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self.procs[name].poll() is not None:
                raise SdnloopError(f"demo: {name} exited with {self.procs[name].returncode} while starting: "
                                   f"{self.last_words(name)}")
            if is_listening(port):
                return
            time.sleep(0.05)
        raise SdnloopError(f"demo: {name} did not listen on port {port} within {timeout_s:g} s")

    def wait_all(self, timeout_s: float) -> bool:
        """Wait for every child to end by itself; True if Ctrl-C cut the run short."""
        interrupted = False
        previous = signal.signal(signal.SIGINT, lambda *_: None)
        got_sigint = [False]

        def on_sigint(*_):
            got_sigint[0] = True

        signal.signal(signal.SIGINT, on_sigint)
        try:
            end = time.monotonic() + timeout_s
            while time.monotonic() < end:
                if got_sigint[0] and not interrupted:
                    interrupted = True
                    self.stop_loop_services()
                    end = time.monotonic() + 15.0
                codes = {n: p.poll() for n, p in self.procs.items()}
                if any(c not in (None, 0) for c in codes.values()) and not interrupted:
                    return False  # a child died: shutdown() stops the rest
                if all(c is not None for c in codes.values()):
                    return interrupted
                time.sleep(0.05)
            return interrupted
        finally:
            signal.signal(signal.SIGINT, previous)

    def stop_loop_services(self) -> None:
        for name in ORDER[::-1]:
            if name != "record" and self.procs[name].poll() is None:
                self.procs[name].send_signal(signal.SIGINT)

    def shutdown(self) -> None:
        """Stop whatever still runs: the loop services, then the recorder (it finalises the log)."""
        self.stop_loop_services()
        for name in ORDER[::-1]:
            if name == "record":
                continue
            _wait(self.procs[name], 10.0)
        rec = self.procs.get("record")
        if rec is not None and rec.poll() is None:
            _wait(rec, 3.0)  # it stops by itself once every source said "stopped"
            if rec.poll() is None:
                rec.send_signal(signal.SIGTERM)  # it writes out its backlog, then finalises
                _wait(rec, 60.0)
        for name, proc in self.procs.items():
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            out = proc.stdout.read() if proc.stdout else b""
            if proc.stdout:
                proc.stdout.close()
            try:
                self.summaries[name] = json.loads(out.decode().strip().splitlines()[-1])
            except (ValueError, IndexError):
                self.summaries[name] = {}

    def failed(self) -> list[tuple[str, int]]:
        return [(n, p.returncode) for n, p in self.procs.items() if p.returncode not in (0, None)
                and p.returncode != -signal.SIGINT]

    def last_words(self, name: str) -> str:
        try:
            lines = self.errfiles[name].read_text(errors="replace").strip().splitlines()
        except OSError:
            return "(no output)"
        return lines[-1] if lines else "(no output)"


def _wait(proc: subprocess.Popen, timeout_s: float) -> None:
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=timeout_s)


