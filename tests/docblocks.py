"""The documentation's code blocks, and how a test runs each shell block as a user would.

Every fenced block of ``README.md``, ``docs/*.md`` and ``examples/**/README.md`` is found here. A
shell block (```` ```sh ````) runs in the test suite, line by line, in a fresh folder holding a copy
of ``examples/`` and ``logs/``, with the project's ``sdnloop`` first on the ``PATH`` (as after
``. .venv/bin/activate``). What a block needs beyond that is said in an HTML comment right above its
fence, invisible on the rendered page::

    <!-- doc-run
    setup: demo-log                 logs/RUN.mcap is a demo's log (see SETUPS)
    sub: HOST=127.0.0.1             a placeholder of the text, and what the test puts there
    ports: 7501 8786                ports of the text (and of the copied examples' files), replaced
                                    by free ones, so that tests never collide
    listener: 7501                  a Zenoh router listens there before the block (the loop that a
                                    command of the text connects to)
    stays: sdnloop router           a line starting so is a server: it runs in the background, must
                                    still be up when the block ends, then stops cleanly on SIGINT
    ready: 8786                     a server's port: the next line starts once it accepts (the
                                    server is the line naming the port, or ``ready: 8765 sdnloop
                                    record`` the line starting so)
    together: sdnloop record        a line starting so runs in the background and must end by itself,
                                    exit 0, by the end of the block (one terminal each)
    expect: E J_100 = 62\\.4         a regular expression the block's output must match (the text
                                    states that result)
    dry-run: make test => make -n test   the text's command, and what runs instead ({root}: the
                                    repository); `why:` says why
    why: the suite cannot run itself
    cwd: root                       run in the repository itself (default: the fresh folder)
    timeout: 300                    seconds for the whole block (default 240)
    shell: fresh                    run in a shell that has not activated the venv (the PATH
                                    without it): the block itself must say how to get sdnloop
    foreign: dask                   lines starting so are another project's programs: their output
                                    is kept apart, and a traceback they print when stopped by SIGINT
                                    (Dask's worker does) is theirs, not a failure of the text
    load-moves: timing              ``check`` rules that judge the host rather than the loop (what
                                    other load on the machine moves): a line may exit 1 when the
                                    rules it reports failed are all among these
    -->

A line ending in ``&`` is a server too (``stays``), unless ``together`` names it. ``export NAME=VALUE``
(alone, or after ``&&``) sets the environment of the lines after it, and so does ``. FILE`` or
``source FILE`` (a venv's ``activate``). Each other line runs under
``bash -c`` and must exit 0; a server stopped at the end must stop cleanly (0, or 130 for SIGINT);
no command may print a traceback.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from helpers import ROOT, accepts, wait_for

from sdnloop.session import free_port

#: The documents whose blocks are read.
DOCUMENTS = (ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")),
             *sorted((ROOT / "examples").rglob("README.md")))
SHELL = ("sh", "bash", "shell", "console")
#: The recipe keys a block may set.
KEYS = {"setup", "sub", "ports", "listener", "stays", "ready", "together", "expect", "dry-run", "why", "cwd",
        "timeout", "load-moves", "shell", "foreign"}
#: What a ``setup:`` word puts in the folder (made by ``tests/live/test_docs.py``).
SETUPS = {
    "demo-log": "logs/RUN.mcap: the log of a demo of the paper's example (400 steps)",
    "broken-log": "BROKEN.mcap: that log cut short, as a killed writer leaves it",
    "keys": "keys/: the services' signing keys, as 'sdnloop keys new keys/' makes them",
    "handover-logs": "logs/first.mcap, a recorder's log cut short where it was killed; logs/second.mcap, "
                     "the log of one that took over before that point",
}

_FAILED_RULE = re.compile(r"^(\w+)\s+FAIL\b", re.M)
_FENCE = re.compile(r"^```([\w+-]*)[^\n]*\n(.*?)^```[ \t]*$", re.M | re.S)
_RECIPE = re.compile(r"<!--\s*doc-run\b(.*?)-->\s*$", re.S)


@dataclass
class Block:
    """One fenced block: where it is, its language, its text, and (for a shell block) its recipe."""

    path: Path
    line: int
    lang: str
    text: str
    recipe: dict[str, list[str]] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return f"{self.path.relative_to(ROOT)}:{self.line}"

    @property
    def shell(self) -> bool:
        return self.lang in SHELL

    def one(self, key: str, default: str | None = None) -> str | None:
        values = self.recipe.get(key)
        return values[-1] if values else default


def read_blocks(paths=DOCUMENTS) -> list[Block]:
    """Every fenced block of ``paths``, with the recipe of the ``<!-- doc-run -->`` comment that ends
    right above its fence (blank lines between are allowed)."""
    found = []
    for path in paths:
        text = path.read_text(encoding="utf-8")
        for m in _FENCE.finditer(text):
            before = text[:m.start()].rstrip()
            recipe: dict[str, list[str]] = {}
            r = _RECIPE.search(before[before.rfind("<!--"):]) if before.endswith("-->") else None
            if r:
                for raw in r.group(1).strip().splitlines():
                    raw = raw.strip()
                    if not raw:
                        continue
                    key, sep, value = raw.partition(":")
                    if not sep:
                        raise ValueError(f"{path}:{text[:m.start()].count(chr(10)) + 1}: doc-run line "
                                         f"{raw!r} is not 'key: value'")
                    recipe.setdefault(key.strip(), []).append(value.strip())
            found.append(Block(path, text[:m.start()].count("\n") + 1, m.group(1), m.group(2), recipe))
    return found


def strip_comment(line: str) -> str:
    """``line`` without a trailing shell comment (a ``#`` after white space, outside quotes)."""
    quote = None
    for i, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = None
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1].isspace()):
            return line[:i].rstrip()
    return line.rstrip()


def commands(text: str) -> list[str]:
    """The block's commands: continuation lines joined, comments and blank lines dropped."""
    out, pending = [], ""
    for raw in text.splitlines():
        line = strip_comment(raw)
        if line.endswith("\\"):
            pending += line[:-1].rstrip() + " "
            continue
        line = (pending + line.strip()).strip()
        pending = ""
        if line:
            out.append(line)
    return out


@dataclass
class Ran:
    """What a block's run printed, and the exit status of each command."""

    output: str
    statuses: list[tuple[str, int]]


class BlockRun:
    """Runs one shell block's commands in ``work`` as the recipe says; servers are stopped at the end."""

    def __init__(self, block: Block, work: Path, env: dict[str, str]):
        self.block, self.env = block, dict(env)
        self.cwd = ROOT if block.one("cwd") == "root" else work
        self.log = work / "doc-run.log"
        self.foreign_log = work / "doc-run-foreign.log"  # what other projects' programs print
        self.subs: list[tuple[str, str]] = []
        for sub in block.recipe.get("sub", []):
            for pair in sub.split():
                word, _, value = pair.partition("=")
                self.subs.append((word, value))
        for port in " ".join(block.recipe.get("ports", [])).split():
            self.subs.append((port, str(free_port())))
        self.dry = [tuple(s.strip().replace("{root}", str(ROOT)) for s in d.split("=>", 1))
                    for d in block.recipe.get("dry-run", [])]
        self.work = work
        self.statuses: list[tuple[str, int]] = []
        self.offsets: dict[int, int] = {}  # where each command's output starts in the log

    def substitute(self, line: str) -> str:
        for word, value in self.subs:
            line = re.sub(rf"(?<![\w-]){re.escape(word)}(?![\w-])", value, line)
        for text, instead in self.dry:
            if line.startswith(text):
                line = instead + line[len(text):]
        return line

    def _starts(self, line: str, key: str) -> bool:
        return any(line.startswith(p) for p in self.block.recipe.get(key, []))

    def _spawn(self, line: str) -> subprocess.Popen:
        out = (self.foreign_log if self._starts(line, "foreign") else self.log).open("ab")
        out.write(f"\n$ {line}\n".encode())
        out.flush()
        start = out.tell()  # before the child writes: it shares this file's offset
        proc = subprocess.Popen(["bash", "-c", line], cwd=self.cwd, env=self.env, stdout=out,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True)
        self.offsets[proc.pid] = start
        out.close()  # the child holds its own copy
        return proc

    def _ports_in_files(self) -> None:
        """The recipe's ports replaced in the copied examples' text files too (a config's endpoint)."""
        ports = [(w, v) for w, v in self.subs if w.isdigit()]
        if not ports:
            return
        for path in (self.work / "examples").rglob("*"):
            if path.suffix not in {".json5", ".toml", ".json", ".sh"}:
                continue
            text = path.read_text(encoding="utf-8")
            new = text
            for word, value in ports:
                new = re.sub(rf"(?<=:){word}\b", value, new)
            if new != text:
                path.write_text(new, encoding="utf-8")

    def _source(self, line: str) -> None:
        """The environment after ``line`` (``. FILE``), as the next line of that shell would have it."""
        r = subprocess.run(["bash", "-c", f"{line} && env -0"], cwd=self.cwd, env=self.env,
                           capture_output=True, timeout=60)
        if r.returncode != 0:
            raise AssertionError(f"{self.block.name}: `{line}` exited with {r.returncode}\n"
                                 f"{r.stderr.decode()}")
        self.statuses.append((line, 0))
        self.env = dict(item.split("=", 1) for item in r.stdout.decode().split("\0") if "=" in item)

    def _export(self, line: str) -> None:
        name, _, value = line.removeprefix("export ").strip().partition("=")
        self.env[name] = os.path.expandvars(value.strip("'\""))

    def run(self) -> Ran:
        timeout = float(self.block.one("timeout", "240"))
        deadline = time.monotonic() + timeout
        ready = []  # (port, the prefix of the server's line, or "" for the line that names the port)
        for entry in self.block.recipe.get("ready", []):
            port, _, prefix = entry.partition(" ")
            ready.append((self.substitute(port), prefix.strip()))
        servers: list[tuple[str, subprocess.Popen]] = []
        together: list[tuple[str, subprocess.Popen]] = []
        self._ports_in_files()
        try:
            for port in " ".join(self.block.recipe.get("listener", [])).split():
                line = f"sdnloop router --listen tcp/127.0.0.1:{self.substitute(port)}"
                proc = self._spawn(line)
                servers.append((line, proc))
                self._await_port(line, proc, int(self.substitute(port)), deadline)
            for raw in commands(self.block.text):
                line = self.substitute(raw)
                head, sep, tail = line.rpartition("&&")
                if sep and tail.strip().startswith("export "):  # `cmd && export X=Y`
                    self._wait(head.strip(), self._spawn(head.strip()), deadline)
                    self._export(tail.strip())
                    continue
                if line.startswith("export "):
                    self._export(line)
                    continue
                if line.startswith((". ", "source ")):
                    self._source(line)
                    continue
                background = line.endswith("&") and not line.endswith("&&")
                line = line[:-1].rstrip() if background else line
                if self._starts(raw, "together"):
                    together.append((line, self._spawn(line)))
                elif background or self._starts(raw, "stays"):
                    proc = self._spawn(line)
                    servers.append((line, proc))
                    for port, prefix in ready:  # a server's port: what follows may need it
                        if raw.startswith(prefix) if prefix else re.search(rf"\b{port}\b", line):
                            self._await_port(line, proc, int(port), deadline)
                else:
                    self._wait(line, self._spawn(line), deadline)
            for line, proc in together:
                self._wait(line, proc, deadline)
            for line, proc in servers:
                if proc.poll() is not None:
                    raise AssertionError(f"{self.block.name}: the server `{line}` exited with "
                                         f"{proc.returncode} before the block ended\n{self.output()}")
        finally:
            # the last started first, as a user stops them: a worker before its scheduler
            stopped = [self._stop(line, proc) for line, proc in reversed(servers + together)]
        for line, rc in stopped:
            if rc not in (0, 130, -signal.SIGINT):
                raise AssertionError(f"{self.block.name}: the server `{line}` stopped with {rc} on SIGINT"
                                     f"\n{self.output()}")
        if "Traceback (most recent call last)" in self._own_output():
            raise AssertionError(f"{self.block.name}: a command printed a traceback\n{self.output()}")
        return Ran(self.output(), self.statuses)

    def _await_port(self, line: str, proc: subprocess.Popen, port: int, deadline: float) -> None:
        """Until the server of ``line`` accepts on ``port``. A poll, as a user's next command would
        try: the documents' servers (a router, another project's scheduler, a live view) write to
        the block's log file and hold no ready token, so their port is the only sign they give."""
        def up() -> bool:
            if proc.poll() is not None:
                raise AssertionError(f"{self.block.name}: the server `{line}` exited with "
                                     f"{proc.returncode} while starting\n{self.output()}")
            return accepts(port)

        if not wait_for(up, max(1.0, deadline - time.monotonic())):
            raise AssertionError(f"{self.block.name}: `{line}` did not listen on {port}\n{self.output()}")

    def _wait(self, line: str, proc: subprocess.Popen, deadline: float) -> None:
        try:
            rc = proc.wait(timeout=max(1.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            self._kill(proc)
            raise AssertionError(f"{self.block.name}: `{line}` did not finish within the block's "
                                 f"{self.block.one('timeout', '240')} s\n{self.output()}") from None
        self.statuses.append((line, rc))
        if rc == 1 and self._only_load_moved(proc):
            return
        if rc != 0:
            raise AssertionError(f"{self.block.name}: `{line}` exited with {rc}\n{self.output()}")

    def _only_load_moved(self, proc: subprocess.Popen) -> bool:
        """Whether ``proc`` failed only ``check`` rules that other load on the machine moves."""
        allowed = set(" ".join(self.block.recipe.get("load-moves", [])).split())
        printed = self.log.read_bytes()[self.offsets.get(proc.pid, 0):].decode(errors="replace")
        failed = set(_FAILED_RULE.findall(printed))
        return bool(allowed) and bool(failed) and failed <= allowed

    def _stop(self, line: str, proc: subprocess.Popen) -> tuple[str, int]:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                # an sdnloop server prints every thread's stack on SIGUSR1: where it was stuck, in the log
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGUSR1)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(timeout=2)  # (it stays stuck: the stacks are written meanwhile)
                self._kill(proc)
        self.statuses.append((line, proc.returncode))
        return line, proc.returncode

    @staticmethod
    def _kill(proc: subprocess.Popen) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)

    def _own_output(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""

    def output(self) -> str:
        foreign = self.foreign_log.read_text(errors="replace") if self.foreign_log.exists() else ""
        return self._own_output() + (f"\n--- other programs' output ---\n{foreign}" if foreign else "")


def fresh_folder(tmp: Path) -> Path:
    """A user's working folder: a copy of ``examples/`` (its files may be written) and ``logs/``."""
    work = tmp / "work"
    shutil.copytree(ROOT / "examples", work / "examples",
                    ignore=shutil.ignore_patterns("certs", "__pycache__"))
    (work / "logs").mkdir()
    return work


def user_env(active: bool = True) -> dict[str, str]:
    """The environment of a user whose shell has the project's venv active (or has not: ``active``)."""
    bindir = str(Path(sys.executable).parent)
    env = {k: v for k, v in os.environ.items() if not k.startswith("SDNLOOP_") and k != "VIRTUAL_ENV"}
    others = [d for d in env.get("PATH", "").split(os.pathsep) if d and Path(d) != Path(bindir)]
    env["PATH"] = os.pathsep.join([bindir, *others] if active else others)
    if active:
        env["VIRTUAL_ENV"] = str(Path(bindir).parent)
    env["RUST_LOG"] = "error"
    return env
