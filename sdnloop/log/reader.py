"""Read a run log back: the meta record and every topic's records as contract models.

The log records the paper's loop (Section III-A) per :mod:`sdnloop.log.contract`. :func:`read_run`
scans the file linearly (:mod:`sdnloop.log.scan`; no seeking, no summary needed), validates every
message against its topic's model (decoding a CDR record validates it; JSON records, and every
record of a log of ``sdnloop-log/2``, go through pydantic) and sorts each topic by log time.
Anything that is not a finished sdnloop run log (missing, not MCAP, written by another program,
corrupt, unfinished) is one :class:`~sdnloop.errors.LogError` line; ``allow_incomplete=True`` reads
what a killed writer left.

For speed (``sdnloop check`` reads >= 100k records/s) each topic also offers its records as dicts
(:meth:`TopicLog.dicts`) and numpy columns (:meth:`TopicLog.column`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, BinaryIO

import numpy as np
from pydantic import BaseModel, ValidationError
from pydantic_core import from_json

from sdnloop.cdr import CdrError
from sdnloop.errors import InputError, LogError, require
from sdnloop.log.contract import (
    MESSAGE_ENCODING,
    TOPIC_EVENT,
    TOPIC_META,
    FlowShaped,
    RunMeta,
    describe_validation_error,
    flow_of_topic,
    model_for_topic,
    record_list_adapter,
    row_list_adapter,
)
from sdnloop.log.loops import loops_in, only_loop
from sdnloop.log.records_cdr import (
    CDR_MESSAGE_ENCODING,
    RecordCodec,
    codec_of,
    message_encoding_of,
    model_of_row,
)
from sdnloop.log.scan import ScanResult, scan_file
from sdnloop.scenario import scenario_from_dict
from sdnloop.wire import role_of_source

LIBRARY_PREFIX = "sdnloop/"


@dataclass
class TopicLog:
    """One topic's records, sorted by log time (ties in file order), with parallel arrays.

    ``rows`` are the validated records as they were read: plain dicts for the record models without
    defaults (see :func:`sdnloop.log.contract.row_list_adapter`), else models. ``records`` (the
    models) are built from them on first use: ``sdnloop check`` works on columns and never needs them.
    """

    topic: str
    model: type[BaseModel] | None
    rows: list[Any] = field(repr=False)
    log_time_ns: np.ndarray
    publish_time_ns: np.ndarray
    sources: list[str]
    payloads: list[bytes] = field(repr=False)
    #: each record's MCAP sequence (its message's number in the file)
    sequences: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64), repr=False)
    #: the payloads are CDR (a hot topic of sdnloop-log/3), else JSON
    cdr: bool = False

    def __len__(self) -> int:
        return len(self.rows)

    def __iter__(self):
        return iter(self.records)

    @cached_property
    def records(self) -> list[Any]:
        """The records as contract models (already validated: built without validating twice)."""
        if self.model is None or not self.rows or not isinstance(self.rows[0], dict):
            return list(self.rows)
        model = self.model
        return [model_of_row(model, dict(r)) for r in self.rows]  # type: ignore[arg-type]

    def dicts(self) -> list[dict[str, Any]]:
        """The records as plain dicts, straight from their bytes (JSON, or CDR with every field)."""
        return self._dicts

    @cached_property
    def _dicts(self) -> list[dict[str, Any]]:
        if self.cdr:
            return [dict(r) for r in self.rows]
        return [from_json(p) for p in self.payloads]

    def to_pandas(self):  # -> pandas.DataFrame
        """The records as a :class:`pandas.DataFrame`: one row per record, one column per field,
        beside ``log_time_ns`` and ``source`` (the stream that wrote it); vectors stay lists.

        Raises
        ------
        MissingDependency
            pandas is not installed.
        """
        pd = require("pandas", "pandas", "to_pandas")
        frame = pd.DataFrame.from_records(self.dicts())
        frame.insert(0, "log_time_ns", self.log_time_ns)
        frame.insert(1, "source", self.sources)
        return frame

    def column(self, name: str, dtype: Any = None) -> np.ndarray:
        """Field ``name`` of every record as an array.

        Vectors give a 2-D array (an object array if their lengths differ); numbers with nulls give
        floats with NaN for null.
        """
        if self.model is None:
            values = [d.get(name) for d in self.dicts()]
        elif self.rows and isinstance(self.rows[0], dict):
            values = [r[name] for r in self.rows]
        else:
            values = [getattr(r, name) for r in self.rows]
        scalars = not any(isinstance(v, list) for v in values)
        if dtype is None and scalars and any(v is None for v in values):
            return np.array([np.nan if v is None else v for v in values], dtype=float)
        try:
            return np.array(values, dtype=dtype)
        except (ValueError, TypeError):  # ragged vectors (a corrupt log): one object per record
            out = np.empty(len(values), dtype=object)
            out[:] = values
            return out


@dataclass
class RunLog:
    """A run: ``meta`` (the ``/run/meta`` record), ``topics`` (name -> :class:`TopicLog`)."""
    path: str
    meta: RunMeta | None
    topics: dict[str, TopicLog]
    complete: bool
    library: str
    seq_by_source: dict[tuple[str, str], np.ndarray]
    unknown_topics: dict[str, int]
    scan: ScanResult = field(repr=False)

    def topic(self, name: str) -> TopicLog:
        """The records of ``name`` (empty if the log has none)."""
        found = self.topics.get(name)
        if found is None:
            empty = np.zeros(0, np.int64)
            return TopicLog(name, model_for_topic(name), [], empty, empty.copy(), [], [])
        return found

    def to_pandas(self, name: str):  # -> pandas.DataFrame
        """Topic ``name``'s records as a :class:`pandas.DataFrame` (:meth:`TopicLog.to_pandas`)."""
        return self.topic(name).to_pandas()

    def records(self, name: str) -> list[Any]:
        """Topic ``name``'s records as contract models (empty if the log has none)."""
        return self.topic(name).records

    def sourced_events(self) -> list[tuple[str, Any]]:
        """Every ``/run/event`` with the stream it came in (its channel's source: who said it, which
        ``check --keyring`` proves; never the source its free-text detail names), by log time."""
        events = self.topic(TOPIC_EVENT)
        return list(zip(events.sources, events.records, strict=True))

    def flows(self) -> dict[int, TopicLog]:
        """Flow number -> its ``/flow/<i>/shaped`` records, in flow order."""
        found = {flow_of_topic(t): tl for t, tl in self.topics.items() if flow_of_topic(t) is not None}
        return dict(sorted(found.items()))  # type: ignore[arg-type]

    @property
    def counts(self) -> dict[str, int]:
        """Records per topic."""
        return {t: len(tl) for t, tl in sorted(self.topics.items())}

    @property
    def start_ns(self) -> int | None:
        """The first record's log time (ns), None for an empty log."""
        firsts = [int(tl.log_time_ns[0]) for tl in self.topics.values() if len(tl)]
        return min(firsts) if firsts else None

    @property
    def end_ns(self) -> int | None:
        """The last record's log time (ns), None for an empty log."""
        lasts = [int(tl.log_time_ns[-1]) for tl in self.topics.values() if len(tl)]
        return max(lasts) if lasts else None

    @property
    def duration_s(self) -> float:
        """Wall seconds from the first record's log time to the last's."""
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / 1e9

    def scenario(self):
        """The run's :class:`sdnloop.scenario.Scenario`, from ``/run/meta``."""
        if self.meta is None:
            raise LogError(f"{self.path}: no /run/meta record, so no scenario")
        try:
            return scenario_from_dict(self.meta.scenario)
        except InputError as exc:
            raise LogError(f"{self.path}: /run/meta holds an invalid {exc}") from None

    def seq_gaps(self, from_first: bool = False) -> dict[str, dict[str, Any]]:
        """Per ``topic@source``: records, missing ``seq`` numbers (first 20) and duplicates.

        Each source numbers its records per topic 0, 1, 2, ...; a finished run has none missing.
        ``from_first``: count from each stream's first record, not from 0 (a log whose recorder
        joined the run in progress).
        """
        out: dict[str, dict[str, Any]] = {}
        for (topic, source), seqs in sorted(self.seq_by_source.items()):
            uniq = np.unique(seqs)
            top = int(uniq[-1]) + 1 if len(uniq) else 0
            base = int(uniq[0]) if from_first and len(uniq) else 0
            missing_count = top - base - len(uniq)
            missing = [m for m in _first_missing(uniq, 20 + base) if m >= base][:20] if missing_count else []
            out[f"{topic}@{source}"] = {"topic": topic, "source": source, "records": len(seqs),
                                        "missing": missing_count, "first_missing": missing,
                                        "duplicates": len(seqs) - len(uniq)}
        return out


def _first_missing(sorted_unique: np.ndarray, limit: int) -> list[int]:
    """The first ``limit`` integers >= 0 absent from ``sorted_unique`` (below its maximum)."""
    bounds = np.concatenate([[-1], sorted_unique])
    out: list[int] = []
    for i in np.nonzero(np.diff(bounds) > 1)[0]:
        start, stop = int(bounds[i]) + 1, int(bounds[i + 1])
        out.extend(range(start, min(stop, start + limit - len(out))))
        if len(out) >= limit:
            break
    return out


def read_run(path: str | os.PathLike[str] | BinaryIO, *, allow_incomplete: bool = False,
             require_meta: bool = True, loop: str | None = None, scan: ScanResult | None = None) -> RunLog:
    """Read the run log at ``path``; :class:`LogError` (one line) if it is not a readable sdnloop log.

    ``path`` may also be a binary stream (a pipe works: the scan never seeks).

    ``allow_incomplete``: accept a file whose writer was killed (no footer) and read the completed
    chunks. ``require_meta``: insist on a ``/run/meta`` record. ``loop``: the loop to read of a log
    of several (:mod:`sdnloop.log.loops`), which cannot be read without one. ``scan``: the file's
    :func:`~sdnloop.log.scan.scan_file` (with ``strict=not allow_incomplete``) where the caller has
    made it already, so that the file is scanned once.
    """
    if hasattr(path, "read"):
        name = str(getattr(path, "name", "<stream>"))
        if scan is None:
            scan = scan_file(path, strict=not allow_incomplete)  # type: ignore[arg-type]
    else:
        name = os.fspath(path)  # type: ignore[arg-type]
        if scan is None:
            scan = scan_file(name, strict=not allow_incomplete)
    if scan.library is None or not scan.library.startswith(LIBRARY_PREFIX):
        writer = scan.library or "an unknown program"
        raise LogError(f"{name}: not an sdnloop run log (MCAP written by {writer!r})")
    library = scan.library
    held = loops_in(scan)
    if held and loop is None:
        raise LogError(f"{name}: a log of {len(held)} loops ({', '.join(held)}); name the one to read "
                       f"(loop=ID; sdnloop check judges each)")
    if held:
        scan = only_loop(scan, loop, name)  # type: ignore[arg-type]
    grouped: dict[str, list[tuple[int, str]]] = {}  # topic -> [(channel id, source)]
    for cid, ch in sorted(scan.channels.items()):
        model = model_for_topic(ch.topic)
        expected = message_encoding_of(model) if model is not None else MESSAGE_ENCODING
        if ch.message_encoding not in (expected, MESSAGE_ENCODING):  # JSON: a log of sdnloop-log/2
            raise LogError(f"{name}: topic {ch.topic!r} has message encoding {ch.message_encoding!r}, "
                           f"expected {expected}")
        grouped.setdefault(ch.topic, []).append((cid, ch.metadata.get("source", "")))
    topics: dict[str, TopicLog] = {}
    seq_by_source: dict[tuple[str, str], np.ndarray] = {}
    unknown: dict[str, int] = {}
    for topic, channels in grouped.items():
        model = model_for_topic(topic)
        if model is None:
            unknown[topic] = sum(len(scan.messages[c].data) for c, _ in channels)
            continue
        encodings = {scan.channels[c].message_encoding for c, _ in channels}
        if len(encodings) > 1:
            raise LogError(f"{name}: topic {topic!r} mixes message encodings {sorted(encodings)} "
                           "(logs of two contracts merged?)")
        topics[topic] = _topic_log(name, topic, model, channels, scan, seq_by_source,
                                   cdr=encodings == {CDR_MESSAGE_ENCODING})
    for topic, tl in topics.items():
        flow = flow_of_topic(topic)
        if flow is not None and tl.model is FlowShaped and len(tl):
            flows = tl.column("flow", np.int64)
            wrong = np.nonzero(flows != flow)[0]
            if wrong.size:
                bad = tl.rows[int(wrong[0])]
                raise LogError(f"{name}: {topic} seq {bad['seq']}: flow {bad['flow']} "
                               f"on the topic of flow {flow}")
    meta_records = topics.get(TOPIC_META)
    meta = None
    if meta_records is not None and len(meta_records):
        meta = _the_meta(meta_records)
    elif require_meta:
        raise LogError(f"{name}: no /run/meta record (not a complete sdnloop run log)")
    if loop is not None and not held and meta is not None and meta.loop != loop:
        raise LogError(f"{name}: the log of loop {meta.loop!r}, not {loop!r}")
    return RunLog(name, meta, dict(sorted(topics.items())), scan.complete, library, seq_by_source,
                  unknown, scan)


def _the_meta(tl: TopicLog) -> RunMeta:
    """The run's meta: the plant's (the first its stream holds), else (a virtual run, a recorder
    that joined) the first. A second meta is not the run's: ``check --keyring`` names it."""
    by_plant = [i for i, s in enumerate(tl.sources) if role_of_source(s) == "plant"]
    return tl.records[by_plant[0]] if by_plant else min(tl.records, key=lambda r: r.seq)


def _each_braced(blob: bytes, payloads: list[bytes]) -> bool:
    """Whether every payload starts with ``{`` and ends with ``}``, read off ``blob`` (``[p0,p1,...]``)."""
    lengths = np.fromiter(map(len, payloads), dtype=np.int64, count=len(payloads))
    if lengths.min() < 2:
        return False
    starts = np.empty_like(lengths)
    starts[0] = 1
    np.cumsum(lengths[:-1] + 1, out=starts[1:])
    starts[1:] += 1
    raw = np.frombuffer(blob, dtype=np.uint8)
    return bool(np.all(raw[starts] == ord("{")) and np.all(raw[starts + lengths - 1] == ord("}")))


def _validate_all(name: str, topic: str, source: str, model: type[BaseModel], payloads: list[bytes]) -> list:
    """Every payload validated as a ``model`` record, in one pydantic call over a JSON array.

    The result holds plain dicts (:func:`row_list_adapter`, the model's rules) where the model has
    no defaults, else models (:func:`record_list_adapter`).

    Each payload must be one JSON object: the array must have exactly one element per payload. (A
    forged file could still split and join objects across payloads with the same count; that gains
    a forger nothing he could not write directly.) On any error, the slow path names the message.
    """
    if not payloads:
        return []
    blob = b"[" + b",".join(payloads) + b"]"
    if _each_braced(blob, payloads):
        try:
            adapter = row_list_adapter(model) or record_list_adapter(model)
            records = adapter.validate_json(blob)
        except ValidationError:
            records = None
        if records is not None and len(records) == len(payloads):
            return records
    for i, data in enumerate(payloads):
        try:
            model.model_validate_json(data)
        except ValidationError as exc:
            raise LogError(f"{name}: {topic} message {i} of source {source!r}: "
                           f"{describe_validation_error(exc)}") from None
    raise LogError(f"{name}: {topic} messages of source {source!r} are not one JSON object each")


def _decode_all(name: str, topic: str, source: str, codec: RecordCodec, payloads: list[bytes]) -> list:
    """Every CDR payload decoded, so validated, as a row (:meth:`RecordCodec.decode_all`)."""
    try:
        return codec.decode_all(payloads)
    except CdrError:
        for i, data in enumerate(payloads):
            try:
                codec.decode(data)
            except CdrError as exc:
                raise LogError(f"{name}: {topic} message {i} of source {source!r}: {exc}") from None
        raise


def _topic_log(name: str, topic: str, model: type[BaseModel], channels: list[tuple[int, str]],
               scan: ScanResult, seq_by_source: dict[tuple[str, str], np.ndarray], *,
               cdr: bool) -> TopicLog:
    records: list[Any] = []
    log_times: list[int] = []
    publish_times: list[int] = []
    sources: list[str] = []
    payloads: list[bytes] = []
    sequences: list[int] = []
    for cid, source in channels:
        msgs = scan.messages[cid]
        start = len(records)
        codec = codec_of(model) if cdr else None
        records += _decode_all(name, topic, source, codec, msgs.data) if codec is not None \
            else _validate_all(name, topic, source, model, msgs.data)
        added = records[start:]
        seqs = np.fromiter((r["seq"] for r in added) if added and isinstance(added[0], dict)
                           else (r.seq for r in added), dtype=np.int64, count=len(added))
        key = (topic, source)
        seq_by_source[key] = np.concatenate([seq_by_source[key], seqs]) if key in seq_by_source else seqs
        if msgs.log_time and max(max(msgs.log_time), max(msgs.publish_time)) >= 2**63:
            raise LogError(f"{name}: {topic}: a log time is beyond the year 2262 (corrupt)")
        log_times += msgs.log_time
        publish_times += msgs.publish_time
        sources += [source] * len(msgs.data)
        payloads += msgs.data
        sequences += msgs.sequence
    lt = np.array(log_times, dtype=np.int64)
    pt = np.array(publish_times, dtype=np.int64)
    seq = np.array(sequences, dtype=np.int64)
    if len(lt) > 1 and np.any(np.diff(lt) < 0):
        order = np.argsort(lt, kind="stable")
        records = [records[i] for i in order]
        sources = [sources[i] for i in order]
        payloads = [payloads[i] for i in order]
        lt, pt, seq = lt[order], pt[order], seq[order]
    return TopicLog(topic, model, records, lt, pt, sources, payloads, seq, cdr=cdr)
