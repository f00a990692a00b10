"""The live-loop services as real processes: start, answer SIGINT cleanly, refuse bad input.

zenoh-python's examples_check style: each service runs in its own process and Zenoh session on
127.0.0.1, gets SIGINT, and must exit 0 with its JSON summary. The actuator is also fed junk over a
real Zenoh session and must record every rejection and keep deciding.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from sdnloop.log.reader import read_run
from sdnloop.scenario import RunSettings
from sdnloop.session import SessionOptions, open_session
from sdnloop.wire import (
    CommandCopy,
    apply_key,
    encode,
    flow_rx_key,
    flow_tx_key,
    pack_apply,
    pack_start,
    pack_state,
    peek_command,
    run_key,
    sign,
    start_key,
    state_key,
)

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "examples" / "paper-stable.toml"
KEY = "ab" * 32
ENV = {**os.environ, "SDNLOOP_HMAC_KEY": KEY, "RUST_LOG": "error"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(service: str, *args: str, port: int | None = None) -> tuple[subprocess.Popen, int]:
    port = port or free_port()
    cmd = [sys.executable, "-m", "sdnloop.cli", service, "--json", *args, "--listen", f"tcp/127.0.0.1:{port}"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=ENV, cwd=ROOT)
    return proc, port


def wait_listening(proc: subprocess.Popen, port: int, timeout_s: float = 30.0) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        assert proc.poll() is None, proc.stderr.read().decode()
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    proc.kill()
    pytest.fail(f"no listener on {port} after {timeout_s} s")


def finish(proc: subprocess.Popen, timeout_s: float = 20.0) -> tuple[int, dict, str]:
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"did not exit within {timeout_s} s: {err.decode()[-500:]}")
    lines = out.decode().strip().splitlines()
    return proc.returncode, (json.loads(lines[-1]) if lines else {}), err.decode()


RUN = ["--scenario", str(SCENARIO), "--steps", "100000", "--time-scale", "0.01"]


@pytest.mark.parametrize("service,extra", [
    ("plant", []),                      # chooses t0 itself and runs: SIGINT mid-run
    ("controller", ["--t0", "FUTURE"]),  # waits for samples
    ("pathsim", []),                    # waits for t0 on the start key: SIGINT before the run
    ("actuator", ["--t0", "NOW"]),      # deciding (every k a dropout)
    ("record", ["--t0", "NOW", "--out", "OUT"]),
    ("router", []),
])
def test_service_starts_and_answers_sigint_cleanly(service, extra, tmp_path):
    now = time.time()
    extra = [{"FUTURE": repr(now + 600), "NOW": repr(now + 2.0), "OUT": str(tmp_path / "r.mcap")}.get(a, a)
             for a in extra]
    args = extra if service == "router" else [*RUN, *extra]
    proc, port = start(service, *args)
    wait_listening(proc, port)
    time.sleep(2.5 if service in ("plant", "actuator", "record") else 0.5)
    proc.send_signal(signal.SIGINT)
    code, summary, err = finish(proc)
    assert code == 0, err
    assert summary["service"] == service
    if service != "router":
        assert summary["signal"] == signal.SIGINT
        assert service == "record" or summary["stopped_early"] is True
    if service == "plant":
        assert 0 < summary["samples"] < 100000
    if service == "actuator":
        assert summary["decided"] > 0 and summary["counts"]["first"] == 0
    if service == "record":
        run = read_run(tmp_path / "r.mcap")  # finalised on SIGINT: a complete file with its meta
        assert run.complete and run.meta is not None and run.meta.loop == "loop1"


def test_sigusr1_prints_every_threads_stack_and_the_service_goes_on():
    proc, port = start("plant", *RUN)
    wait_listening(proc, port)
    time.sleep(2.5)  # running: sampling every 10 ms
    proc.send_signal(signal.SIGUSR1)
    time.sleep(0.5)
    assert proc.poll() is None, "SIGUSR1 must not end the service"
    proc.send_signal(signal.SIGINT)
    code, summary, err = finish(proc)
    assert code == 0 and summary["signal"] == signal.SIGINT and summary["samples"] > 0, err
    assert "Current thread" in err and "plant_service.py" in err, err[-2000:]  # the main loop's frame
    assert 'Thread 0x' in err and "runtime.py" in err  # the log worker's, waiting for records


def test_bad_scenario_and_missing_key_fail_fast_with_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('A = [[1, 2]]\nB = [[1]]\nh = 1\nd = 2\n[[flows]]\ndelay = "exp:rate=0.5"\n')
    env = {k: v for k, v in ENV.items() if k != "SDNLOOP_HMAC_KEY"}
    safe2 = tmp_path / "safe2.toml"  # a safe input of the wrong length for the scalar plant
    safe2.write_text(SCENARIO.read_text().replace("[run]", "[run]\nsafe_input = [1.0, 2.0]"))
    cases = [
        (["plant", "--scenario", str(bad)], ENV, "A: expected a square matrix"),
        (["actuator", "--scenario", str(SCENARIO)], env, "no HMAC key"),
        (["controller", "--scenario", str(SCENARIO), "--no-auth", "--key", "x"], ENV, "--no-auth"),
        (["pathsim", "--scenario", str(SCENARIO), "--flows", "3"], ENV, "--flows"),
        (["plant", "--scenario", str(SCENARIO), "--connect", "nonsense"], ENV, "endpoint"),
        (["plant", "--scenario", str(SCENARIO)], env, "no HMAC key"),  # the plant signs its samples
        (["actuator", "--scenario", str(SCENARIO), "--watchdog", "-1"], ENV, "--watchdog"),
        (["actuator", "--scenario", str(SCENARIO), "--safe-input", "1,2"], ENV, "--safe-input"),
        (["actuator", "--scenario", str(SCENARIO), "--watchdog", "0", "--safe-input", "1"], ENV,
         "needs a watchdog"),
        (["actuator", "--scenario", str(safe2)], ENV, "run.safe_input"),
    ]
    for argv, e, needle in cases:
        r = subprocess.run([sys.executable, "-m", "sdnloop.cli", *argv], capture_output=True, env=e,
                           cwd=ROOT, timeout=60)
        assert r.returncode == 2, (argv, r.stderr)
        err = r.stderr.decode().strip()
        assert len(err.splitlines()) == 1 and needle in err, (argv, err)


def _with_security(tmp_path: Path, security: str) -> Path:
    path = tmp_path / "secured.toml"
    path.write_text(SCENARIO.read_text() + "\n[security]\n" + security + "\n")
    return path


def _key_args(*argv: str):
    import argparse

    ap = argparse.ArgumentParser()
    ap.add_argument("--key")
    ap.add_argument("--no-auth", action="store_true")
    return ap.parse_args(list(argv))


def test_the_key_comes_from_the_flags_then_the_scenario_then_the_environment(tmp_path, monkeypatch):
    from sdnloop.errors import InputError
    from sdnloop.scenario import load_scenario
    from sdnloop.services import resolve_key

    (tmp_path / "loop.key").write_text("from-the-scenario-file\n")
    (tmp_path / "flag.key").write_text("from-the-flag")
    with_file = load_scenario(_with_security(tmp_path, 'key = "loop.key"'))  # relative to the scenario
    monkeypatch.setenv("SDNLOOP_HMAC_KEY", "from-the-env")
    assert resolve_key(_key_args(), with_file) == b"from-the-scenario-file"
    assert resolve_key(_key_args("--key", str(tmp_path / "flag.key")), with_file) == b"from-the-flag"
    assert resolve_key(_key_args("--no-auth"), with_file) is None
    monkeypatch.setenv("LOOP_KEY", "from-a-named-variable")
    named = load_scenario(_with_security(tmp_path, 'key = "env:LOOP_KEY"'))
    assert resolve_key(_key_args(), named) == b"from-a-named-variable"
    off = load_scenario(_with_security(tmp_path, "auth = false"))
    assert resolve_key(_key_args(), off) is None  # explicitly off, although the env var is set
    assert resolve_key(_key_args("--key", str(tmp_path / "flag.key")), off) == b"from-the-flag"
    plain = load_scenario(SCENARIO)
    assert resolve_key(_key_args(), plain) == b"from-the-env"
    monkeypatch.delenv("SDNLOOP_HMAC_KEY")
    with pytest.raises(InputError, match="no HMAC key"):
        resolve_key(_key_args(), plain)


def test_a_scenario_key_file_or_auth_off_is_used_by_the_services_and_a_missing_one_is_one_line(tmp_path):
    env = {k: v for k, v in ENV.items() if k != "SDNLOOP_HMAC_KEY"}
    missing = _with_security(tmp_path, 'key = "nowhere.key"')
    r = subprocess.run([sys.executable, "-m", "sdnloop.cli", "actuator", "--scenario", str(missing)],
                       capture_output=True, env=env, cwd=ROOT, timeout=60)
    err = r.stderr.decode().strip()
    assert r.returncode == 2 and len(err.splitlines()) == 1 and "nowhere.key" in err, err
    # with the key file (or auth = false) and no environment variable, the actuator starts
    for security in ('key = "loop.key"', "auth = false"):
        (tmp_path / "loop.key").write_text(KEY)
        scenario = _with_security(tmp_path, security)
        port = free_port()
        cmd = [sys.executable, "-m", "sdnloop.cli", "actuator", "--json", "--scenario", str(scenario),
               "--t0", repr(time.time() + 600), "--listen", f"tcp/127.0.0.1:{port}"]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=ROOT)
        wait_listening(proc, port)
        proc.send_signal(signal.SIGINT)
        code, summary, err = finish(proc)
        assert code == 0, err
        assert summary["service"] == "actuator" and summary["stopped_early"], summary


def test_actuator_records_junk_and_replays_and_keeps_deciding(tmp_path):
    """Malformed, foreign, unsigned, wrongly signed, duplicate and replayed copies over real Zenoh."""
    t0 = time.time() + 4.0
    ts = 0.02  # 20 ms per model second (h = 1)
    out = tmp_path / "act.mcap"
    common = ["--scenario", str(SCENARIO), "--steps", "60", "--time-scale", repr(ts), "--t0", repr(t0)]
    rec, rport = start("record", *common, "--out", str(out), "--sources", "actuator")
    wait_listening(rec, rport)
    act, aport = start("actuator", *common, "--connect", f"tcp/127.0.0.1:{rport}")
    wait_listening(act, aport)
    session = open_session(SessionOptions(connect=[f"tcp/127.0.0.1:{aport}"]))
    try:
        pub = session.declare_publisher(flow_rx_key("loop1", 1),
                                        congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(max(0.0, t0 - time.time()) + 0.5)  # model time ~ 25: k = 0..22 decided

        this_run = run_key(KEY.encode(), "loop1", t0)  # the key this run's packets are signed with

        def signed(k, flow=1, loop="loop1", u=0.1, key=this_run):
            c = CommandCopy(loop=loop, k=k, flow=flow, seq=k, t_send=float(k), u=[u])
            return encode(sign(c, key))

        model_now = (time.time() - t0) / ts
        k_next = int(model_now) + 1  # sent "now": its deadline k+2 is ahead
        junk = [b"not json", b'{"loop": "loop1"}', b"\xff" * 10,
                encode(CommandCopy(loop="loop1", k=k_next, flow=1, seq=0, t_send=float(k_next), u=[0.1])),
                signed(k_next, loop="other"), signed(k_next, u=0.2)[:-5] + b'"}',
                signed(1),  # k = 1 was decided long ago: a late copy (inside the window)
                signed(k_next, key=KEY.encode())]  # signed, but not with this run's key: another run's
        for payload in junk:
            pub.put(payload)
        pub.put(signed(k_next))  # the one good copy
        pub.put(signed(k_next))  # its duplicate
        code, summary, err = finish(act, timeout_s=30)
        assert code == 0, err
        counts = summary["counts"]
        assert counts["malformed"] >= 3 and counts["unsigned"] == 1 and counts["wrong_loop"] == 1
        assert counts["duplicate"] == 1 and counts["first"] == 1 and counts["late"] == 1
        assert counts["bad_mac"] == 1
        assert summary["decided"] == 60
        code, _, err = finish(rec, timeout_s=30)
        assert code == 0, err
    finally:
        session.close()
        for p in (act, rec):
            if p.poll() is None:
                p.kill()
    run = read_run(out)
    rejects = run.records("/actuator/reject")
    reasons = sorted(r.reason for r in rejects)
    assert reasons.count("malformed") >= 3 and "unsigned" in reasons and "duplicate" in reasons
    assert all(r.detail for r in rejects)
    applies = {a.k: a for a in run.records("/actuator/apply")}
    assert sorted(applies) == list(range(60))
    assert applies[k_next].applied and applies[k_next].u == [0.1] and applies[k_next].flow == 1
    assert sum(a.applied for a in applies.values()) == 1  # nothing else drove the plant


def test_a_sample_with_a_k_beyond_the_run_does_not_stop_the_controller(tmp_path):
    """A sample stamped past the last command (here from a compromised sensor, signed) is not
    answered, and it does not end the controller: every genuine sample after it is still answered."""
    steps, ts = 20, 0.02
    t0 = time.time() + 4.0
    common = ["--scenario", str(SCENARIO), "--steps", str(steps), "--time-scale", repr(ts), "--t0", repr(t0)]
    rec, rport = start("record", *common, "--out", str(tmp_path / "c.mcap"), "--sources", "controller")
    wait_listening(rec, rport)
    ctl, cport = start("controller", *common, "--connect", f"tcp/127.0.0.1:{rport}")
    wait_listening(ctl, cport)
    session = open_session(SessionOptions(connect=[f"tcp/127.0.0.1:{cport}"]))
    answered: list[int] = []
    try:
        sub = session.declare_subscriber(flow_tx_key("loop1", 1),
                                         lambda s: answered.append(peek_command(s.payload.to_bytes())[0]))
        pub = session.declare_publisher(state_key("loop1"), congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(max(0.0, t0 - time.time()) + 0.2)
        key = run_key(KEY.encode(), "loop1", t0)  # the test is the plant: it holds the run's key
        for k in (2**53, steps, 10**6):  # beyond the run: what a forger (or the plant's last) sends
            pub.put(pack_state("loop1", k, k, float(k), [1.0], key))
        for k in range(steps):
            pub.put(pack_state("loop1", k, k, float(k), [1.0], key))
            time.sleep(0.005)
        code, summary, err = finish(ctl, timeout_s=30)
        assert code == 0, err
        assert summary["commands"] == steps and not summary["stopped_early"]
        assert sorted(answered) == list(range(steps))
        sub.undeclare()
    finally:
        session.close()
        for p in (ctl, rec):
            if p.poll() is None:
                p.kill()
        finish(rec, timeout_s=30)


def test_forged_samples_applies_and_start_answers_change_nothing(tmp_path):
    """An outsider on the bus without the run's key: its samples are not answered, its applies do not
    move the plant, its start answers (unsigned, or signed with another key, and in the past) do not
    set anyone's t0. Every forgery is counted; the plant follows only what it was really given."""
    steps, ts = 30, 0.02
    common = ["--scenario", str(SCENARIO), "--steps", str(steps), "--time-scale", repr(ts)]
    rec, rport = start("record", *common, "--out", str(tmp_path / "f.mcap"), "--sources", "plant,controller")
    wait_listening(rec, rport)
    outsider = open_session(SessionOptions(connect=[f"tcp/127.0.0.1:{rport}"]))
    procs = [rec]
    try:
        def fake_start(query: zenoh.Query) -> None:  # answers first, with a t0 long gone
            query.reply(query.key_expr, pack_start("loop1", time.time() - 100.0))
            query.reply(query.key_expr, pack_start("loop1", time.time() - 50.0, b"another key"))

        fakes = outsider.declare_queryable(start_key("loop1"), fake_start)
        plant, pport = start("plant", *common, "--start-delay", "4", "--connect", f"tcp/127.0.0.1:{rport}")
        procs.append(plant)
        wait_listening(plant, pport)
        ctl, cport = start("controller", *common, "--connect", f"tcp/127.0.0.1:{rport}",
                           "--connect", f"tcp/127.0.0.1:{pport}")  # t0 from the start key
        procs.append(ctl)
        wait_listening(ctl, cport)
        block = zenoh.CongestionControl.BLOCK
        states = outsider.declare_publisher(state_key("loop1"), congestion_control=block)
        applies = outsider.declare_publisher(apply_key("loop1"), congestion_control=block)
        time.sleep(2.0)
        forged = 0
        for k in range(steps):
            for key in (None, KEY.encode()):  # unsigned, and signed with the key but not this run's
                states.put(pack_state("loop1", k, k, float(k), [50.0], key))
                applies.put(pack_apply("loop1", k, k, float(k + 2), float(k + 2), True, 1, [7.0], key))
                forged += 1
        code, plant_summary, err = finish(plant, timeout_s=40)
        assert code == 0, err
        code, ctl_summary, err = finish(ctl, timeout_s=40)
        assert code == 0, err
        assert ctl_summary["commands"] == steps and ctl_summary["bad_state"] == forged
        assert plant_summary["bad_apply"] == forged
        fakes.undeclare()
    finally:
        outsider.close()
        for p in procs:
            if p.poll() is None:
                p.kill()
        finish(rec, timeout_s=30)
    run = read_run(tmp_path / "f.mcap")
    # no actuator ran: every input the plant integrated was zero, so x_k = A_h^k x_0 exactly
    a_h = float(np.exp(0.25))
    xs = {r.k: r.x[0] for r in run.records("/plant/state")}
    assert all(xs[k] == pytest.approx(2.0 * a_h**k, rel=1e-9) for k in range(steps))
    # and the controller answered the plant's own samples only
    assert sorted(c.k for c in run.records("/controller/command")) == list(range(steps))


def test_controller_uses_the_design_core_gain_and_refuses_an_unstabilizable_scenario():
    """No processes: the gain the controller service would run, against the design core's."""
    from controller.design import design_scenario
    from controller.service import gain_for
    from sdnloop.errors import InputError
    from sdnloop.runtime import LiveConfig
    from sdnloop.scenario import load_scenario

    sc = load_scenario(SCENARIO)
    law = gain_for(LiveConfig(scenario=sc, loop="loop1", steps=10, time_scale=0.01, seed=1))
    assert law.K.tolist() == design_scenario(sc).K.tolist() and law.gain_source == "design"
    assert law.K[0, 0] == pytest.approx(-0.72312, abs=5e-5)  # corrected DARE (i < d)
    unstable = load_scenario(ROOT / "examples" / "paper-unstable.toml")
    with pytest.raises(InputError, match="not stabilizable"):
        gain_for(LiveConfig(scenario=unstable, loop="loop1", steps=10, time_scale=0.01, seed=1))
    fig3 = gain_for(LiveConfig(scenario=unstable, loop="loop1", steps=10, time_scale=0.01, seed=1,
                               options={"design_p": float(np.exp(-2.0))}))
    assert fig3.K.tolist() == law.K.tolist() and fig3.p_model == pytest.approx(np.exp(-2.0))


def test_a_killed_controller_leaves_dropouts_and_a_restarted_one_rejoins(tmp_path):
    """SIGKILL the decision-maker mid-run: the actuator applies zero at every deadline meanwhile;
    a controller restarted with --join (t0 from the plant's start key) brings the loop back."""
    from sdnloop.demo import Launcher

    out = tmp_path / "rejoin.mcap"
    steps, ts = 700, 0.01
    common = ["--scenario", str(SCENARIO), "--steps", str(steps), "--time-scale", repr(ts), "--seed", "2"]
    extra = {"record": ["--out", str(out), "--sources", "plant,pathsim,actuator"],
             "controller": ["--no-auth"], "actuator": ["--no-auth"], "pathsim": [],
             "plant": ["--no-auth", "--start-delay", "2"]}
    launcher = Launcher(common, extra)
    try:
        launcher.start_all()
        time.sleep(2.0 + 1.5)  # ~ k = 150
        launcher.procs["controller"].kill()
        launcher.procs["controller"].wait()
        time.sleep(0.5)
        ports = [f"tcp/127.0.0.1:{p}" for n, p in launcher.ports.items() if n != "controller"]
        cmd = [sys.executable, "-m", "sdnloop.cli", "controller", "--json", *common, "--no-auth", "--join",
               *[a for ep in ports for a in ("--connect", ep)]]
        launcher.procs["controller"] = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                                        env=launcher.env, cwd=ROOT)
        for name in ("plant", "pathsim", "actuator", "controller"):
            assert launcher.procs[name].wait(timeout=60) == 0, name
    finally:
        launcher.shutdown()
    run = read_run(out)
    applies = sorted(run.records("/actuator/apply"), key=lambda a: a.k)
    assert [a.k for a in applies] == list(range(steps))
    commands = run.topic("/controller/command")
    sources = sorted(set(commands.sources))
    assert sources[0] == "controller" and sources[1].startswith("controller-")  # two instances
    ks = {src: sorted(c.k for c, s in zip(commands.records, commands.sources, strict=True) if s == src)
          for src in sources}
    # the outage: from the last copy of the first instance to reach the actuator (its own last
    # records may be lost: SIGKILL loses at most the last run.log_batch of them)
    restart_k = ks[sources[1]][0]
    gap = range(max(a.k for a in run.records("/actuator/arrival") if a.k < restart_k) + 1, restart_k)
    assert gap.start - 1 - RunSettings().log_batch / ts - 2 <= ks["controller"][-1] < gap.start
    assert len(gap) >= 10  # the controller was away for a while
    # every k without a command was a dropout with zero input: the deadline rule held throughout
    assert all(not applies[k].applied and applies[k].u == [0.0] for k in gap)
    after = [a for a in applies if a.k >= ks[sources[1]][0] + 2]
    assert after and sum(a.applied for a in after) > 0.6 * len(after)  # the loop is back
    assert not any(v["missing"] or v["duplicates"] for v in run.seq_gaps().values())
    # every other service saw the first controller's session go (its liveliness token), before the
    # run ended, and the second one come; the actuator saw it first, then the new one
    events = run.topic("/run/event")
    seen = [(src, e.kind, json.loads(e.detail.split(": ", 1)[1])["peer"])
            for e, src in zip(events.records, events.sources, strict=True) if e.kind.startswith("peer_")]
    for watcher in ("plant", "pathsim", "actuator"):
        mine = [(kind, peer) for src, kind, peer in seen if src == watcher]
        assert ("peer_up", "controller") in mine and ("peer_lost", "controller") in mine, (watcher, mine)
        assert ("peer_up", sources[1]) in mine, (watcher, mine)
        assert mine.index(("peer_lost", "controller")) < mine.index(("peer_up", sources[1]))


def test_the_controllers_packing_path_gives_the_same_signed_packet_as_the_model():
    from sdnloop.wire import WireError, decode_command, pack_command, verify

    key = b"some key"
    for u in ([0.5], [-1e-300, 3.25e17], [0.1, 0.2, 0.30000000000000004]):
        raw = pack_command("loop-7", 12, 3, 99, 12.000123456789, u, key)
        got = decode_command(raw)
        ref = sign(CommandCopy(loop="loop-7", k=12, flow=3, seq=99, t_send=12.000123456789, u=u), key)
        assert got == ref and verify(got, key) and raw == encode(ref)
        assert decode_command(pack_command("loop-7", 12, 3, 99, 1.0, u, None)).mac is None
    with pytest.raises(WireError):
        pack_command("loop1", 0, 1, 0, 0.0, [float("inf")], key)
