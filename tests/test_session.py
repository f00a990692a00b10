"""sdnloop.session: configs that say what is wrong, and sessions that really talk on loopback."""

import json
import threading

import pytest
import zenoh

from sdnloop.errors import InputError
from sdnloop.session import SessionOptions, control_publisher, open_session, zenoh_config


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_default_config_is_a_peer_without_multicast_and_with_the_given_endpoints():
    conf = zenoh_config(SessionOptions(listen=["tcp/127.0.0.1:7001"], connect=["tcp/127.0.0.1:7002"]))
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7001"]
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7002"]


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
