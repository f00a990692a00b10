"""``--foxglove``: a real demo (and a replay of its log) served live, watched by a real WebSocket client.

The client speaks Foxglove's protocol as the app does: it reads ``serverInfo`` and every
``advertise``, subscribes to every channel, and decodes the binary ``messageData`` frames (opcode
0x01, subscription id u32 LE, log time u64 LE ns, JSON payload). What it received is then compared
with the MCAP file the same run wrote: the same records with the same log times, the same schemas,
and derived series that agree with what the log says.
"""

from __future__ import annotations

import asyncio
import collections
import functools
import json
import math
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import pytest
from helpers import (
    PAPER_TOML,
    REPO_ENV,
    ROOT,
    SERVICE_ENV,
    in_own_netns,
    listening_sockets,
    own_netns_unavailable,
    paper_scenario,
    sdnloop,
    spawn,
    wait_for,
    wait_line,
)
from mcap_ros2._dynamic import generate_dynamic
from overstay import communicate_or_dump

from sdnloop.live.live_view import live_model_for_topic
from sdnloop.log.contract import TOPIC_APPLY, TOPIC_COMMAND, TOPIC_STATE, model_for_topic
from sdnloop.log.reader import read_run
from sdnloop.offline.simulate import simulate_log
from sdnloop.session import free_port

websockets = pytest.importorskip("websockets", reason="the live view's tests need websockets (test extra)")
pytest.importorskip("foxglove", reason="the live view needs foxglove-sdk (the live extra)")

#: foxglove-sdk names the protocol foxglove.sdk.v1; foxglove.websocket.v1 is its older name, same messages.
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
OP_MESSAGE_DATA = 0x01


@dataclass
class Watched:
    """What a client saw: the server's info, every channel advertised, every message received."""

    subprotocol: str | None = None
    server_info: dict = field(default_factory=dict)
    channels: dict[int, dict] = field(default_factory=dict)  # channel id -> advertised channel
    messages: list[tuple[str, int, dict]] = field(default_factory=list)  # (topic, log time ns, payload)
    status: list[dict] = field(default_factory=list)  # what the server said went wrong, if anything
    closed_by_server: bool = False

    def on(self, topic: str) -> list[tuple[int, dict]]:
        return [(t, m) for name, t, m in self.messages if name == topic]

    def topics(self) -> dict[str, dict]:
        return {c["topic"]: c for c in self.channels.values()}

    def summary(self) -> str:
        """For a failure's message: what came, per topic."""
        counts = collections.Counter(topic for topic, _, _ in self.messages)
        return (f"{len(self.channels)} channels, closed by the server: {self.closed_by_server}, "
                f"messages: {dict(counts)}")


async def _watch(port: int, proc: subprocess.Popen, timeout_s: float) -> Watched:
    seen = Watched()
    end = time.monotonic() + timeout_s
    ws = None
    # the server comes up with the recorder, a moment after the command starts; for a demo it runs
    # in a grandchild, whose accepting is the only sign it gives: a poll
    while ws is None:
        if proc.poll() is not None or time.monotonic() > end:
            pytest.fail(f"no live view on port {port} (the command exited with {proc.returncode})")
        try:
            ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS,
                                          open_timeout=2, max_size=None)
        except (TimeoutError, OSError, websockets.InvalidHandshake):
            await asyncio.sleep(0.05)
    seen.subprotocol = ws.subprotocol
    subscription_of: dict[int, int] = {}  # subscription id -> channel id
    try:
        while time.monotonic() < end:
            try:
                frame = await asyncio.wait_for(ws.recv(), timeout=max(0.01, end - time.monotonic()))
            except TimeoutError:
                break
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "serverInfo":
                    seen.server_info = msg
                elif msg["op"] == "advertise":
                    subs = []
                    for channel in msg["channels"]:
                        seen.channels[channel["id"]] = channel
                        sub = len(subscription_of) + 1
                        subscription_of[sub] = channel["id"]
                        subs.append({"id": sub, "channelId": channel["id"]})
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                elif msg["op"] == "status":
                    seen.status.append(msg)
            elif frame[0] == OP_MESSAGE_DATA:
                sub, log_ns = struct.unpack_from("<IQ", frame, 1)
                channel = seen.channels[subscription_of[sub]]
                seen.messages.append((channel["topic"], log_ns, _decoded(channel, frame[13:])))
    except websockets.ConnectionClosed:
        seen.closed_by_server = True  # the command ended and stopped its server
    finally:
        await ws.close()
    return seen


def watch(port: int, proc: subprocess.Popen, timeout_s: float) -> Watched:
    return asyncio.run(_watch(port, proc, timeout_s))


#: The tests of the module's watched demo: one worker of the suite runs it once.
WATCHED_DEMO = pytest.mark.xdist_group("live-view-demo")


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    """A 60-step demo served on a free port, watched from its start: (log, summary, stderr, watched)."""
    out = tmp_path_factory.mktemp("live") / "run.mcap"
    port = free_port()
    proc = spawn("demo", "--json", "--steps", "60",
                 "--time-scale", "0.01", "--no-plot", "--out", str(out),
                 "--foxglove", f"127.0.0.1:{port}",
                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT, env=SERVICE_ENV)
    try:
        seen = watch(port, proc, timeout_s=90)
        stdout, stderr = communicate_or_dump(proc, 60, "the demo")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, stderr.decode()
    return out, json.loads(stdout), stderr.decode(), seen, port


@functools.cache
def _ros2_decoder(name: str, schema: str):
    return generate_dynamic(name, schema)[name]


def _decoded(channel: dict, data: bytes) -> dict:
    """A message as a dict: JSON, or CDR by the ros2msg schema the channel advertised, read by an
    independent ROS 2 decoder (null: NaN and flow 0, as the schema says, read back as None)."""
    if channel["encoding"] == "json":
        return json.loads(data)
    assert (channel["encoding"], channel["schemaEncoding"]) == ("cdr", "ros2msg"), channel
    message = _ros2_decoder(channel["schemaName"], channel["schema"])(data)
    fields = {name: getattr(message, name) for name in message.__slots__}
    return {n: None if (isinstance(v, float) and math.isnan(v)) or (n == "flow" and v == 0) else v
            for n, v in fields.items()}


def _logged(run, topic: str) -> dict[int, tuple[int, dict]]:
    tl = run.topic(topic)
    return {d["seq"]: (int(t), d) for d, t in zip(tl.dicts(), tl.log_time_ns, strict=True)}


@WATCHED_DEMO
def test_every_record_received_live_is_the_logged_one_and_most_of_the_run_arrives(demo_run):
    out, summary, stderr, seen, port = demo_run
    assert f"ws://127.0.0.1:{port}" in stderr  # where to point Foxglove
    assert seen.subprotocol in SUBPROTOCOLS and seen.server_info.get("op") == "serverInfo"
    assert seen.closed_by_server and seen.status == []  # e.g. no subscription refused
    run = read_run(out)
    for topic in (TOPIC_STATE, TOPIC_COMMAND, TOPIC_APPLY):
        logged = _logged(run, topic)
        received = seen.on(topic)
        seqs = [m["seq"] for _, m in received]
        assert len(seqs) == len(set(seqs)), f"{topic}: a record came twice"
        for log_ns, message in received:
            assert (log_ns, message) == logged[message["seq"]], topic
        assert len(received) >= 0.9 * len(logged), f"{topic}: {len(received)} of {len(logged)} received"
    live = summary["services"]["record"]["live"]
    assert live["records"] == sum(len(tl) for tl in run.topics.values())  # everything written was served
    assert live["dropped"] == 0 and live["errors"] == 0 and live["clients"] >= 1


@WATCHED_DEMO
def test_the_channels_carry_the_schemas_of_the_mcap_file(demo_run):
    out, _, _, seen, _ = demo_run
    run = read_run(out)
    advertised = seen.topics()
    assert len(advertised) == len(seen.channels), "one channel per topic"
    for ch in run.scan.channels.values():  # every channel of the file, whatever its source
        schema = run.scan.schemas[ch.schema_id]
        live = advertised[ch.topic]
        assert (live["encoding"], live["schemaName"], live["schemaEncoding"], live["schema"]) == \
            (ch.message_encoding, schema.name, schema.encoding, schema.data.decode()), ch.topic
    for topic in advertised:
        model = model_for_topic(topic) or live_model_for_topic(topic)
        assert model is not None, f"{topic}: advertised, but neither logged nor derived"
    assert {"/live/dropout_rate", "/live/apply_error", "/live/delays/1", "/live/delays/2"} <= set(advertised)


@WATCHED_DEMO
def test_the_derived_series_agree_with_the_log(demo_run):
    out, _, _, seen, _ = demo_run
    run = read_run(out)
    sc = run.scenario()
    applies = {a.k: a for a in run.records(TOPIC_APPLY)}
    rates = [m for _, m in seen.on("/live/dropout_rate")]
    final = max(rates, key=lambda m: m["decisions"])
    assert final["decisions"] == len(applies)
    assert final["dropouts"] == sum(not a.applied for a in applies.values())
    assert final["rate"] == final["dropouts"] / final["decisions"]
    assert final["lo"] <= final["rate"] <= final["hi"] and final["confidence"] == 0.999
    rbar = sum(float(f.delay.split("rate=")[1]) for f in sc.flows)  # exp flows: p = e^{-rbar d h}
    assert final["p"] == pytest.approx(math.exp(-rbar * sc.d * sc.h))
    for _, err in seen.on("/live/apply_error"):
        a = applies[err["k"]]
        assert err["error_us"] == pytest.approx(abs(a.t_applied - a.t_deadline) * run.meta.time_scale * 1e6)
    for flow, tl in run.flows().items():
        last = max((m for _, m in seen.on(f"/live/delays/{flow}")), key=lambda m: m["copies"])
        delays = np.array([r.delay for r in tl.records if r.delay is not None])
        assert last["copies"] == len(tl) and last["lost"] == len(tl) - delays.size
        counts, edges = np.histogram(delays, bins=np.array(last["edges"]))
        np.testing.assert_allclose(last["density"], counts / (len(tl) * np.diff(edges)))


@WATCHED_DEMO
def test_a_replay_serves_the_log_again_with_its_log_times(demo_run, tmp_path):
    out = demo_run[0]
    port = free_port()
    proc = spawn("replay", str(out), "--json", "--rate", "4",
                 "--start-delay", "1", "--listen", f"tcp/127.0.0.1:{free_port()}",
                 "--foxglove", f"127.0.0.1:{port}",
                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT, env=SERVICE_ENV)
    try:
        seen = watch(port, proc, timeout_s=60)
        stdout, stderr = communicate_or_dump(proc, 30, "the replay")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, stderr.decode()
    assert seen.status == []
    run = read_run(out)
    for topic, tl in run.topics.items():
        logged = _logged(run, topic)
        received = seen.on(topic)
        assert len(received) == len(tl), (topic, seen.summary())  # connected in the start delay: all
        for log_ns, message in received:
            # events and seals are numbered per source: several share a seq
            assert (log_ns, message) == logged[message["seq"]] or topic in ("/run/event", "/log/seal"), topic
    final = max((m for _, m in seen.on("/live/dropout_rate")), key=lambda m: m["decisions"])
    assert final["decisions"] == len(run.topic(TOPIC_APPLY))
    assert json.loads(stdout)["live"]["dropped"] == 0


def test_the_view_never_holds_up_or_fails_its_caller_and_counts_what_it_dropped():
    """A stalled view (no one keeping up) drops its oldest records, counted; a record it cannot serve
    costs that message only; offering never waits and never raises."""
    from sdnloop.live.live_view import LiveView

    view = LiveView("127.0.0.1", free_port(), flows=2, queue_size=10)
    gate = threading.Event()
    serve = view._serve

    def stalled(*args):
        gate.wait(10)
        serve(*args)

    view._serve = stalled  # type: ignore[method-assign]
    state = {"seq": 0, "k": 0, "t": 0.0, "x": [2.0]}
    view.offer(TOPIC_STATE, state, 1)
    # the view's thread holds the first, stalled (a count it keeps, with no event: a poll)
    assert wait_for(lambda: view.taken == 1, 5)
    t = time.perf_counter()
    for seq in range(1, 1001):
        view.offer(TOPIC_STATE, {**state, "seq": seq, "k": seq}, 1 + seq)
    view.offer("/no/such/topic", {}, 2000)
    view.offer(TOPIC_STATE, {"seq": -1}, 2001)
    assert time.perf_counter() - t < 0.5  # 1002 appends, no waiting
    gate.set()
    report = view.close()
    assert report["dropped"] == 1003 - 1 - 10  # the queue kept the newest 10
    assert report["records"] == 1 + 8 and report["errors"] == 2 and "first_error" in report
    assert view.close() is report  # idempotent
    view.offer(TOPIC_STATE, state, 1)  # after close: ignored, not an error
    assert view.report()["errors"] == 2


def _first_message(port: int, origin: str | None) -> str:
    """The op of the first message a client sending ``origin`` (None: no Origin header) gets; a
    refused handshake raises ``websockets.InvalidStatus``."""
    async def go() -> str:
        async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, origin=origin,
                                      open_timeout=10) as ws:
            return json.loads(await asyncio.wait_for(ws.recv(), 10))["op"]
    return asyncio.run(go())


def test_a_browser_from_another_site_is_refused_with_403_and_said_once(capsys):
    """Any page can open a WebSocket to loopback; only the view's own origin, Foxglove's web app
    and the origins named get in, and clients that send no Origin (not browsers)."""
    from sdnloop.live.live_view import LiveView
    from sdnloop.live.origin_gate import BROWSER_BLOCKED_PORTS

    view = LiveView("127.0.0.1", free_port(), origins=["https://Viewer.example/"])
    try:
        refused = ["https://evil.example", "http://127.0.0.1:1", "null", "https://app.foxglove.dev.evil.example",
                   "https://evil.example"]
        for origin in refused:
            with pytest.raises(websockets.InvalidStatus) as info:
                _first_message(view.port, origin)
            assert info.value.response.status_code == 403, origin
        for origin in (None, f"http://127.0.0.1:{view.port}", "https://app.foxglove.dev", "https://viewer.example"):
            assert _first_message(view.port, origin) == "serverInfo", origin
        # the server behind the gate: on loopback, on a port browsers never connect to
        inner = view._server.port
        assert inner in BROWSER_BLOCKED_PORTS and ("127.0.0.1", inner) in listening_sockets(os.getpid())
        assert f"ds.url=ws%3A%2F%2F127.0.0.1%3A{view.port}" in view.app_url  # the gate's, not the server's
    finally:
        report = view.close()
    assert report["refused"] == len(refused)
    said = capsys.readouterr().err.splitlines()
    assert [line for line in said if "'https://evil.example'" in line] == [
        "sdnloop: live view: refused a browser from origin 'https://evil.example' (HTTP 403); to let it in: "
        "--foxglove-origin https://evil.example"]  # once per origin


def test_a_bare_foxglove_flag_listens_on_loopback_only(tmp_path):
    """``--foxglove`` without an address, in a network namespace of its own (so port 8765 is free):
    every socket the replay listens on, the view's and its Zenoh session's, is loopback's."""
    reason = own_netns_unavailable()
    if reason:
        pytest.skip(reason)
    log = tmp_path / "fast.mcap"
    simulate_log(log, paper_scenario(run={"steps": 5, "time_scale": 0.01}), 5, 1)
    command = [sys.executable, "-m", "sdnloop", "replay", str(log), "--start-paused", "--foxglove"]
    proc = subprocess.Popen(in_own_netns(command), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, cwd=ROOT, env=SERVICE_ENV)
    try:
        said = wait_line(proc, "live view on", name="the replay")
        bound = listening_sockets(proc.pid)
        assert ("127.0.0.1", 8765) in bound and {addr for addr, _ in bound} == {"127.0.0.1"}, (bound, said)
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=30)
    assert proc.returncode == 0


@pytest.mark.parametrize("command", [
    ["demo", "--steps", "5"],
    ["record", "--scenario", str(PAPER_TOML), "--no-auth"],
    ["replay", "no-such.mcap"],
])
def test_a_bad_value_is_one_line_and_exit_2(command):
    r = sdnloop(*command, "--foxglove", "8765", cwd=ROOT)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "--foxglove: expected HOST:PORT" in lines[0], r.stderr


@pytest.mark.parametrize("flags,named", [
    (["--foxglove", "--foxglove-origin", "app.foxglove.dev"], "--foxglove-origin: expected an origin"),
    (["--foxglove-origin", "https://viewer.example"], "--foxglove-origin: needs --foxglove"),
])
def test_a_bad_origin_flag_is_one_line_and_exit_2(flags, named):
    r = sdnloop("replay", "no-such.mcap", *flags, cwd=ROOT)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and named in lines[0], r.stderr


def test_without_the_live_extra_the_flag_is_one_line_naming_it_and_exit_2():
    code = ("import sys; sys.modules['foxglove'] = None\n"  # as if foxglove-sdk were not installed
            "from sdnloop.app.cli import main\n"
            "sys.exit(main(sys.argv[1:]))\n")
    for command in (["demo", "--foxglove", "--steps", "5"],
                    ["record", "--scenario", str(PAPER_TOML), "--no-auth", "--foxglove"]):
        r = subprocess.run([sys.executable, "-c", code, *command], capture_output=True, text=True,
                           cwd=ROOT, env=REPO_ENV, timeout=60)
        assert r.returncode == 2, r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and "'live' extra" in lines[0] and "sdnloop[live]" in lines[0], r.stderr
