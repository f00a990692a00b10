"""sdnloop.session: configs that say what is wrong, and sessions that really talk on loopback."""

import json
import threading

import pytest
import zenoh
from helpers import free_port

from sdnloop.errors import InputError
from sdnloop.session import SessionOptions, control_publisher, open_session, zenoh_config


def test_default_config_is_a_peer_without_multicast_and_with_the_given_endpoints():
    conf = zenoh_config(SessionOptions(listen=["tcp/127.0.0.1:7001"], connect=["tcp/127.0.0.1:7002"]))
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7001"]
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7002"]


def _listening_addresses(pid: int) -> set[str]:
    """The local addresses the process ``pid`` has TCP sockets listening on (from /proc)."""
    import os

    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        target = os.readlink(f"/proc/{pid}/fd/{fd}") if os.path.islink(f"/proc/{pid}/fd/{fd}") else ""
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = set()
    for table in ("tcp", "tcp6"):
        with open(f"/proc/{pid}/net/{table}") as fh:
            for line in list(fh)[1:]:
                cols = line.split()
                if cols[3] == "0A" and cols[9] in inodes:  # state LISTEN, one of ours
                    found.add(cols[1].split(":")[0])  # hex: 0100007F is 127.0.0.1
    return found


@pytest.mark.skipif(not __import__("os").path.exists("/proc/self/net/tcp"), reason="reads /proc (Linux)")
def test_a_peer_given_only_connect_listens_on_loopback_alone():
    """Zenoh's own default would be every interface: a service started with only --connect to this
    host must not be reachable from the LAN (its gossip then advertises loopback only)."""
    import os

    for local in (["tcp/127.0.0.1:7002"], ["tcp/localhost:7002", "tcp/[::1]:7003"], []):
        conf = zenoh_config(SessionOptions(connect=local))
        assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"], local
    # connecting to another host (or namespace): peers there must reach it, Zenoh's default stays
    remote = zenoh_config(SessionOptions(connect=["tcp/10.1.2.3:7447"])).get_json("listen/endpoints")
    assert json.loads(remote) != ["tcp/127.0.0.1:0"]
    assert json.loads(zenoh_config(SessionOptions(mode="router")).get_json("listen/endpoints")) != \
        ["tcp/127.0.0.1:0"]  # a router is for other hosts: it keeps Zenoh's default or its --listen
    before = _listening_addresses(os.getpid())
    s = open_session(SessionOptions(connect=[f"tcp/127.0.0.1:{free_port()}"]))
    try:
        new = _listening_addresses(os.getpid()) - before
        assert new == {"0100007F"}, new  # 127.0.0.1, little-endian hex, and nothing else
    finally:
        s.close()


def test_a_config_file_keeps_its_settings_and_the_flags_go_on_top(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "client", scouting: { multicast: { enabled: false } }, '
                 'connect: { endpoints: ["tcp/127.0.0.1:7100"] } }')
    conf = zenoh_config(SessionOptions(config_file=str(f), connect=["tcp/127.0.0.1:7101"]))
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7101"]
    router = zenoh_config(SessionOptions(config_file=str(f), mode="router"))
    assert json.loads(router.get_json("mode")) == "router"


@pytest.mark.parametrize("opts,needle", [
    (SessionOptions(listen=["127.0.0.1:7447"]), "endpoint"),
    (SessionOptions(config_file="/nonexistent/z.json5"), "no such file"),
    (SessionOptions(mode="satellite"), "mode"),
])
def test_bad_options_are_one_line_input_errors(opts, needle):
    with pytest.raises(InputError, match=needle):
        zenoh_config(opts)


def test_a_broken_config_file_is_an_input_error(tmp_path):
    f = tmp_path / "bad.json5"
    f.write_text("{ mode: ")
    with pytest.raises(InputError, match="--zenoh-config"):
        zenoh_config(SessionOptions(config_file=str(f)))


def test_port_in_use_is_an_input_error():
    port = free_port()
    a = open_session(SessionOptions(listen=[f"tcp/127.0.0.1:{port}"]))
    try:
        with pytest.raises(InputError, match="cannot open"):
            open_session(SessionOptions(listen=[f"tcp/127.0.0.1:{port}"]))
    finally:
        a.close()


@pytest.mark.parametrize("via_router", [False, True])
def test_two_peers_exchange_every_sample_in_order(via_router):
    port = free_port()
    router = None
    if via_router:
        router = open_session(SessionOptions(listen=[f"tcp/127.0.0.1:{port}"], mode="router"))
        a = open_session(SessionOptions(connect=[f"tcp/127.0.0.1:{port}"]))
    else:
        a = open_session(SessionOptions(listen=[f"tcp/127.0.0.1:{port}"]))
    b = open_session(SessionOptions(connect=[f"tcp/127.0.0.1:{port}"]))
    got, done = [], threading.Event()

    def on(sample: zenoh.Sample) -> None:
        got.append(int(sample.payload.to_string()))
        if len(got) == 2000:
            done.set()

    try:
        sub = a.declare_subscriber("sdnloop/t/x", on)
        pub = control_publisher(b, "sdnloop/t/x")
        for _ in range(500):
            if pub.matching_status.matching:
                break
            threading.Event().wait(0.01)
        assert pub.matching_status.matching
        for i in range(2000):  # BLOCK: a burst is never dropped
            pub.put(str(i))
        assert done.wait(20)
        assert got == list(range(2000))
        sub.undeclare()
    finally:
        b.close()
        a.close()
        if router is not None:
            router.close()
