"""Zenoh-level protection of the control path, with the shipped configs in ``examples/secure/``.

The actuator applies whatever arrives on ``sdnloop/<loop>/flow/<i>/rx`` (nobody but the
controller may drive it). These tests run a real Zenoh router with each example router config, a
subscriber standing in for the actuator (and pathsim: it listens on both ``tx`` and ``rx``), and
publishers with right and wrong credentials, each in its own process because each has its own
config. A wrong identity must either be refused the session (no client certificate, a certificate
from another CA, a wrong password, plain TCP) or have its puts dropped by the router's access-control
policy (a valid identity putting on a key it may not use); in the same run the right identity's puts
do reach the subscriber, so a silent subscriber cannot pass the test by accident.
"""

from __future__ import annotations

import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from helpers import EXAMPLES, PAPER_TOML, free_port, run_sdnloop, spawn, wait_line

SECURE = EXAMPLES / "secure"
LOOP = "secloop"
TX = f"sdnloop/{LOOP}/flow/1/tx"
RX = f"sdnloop/{LOOP}/flow/2/rx"

pytestmark = [
    pytest.mark.skipif(shutil.which("openssl") is None,
                       reason="openssl is needed to make the test certificates"),
    pytest.mark.timeout(120),
]

# One Zenoh session per process: open it with CONFIG (endpoints overridden), then act as ROLE.
# Relative certificate paths in the configs resolve against the process's working directory.
PARTY = r"""
import json, sys, threading, time, zenoh
role, config, endpoint = sys.argv[1], sys.argv[2], sys.argv[3]
conf = zenoh.Config.from_file(config)
conf.insert_json5("listen/endpoints" if role == "router" else "connect/endpoints", json.dumps([endpoint]))
try:
    session = zenoh.open(conf)
except Exception as exc:
    print(json.dumps({"event": "refused", "reason": " ".join(str(exc).split())}), flush=True)
    sys.exit(3)
if role == "router":
    print(json.dumps({"event": "ready"}), flush=True)
    sys.stdin.read()  # until the test closes our stdin
elif role == "subscriber":  # KEY[,KEY...]: one subscription each (a refused one hears nothing)
    def on_sample(sample):
        print(json.dumps({"event": "sample", "key": str(sample.key_expr),
                          "tag": sample.payload.to_bytes().decode()}), flush=True)
    subs = [session.declare_subscriber(key, on_sample) for key in sys.argv[4].split(",")]
    print(json.dumps({"event": "ready"}), flush=True)
    sys.stdin.read()
else:  # publisher: KEY[,KEY...] TAG COUNT [HEARD[,HEARD...]] (the payload: TAG, or "TAG|KEY" for a
    # list of keys; HEARD: the keys a listener subscribes to)
    keys, tag, count = sys.argv[4].split(","), sys.argv[5], int(sys.argv[6])
    heard = [k for k in sys.argv[7].split(",") if k] if len(sys.argv) > 7 else []
    pubs = {key: session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            for key in keys}
    # a put goes out only to a subscriber this session knows of: wait until the router's declaration
    # of each listener has come (the publisher's matching listener), at most 5 s
    end = time.monotonic() + 5.0
    for key, pub in pubs.items():
        if any(zenoh.KeyExpr(key).intersects(zenoh.KeyExpr(h)) for h in heard):
            matched = threading.Event()
            listener = pub.declare_matching_listener(lambda st, m=matched: m.set() if st.matching else None)
            pub.matching_status.matching or matched.wait(max(0.0, end - time.monotonic()))
            listener.undeclare()
    for _ in range(count):  # ten rounds: any one of them that reaches a listener counts
        for key, pub in pubs.items():
            pub.put(tag if len(keys) == 1 else f"{tag}|{key}")
        time.sleep(0.02)  # the rounds' pace, spread over 0.2 s: not a wait
    print(json.dumps({"event": "sent", "count": count}), flush=True)
session.close()
"""


class Party:
    """A Zenoh session in a child process; its JSON event lines are read by a thread."""

    def __init__(self, work: Path, role: str, config: Path, endpoint: str, *extra: str):
        self.proc = subprocess.Popen(
            [sys.executable, "-c", PARTY, role, str(config), endpoint, *extra],
            cwd=work, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        self.events: queue.Queue[dict] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            try:
                self.events.put(json.loads(line))
            except json.JSONDecodeError:
                continue

    def wait_event(self, names: set[str], timeout: float) -> dict:
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            try:
                event = self.events.get(timeout=left)
            except queue.Empty:
                break
            if event["event"] in names:
                return event
            if event["event"] == "refused":
                raise AssertionError(f"session refused: {event['reason']}")
        raise AssertionError(f"no {sorted(names)} event within {timeout} s (exit code {self.proc.poll()})")

    def stop(self) -> None:
        if self.proc.poll() is None:
            try:
                assert self.proc.stdin is not None
                self.proc.stdin.close()
                self.proc.wait(timeout=5)
            except (subprocess.TimeoutExpired, BrokenPipeError):
                self.proc.kill()
                self.proc.wait(timeout=5)


#: Every listener's tags are kept under this one condition, so one wait can watch several listeners.
HEARD = threading.Condition()


class Hearing:
    """What one or several listeners heard (``seen``), and waits on it."""

    def seen(self) -> set[str]:
        raise NotImplementedError

    def heard(self, until: Callable[[set[str]], bool] = lambda _tags: False,
              timeout: float = 0.0) -> set[str]:
        """The tags heard once ``until(tags)`` holds, or ``timeout`` seconds passed (the window of a
        negative check: a sample that must not come is waited for that long, and ends the wait)."""
        with HEARD:
            HEARD.wait_for(lambda: until(self.seen()), timeout)
            return self.seen()

    def wait_tag(self, tag: str, timeout: float) -> None:
        """Until ``tag`` was heard: the allowed put got through (the control of a test)."""
        if tag not in self.heard(lambda tags: tag in tags, timeout):
            raise AssertionError(f"the allowed put {tag!r} never reached the listener (control failed)")


class Subscriber(Party, Hearing):
    """A listener: its reader thread collects every sample's tag as it comes."""

    def __init__(self, *args: str | Path):
        self._seen: set[str] = set()
        super().__init__(*args)  # type: ignore[arg-type]

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            try:
                event = json.loads(line)
            except json.JSONDecodeError:
                continue
            if event["event"] == "sample":
                with HEARD:
                    self._seen.add(event["tag"])
                    HEARD.notify_all()
            self.events.put(event)

    def seen(self) -> set[str]:
        return set(self._seen)


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    """A working directory laid out like the repository root, with freshly made certificates."""
    root = tmp_path_factory.mktemp("secure")
    certs = root / "examples" / "secure" / "certs"
    names = ["router", "controller", "pathsim", "actuator", "plant", "recorder", "monitor", "intruder"]
    subprocess.run(["bash", str(SECURE / "make-certs.sh"), str(certs), *names], check=True,
                   capture_output=True, timeout=60)
    # A second, unrelated CA: its certificates carry the right names but no authority here.
    subprocess.run(["bash", str(SECURE / "make-certs.sh"), str(root / "foreign"), "controller"],
                   check=True, capture_output=True, timeout=60)
    shutil.copy(SECURE / "usrpwd-users.txt", root / "examples" / "secure" / "usrpwd-users.txt")
    return root


def variant(work: Path, base: str, replace: dict[str, str]) -> Path:
    """A copy of an example config with some strings replaced (a wrong password, another cert)."""
    text = (SECURE / base).read_text()
    for old, new in replace.items():
        assert old in text, f"{base} has no {old!r}"
        text = text.replace(old, new)
    path = work / f"{uuid.uuid4().hex[:8]}-{base}"
    path.write_text(text)
    return path


#: What a monitor may hear (everything of the loop but the log batches, which go to the recorder
#: alone) and what each service hears: its own inputs (examples/secure/*-router.json5).
CONTROL_KEYS = [f"sdnloop/{LOOP}/state", f"sdnloop/{LOOP}/apply", f"sdnloop/{LOOP}/flow/*/tx",
                f"sdnloop/{LOOP}/flow/*/rx"]
LOG_KEYS = [f"sdnloop/{LOOP}/log/*"]


class Listeners(Hearing):
    """Several listeners read as one: the tags any of them heard."""

    def __init__(self, parties: list[Subscriber]) -> None:
        self.parties = parties

    def seen(self) -> set[str]:
        return set().union(*(p.seen() for p in self.parties))


@dataclass
class Network:
    work: Path
    port: int
    subscriber: Listeners
    heard: list[str]  # the keys the listeners subscribe to

    def publish(self, config: Path, key: str, scheme: str = "tls",
                host: str = "localhost") -> tuple[str, dict]:
        tag = uuid.uuid4().hex
        pub = Party(self.work, "publisher", config, f"{scheme}/{host}:{self.port}", key, tag, "10",
                    ",".join(self.heard))
        try:
            outcome = pub.wait_event({"sent", "refused"}, timeout=20)
            pub.proc.wait(timeout=10)
        finally:
            pub.stop()
        return tag, outcome


@pytest.fixture(scope="module")
def network(request, work) -> Iterator[Network]:
    """A router with examples/secure/<kind>-router.json5 and a subscriber allowed to receive.

    ``kind`` comes from each test's ``@only(kind)``; tests of one kind share one router.
    """
    kind = request.param
    port = free_port()
    router = Party(work, "router", SECURE / f"{kind}-router.json5", f"tls/127.0.0.1:{port}")
    if kind == "tls":  # no access control: one client hears it all
        configs = [(SECURE / "tls-client.json5", [f"sdnloop/{LOOP}/**"])]
    else:
        configs = [(SECURE / f"{kind}-monitor.json5", CONTROL_KEYS),
                   (SECURE / f"{kind}-recorder.json5", LOG_KEYS)]
    listeners: list[Subscriber] = []
    try:
        router.wait_event({"ready"}, timeout=20)
        for config, keys in configs:
            listeners.append(Subscriber(work, "subscriber", config, f"tls/localhost:{port}",
                                        ",".join(keys)))
            listeners[-1].wait_event({"ready"}, timeout=20)
        yield Network(work, port, Listeners(listeners), [k for _, keys in configs for k in keys])
    finally:
        for listener in listeners:
            listener.stop()
        router.stop()


def assert_blocked(net: Network, config: Path, key: str, expect: str, allowed: tuple[Path, str],
                   **link: str) -> None:
    """``config`` putting on ``key`` never reaches the subscriber; ``allowed`` does, in the same run."""
    bad_tag, outcome = net.publish(config, key, **link)
    assert outcome["event"] == expect, outcome
    good_tag, good = net.publish(*allowed)
    assert good["event"] == "sent", good
    net.subscriber.wait_tag(good_tag, timeout=10)
    # a put that got through would come within 0.3 s of the allowed one (it was sent before it)
    assert bad_tag not in net.subscriber.heard(lambda tags: bad_tag in tags, 0.3), \
        f"{config.name} reached a listener on {key}"


def only(kind: str):
    return pytest.mark.parametrize("network", [kind], indirect=True)


# --- mTLS + access control by certificate common name ---------------------------------------------

@only("mtls")
def test_mtls_controller_reaches_tx_and_pathsim_reaches_rx(network):
    for config, key in ((SECURE / "mtls-controller.json5", TX), (SECURE / "mtls-pathsim.json5", RX)):
        tag, outcome = network.publish(config, key)
        assert outcome["event"] == "sent", outcome
        network.subscriber.wait_tag(tag, timeout=10)


@only("mtls")
def test_mtls_refuses_a_client_without_certificate(network):
    assert_blocked(network, SECURE / "tls-client.json5", TX, "refused",
                   (SECURE / "mtls-controller.json5", TX))


@only("mtls")
def test_mtls_refuses_a_certificate_from_another_ca(network):
    foreign = variant(network.work, "mtls-controller.json5", {
        "examples/secure/certs/controller.pem": "foreign/controller.pem",
        "examples/secure/certs/controller.key": "foreign/controller.key",
    })
    assert_blocked(network, foreign, TX, "refused", (SECURE / "mtls-controller.json5", TX))


@only("mtls")
def test_mtls_refuses_plain_tcp(network):
    plain = network.work / "plain-tcp.json5"
    plain.write_text('{ mode: "client", scouting: { multicast: { enabled: false } } }')
    assert_blocked(network, plain, TX, "refused", (SECURE / "mtls-controller.json5", TX),
                   scheme="tcp", host="127.0.0.1")


@pytest.mark.parametrize(("who", "key"), [
    ("intruder", TX),      # a valid certificate of the CA whose name the policy does not know
    ("intruder", RX),
    ("actuator", TX),      # known services putting on a key that is not theirs
    ("plant", RX),
    ("pathsim", TX),
    ("controller", RX),    # the controller may not bypass the flows
])
@only("mtls")
def test_mtls_acl_drops_puts_of_subjects_not_allowed_on_the_key(network, who, key):
    config = SECURE / f"mtls-{who}.json5"
    if who == "intruder":
        config = variant(network.work, "mtls-controller.json5", {"certs/controller.": "certs/intruder."})
    allowed = (SECURE / "mtls-controller.json5", TX) if key == TX else (SECURE / "mtls-pathsim.json5", RX)
    assert_blocked(network, config, key, "sent", allowed)


# Every key of a loop a service may put on, and who may (a restarted service logs as <role>-<pid>).
OWN_KEYS = {
    "plant": [f"sdnloop/{LOOP}/state", f"sdnloop/{LOOP}/log/plant", f"sdnloop/{LOOP}/log/plant-4242"],
    "controller": [TX, f"sdnloop/{LOOP}/log/controller", f"sdnloop/{LOOP}/log/controller-4242"],
    "pathsim": [RX, f"sdnloop/{LOOP}/log/pathsim"],
    "actuator": [f"sdnloop/{LOOP}/apply", f"sdnloop/{LOOP}/log/actuator"],
    "recorder": [],
}
ALL_KEYS = sorted({k for keys in OWN_KEYS.values() for k in keys}
                  | {f"sdnloop/{LOOP}/start", f"sdnloop/{LOOP}/log/intruder", f"sdnloop/{LOOP}/other"})


def assert_each_identity_puts_only_on_its_own_keys(net: Network, config_of) -> None:
    """Every identity (and a stranger the CA or the password file knows nothing of) puts on every
    key of the loop; exactly the puts of each identity on its own keys reach the subscriber."""
    for who in [*OWN_KEYS, "intruder"]:
        tag, outcome = net.publish(config_of(who), ",".join(ALL_KEYS))
        assert outcome["event"] in ("sent", "refused"), outcome
        for key in OWN_KEYS.get(who, []):
            net.subscriber.wait_tag(f"{tag}|{key}", timeout=10)  # the allowed put got through
        own = {f"{tag}|{key}" for key in OWN_KEYS.get(who, [])}

        def stray(tags: set[str], tag: str = tag, own: set[str] = own) -> bool:
            return any(t.startswith(tag) and t not in own for t in tags)

        # a put on another key that got through would come within 0.3 s (its rounds were over)
        got = {t for t in net.subscriber.heard(stray, 0.3) if t.startswith(tag)}
        assert got == own, (who, sorted(got))


@only("mtls")
def test_mtls_acl_lets_each_identity_put_only_on_its_own_keys(network):
    def config_of(who):
        if who == "intruder":  # a certificate of the CA whose name the policy does not know
            return variant(network.work, "mtls-controller.json5", {"certs/controller.": "certs/intruder."})
        return SECURE / f"mtls-{who}.json5"

    assert_each_identity_puts_only_on_its_own_keys(network, config_of)


# --- user/password authentication + access control by user name ----------------------------------

@only("usrpwd")
def test_usrpwd_controller_reaches_tx_and_pathsim_reaches_rx(network):
    for config, key in ((SECURE / "usrpwd-controller.json5", TX), (SECURE / "usrpwd-pathsim.json5", RX)):
        tag, outcome = network.publish(config, key)
        assert outcome["event"] == "sent", outcome
        network.subscriber.wait_tag(tag, timeout=10)


@only("usrpwd")
def test_usrpwd_refuses_a_wrong_password(network):
    wrong = variant(network.work, "usrpwd-controller.json5",
                    {"example-controller-password-change-me": "not-the-password"})
    assert_blocked(network, wrong, TX, "refused", (SECURE / "usrpwd-controller.json5", TX))


@only("usrpwd")
def test_usrpwd_refuses_a_client_without_credentials(network):
    assert_blocked(network, SECURE / "tls-client.json5", TX, "refused",
                   (SECURE / "usrpwd-controller.json5", TX))


@only("usrpwd")
def test_usrpwd_refuses_an_unknown_user(network):
    stranger = variant(network.work, "usrpwd-controller.json5", {"sdnloop-controller": "intruder"})
    assert_blocked(network, stranger, TX, "refused", (SECURE / "usrpwd-controller.json5", TX))


@pytest.mark.parametrize(("who", "key"), [("plant", TX), ("recorder", RX), ("controller", RX)])
@only("usrpwd")
def test_usrpwd_acl_drops_puts_of_users_not_allowed_on_the_key(network, who, key):
    allowed = (SECURE / "usrpwd-controller.json5", TX) if key == TX else (SECURE / "usrpwd-pathsim.json5", RX)
    assert_blocked(network, SECURE / f"usrpwd-{who}.json5", key, "sent", allowed)


# What each identity may hear: its own inputs. Each listens on every channel of the loop, then each
# channel's owner puts on it; a subscription outside what the router grants hears nothing.
HEARS = {"plant": [f"sdnloop/{LOOP}/apply"], "controller": [f"sdnloop/{LOOP}/state"], "pathsim": [TX],
         "actuator": [RX], "recorder": [f"sdnloop/{LOOP}/log/plant", f"sdnloop/{LOOP}/log/actuator"],
         "monitor": [f"sdnloop/{LOOP}/state", f"sdnloop/{LOOP}/apply", TX, RX]}
SAYS = {"plant": [f"sdnloop/{LOOP}/state", f"sdnloop/{LOOP}/log/plant"], "controller": [TX], "pathsim": [RX],
        "actuator": [f"sdnloop/{LOOP}/apply", f"sdnloop/{LOOP}/log/actuator"]}


@pytest.mark.parametrize("kind", ["mtls", "usrpwd"])
def test_acl_lets_each_identity_hear_only_its_own_inputs(work, kind):
    port = free_port()
    router = Party(work, "router", SECURE / f"{kind}-router.json5", f"tls/127.0.0.1:{port}")
    listeners: dict[str, Subscriber] = {}
    try:
        router.wait_event({"ready"}, timeout=20)
        for who in HEARS:
            listeners[who] = Subscriber(work, "subscriber", SECURE / f"{kind}-{who}.json5",
                                        f"tls/localhost:{port}", ",".join(CONTROL_KEYS + LOG_KEYS))
        for listener in listeners.values():
            listener.wait_event({"ready"}, timeout=20)
        tags = {}
        for who, keys in SAYS.items():
            tag = uuid.uuid4().hex
            pub = Party(work, "publisher", SECURE / f"{kind}-{who}.json5", f"tls/localhost:{port}",
                        ",".join(keys), tag, "10", ",".join(CONTROL_KEYS + LOG_KEYS))
            try:
                assert pub.wait_event({"sent", "refused"}, timeout=20)["event"] == "sent"
                pub.proc.wait(timeout=10)
            finally:
                pub.stop()
            tags.update({key: tag if len(keys) == 1 else f"{tag}|{key}" for key in keys})
        listeners["monitor"].wait_tag(tags[RX], timeout=10)  # the puts went out (control)
        listeners["recorder"].wait_tag(tags[f"sdnloop/{LOOP}/log/actuator"], timeout=10)
        for who, listener in listeners.items():
            own = {tags[key] for key in HEARS[who]}
            heard = listener.heard(lambda got, own=own: not got <= own, 0.3 if who == "plant" else 0.0)
            assert heard == own, (who, sorted(heard))
    finally:
        for listener in listeners.values():
            listener.stop()
        router.stop()


# --- TLS transport (server authentication, encryption) --------------------------------------------

@only("usrpwd")
def test_usrpwd_acl_lets_each_identity_put_only_on_its_own_keys(network):
    def config_of(who):
        if who == "intruder":  # an unknown user: refused the session
            return variant(network.work, "usrpwd-controller.json5", {"sdnloop-controller": "intruder"})
        return SECURE / f"usrpwd-{who}.json5"

    assert_each_identity_puts_only_on_its_own_keys(network, config_of)


@only("tls")
def test_tls_refuses_plain_tcp(network):
    plain = network.work / "plain-tcp-2.json5"
    plain.write_text('{ mode: "client", scouting: { multicast: { enabled: false } } }')
    assert_blocked(network, plain, TX, "refused", (SECURE / "tls-client.json5", TX),
                   scheme="tcp", host="127.0.0.1")


@only("tls")
def test_tls_client_refuses_a_router_it_cannot_verify(network):
    # The client trusts only the foreign CA, so the genuine router looks like an impostor to it:
    # the same check stops a client from handing commands to a fake router.
    distrustful = variant(network.work, "tls-client.json5",
                          {"examples/secure/certs/ca.pem": "foreign/ca.pem"})
    assert_blocked(network, distrustful, TX, "refused", (SECURE / "tls-client.json5", TX))


# --- the real actuator behind the mTLS router ------------------------------------------------------

# Put COUNT command copies for "now" (k from t0 and the time scale) on KEY; print the k's sent, then
# keep the session (so every put leaves) until the test closes our stdin.
COMMANDER = r"""
import json, sys, threading, time, zenoh
from sdnloop.wire import CommandCopy, encode
config, endpoint, loop, flow, t0, scale, count = sys.argv[1:8]
conf = zenoh.Config.from_file(config)
conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
try:
    session = zenoh.open(conf)
except Exception as exc:
    print(json.dumps({"event": "refused", "reason": " ".join(str(exc).split())}), flush=True)
    sys.exit(3)
pub = session.declare_publisher(f"sdnloop/{loop}/flow/{flow}/rx",
                                congestion_control=zenoh.CongestionControl.BLOCK)
# a put goes out only to a subscriber this session knows of: wait (at most 2 s) until the router's
# declaration of the actuator's has come; one the policy keeps from us never does
matched = threading.Event()
listener = pub.declare_matching_listener(lambda st: matched.set() if st.matching else None)
pub.matching_status.matching or matched.wait(2.0)
sent = []
for _ in range(int(count)):
    k = int((time.time() - float(t0)) / float(scale)) + 1  # sent "now": its deadline is ahead
    pub.put(encode(CommandCopy(loop=loop, k=k, flow=int(flow), seq=k, t_send=float(k), u=[0.125])))
    sent.append(k)
    time.sleep(0.1)  # one copy per 5 periods, each for its own k: the pace, not a wait
print(json.dumps({"event": "sent", "ks": sent}), flush=True)
sys.stdin.read()
session.close()
"""


def test_real_actuator_behind_the_mtls_router_hears_only_pathsim(work):
    """``sdnloop router`` and ``sdnloop actuator`` with the shipped mTLS configs, HMAC OFF: only the
    transport stands between the plant and a forger. The pathsim identity's copies are applied;
    the same copies from an unknown certificate or from the controller's never reach the actuator."""
    port = free_port()
    env = {**os.environ, "RUST_LOG": "error"}
    router = spawn("router", "--zenoh-config",
                   str(SECURE / "mtls-router.json5"), "--listen", f"tls/127.0.0.1:{port}",
                   cwd=work, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    scale, steps = 0.02, 800  # 16 s: three clients start, connect over TLS and send on a busy machine
    t0 = time.time() + 12.0  # the actuator must be up before t0, on a busy host too
    actuator = monitor = None
    commanders: list[subprocess.Popen] = []
    try:
        wait_line(router, "listening on", 20, "the router")  # its TLS port is up once it says so
        monitor = Subscriber(work, "subscriber", SECURE / "mtls-monitor.json5", f"tls/localhost:{port}",
                             f"sdnloop/{LOOP}/apply")  # hears the actuator's applies
        monitor.wait_event({"ready"}, timeout=20)
        actuator = subprocess.Popen(
            [sys.executable, "-m", "sdnloop", "actuator", "--json", "--scenario",
             str(PAPER_TOML), "--loop", LOOP, "--steps", str(steps),
             "--time-scale", repr(scale), "--t0", repr(t0), "--no-auth",
             "--zenoh-config", str(SECURE / "mtls-actuator.json5"), "--connect", f"tls/localhost:{port}"],
            cwd=work, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        monitor.wait_event({"sample"}, timeout=60)  # its first apply: it is deciding, in its run
        intruder = variant(work, "mtls-controller.json5", {"certs/controller.": "certs/intruder."})
        sent = {}
        parties = (("intruder", intruder, 1), ("controller", SECURE / "mtls-controller.json5", 1),
                   ("pathsim", SECURE / "mtls-pathsim.json5", 2))
        for _, config, flow in parties:  # all three at once: each has its own session
            commanders.append(subprocess.Popen(
                [sys.executable, "-c", COMMANDER, str(config), f"tls/localhost:{port}", LOOP, str(flow),
                 repr(t0), repr(scale), "5"], cwd=work, env=env, stdin=subprocess.PIPE,
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
        for (who, _, _), commander in zip(parties, commanders, strict=True):
            outcome = json.loads(wait_line(commander, '"event"', 30, who, stream="stdout"))
            assert outcome["event"] == "sent", (who, outcome)
            sent[who] = outcome["ks"]
        assert (time.time() - t0) / scale < steps - 10, "the run ended before the copies were sent"
        out, err = actuator.communicate(timeout=steps * scale + 30)
        assert actuator.returncode == 0, err.decode()[-500:]
    finally:
        for commander in commanders:
            commander.communicate(timeout=30)  # its stdin closed: it closes its session
        if monitor is not None:
            monitor.stop()
        for proc in (actuator, router):
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
    summary = json.loads(out.decode().strip().splitlines()[-1])
    counts = summary["counts"]
    assert summary["decided"] == steps
    assert counts["first"] == len(set(sent["pathsim"])) == 5, counts  # pathsim's copies were applied
    # ...and nothing else reached the actuator at all: no arrival, no rejection of any kind.
    assert sum(counts.values()) == counts["first"], counts


def test_the_whole_signed_loop_runs_behind_the_per_identity_acl(work):
    """The five services, each with its own certificate and its own signing key, through the mTLS
    router: the per-identity ACL lets every genuine message of the loop through (samples, copies,
    applies, the start query and its answer, the log batches, the liveliness and ready tokens), and `check`
    finds every rule kept in the log."""
    from sdnloop.wire import new_keys

    port = free_port()
    keys = work / "loop-keys"
    if not keys.exists():
        new_keys(keys)
    env = {**os.environ, "RUST_LOG": "error", "SDNLOOP_KEYS": str(keys)}
    out = work / "acl-loop.mcap"
    steps = 80
    common = ["--scenario", str(PAPER_TOML), "--loop", LOOP,
              "--steps", str(steps), "--time-scale", "0.02", "--connect", f"tls/localhost:{port}"]
    procs: dict[str, subprocess.Popen] = {}

    def launch(name: str, config: str, *extra: str) -> None:
        cmd = [name, "--json", *common, *extra,
               "--zenoh-config", str(SECURE / config)]
        procs[name] = spawn(*cmd, cwd=work, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)

    router = spawn("router", "--zenoh-config",
                   str(SECURE / "mtls-router.json5"), "--listen", f"tls/127.0.0.1:{port}",
                   cwd=work, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        wait_line(router, "listening on", 20, "the router")  # a client's session needs it up
        launch("record", "mtls-recorder.json5", "--out", str(out),
               "--sources", "plant,controller,pathsim,actuator")
        for name in ("controller", "pathsim", "actuator"):
            launch(name, f"mtls-{name}.json5")  # they ask the plant for t0 through the router
        # the plant fixes t0 once the four others' ready tokens have come through the router
        launch("plant", "mtls-plant.json5", "--wait-ready", "60")
        for name in ("plant", "controller", "pathsim", "actuator", "record"):
            _, err = procs[name].communicate(timeout=120)
            assert procs[name].returncode == 0, (name, err.decode()[-800:])
    finally:
        for proc in [*procs.values(), router]:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    check = run_sdnloop("check", str(out), "--json", cwd=work,
                        env=env, capture_output=True, text=True, timeout=120)
    verdict = {c["name"]: c for c in json.loads(check.stdout)["checks"]}
    for rule in ("deadline_rule", "model_consistency", "completeness"):  # not timing: load can move it
        assert verdict[rule]["ok"], verdict[rule]
    assert f"{steps} decisions" in verdict["deadline_rule"]["detail"]
    # every service's topics got through: 11 of theirs, a seal channel each and the recorder's settings
    assert "from 16 sources" in verdict["completeness"]["detail"]
