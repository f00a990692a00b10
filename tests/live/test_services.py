"""The live-loop services as real processes: start, answer SIGINT cleanly, refuse bad input.

zenoh-python's examples_check style: each service runs in its own process and Zenoh session on
127.0.0.1, gets SIGINT, and must exit 0 with its JSON summary. The actuator is also fed junk over a
real Zenoh session and must record every rejection and keep deciding.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
from collections import Counter
from pathlib import Path

import nacl.signing
import numpy as np
import pytest
import zenoh
from helpers import (
    PAPER_TOML,
    ROOT,
    SERVICE_ENV,
    PlayedRoles,
    agreed_macs,
    free_port,
    run_sdnloop,
    shared_keys,
    spawn,
    wait_for,
    wait_line,
    wait_matching,
    wait_sample,
)

from sdnloop.log.reader import read_run
from sdnloop.scenario import RunSettings
from sdnloop.service.ready import declare_ready
from sdnloop.session import SessionOptions, open_session
from sdnloop.wire import (
    CommandCopy,
    Identity,
    LinkMacs,
    RunKeys,
    apply_key,
    encode,
    flow_rx_key,
    flow_tx_key,
    keys_key,
    load_keys,
    log_context,
    log_key,
    new_keys,
    pack_apply,
    pack_state,
    peek_command,
    retag_copy,
    run_context,
    state_key,
    unpack_apply,
)
from sdnloop.wire.packets import pack_announcement
from sdnloop.wire.run_keys import keys_context

SCENARIO = PAPER_TOML
KEYDIR = shared_keys()  # one key per role, for these tests only
ENV = {**SERVICE_ENV, "SDNLOOP_KEYS": str(KEYDIR), "PYTHONFAULTHANDLER": "1"}  # stacks of one that overstays


def signer_of(role: str, t0: float, loop: str = "loop1"):
    """What ``role`` signs a run's packets with (the test plays that role)."""
    return load_keys(KEYDIR, role).identity.signer(run_context(loop, t0))


def log_signer_of(role: str, t0: float, source: str, loop: str = "loop1"):
    """What ``role`` signs the log batches of ``source`` with."""
    return load_keys(KEYDIR, role).identity.signer(log_context(loop, t0, source))


def stranger(role: str, t0: float, loop: str = "loop1"):
    """An outsider's key posing as ``role``: the role's key id, but not its key."""
    key_id = load_keys(KEYDIR, role).identity.key_id
    return Identity(role, key_id, nacl.signing.SigningKey.generate()).signer(run_context(loop, t0))


def start(service: str, *args: str, port: int | None = None) -> tuple[subprocess.Popen, int]:
    port = port or free_port()
    cmd = [service, "--json", *args, "--listen", f"tcp/127.0.0.1:{port}"]
    proc = spawn(*cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=ENV, cwd=ROOT)
    return proc, port


def finish(proc: subprocess.Popen, timeout_s: float = 20.0) -> tuple[int, dict, str]:
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        try:  # which signals it blocks, ignores, has pending (hex masks), and its state
            status = [line for line in Path(f"/proc/{proc.pid}/status").read_text().splitlines()
                      if line.startswith(("State", "SigPnd", "ShdPnd", "SigBlk", "SigIgn", "SigCgt"))]
        except OSError as exc:
            status = [str(exc)]
        proc.send_signal(signal.SIGABRT)  # its threads' stacks, by faulthandler (ENV turns it on)
        try:
            out, err = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, err = proc.communicate()
        pytest.fail(f"did not exit within {timeout_s} s ({'; '.join(status)}); its stderr then:\n"
                    f"{err.decode()[-4000:]}")
    lines = out.decode().strip().splitlines()
    return proc.returncode, (json.loads(lines[-1]) if lines else {}), err.decode()


RUN = ["--scenario", str(SCENARIO), "--steps", "100000", "--time-scale", "0.01"]


@pytest.mark.parametrize("service,extra", [
    ("plant", ["--wait-ready", "0"]),   # alone: fixes t0 at once and runs: SIGINT mid-run
    ("controller", ["--t0", "FUTURE"]),  # ready once it subscribes to the samples: it waits for them
    ("pathsim", []),                    # ready, asking for t0 on the start key: SIGINT before the run
    ("actuator", ["--t0", "NOW"]),      # deciding (every k a dropout)
    ("record", ["--t0", "NOW", "--out", "OUT"]),  # ready once it subscribes to the log streams
    ("router", []),
])
def test_service_starts_and_answers_sigint_cleanly(service, extra, tmp_path, watch):
    now = time.time()
    # t0 10 s ahead: a service must start before its run does, and starting can take several seconds on
    # a busy host (the suite's other workers, other work)
    extra = [{"FUTURE": repr(now + 600), "NOW": repr(now + 10.0), "OUT": str(tmp_path / "r.mcap")}.get(a, a)
             for a in extra]
    if service == "router":  # no loop, no ready token: it says on stderr once its session is open
        proc, _ = start(service, *extra)
        wait_line(proc, "listening on", name="the router")
    else:
        proc, _ = start(service, *RUN, *extra, *watch.args)
        watch.wait(proc, "loop1", service)
    if service in ("plant", "actuator"):  # running: their samples and applies go out at every period
        key = state_key("loop1") if service == "plant" else apply_key("loop1")
        assert wait_sample(watch.session, key) is not None, f"{service}: nothing sent within 30 s"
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


def test_sigusr1_prints_every_threads_stack_and_the_service_goes_on(watch):
    proc, _ = start("plant", *RUN, "--wait-ready", "0", *watch.args)
    watch.wait(proc, "loop1", "plant")
    assert wait_sample(watch.session, state_key("loop1")) is not None  # running: sampling every 10 ms
    proc.send_signal(signal.SIGUSR1)
    # the stacks come on its stderr; a SIGUSR1 that ended it would end the pipe instead
    dump = wait_line(proc, "most recent call first", name="the plant")
    assert proc.poll() is None, "SIGUSR1 must not end the service"
    proc.send_signal(signal.SIGINT)
    code, summary, err = finish(proc)
    err = dump + err
    assert code == 0 and summary["signal"] == signal.SIGINT and summary["samples"] > 0, err
    assert "Current thread" in err and "plant_service.py" in err, err[-2000:]  # the main loop's frame
    assert 'Thread 0x' in err and "log_stream.py" in err  # the log worker's, waiting for records


def test_a_plant_whose_loop_is_not_ready_names_who_was_not_and_exits():
    """Without --t0 the plant waits (--wait-ready) for the ready tokens of --wait-for; none comes
    here: it exits with one line naming each, a shaper per flow, and has run nothing."""
    t = time.monotonic()
    r = run_sdnloop("plant", *RUN, "--wait-ready", "1",
                    "--wait-for", "controller,pathsim", "--listen", f"tcp/127.0.0.1:{free_port()}",
                    capture_output=True, text=True, env=ENV, cwd=ROOT, timeout=60)
    err = r.stderr.strip()
    assert r.returncode == 1 and len(err.splitlines()) == 1, err
    assert "not ready within 1 s: controller, pathsim-1, pathsim-2" in err, err
    assert r.stdout == "" and time.monotonic() - t < 30
    bad = run_sdnloop("plant", *RUN, "--wait-for", "plant",
                      capture_output=True, text=True, env=ENV, cwd=ROOT, timeout=60)
    assert bad.returncode == 2 and "--wait-for" in bad.stderr, bad.stderr


def test_bad_scenario_and_missing_key_fail_fast_with_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('A = [[1, 2]]\nB = [[1]]\nh = 1\nd = 2\n[[flows]]\ndelay = "exp:rate=0.5"\n')
    env = {k: v for k, v in ENV.items() if k != "SDNLOOP_KEYS"}
    safe2 = tmp_path / "safe2.toml"  # a safe input of the wrong length for the scalar plant
    safe2.write_text(SCENARIO.read_text().replace("[run]", "[run]\nsafe_input = [1.0, 2.0]"))
    cases = [
        (["plant", "--scenario", str(bad)], ENV, "A: expected a square matrix"),
        (["actuator", "--scenario", str(SCENARIO)], env, "no key directory"),
        (["controller", "--scenario", str(SCENARIO), "--no-auth", "--keys", "x"], ENV, "--no-auth"),
        (["controller", "--scenario", str(SCENARIO), "--keys", str(tmp_path)], env, "no keyring"),
        (["record", "--scenario", str(SCENARIO)], env, "no key directory"),  # it checks every batch
        (["pathsim", "--scenario", str(SCENARIO), "--flows", "3"], ENV, "--flows"),
        (["plant", "--scenario", str(SCENARIO), "--connect", "nonsense"], ENV, "endpoint"),
        (["plant", "--scenario", str(SCENARIO)], env, "no key directory"),  # the plant signs its samples
        (["actuator", "--scenario", str(SCENARIO), "--watchdog", "-1"], ENV, "--watchdog"),
        (["actuator", "--scenario", str(SCENARIO), "--safe-input", "1,2"], ENV, "--safe-input"),
        (["actuator", "--scenario", str(SCENARIO), "--watchdog", "0", "--safe-input", "1"], ENV,
         "needs a watchdog"),
        (["actuator", "--scenario", str(safe2)], ENV, "run.safe_input"),
    ]
    for argv, e, needle in cases:
        r = run_sdnloop(*argv, capture_output=True, env=e,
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
    ap.add_argument("--keys")
    ap.add_argument("--no-auth", action="store_true")
    return ap.parse_args(list(argv))


def test_the_keys_come_from_the_flags_then_the_scenario_then_the_environment(tmp_path, monkeypatch):
    from sdnloop.app.service_commands import resolve_keys
    from sdnloop.errors import InputError
    from sdnloop.scenario import load_scenario

    dirs = {name: tmp_path / name for name in ("scenario", "flag", "env")}
    ids = {name: new_keys(d)["actuator"] and load_keys(d, "actuator").identity.key.verify_key
           for name, d in dirs.items()}

    def which(keys):
        return next(n for n, v in ids.items() if v == keys.identity.key.verify_key)

    with_dir = load_scenario(_with_security(tmp_path, 'keys = "scenario"'))  # relative to the scenario
    monkeypatch.setenv("SDNLOOP_KEYS", str(dirs["env"]))
    assert which(resolve_keys(_key_args(), with_dir, "actuator")) == "scenario"
    assert which(resolve_keys(_key_args("--keys", str(dirs["flag"])), with_dir, "actuator")) == "flag"
    assert resolve_keys(_key_args("--no-auth"), with_dir, "actuator") is None
    off = load_scenario(_with_security(tmp_path, "auth = false"))
    assert resolve_keys(_key_args(), off, "actuator") is None  # explicitly off, although the env var is set
    assert which(resolve_keys(_key_args("--keys", str(dirs["flag"])), off, "actuator")) == "flag"
    plain = load_scenario(SCENARIO)
    assert which(resolve_keys(_key_args(), plain, "actuator")) == "env"
    recorder = resolve_keys(_key_args(), plain, "record")
    assert recorder.identity is None and recorder.keyring.ids_of("actuator")  # it signs nothing
    monkeypatch.delenv("SDNLOOP_KEYS")
    with pytest.raises(InputError, match="no key directory"):
        resolve_keys(_key_args(), plain, "actuator")


def test_a_scenario_key_dir_or_auth_off_is_used_by_the_services_and_a_missing_one_is_one_line(
        tmp_path, watch):
    env = {k: v for k, v in ENV.items() if k != "SDNLOOP_KEYS"}
    missing = _with_security(tmp_path, 'keys = "nowhere"')
    r = run_sdnloop("actuator", "--scenario", str(missing),
                    capture_output=True, env=env, cwd=ROOT, timeout=60)
    err = r.stderr.decode().strip()
    assert r.returncode == 2 and len(err.splitlines()) == 1 and "nowhere" in err, err
    # with the key directory (or auth = false) and no environment variable, the actuator starts
    shutil.copytree(KEYDIR, tmp_path / "keys")
    for security in ('keys = "keys"', "auth = false"):
        scenario = _with_security(tmp_path, security)
        cmd = ["actuator", "--json", "--scenario", str(scenario),
               "--t0", repr(time.time() + 600), "--listen", f"tcp/127.0.0.1:{free_port()}", *watch.args]
        proc = spawn(*cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=ROOT)
        watch.wait(proc, "loop1", "actuator")
        proc.send_signal(signal.SIGINT)
        code, summary, err = finish(proc)
        assert code == 0, err
        assert summary["service"] == "actuator" and summary["stopped_early"], summary


def test_actuator_records_junk_and_replays_and_keeps_deciding(tmp_path, watch):
    """Malformed, foreign, untagged, wrongly tagged, unreleased, duplicate and replayed copies over
    real Zenoh. The test plays the plant, the controller and the shapers in the key agreement (it
    holds their identities), so its genuine copies carry the tags the actuator expects."""
    t0 = time.time() + 10.0  # both processes must be up before t0, on a busy host too
    ts = 0.02  # 20 ms per model second (h = 1)
    out = tmp_path / "act.mcap"
    common = ["--scenario", str(SCENARIO), "--steps", "60", "--time-scale", repr(ts), "--t0", repr(t0)]
    rec, rport = start("record", *common, "--out", str(out), "--sources", "actuator", *watch.args)
    watch.wait(rec, "loop1", "record")
    act, aport = start("actuator", *common, "--connect", f"tcp/127.0.0.1:{rport}", *watch.args)
    session = open_session(SessionOptions(connect=[f"tcp/127.0.0.1:{aport}"]))
    played = PlayedRoles(session, "loop1", t0, 2, KEYDIR, {"plant": ["plant"], "controller": ["controller"],
                                                          "pathsim": ["pathsim-1", "pathsim-2"]})
    try:
        watch.wait(act, "loop1", "actuator")
        played.wait_links({"controller": ["command"], "pathsim": ["rx/1"]})
        pub = session.declare_publisher(flow_rx_key("loop1", 1),
                                        congestion_control=zenoh.CongestionControl.BLOCK)
        assert wait_matching(pub), "the actuator's subscription to the copies did not come"
        # k = 0..22 decided (model time ~ 25): k = 1 is long decided, the next k still ahead
        decided = wait_sample(session, apply_key("loop1"), lambda p: unpack_apply(p)[0].k >= 22)
        assert decided is not None, "the actuator did not decide k = 22 within 30 s"
        controller, shaper = played.macs("controller"), played.macs("pathsim")
        other_run = agreed_macs("loop1", 2, t0=t0)  # the same identities, another run's link keys

        def released(k, flow=1, loop="loop1", u=0.1, by=controller, via=shaper):
            c = CommandCopy(loop=loop, k=k, flow=flow, seq=k, t_send=float(k), u=[u])
            return retag_copy(encode(c, by), flow, via)

        model_now = (time.time() - t0) / ts
        k_next = int(model_now) + 1  # sent "now": its deadline k+2 is ahead
        junk = [b"not json", b'{"loop": "loop1"}', b"\xff" * 10,
                encode(CommandCopy(loop="loop1", k=k_next, flow=1, seq=0, t_send=float(k_next), u=[0.1])),
                released(k_next, loop="other"), released(k_next, u=0.2)[:-5] + b'"}',
                released(1),  # k = 1 was decided long ago: a late copy (inside the window)
                released(k_next, by=other_run["controller"]),  # another run's copy
                released(k_next, via=other_run["pathsim"]),  # released by another run's shaper
                encode(CommandCopy(loop="loop1", k=k_next, flow=1, seq=k_next, t_send=float(k_next),
                                   u=[0.1]), controller)]  # the controller's, off tx: never released
        for payload in junk:
            pub.put(payload)
        pub.put(released(k_next))  # the one good copy
        pub.put(released(k_next))  # its duplicate
        code, summary, err = finish(act, timeout_s=30)
        assert code == 0, err
        counts = summary["counts"]
        assert counts["malformed"] >= 3 and counts["unsigned"] == 1 and counts["wrong_loop"] == 1
        assert counts["duplicate"] == 1 and counts["first"] == 1 and counts["late"] == 1
        assert counts["bad_mac"] == 1 and counts["not_released"] == 2
        assert summary["decided"] == 60
        code, _, err = finish(rec, timeout_s=30)
        assert code == 0, err
    finally:
        played.close()
        session.close()
        for p in (act, rec):
            if p.poll() is None:
                p.kill()
    run = read_run(out)
    rejects = run.records("/actuator/reject")
    told: Counter = Counter()
    for r in rejects:
        told[r.reason] += r.count
    assert told["malformed"] >= 3 and told["unsigned"] and told["duplicate"]
    assert all(r.detail for r in rejects)
    applies = {a.k: a for a in run.records("/actuator/apply")}
    assert sorted(applies) == list(range(60))
    assert applies[k_next].applied and applies[k_next].u == [0.1] and applies[k_next].flow == 1
    assert sum(a.applied for a in applies.values()) == 1  # nothing else drove the plant


def test_a_sample_with_a_k_beyond_the_run_does_not_stop_the_controller(tmp_path, watch):
    """A sample stamped past the last command (here from a compromised sensor, signed) is not
    answered, and it does not end the controller: every genuine sample after it is still answered."""
    steps, ts = 20, 0.02
    common = ["--scenario", str(SCENARIO), "--steps", str(steps), "--time-scale", repr(ts), *watch.args]
    rec, rport = start("record", *common, "--out", str(tmp_path / "c.mcap"), "--sources", "controller")
    ctl, cport = start("controller", *common, "--connect", f"tcp/127.0.0.1:{rport}")
    watch.wait(rec, "loop1", "record")
    watch.wait(ctl, "loop1", "controller")
    session = open_session(SessionOptions(connect=[f"tcp/127.0.0.1:{cport}"]))
    answered: list[int] = []
    try:
        # the test is the plant: it fixes t0 once the others are ready, announces it with its link
        # key and says it does with its ready token, as the plant's service would
        t0 = time.time() + 1.0
        played = PlayedRoles(session, "loop1", t0, 2, KEYDIR, {"plant": ["plant"]})
        ready = declare_ready(session, "loop1", ["plant"])
        sub = session.declare_subscriber(flow_tx_key("loop1", 1),
                                         lambda s: answered.append(peek_command(s.payload.to_bytes())[0]))
        pub = session.declare_publisher(state_key("loop1"), congestion_control=zenoh.CongestionControl.BLOCK)
        assert wait_matching(pub), "the controller's subscription to the samples did not come"
        # a plant samples in the run, from t0 on: a clock instant to reach, not an event to wait for
        played.wait_links({"plant": ["state"]})
        time.sleep(max(0.0, t0 - time.time()))
        plant = played.macs("plant")  # the test is the plant: it holds the plant's key
        for k in (2**53, steps, 10**6):  # beyond the run: what a forger (or the plant's last) sends
            pub.put(pack_state("loop1", k, k, float(k), [1.0], plant))
        for k in range(steps):
            pub.put(pack_state("loop1", k, k, float(k), [1.0], plant))
            time.sleep(0.005)  # the pace of the plant's samples, not a wait
        code, summary, err = finish(ctl, timeout_s=30)
        assert code == 0, err
        assert summary["commands"] == steps and not summary["stopped_early"]
        assert sorted(answered) == list(range(steps))
        sub.undeclare()
        for declared in ready:
            declared.undeclare()
        played.close()
    finally:
        session.close()
        for p in (ctl, rec):
            if p.poll() is None:
                p.kill()
        finish(rec, timeout_s=30)


def test_forged_samples_applies_and_start_answers_change_nothing(tmp_path, watch):
    """An outsider on the bus without this run's link keys: its samples are not answered, its
    applies do not move the plant, its announcements of the plant (unsigned, signed with another
    key, or the plant's own from an earlier run) do not set anyone's t0. Every forgery is counted;
    the plant follows only what it was really given."""
    steps, ts = 30, 0.02
    common = ["--scenario", str(SCENARIO), "--steps", str(steps), "--time-scale", repr(ts), *watch.args]
    rec, rport = start("record", *common, "--out", str(tmp_path / "f.mcap"), "--sources", "plant,controller")
    watch.wait(rec, "loop1", "record")
    outsider = open_session(SessionOptions(connect=[f"tcp/127.0.0.1:{rport}"]))
    procs = [rec]
    try:
        plant_id = load_keys(KEYDIR, "plant").identity
        impostor = Identity("plant", plant_id.key_id, nacl.signing.SigningKey.generate())
        # the plant's own announcement of an earlier run (recorded then), one signed by a stranger
        # under the plant's key id, and one unsigned: each with a t0 of its own
        old_t0, fake_t0 = time.time() - 30.0, time.time() + 3.0
        old_run = RunKeys("loop1", old_t0, ["plant"], 2, plant_id, load_keys(KEYDIR, None).keyring)
        forged = [old_run.announcement("plant"),
                  pack_announcement("loop1", fake_t0, bytes(16), 1, "plant", bytes(32),
                                    impostor.signer(keys_context("loop1", fake_t0)))]
        forged.append(forged[1][:4] + b"\0" + forged[1][5:-64])

        def fake_plant(query: zenoh.Query) -> None:  # answers too, under the plant's name
            for payload in forged:
                query.reply(keys_key("loop1", "plant"), payload)

        fakes = outsider.declare_queryable(keys_key("loop1", "plant"), fake_plant)
        for payload in forged:
            outsider.put(keys_key("loop1", "plant"), payload)
        # the plant fixes t0 once the recorder and the controller are ready (no shaper, no actuator)
        plant, pport = start("plant", *common, "--wait-for", "record,controller",
                             "--connect", f"tcp/127.0.0.1:{rport}")
        procs.append(plant)
        ctl, _ = start("controller", *common, "--connect", f"tcp/127.0.0.1:{rport}",
                       "--connect", f"tcp/127.0.0.1:{pport}")  # t0 from the plant's announcement
        procs.append(ctl)
        watch.wait(ctl, "loop1", "controller")
        watch.wait(plant, "loop1", "plant")
        block = zenoh.CongestionControl.BLOCK
        states = outsider.declare_publisher(state_key("loop1"), congestion_control=block)
        applies = outsider.declare_publisher(apply_key("loop1"), congestion_control=block)
        # every forgery must reach its target: the controller's subscriber to the samples and the
        # plant's to the applies, each declared once that service has its t0
        assert wait_matching(states, applies), "the controller's or the plant's subscription did not come"
        forged_states = 0
        # untagged, tagged with another run's link keys, and with keys of its own: without the
        # plant's or the controller's key pair of this run it cannot derive the state link's key
        other_run = agreed_macs("loop1", 2)
        for k in range(steps):
            for macs in (None, other_run["plant"], LinkMacs({"state": os.urandom(32)})):
                states.put(pack_state("loop1", k, k, float(k), [50.0], macs))
                forged_states += 1
            for macs in (None, other_run["actuator"], LinkMacs({"apply": os.urandom(32)})):
                applies.put(pack_apply("loop1", k, k, float(k + 2), float(k + 2), True, 1, [7.0], macs))
        code, plant_summary, err = finish(plant, timeout_s=40)
        assert code == 0, err
        code, ctl_summary, err = finish(ctl, timeout_s=40)
        assert code == 0, err
        assert ctl_summary["commands"] == steps and ctl_summary["bad_state"] == forged_states
        # each forged announcement refused (stale_t0, bad_signature, unsigned; wrong_run once t0 was known)
        assert sum(ctl_summary["key_refusals"].values()) >= len(forged), ctl_summary["key_refusals"]
        assert plant_summary["bad_apply"] == forged_states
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
    # the controller ran the plant's own run: the same run id in both started events
    started = {e.detail.split(":", 1)[0]: json.loads(e.detail.split(": ", 1)[1])
               for e in run.records("/run/event") if e.kind == "started"}
    assert started["controller"]["run_id"] == started["plant"]["run_id"] is not None
    # and the controller answered the plant's own samples only
    assert sorted(c.k for c in run.records("/controller/command")) == list(range(steps))


def _batch(records: list[dict], batch: int, signer, source_loop: str = "loop1") -> bytes:
    from sdnloop.wire import pack_log

    now = time.time_ns()
    frames = [("/run/event", now, json.dumps(r).encode()) for r in records]
    return pack_log(source_loop, batch, frames, signer)


def test_the_recorder_keeps_only_batches_its_source_signed_and_a_forged_stopped_ends_nothing(tmp_path, watch):
    """Forged log batches (unsigned, another role's key, a stranger's key, junk, a made-up source,
    another loop, a replay) are refused with a /recorder/reject record each and add nothing; a
    forged ``stopped`` from the actuator does not end the recording, the genuine one does."""
    t0 = time.time() + 2.0
    out = tmp_path / "rec.mcap"
    common = ["--scenario", str(SCENARIO), "--steps", "10", "--t0", repr(t0)]
    rec, rport = start("record", *common, "--out", str(out), "--sources", "actuator", *watch.args)
    watch.wait(rec, "loop1", "record")
    session = open_session(SessionOptions(connect=[f"tcp/127.0.0.1:{rport}"]))
    try:
        pub = session.declare_publisher("sdnloop/loop1/log/actuator",
                                        congestion_control=zenoh.CongestionControl.BLOCK)
        assert wait_matching(pub), "the recorder's subscription to the log streams did not come"
        actuator = log_signer_of("actuator", t0, "actuator")  # the test plays the actuator

        def event(kind, seq):
            return {"seq": seq, "kind": kind, "detail": "actuator", "t": 0.0}

        started = _batch([event("started", 0)], 0, actuator)
        forged_stop = [event("stopped", 1)]
        attempts = {"unsigned": _batch(forged_stop, 5, None),
                    "wrong_role": _batch(forged_stop, 5, log_signer_of("pathsim", t0, "actuator")),
                    "bad_signature": _batch(forged_stop, 5, stranger("actuator", t0)),
                    "malformed": b"not a batch",
                    "wrong_loop": _batch(forged_stop, 5, signer_of("actuator", t0, "loop2"), "loop2")}
        pub.put(started)
        for payload in attempts.values():
            pub.put(payload)
        pub.put(started)  # a replay of a genuine batch
        session.put("sdnloop/loop1/log/intruder", _batch(forged_stop, 0, signer_of("plant", t0)))
        # a genuine batch of the actuator's, re-put as another source of the same role: the source
        # is signed, so it does not verify there
        session.put("sdnloop/loop1/log/actuator-4242", _batch(forged_stop, 7, actuator))
        with pytest.raises(subprocess.TimeoutExpired):  # an end a forged stopped caused would come in 1 s
            rec.wait(timeout=1.0)
        pub.put(_batch([event("stopped", 1)], 1, actuator))  # the genuine end
        code, summary, err = finish(rec, timeout_s=30)
        assert code == 0, err
    finally:
        session.close()
        if rec.poll() is None:
            rec.kill()
    expected = {**dict.fromkeys(attempts, 1), "unknown_source": 1}
    expected["bad_signature"] += 1  # the batch moved to actuator-4242
    assert summary["rejected_batches"] == expected
    assert summary["duplicate_batches"] == {"actuator": 1}  # the replay: written once, not refused
    run = read_run(out)
    assert [(e.kind, s) for e, s in zip(run.topic("/run/event").records, run.topic("/run/event").sources,
                                        strict=True)] == [("started", "actuator"), ("stopped", "actuator")]
    rejects = run.records("/recorder/reject")
    told: Counter = Counter()
    for r in rejects:
        told[r.reason] += r.count
    assert told == expected
    assert {r.source for r in rejects} == {"actuator", "intruder", "actuator-4242"}


def test_a_recorder_flooded_with_forged_batches_ends_soon_after_sigterm(tmp_path, watch):
    """An outsider puts 1 MiB forged batches on a log key as fast as it can (bounded in count and
    time); SIGTERM still ends the recording (STOP_WITHIN_S after the signal: asserted loosely here,
    the machine's load moves it), the file is whole, and what the inbox could not hold is counted,
    not kept."""
    import threading

    from sdnloop.app.recorder import INBOX_BYTES

    t0 = time.time() + 600.0  # no loop runs: only the flood reaches it
    rec, rport = start("record", "--scenario", str(SCENARIO), "--t0", repr(t0), "--out",
                       str(tmp_path / "flood.mcap"), "--sources", "plant", *watch.args)
    watch.wait(rec, "loop1", "record")
    outsider = open_session(SessionOptions(connect=[f"tcp/127.0.0.1:{rport}"]))
    pub = outsider.declare_publisher(log_key("loop1", "plant"))
    assert wait_matching(pub), "the recorder's subscription did not come"
    junk = b"SL" + bytes(1 << 20)  # a batch's size, no batch: refused once read
    sent = [0]
    stop = threading.Event()

    def flood() -> None:
        end = time.monotonic() + 30
        while not stop.is_set() and sent[0] < 4000 and time.monotonic() < end:
            pub.put(junk)
            sent[0] += 1

    flooder = threading.Thread(target=flood)
    flooder.start()
    try:
        assert wait_for(lambda: sent[0] >= 300, timeout=30), "300 forged batches were not sent"
        rec.send_signal(signal.SIGTERM)
        signalled = time.monotonic()
        code, summary, err = finish(rec, timeout_s=30)
        took = time.monotonic() - signalled
    finally:
        stop.set()
        flooder.join(30)
        outsider.close()
    assert code == 0 and summary["ended_by"] == "signal", err
    assert took < 15, took  # the design's bound is STOP_WITHIN_S; exiting also closes the file
    refused = sum(summary["rejected_batches"].values()) + summary["unread_at_stop"]
    assert refused + sum(summary["inbox_turned_away"].values()) >= 1
    assert INBOX_BYTES < 100 << 20  # what it may hold unread, by design
    assert read_run(tmp_path / "flood.mcap", require_meta=False) is not None  # the file is whole


def test_controller_uses_the_design_core_gain_and_refuses_an_unstabilizable_scenario():
    """No processes: the gain the controller service would run, against the design core's."""
    from controller.design.loop_design import design_loop
    from controller.service import gain_for
    from sdnloop.errors import InputError
    from sdnloop.scenario import load_scenario
    from sdnloop.service.config import LiveConfig, LiveOptions

    sc = load_scenario(SCENARIO)
    law = gain_for(LiveConfig(scenario=sc, loop="loop1", steps=10, time_scale=0.01, seed=1))
    assert law.K.tolist() == design_loop(sc).K.tolist() and law.gain_source == "design"
    assert law.K[0, 0] == pytest.approx(-0.72312, abs=5e-5)  # corrected DARE (i < d)
    unstable = load_scenario(ROOT / "examples" / "paper-unstable.toml")
    with pytest.raises(InputError, match="not stabilizable"):
        gain_for(LiveConfig(scenario=unstable, loop="loop1", steps=10, time_scale=0.01, seed=1))
    fig3 = gain_for(LiveConfig(scenario=unstable, loop="loop1", steps=10, time_scale=0.01, seed=1,
                               options=LiveOptions(design_p=float(np.exp(-2.0)))))
    assert fig3.K.tolist() == law.K.tolist() and fig3.p_model == pytest.approx(np.exp(-2.0))


def test_a_killed_controller_leaves_dropouts_and_a_restarted_one_rejoins(tmp_path):
    """SIGKILL the decision-maker mid-run: the actuator applies zero at every deadline meanwhile;
    a controller restarted with --join (t0 from the plant's start key) brings the loop back."""
    from sdnloop.app.launcher import Launcher

    out = tmp_path / "rejoin.mcap"
    steps, ts = 1500, 0.01  # 11 s after the restart: a process started on a busy machine takes seconds
    common = ["--scenario", str(SCENARIO), "--steps", str(steps), "--time-scale", repr(ts), "--seed", "2"]
    extra = {"record": ["--out", str(out), "--sources", "plant,pathsim,actuator"],
             "controller": [], "actuator": [], "pathsim": [], "plant": []}  # signed: the restarted
    launcher = Launcher(common, extra, loop="loop1", m=2)                # controller signs with its key
    session = None
    try:
        launcher.start_all()
        ports = [f"tcp/127.0.0.1:{p}" for n, p in launcher.ports.items() if n != "controller"]
        session = open_session(SessionOptions(connect=ports))  # hears the actuator's applies

        def applied(k: int) -> int:
            """Once the actuator decided ``k`` (or later): the ``k`` it did."""
            got = wait_sample(session, apply_key("loop1"), lambda p: unpack_apply(p)[0].k >= k, timeout_s=60)
            assert got is not None, f"the actuator did not decide k = {k}"
            return unpack_apply(got)[0].k

        k_killed = applied(150)
        launcher.procs["controller"].kill()
        launcher.procs["controller"].wait()
        applied(k_killed + 20)  # the outage: 20 periods and more with no controller
        cmd = ["controller", "--json", *common, "--join",
               *[a for ep in ports for a in ("--connect", ep)]]
        launcher.procs["controller"] = spawn(*cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                             env=launcher.env, cwd=ROOT)
        for name in ("plant", "pathsim", "actuator", "controller"):
            assert launcher.procs[name].wait(timeout=60) == 0, name
    finally:
        if session is not None:
            session.close()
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


def test_the_controllers_packing_path_gives_the_same_tagged_packet_as_the_model():
    from sdnloop.wire import WireError, decode_command, pack_command

    macs = agreed_macs("loop-7", 3)["controller"]
    for u in ([0.5], [-1e-300, 3.25e17], [0.1, 0.2, 0.30000000000000004]):
        raw = pack_command("loop-7", 12, 3, 99, 12.000123456789, u, macs)
        ref = CommandCopy(loop="loop-7", k=12, flow=3, seq=99, t_send=12.000123456789, u=u)
        assert decode_command(raw) == ref and raw == encode(ref, macs)
        assert pack_command("loop-7", 12, 3, 99, 1.0, u, None)[4] == 0  # untagged: auth byte 0
    with pytest.raises(WireError):
        pack_command("loop1", 0, 1, 0, 0.0, [float("inf")], macs)


# -- the five services started by hand, as the README does -------------------------------------------

#: ``check`` rules that judge the host rather than the loop: other load on the machine can fail them.
LOAD_MOVES = {"timing"}


def _loop_by_hand(out: Path, watch, *record_flags: str
                  ) -> tuple[subprocess.Popen, dict[str, subprocess.Popen]]:
    """The README's by-hand run: the recorder listening, then the plant, the controller, pathsim and
    the actuator connecting to it, all at once (the plant fixes t0 once the others are ready, they
    ask it), each its own process with the scenario's own length (200 periods of 10 ms). Returns the
    recorder and the loop services, each ready."""
    scenario = ["--scenario", str(SCENARIO), *watch.args]
    rec, rport = start("record", *scenario, "--out", str(out), *record_flags)
    watch.wait(rec, "loop1", "record", name="the recorder")
    hub = ["--connect", f"tcp/127.0.0.1:{rport}"]
    readme = {"plant": ["--wait-ready", "30"],  # as the README gives them
              "actuator": ["--watchdog", "10", "--safe-input", "0"]}  # the defaults, spelled out there
    procs = {name: start(name, *scenario, *hub, *readme.get(name, []))[0]
             for name in ("plant", "controller", "pathsim", "actuator")}
    for name, proc in procs.items():
        watch.wait(proc, "loop1", name)
    return rec, procs


def _finish_loop(procs: dict[str, subprocess.Popen]) -> None:
    """Each loop service ends with the run (2 s of it, after at most a minute of start-up)."""
    for name, proc in procs.items():
        code, summary, err = finish(proc, timeout_s=90)
        assert code == 0, (name, err[-2000:])
        assert not summary.get("stopped_early"), (name, summary)


def _kill_left(procs) -> None:
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)


def _assert_log_passes_check(out: Path) -> None:
    r = run_sdnloop("check", str(out), "--json", capture_output=True,
                    text=True, env=ENV, cwd=ROOT, timeout=120)
    assert r.returncode in (0, 1) and r.stdout, r.stderr
    failing = {c["name"]: c["detail"] for c in json.loads(r.stdout)["checks"] if not c["ok"]}
    assert set(failing) <= LOAD_MOVES, failing


def test_a_recorder_started_by_hand_ends_by_itself_once_every_source_has_stopped(tmp_path, watch):
    """No ``--sources``: the recorder ends, exit 0, once the plant, controller, pathsim and actuator
    it recorded have each sent their ``stopped``, with a finalised log that passes check."""
    out = tmp_path / "by-hand.mcap"
    rec, procs = _loop_by_hand(out, watch)
    try:
        _finish_loop(procs)
        code, summary, err = finish(rec, timeout_s=20)  # the drain takes about a second
        assert code == 0, err
    finally:
        _kill_left((*procs.values(), rec))
    assert summary["ended_by"] == "loop_ended" and "signal" not in summary, summary
    assert summary["sources_stopped"] == ["actuator", "controller", "pathsim", "plant"]
    assert summary["missing_stopped"] == [] and not summary["gaps"]
    run = read_run(out)  # strict: a finalised file
    assert run.complete and len(run.records("/actuator/apply")) == 200
    _assert_log_passes_check(out)


def test_a_recorder_started_with_keep_running_outlives_the_run_until_sigint(tmp_path, watch):
    out = tmp_path / "kept.mcap"
    rec, procs = _loop_by_hand(out, watch, "--keep-running")
    try:
        _finish_loop(procs)
        # the run is over: a recorder that ends with it would be gone in about a second
        with pytest.raises(subprocess.TimeoutExpired):
            rec.wait(timeout=4.0)  # --keep-running: it must not end by itself
        rec.send_signal(signal.SIGINT)
        # (it ends within a second or two of the signal; the bound here is for a loaded host)
        code, summary, err = finish(rec, timeout_s=60)
        assert code == 0, err
    finally:
        _kill_left((*procs.values(), rec))
    assert summary["ended_by"] == "signal" and summary["signal"] == signal.SIGINT, summary
    assert summary["missing_stopped"] == []
    _assert_log_passes_check(out)


def test_keep_running_and_sources_do_not_go_together():
    cmd = ["record", "--scenario", str(SCENARIO), "--keep-running",
           "--sources", "plant"]
    r = run_sdnloop(*cmd, capture_output=True, text=True, env=ENV, cwd=ROOT, timeout=60)
    err = r.stderr.strip()
    assert r.returncode == 2 and len(err.splitlines()) == 1 and "--keep-running" in err, err


def test_the_recorder_ends_only_on_a_whole_loop_that_has_stopped():
    """No process: the rule of :func:`sdnloop.app.recorder.loop_ended` on what the recorder heard."""
    from sdnloop.log.recorder_core import loop_ended

    loop = {"plant", "controller", "pathsim", "actuator"}
    every_flow = {"pathsim": {1, 2}}
    assert loop_ended(loop, loop, every_flow, 2)
    assert not loop_ended(set(), set(), {}, 2)  # nothing heard yet
    assert not loop_ended(loop, loop - {"actuator"}, every_flow, 2)  # one still running
    # everyone heard of has stopped, but the plant's started has not come yet (a short run)
    assert not loop_ended(loop - {"plant"}, loop - {"plant"}, every_flow, 2)
    # two shapers, one per flow: only once both have stopped
    split = {"plant", "controller", "actuator", "pathsim-1", "pathsim-2"}
    flows = {"pathsim-1": {1}, "pathsim-2": {2}}
    assert loop_ended(split, split, flows, 2)
    assert not loop_ended(split - {"pathsim-2"}, split - {"pathsim-2"}, flows, 2)
    # a restarted controller (its own source) ends the run: the first one must have stopped too
    rejoined = loop | {"controller-4242"}
    assert not loop_ended(rejoined, loop, every_flow, 2)
    assert loop_ended(rejoined, rejoined, every_flow, 2)
