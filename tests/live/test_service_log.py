"""A service's log stream over real Zenoh sessions on loopback: signed, numbered batches, held while
no recorder listens and delivered in order when one comes; what never found a recorder is counted."""

from __future__ import annotations

import json
import threading
import time

import nacl.signing
from helpers import free_port, wait_for, wait_matching

from sdnloop.service.log_stream import ServiceLog
from sdnloop.session import SessionOptions, open_session
from sdnloop.wire import (
    CHAIN_START,
    Identity,
    Keyring,
    log_all_key,
    log_chain_hash,
    log_context,
    signature_failure,
    unpack_log,
)

T0 = 1_700_000_000.0


def test_batches_wait_for_a_recorder_and_arrive_in_order_signed():
    key = nacl.signing.SigningKey(b"s" * 32)
    signer = Identity("plant", 1, key).signer(log_context("loop1", T0, "plant"))
    verifier = Keyring({1: ("plant", key.verify_key)}).verifier("plant", log_context("loop1", T0, "plant"))
    port = free_port()
    service = open_session(SessionOptions(listen=[f"tcp/127.0.0.1:{port}"]))
    recorder = None
    try:
        log = ServiceLog(service, "loop1", "plant", batch_s=0.02, signer=signer)
        for i in range(50):  # no recorder anywhere yet: Zenoh alone would drop these
            log.emit("/run/event", kind="tick", detail=str(i), t=float(i))
            time.sleep(0.002)  # the records' pace, over several batches: not a wait
        # held, not sent: a count the log's own thread keeps, which sends no event (a poll)
        assert wait_for(lambda: log.unsent_batches > 0)
        got: list[bytes] = []
        all_in = threading.Event()

        def on_batch(sample) -> None:
            got.append(sample.payload.to_bytes())
            if unpack_log(got[-1])[0].final:  # the stream's last batch
                all_in.set()

        recorder = open_session(SessionOptions(connect=[f"tcp/127.0.0.1:{port}"]))
        sub = recorder.declare_subscriber(log_all_key("loop1"), on_batch)
        assert wait_matching(log._pub)  # a recorder listens: its publisher's matching listener says so
        for i in range(50, 60):
            log.emit("/run/event", kind="tick", detail=str(i), t=float(i))
        assert log.close()
        assert all_in.wait(10)
        sub.undeclare()
        numbers, details = [], []
        prev = CHAIN_START
        for payload in got:
            packet, sig, signed = unpack_log(payload)
            assert packet.loop == "loop1" and signature_failure(signed, sig, verifier) is None
            assert packet.prev == prev  # each batch links to the one before: a chain
            prev = log_chain_hash(signed)
            numbers.append(packet.batch)
            details += [json.loads(data)["detail"] for _, _, data in packet.records]
        assert numbers == list(range(len(numbers)))  # every batch, in order, none twice
        assert [unpack_log(p)[0].final for p in got] == [False] * (len(got) - 1) + [True]
        assert details == [str(i) for i in range(60)]
        assert log.unsent_batches == 0
    finally:
        if recorder is not None:
            recorder.close()
        service.close()


def test_what_never_finds_a_recorder_is_counted():
    service = open_session(SessionOptions(listen=[f"tcp/127.0.0.1:{free_port()}"]))
    try:
        log = ServiceLog(service, "loop1", "plant", batch_s=0.01)
        for i in range(5):
            log.emit("/run/event", kind="tick", detail=str(i), t=float(i))
            time.sleep(0.03)  # one record per batch (0.01 s): the pace, not a wait
        assert log.close()
        assert log.unsent_batches >= 1 and log.dropped_batches == 0
    finally:
        service.close()


def test_a_flood_of_queries_for_t0_costs_the_plant_no_signing_and_every_service_learns_it(tmp_path):
    """The plant signs its announcement (t0, the run id, its link key) once; every query is answered
    with those same bytes, so 2000 queries from an outsider cost it replies, not signatures, and a
    service asking meanwhile learns t0 (there is no budget for the flood to use up)."""
    import threading

    from sdnloop.service.key_exchange import KeyExchange
    from sdnloop.service.start import t0_from_plant
    from sdnloop.service.stop import StopFlag
    from sdnloop.wire import RunKeys, keys_all_key, keys_key, load_keys, new_keys

    new_keys(tmp_path)
    port = free_port()
    plant = open_session(SessionOptions(listen=[f"tcp/127.0.0.1:{port}"]))
    outsider = open_session(SessionOptions(connect=[f"tcp/127.0.0.1:{port}"]))
    service = open_session(SessionOptions(connect=[f"tcp/127.0.0.1:{port}"]))
    keys = load_keys(tmp_path, "plant")
    announcer = KeyExchange(plant, RunKeys("loop1", T0, ["plant"], 2, keys.identity, keys.keyring))
    querier = outsider.declare_querier(keys_key("loop1", "plant"))  # matched once the queryable reached it
    assert wait_matching(querier)
    querier.undeclare()
    answers: list[bytes] = []

    def flood() -> None:
        end = time.monotonic() + 20  # bounded in count and time
        for _ in range(2000):
            if time.monotonic() > end:
                break
            for reply in outsider.get(keys_all_key("loop1"), timeout=0.5):
                if reply.ok is not None:
                    answers.append(reply.ok.payload.to_bytes())

    flooder = threading.Thread(target=flood)
    try:
        flooder.start()
        learner = KeyExchange(service, RunKeys("loop1", None, ["controller"], 2,
                                               load_keys(tmp_path, "controller").identity, keys.keyring))
        assert t0_from_plant(learner, StopFlag(install=False), timeout_s=20) == T0
        assert learner.keys.run_id == announcer.keys.run_id
        flooder.join(30)
        assert len(answers) >= 1000 and len(set(answers)) == 1  # one signing, the same bytes for all
        learner.close()
        announcer.close()
    finally:
        flooder.join(30)
        for s in (service, outsider, plant):
            s.close()


def test_the_recorders_batch_window_takes_overtaken_batches_once_and_refuses_old_ones():
    from sdnloop.log.recorder_core import BATCH_WINDOW, _admit_batch, _replayed

    state = None
    for b in (0, 1, 3, 2, 5):  # 2 overtaken by 3: still taken
        assert not _replayed(state, b)
        state = _admit_batch(state, b)
    assert _replayed(state, 2) and _replayed(state, 5)  # each once
    state = _admit_batch(state, 5 + BATCH_WINDOW)
    assert _replayed(state, 4) and not _replayed(state, 6 + BATCH_WINDOW)  # too old; new
    assert len(state[1]) <= BATCH_WINDOW
