"""RunLogWriter and read_run on real MCAP files, cross-checked with the plain ``mcap`` library."""

from __future__ import annotations

import json
import random
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from helpers import REPO_ENV, paper_scenario, wait_for
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_ros2.decoder import DecoderFactory
from overstay import FAULTHANDLER_ENV, communicate_or_dump

from sdnloop.errors import LogError
from sdnloop.log import (
    TOPIC_APPLY,
    TOPIC_EVENT,
    TOPIC_META,
    TOPIC_STATE,
    RunLogWriter,
    Sequencer,
    flow_topic,
    make_meta,
    read_run,
)
from sdnloop.log.scan import scan_file
from sdnloop.scenario import scenario_from_dict

PAPER = paper_scenario()
T0 = 1_800_000_000_000_000_000


def meta():
    return make_meta(scenario_from_dict(PAPER), loop="loop1", seed=1, t0=T0 / 1e9, time_scale=0.01)


def write_small_run(path, steps=50, **kw):
    seq = Sequencer()
    with RunLogWriter(path, **kw) as w:
        w.write(TOPIC_META, meta(), T0)
        for k in range(steps):
            tk = T0 + k * 10_000_000
            w.write(TOPIC_STATE, seq.make(TOPIC_STATE, k=k, t=float(k), x=[2.0 * 0.5**k]), tk)
            for flow in (1, 2):
                lost = (k + flow) % 5 == 0
                w.write(flow_topic(flow), seq.make(flow_topic(flow), k=k, flow=flow, t_in=float(k),
                                                   delay=None if lost else 0.25 * flow,
                                                   t_out=None if lost else k + 0.25 * flow), tk + 1000)
            w.write(TOPIC_APPLY, seq.make(TOPIC_APPLY, k=k, t_deadline=k + 2.0, t_applied=k + 2.0,
                                          applied=True, flow=1, u=[-0.7 * k]), tk + 20_000_000)
    return path


def test_round_trip(tmp_path):
    log = read_run(write_small_run(tmp_path / "run.mcap"))
    assert log.complete
    assert log.counts == {TOPIC_META: 1, TOPIC_STATE: 50, TOPIC_APPLY: 50, "/flow/1/shaped": 50,
                          "/flow/2/shaped": 50}
    assert log.meta == meta()
    assert log.scenario() == scenario_from_dict(PAPER)
    states = log.records(TOPIC_STATE)
    assert [s.k for s in states] == list(range(50))
    assert states[3].x == [2.0 * 0.5**3]
    assert log.topic(TOPIC_STATE).log_time_ns[3] == T0 + 3 * 10_000_000
    assert log.topic(TOPIC_STATE).publish_time_ns[3] == T0 + 3 * 10_000_000
    assert list(log.flows()) == [1, 2]
    delays = log.flows()[1].column("delay")
    assert np.isnan(delays[4]) and delays[0] == 0.25
    assert log.topic(TOPIC_STATE).column("x").shape == (50, 1)
    assert log.topic(TOPIC_APPLY).dicts()[2] == {"seq": 2, "k": 2, "t_deadline": 4.0, "t_applied": 4.0,
                                                 "applied": True, "flow": 1, "u": [-1.4]}
    assert all(g["missing"] == 0 and g["duplicates"] == 0 for g in log.seq_gaps().values())
    assert log.duration_s == pytest.approx(49 * 0.01 + 0.02)
    assert len(log.topic("/never/written")) == 0


def test_plain_mcap_library_reads_it_cdr_with_ros2msg_and_json_with_jsonschema(tmp_path):
    path = write_small_run(tmp_path / "run.mcap", steps=20)
    cdr = DecoderFactory()  # an independent ROS 2 decoder, from the schema text the file holds
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == 1 + 20 * 4
        for ch in summary.channels.values():
            encodings = (ch.message_encoding, summary.schemas[ch.schema_id].encoding)
            assert encodings == (("json", "jsonschema") if ch.topic == TOPIC_META else ("cdr", "ros2msg"))
            assert ch.metadata["source"] == "main"
        n = 0
        numbers = []
        for schema, channel, message in reader.iter_messages():
            if channel.message_encoding == "cdr":
                decoded = cdr.decoder_for("cdr", schema)(message.data)
                body = {name: getattr(decoded, name) for name in decoded.__slots__}
                props = [line.split()[1] for line in schema.data.decode().splitlines()
                         if line and not line.startswith("#")]
                assert list(body) == props and schema.name.startswith("sdnloop/")
            else:
                body = json.loads(message.data)
                props = json.loads(schema.data)["properties"]
            assert set(body) <= set(props) and "seq" in body
            numbers.append(message.sequence)
            n += 1
        assert n == 81 and sorted(numbers) == list(range(n))  # each its number in the file


def test_sources_get_their_own_channels_and_merge_by_log_time(tmp_path):
    path = tmp_path / "merged.mcap"
    with RunLogWriter(path, source="recorder") as w:
        w.write(TOPIC_META, meta(), T0)
        w.write(TOPIC_EVENT, {"seq": 0, "kind": "start", "t": 0.0}, T0 + 30, source="actuator")
        w.write(TOPIC_EVENT, {"seq": 0, "kind": "start", "t": 0.0}, T0 + 10, source="controller")
        w.write(TOPIC_EVENT, {"seq": 1, "kind": "stop", "t": 5.0}, T0 + 50, source="controller")
        w.write(TOPIC_EVENT, {"seq": 1, "kind": "alarm", "t": 4.0}, T0 + 40, source="actuator")
    log = read_run(path)
    events = log.topic(TOPIC_EVENT)
    assert list(events.log_time_ns - T0) == [10, 30, 40, 50]
    assert events.sources == ["controller", "actuator", "actuator", "controller"]
    assert [e.kind for e in events] == ["start", "start", "alarm", "stop"]
    assert log.topic(TOPIC_META).sources == ["recorder"]
    assert all(g["missing"] == 0 for g in log.seq_gaps().values())


def test_sequence_gaps_and_duplicates_are_reported(tmp_path):
    path = tmp_path / "gaps.mcap"
    with RunLogWriter(path) as w:
        w.write(TOPIC_META, meta(), T0)
        for s in (0, 1, 3, 4, 4, 7):
            w.write(TOPIC_STATE, {"seq": s, "k": s, "t": float(s), "x": [0.0]}, T0 + s)
    gaps = read_run(path).seq_gaps()[f"{TOPIC_STATE}@main"]
    assert gaps["missing"] == 3 and gaps["first_missing"] == [2, 5, 6] and gaps["duplicates"] == 1


def test_timed_flush_puts_records_on_disk_without_further_writes(tmp_path):
    path = tmp_path / "flushing.mcap"
    w = RunLogWriter(path, flush_interval_s=0.1)
    try:
        w.write(TOPIC_META, meta(), T0)
        w.write(TOPIC_STATE, {"seq": 0, "k": 0, "t": 0.0, "x": [1.0]}, T0)
        # the file the writer's thread flushes sends no event: a poll
        wait_for(lambda: scan_file(str(path), strict=False).message_count >= 2, timeout=5.0)
        found = scan_file(str(path), strict=False).message_count
        assert found == 2, "the background flusher did not write the chunk"
    finally:
        w.close()


def test_without_timed_flush_records_wait_in_memory(tmp_path):
    path = tmp_path / "buffered.mcap"
    w = RunLogWriter(path, flush_interval_s=None)
    try:
        w.write(TOPIC_META, meta(), T0)
        time.sleep(0.3)  # not a wait: three timed flushes' time (0.1 s above), in which one would show
        assert scan_file(str(path), strict=False).message_count == 0
        w.flush()
        assert scan_file(str(path), strict=False).message_count == 1
    finally:
        w.close()
    assert read_run(path).counts == {TOPIC_META: 1}


def test_close_is_idempotent_and_write_after_close_fails(tmp_path):
    path = tmp_path / "closed.mcap"
    w = RunLogWriter(path)
    w.write(TOPIC_META, meta(), T0)
    w.close()
    w.close()
    assert w.closed
    with pytest.raises(LogError, match="write after close"):
        w.write(TOPIC_EVENT, {"seq": 0, "kind": "x", "t": 0.0})
    assert read_run(path).counts == {TOPIC_META: 1}


def test_context_manager_finalises_on_an_exception(tmp_path):
    path = tmp_path / "raised.mcap"
    with pytest.raises(KeyboardInterrupt), RunLogWriter(path) as w:
        w.write(TOPIC_META, meta(), T0)
        raise KeyboardInterrupt
    assert read_run(path).complete


def test_close_from_a_signal_handler_during_writes_leaves_a_valid_file(tmp_path):
    """The handler lands at a random point of a write: a write that returned is in the file, and one
    that raised is not (the handler may fall between the write's own check and its hand-over)."""
    rng = random.Random(11)
    landed_among_writes = 0
    for trial in range(100):  # with the check before the hand-over alone, about 1 in 20 miscounted
        path = tmp_path / f"signalled{trial % 3}.mcap"
        w = RunLogWriter(path, flush_interval_s=0.05)
        previous = signal.signal(signal.SIGALRM, lambda *_, w=w: w.close())
        written = 0
        try:
            w.write(TOPIC_META, meta(), T0)
            signal.setitimer(signal.ITIMER_REAL, rng.uniform(0.005, 0.03))
            for k in range(2_000_000):  # bounded; the alarm closes the writer long before
                try:
                    w.write(TOPIC_STATE, {"seq": k, "k": k, "t": float(k), "x": [1.0]}, T0 + k)
                except LogError:
                    break
                written += 1
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, previous)
            w.close()
        # (a host that stalls this process past the alarm lets it land before the first write)
        assert w.closed and 0 <= written < 2_000_000
        landed_among_writes += written > 0
        log = read_run(path)
        assert len(log.topic(TOPIC_STATE)) == written, f"trial {trial}"  # every accepted write, no other
    assert landed_among_writes >= 50  # the handler did land among the writes, as the test is for


def test_concurrent_writers_threads(tmp_path):
    path = tmp_path / "threads.mcap"
    with RunLogWriter(path, flush_interval_s=0.01) as w:
        w.write(TOPIC_META, meta(), T0)

        def work(source):
            for s in range(500):
                w.write(TOPIC_EVENT, {"seq": s, "kind": "tick", "t": float(s)}, T0 + s, source=source)

        threads = [threading.Thread(target=work, args=(f"s{i}",)) for i in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=30)
    log = read_run(path)
    assert len(log.topic(TOPIC_EVENT)) == 2000
    assert all(g["missing"] == 0 and g["duplicates"] == 0 for g in log.seq_gaps().values())


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_compressions(tmp_path, compression):
    log = read_run(write_small_run(tmp_path / f"{compression}.mcap", steps=5, compression=compression))
    assert log.counts[TOPIC_STATE] == 5


def test_fsync_mode_writes_the_same_log(tmp_path):
    a = read_run(write_small_run(tmp_path / "a.mcap", steps=5, fsync=True, flush_interval_s=0.01))
    b = read_run(write_small_run(tmp_path / "b.mcap", steps=5))
    assert a.records(TOPIC_APPLY) == b.records(TOPIC_APPLY) and a.meta == b.meta


def test_writer_argument_errors(tmp_path):
    with pytest.raises(LogError, match="flush_interval_s"):
        RunLogWriter(tmp_path / "x.mcap", flush_interval_s=0)
    with pytest.raises(LogError, match="compression"):
        RunLogWriter(tmp_path / "x.mcap", compression="gzip")
    with pytest.raises(LogError, match="cannot create"):
        RunLogWriter(tmp_path / "no" / "such" / "dir.mcap")
    with RunLogWriter(tmp_path / "y.mcap") as w:
        with pytest.raises(LogError, match="/plant/state: k"):
            w.write(TOPIC_STATE, {"seq": 0, "k": "0", "t": 0.0, "x": [1.0]})
        for bad in (-1, 2**63):
            with pytest.raises(LogError, match="log and publish times"):
                w.write(TOPIC_STATE, {"seq": 0, "k": 0, "t": 0.0, "x": [1.0]}, bad)


# -- reader errors ---------------------------------------------------------------------------------

def _foreign(path, library="someone-else/1.0", topic="/plant/state", encoding="json",
             data=b'{"seq":0,"k":0,"t":0.0,"x":[1.0]}'):
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library=library)
        sid = w.register_schema("s", "jsonschema", b"{}")
        cid = w.register_channel(topic, encoding, sid)
        w.add_message(cid, T0, data, T0)
        w.finish()
    return path


def test_reader_errors_are_one_line_log_errors(tmp_path):
    (tmp_path / "empty.mcap").write_bytes(b"")
    (tmp_path / "text.mcap").write_text("hello")
    cases = {
        tmp_path / "missing.mcap": "no such file",
        tmp_path: "is a directory",
        tmp_path / "empty.mcap": "not an MCAP file",
        tmp_path / "text.mcap": "not an MCAP file",
        _foreign(tmp_path / "foreign.mcap"): "not an sdnloop run log",
        _foreign(tmp_path / "cbor.mcap", library="sdnloop/0", encoding="cbor"): "message encoding 'cbor'",
        _foreign(tmp_path / "bad.mcap", library="sdnloop/0", data=b'{"seq":0,"k":"x","t":0,"x":[]}'):
            "/plant/state message 0",
        _foreign(tmp_path / "nometa.mcap", library="sdnloop/0"): "no /run/meta",
        _foreign(tmp_path / "wrongflow.mcap", library="sdnloop/0", topic="/flow/2/shaped",
                 data=b'{"seq":0,"k":0,"flow":1,"t_in":0,"delay":null,"t_out":null}'):
            "flow 1 on the topic of flow 2",
    }
    for path, message in cases.items():
        with pytest.raises(LogError) as info:
            read_run(path)
        assert message in str(info.value), (path, str(info.value))
        assert "\n" not in str(info.value)


def test_unknown_topics_are_kept_aside(tmp_path):
    path = _foreign(tmp_path / "extra.mcap", library="sdnloop/0", topic="/recorder/stats", data=b'{"a": 1}')
    log = read_run(path, require_meta=False)
    assert log.unknown_topics == {"/recorder/stats": 1} and log.topics == {}


def test_an_unfinished_file_needs_recover_or_allow_incomplete(tmp_path):
    full = write_small_run(tmp_path / "run.mcap", steps=200, flush_interval_s=None, chunk_size=2000)
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(LogError, match="recover"):
        read_run(cut)
    partial = read_run(cut, allow_incomplete=True)
    assert not partial.complete
    states = partial.topic(TOPIC_STATE)
    assert 0 < len(states) < 200
    assert [s.k for s in states] == list(range(len(states)))  # a prefix, in order


def test_every_single_byte_corruption_is_detected(tmp_path):
    """DataEnd's data CRC, the summary CRC and chunk CRCs cover every byte of the file."""
    data = write_small_run(tmp_path / "run.mcap", steps=3).read_bytes()
    bad = tmp_path / "bad.mcap"
    rng = np.random.default_rng(5)
    positions = sorted(set(rng.integers(0, len(data), 300).tolist()) | {0, 8, len(data) - 1, len(data) - 20})
    for pos in positions:
        mutated = bytearray(data)
        mutated[pos] ^= 0x5A
        bad.write_bytes(bytes(mutated))
        with pytest.raises(LogError):
            read_run(bad)


def test_reading_from_a_pipe_needs_no_seeking(tmp_path):
    path = write_small_run(tmp_path / "run.mcap", steps=10)
    reader = subprocess.Popen(["cat", str(path)], stdout=subprocess.PIPE)
    try:
        assert not reader.stdout.seekable()  # type: ignore[union-attr]
        log = read_run(reader.stdout)  # type: ignore[arg-type]
    finally:
        reader.stdout.close()  # type: ignore[union-attr]
        reader.wait(timeout=10)
    assert log.counts[TOPIC_STATE] == 10 and log.complete


def test_columns_of_ragged_vectors_do_not_raise(tmp_path):
    path = tmp_path / "ragged.mcap"
    with RunLogWriter(path) as w:
        w.write(TOPIC_META, meta(), T0)
        w.write(TOPIC_STATE, {"seq": 0, "k": 0, "t": 0.0, "x": [1.0]}, T0)
        w.write(TOPIC_STATE, {"seq": 1, "k": 1, "t": 1.0, "x": [1.0, 2.0]}, T0 + 1)
    x = read_run(path).topic(TOPIC_STATE).column("x")
    assert x.dtype == object and x[1] == [1.0, 2.0]


SIGTERM_CHILD = """
import signal, sys, time
from sdnloop.log import RunLogWriter, TOPIC_STATE
w = RunLogWriter(sys.argv[1], flush_interval_s=60.0)  # nothing would reach the disk without close()
def stop(*_):
    w.close()
    sys.exit(0)
signal.signal(signal.SIGTERM, stop)
k = 0
while k < 10_000_000:
    w.write(TOPIC_STATE, {"seq": k, "k": k, "t": float(k), "x": [1.0]})
    if k == 20_000:  # a backlog in memory, and it goes on writing
        print("ready", flush=True)
    k += 1
"""


def test_sigterm_handler_that_closes_finalises_a_real_process_log(tmp_path):
    path = tmp_path / "term.mcap"
    env = REPO_ENV
    child = subprocess.Popen([sys.executable, "-c", SIGTERM_CHILD, str(path)], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, env=env)
    try:
        assert child.stdout.readline().strip() == "ready", child.stderr.read()  # type: ignore[union-attr]
        child.send_signal(signal.SIGTERM)  # while it writes, with a backlog in memory
        assert child.wait(timeout=30) == 0, child.stderr.read()  # type: ignore[union-attr]
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(timeout=10)
    states = read_run(path, require_meta=False).topic(TOPIC_STATE)
    assert len(states) > 20_000
    assert [s.seq for s in states] == list(range(len(states)))


CLOSE_RACE_CHILD = """
import signal, sys, time
from sdnloop.log import RunLogWriter, TOPIC_STATE
w = RunLogWriter(sys.argv[1], flush_interval_s=60.0)
def stop(*_):
    w.close()  # often while the main thread below is itself waiting in close()
    sys.exit(0)
signal.signal(signal.SIGTERM, stop)
for k in range(30_000):
    w.write(TOPIC_STATE, {"seq": k, "k": k, "t": float(k), "x": [1.0]})
w.close()  # writes the backlog (about 0.1 s here)
print("closing", flush=True)
sys.stdin.readline()  # the test's go: from here until its SIGTERM, this process spins
end = time.monotonic() + 30
while time.monotonic() < end:  # bounded; the SIGTERM ends it
    w.close()  # returns at once: nearly all the time goes to its wait on the closed writer
"""


def test_close_from_a_signal_handler_while_the_main_thread_is_in_close(tmp_path):
    """A handler's close() lands at a random instant of the main thread's own close(): neither may
    wait for the other (a lock held by the interrupted wait would hang the process). The children
    start together but spin one at a time (each from the test's go on its stdin until its SIGTERM):
    eight spinning at once would take the machine from every other test for seconds."""
    env = REPO_ENV
    rng = random.Random(7)
    paths = [tmp_path / f"race{i}.mcap" for i in range(8)]
    children = [subprocess.Popen([sys.executable, "-c", CLOSE_RACE_CHILD, str(p)], stdin=subprocess.PIPE,
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
                for p in paths]
    try:
        for i, child in enumerate(children):
            assert child.stdout.readline().strip() == "closing", child.stderr.read()  # type: ignore[union-attr]
            child.stdin.write("go\n")  # type: ignore[union-attr]
            child.stdin.flush()  # type: ignore[union-attr]
            time.sleep(rng.uniform(0.0, 0.2))  # not a wait: a random instant of its close() loop
            child.send_signal(signal.SIGTERM)
            try:
                code = child.wait(timeout=30)
            except subprocess.TimeoutExpired:
                pytest.fail(f"child {i} hung after SIGTERM during close()")
            assert code == 0, child.stderr.read()  # type: ignore[union-attr]
    finally:
        for child in children:
            if child.poll() is None:
                child.kill()
                child.wait(timeout=10)
    for p in paths:
        states = read_run(p, require_meta=False).topic(TOPIC_STATE)
        assert [s.seq for s in states] == list(range(30_000))


def _run_child(code: str, *args: str, signal_after_ready: int | None = None) -> subprocess.CompletedProcess:
    env = {**FAULTHANDLER_ENV, "PYTHONPATH": REPO_ENV["PYTHONPATH"]}
    child = subprocess.Popen([sys.executable, "-c", code, *args], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, env=env)
    try:
        if signal_after_ready is not None:
            assert child.stdout.readline().strip() == "ready"  # type: ignore[union-attr]
            child.send_signal(signal_after_ready)  # it goes on writing after "ready": mid-write
        out, err = communicate_or_dump(child, 60, "the child")
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(timeout=10)
    return subprocess.CompletedProcess(child.args, child.returncode, out, err)


UNCLOSED_CHILD = """
import signal, sys
from sdnloop.log import RunLogWriter, TOPIC_STATE
# Ctrl-C as in a terminal, even if this test runs in the background (which inherits SIGINT ignored)
signal.signal(signal.SIGINT, signal.default_int_handler)
w = RunLogWriter(sys.argv[1], flush_interval_s=60.0)
for k in range(10_000_000):
    w.write(TOPIC_STATE, {"seq": k, "k": k, "t": float(k), "x": [1.0]})
    if k == 200:
        print("ready", flush=True)
    if k == 1000 and sys.argv[2] == "exit":
        sys.exit(0)  # never closes the writer
"""


@pytest.mark.parametrize("how", ["exit", "ctrl-c"])
def test_a_writer_never_closed_still_ends_valid(tmp_path, how):
    """Normal exit without close(), or an unhandled KeyboardInterrupt mid-write: the writer thread
    finishes the file at interpreter exit, with every record write() accepted."""
    path = tmp_path / f"{how}.mcap"
    out = _run_child(UNCLOSED_CHILD, str(path), how,
                     signal_after_ready=signal.SIGINT if how == "ctrl-c" else None)
    if how == "exit":
        assert out.returncode == 0, out.stderr
    else:
        assert "KeyboardInterrupt" in out.stderr
    states = read_run(path, require_meta=False).topic(TOPIC_STATE)
    assert len(states) > 200 and [s.seq for s in states] == list(range(len(states)))
    if how == "exit":
        assert len(states) == 1001


FULL_DISK_CHILD = """
import resource, signal, sys
from sdnloop.errors import LogError
from sdnloop.log import RunLogWriter, TOPIC_STATE
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG instead
resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, 20_000))
w = RunLogWriter(sys.argv[1], flush_interval_s=0.01, compression="none")
try:
    for k in range(1_000_000):
        w.write(TOPIC_STATE, {"seq": k, "k": k, "t": float(k), "x": [1.0]})
        if k % 100 == 0:
            w.flush()
except LogError as exc:
    print("LogError", k, exc)
try:
    w.close()
except LogError as exc:
    print("close LogError", exc)
"""


def test_a_full_disk_is_a_log_error_not_a_hang(tmp_path):
    path = tmp_path / "full.mcap"
    out = _run_child(FULL_DISK_CHILD, str(path))
    assert out.returncode == 0, out.stderr
    assert "LogError" in out.stdout and "writing the log failed" in out.stdout, out.stdout
    assert path.stat().st_size <= 20_000
    fixed = tmp_path / "fixed.mcap"
    from sdnloop.log.recover import recover

    assert recover(path, fixed).records > 0
    assert len(read_run(fixed, require_meta=False).topic(TOPIC_STATE)) > 0


def test_a_damaged_data_end_record_is_detected_not_skipped_as_unknown(tmp_path):
    """DataEnd carries the data section's CRC: were its opcode damaged, a reader that skips unknown
    records (as the MCAP spec lets it) would never check that CRC. The spec requires DataEnd, so its
    absence before the footer is corruption."""
    data = bytearray(write_small_run(tmp_path / "run.mcap", steps=3).read_bytes())
    summary_start = int.from_bytes(data[-28:-20], "little")  # footer: summary start, offset, crc
    data_end = summary_start - 13  # DataEnd: opcode, u64 length 4, u32 crc
    assert data[data_end] == 0x0F
    data[data_end] ^= 0x5A
    (tmp_path / "bad.mcap").write_bytes(bytes(data))
    with pytest.raises(LogError, match="DataEnd"):
        read_run(tmp_path / "bad.mcap")
