"""The loop across two network namespaces joined by a veth pair, through ``sdnloop router``.

Namespace A holds the router, the recorder, the plant and the controller; namespace B the flows
(pathsim) and the actuator. Every service connects to the router's address on the veth link only,
so the control path really crosses a (virtual) network between two hosts. Needs root and
``ip netns``; skipped with the reason otherwise. Names are unique per run and both namespaces (and
with them the veth ends) are always deleted.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import subprocess
import sys

import pytest
from helpers import ONE_AT_A_TIME, PAPER_TOML, ROOT, wait_line

from sdnloop.log.reader import read_run
from sdnloop.wire import new_keys

SCENARIO = PAPER_TOML
pytestmark = [pytest.mark.netns, ONE_AT_A_TIME]


def _unavailable() -> str | None:
    if not sys.platform.startswith("linux"):
        return "network namespaces need Linux"
    if os.geteuid() != 0:
        return f"creating network namespaces needs root (uid {os.geteuid()})"
    if shutil.which("ip") is None:
        return "the ip command (iproute2) is not installed"
    probe = f"sdnlp{secrets.token_hex(3)}"
    r = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True, timeout=10)
    if r.returncode != 0:
        return f"ip netns add failed: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True, timeout=10)
    return None


def ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=10)


@pytest.fixture
def two_namespaces():
    reason = _unavailable()
    if reason:
        pytest.skip(reason)
    tag = secrets.token_hex(3)
    a, b = f"sdnlA{tag}", f"sdnlB{tag}"
    try:
        ip("netns", "add", a)
        ip("netns", "add", b)
        # both ends are created inside their namespaces: no clash with the host's interface names
        ip("link", "add", "vethA", "netns", a, "type", "veth", "peer", "name", "vethB", "netns", b)
        for ns, dev, addr in ((a, "vethA", "10.77.0.1/30"), (b, "vethB", "10.77.0.2/30")):
            ip("-n", ns, "addr", "add", addr, "dev", dev)
            ip("-n", ns, "link", "set", dev, "up")
            ip("-n", ns, "link", "set", "lo", "up")
        yield a, b
    finally:
        for ns in (a, b):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)


def test_loop_runs_across_two_namespaces_through_a_router(two_namespaces, tmp_path):
    ns_a, ns_b = two_namespaces
    router_port = 17447
    router_ep = f"tcp/10.77.0.1:{router_port}"
    out = tmp_path / "netns.mcap"
    new_keys(tmp_path / "keys")  # both namespaces' services read the same directory here
    env = {**os.environ, "SDNLOOP_KEYS": str(tmp_path / "keys"), "RUST_LOG": "error"}
    common = ["--scenario", str(SCENARIO), "--steps", "150", "--time-scale", "0.01", "--seed", "3",
              "--connect", router_ep]
    procs: dict[str, subprocess.Popen] = {}

    def launch(name: str, ns: str, argv: list[str]) -> None:
        procs[name] = subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m", "sdnloop",
                                        *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                       cwd=ROOT, env=env)

    try:
        launch("router", ns_a, ["router", "--listen", router_ep])
        wait_line(procs["router"], "listening on", 30, "the router")  # the clients need it up
        launch("record", ns_a, ["record", *common, "--out", str(out),
                                "--sources", "plant,controller,pathsim,actuator"])
        launch("controller", ns_a, ["controller", *common])
        launch("pathsim", ns_b, ["pathsim", *common])
        launch("actuator", ns_b, ["actuator", *common])
        # the plant fixes t0 once the four others' ready tokens have come through the router
        launch("plant", ns_a, ["plant", *common, "--wait-ready", "60"])
        for name in ("plant", "controller", "pathsim", "actuator", "record"):
            try:
                _, err = procs[name].communicate(timeout=90)
            except subprocess.TimeoutExpired:
                pytest.fail(f"{name} did not finish")
            assert procs[name].returncode == 0, (name, err.decode()[-800:])
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
    run = read_run(out)
    assert run.complete
    assert not any(v["missing"] for v in run.seq_gaps().values())
    applies = run.records("/actuator/apply")
    assert [a.k for a in applies] == list(range(150))
    on_time = {(a.k) for a in run.records("/actuator/arrival") if a.on_time}
    # a decision taken after the plant's next sample (the actuator held up by a busy host) is a dropout
    # whatever arrived (actuator/deadline.py): load, not the network, decides those k
    late = {a.k for a in applies if a.t_applied > a.t_deadline + run.scenario().h}
    assert {a.k for a in applies if a.applied} == on_time - late
    assert 0 < sum(not a.applied for a in applies) < 60  # p = e^-2 ~ 0.135 of 150
    assert abs(run.records("/plant/state")[-1].x[0]) < 1e-2
