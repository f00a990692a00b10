"""``sdnloop demo --ros2 ROUTER``: the loop as ROS 2 topics in rmw_zenoh's conventions, seen by an
independent rmw_zenoh client (``zenoh-ros2-sdk``: its subscribers, which build the data key from the
topic, the DDS type name and the type hash they compute from the .msg files; its liveliness
discovery, as ``ros2 topic info -v``; its attachment parser), never by the project's own code.

Every message a ROS 2 subscriber gets equals its record in the run's log (``tests/bags.py``: the
form the sdnloop_msgs .msg files document, the stamp the record's log time).
"""

from __future__ import annotations

import dataclasses
import json
import signal
import threading
from pathlib import Path

import pytest
from bags import PACKAGE_DIR, expected, plain
from helpers import PAPER_TOML, demo, spawn, wait_line
from zenoh_ros2_sdk import ROS2Subscriber, discovery
from zenoh_ros2_sdk.attachment import Attachment
from zenoh_ros2_sdk.session import ZenohSession
from zenoh_ros2_sdk.utils import get_type_hash

from sdnloop.session import free_port

TIME = ("builtin_interfaces/msg/Time", "int32 sec\nuint32 nanosec\n")
TOPICS = {"/plant/state": "PlantState", "/controller/command": "ControllerCommand",
          "/flow_1/shaped": "FlowShaped", "/actuator/arrival": "ActuatorArrival",
          "/actuator/apply": "ActuatorApply"}


@pytest.fixture
def router():
    port = free_port()
    proc = spawn("router", "--listen", f"tcp/127.0.0.1:{port}", stderr=-1)
    wait_line(proc, "listening on", name="the router")
    yield port
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=30)


def _topic_info(topic: str, router: int, run: threading.Thread):
    """The rmw_zenoh client library's ``get_topic_info`` of ``topic``, asked until it answers, for as
    long as the demo ``run`` runs (at most ten times)."""
    for _ in range(10):
        info = discovery.get_topic_info(topic, domain_id=0, router_ip="127.0.0.1", router_port=router,
                                        verbose=True, timeout=2.0)
        if info is not None or not run.is_alive():
            return info
    return None


def test_ros2_tools_see_the_loop_and_every_message_is_its_record(router, tmp_path):
    sdk = ZenohSession.get_instance("127.0.0.1", router)  # the client's one session of this process
    sdk.register_message_type(TIME[1], TIME[0])  # the stamp's type, which its empty store lacks
    got: dict[str, list[dict]] = {t: [] for t in TOPICS}
    attachments: dict[str, list[Attachment]] = {}
    first = {t: threading.Event() for t in TOPICS}  # a topic's publisher is declared at its first record
    hashes = {}
    subs = []
    for topic, name in TOPICS.items():
        msg_type = f"sdnloop_msgs/msg/{name}"
        text = (PACKAGE_DIR / "msg" / f"{name}.msg").read_text(encoding="utf-8")
        hashes[topic] = get_type_hash(msg_type, msg_definition=text, dependencies=dict([TIME]))

        def on_message(msg, topic=topic):
            got[topic].append(plain(dataclasses.asdict(msg)))
            first[topic].set()

        subs.append(ROS2Subscriber(topic=topic, msg_type=msg_type, callback=on_message, msg_definition=text,
                                   router_ip="127.0.0.1", router_port=router, type_hash=hashes[topic]))

    def on_sample(sample):  # the raw puts, for their attachments
        topic = "/" + str(sample.key_expr).split("/", 1)[1].rsplit("/", 2)[0]
        attachments.setdefault(topic, []).append(Attachment.from_bytes(sample.attachment.to_bytes()))

    raw = sdk.session.declare_subscriber("0/**", on_sample)
    out = tmp_path / "run.mcap"
    result: dict = {}
    args = ("--scenario", str(PAPER_TOML), "--steps", "600", "--time-scale", "0.01", "--seed", "3",
            "--out", str(out), "--no-plot", "--ros2", f"tcp/127.0.0.1:{router}")
    run = threading.Thread(target=lambda: result.update(r=demo(*args)))
    run.start()
    try:
        for topic in ("/plant/state", "/actuator/apply"):
            assert first[topic].wait(60), f"no ROS 2 message on {topic} within 60 s"
        # while the loop runs (6 s of periods), as `ros2 topic info -v` would ask; asked again while
        # it runs if a busy host let a query's 2 s go by unanswered
        info = {t: _topic_info(t, router, run) for t in ("/plant/state", "/actuator/apply")}
    finally:
        run.join(120)
    r = result["r"]
    assert r.returncode == 0, r.stderr.decode()[-2000:]
    raw.undeclare()
    for sub in subs:
        sub.close()
    sdk.close()  # the next test's client opens its own, to its own router

    for topic, node in (("/plant/state", "sdnloop_plant"), ("/actuator/apply", "sdnloop_actuator")):
        pubs = info[topic].publishers
        assert [(p.node_name, p.topic_type, p.type_hash) for p in pubs] == \
            [(node, f"sdnloop_msgs/msg/{TOPICS[topic]}", hashes[topic])], topic
    want = expected(out)

    def order(m: dict) -> tuple:
        return m["_time"], m["seq"]

    for topic in TOPICS:
        mine = sorted(want[topic], key=order)
        stamped = [{**m, "_time": m["stamp"]["sec"] * 10**9 + m["stamp"]["nanosec"]} for m in got[topic]]
        assert sorted(stamped, key=order) == mine, topic  # every record, once, its stamp its log time
        sent = attachments[topic]
        assert [a.sequence_id for a in sent] == list(range(1, len(mine) + 1)), topic
        assert sorted(a.timestamp_ns for a in sent) == [m["_time"] for m in mine], topic
        assert {len(a.gid) for a in sent} == {16}, topic
    assert len(got["/actuator/apply"]) == 600 and json.loads(r.stdout)["log"] == str(out)
    assert Path(out).exists()
