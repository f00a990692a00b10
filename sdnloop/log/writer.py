"""Write one run to one MCAP file, losing at most ``flush_interval_s`` of records if killed.

The records follow :mod:`sdnloop.log.contract` (the paper's loop, Section III-A, as it happened).
An MCAP writer buffers messages in a chunk in memory and writes the chunk when it is full; a
process killed before that loses the whole chunk, and a file without its footer cannot be opened by
a seeking reader. So this writer completes the chunk in progress (``mcap.writer.Writer.flush()``:
finalise the chunk with its message index, write, flush the stream) whenever its oldest buffered
record is ``flush_interval_s`` old: on the next :meth:`RunLogWriter.write` or, if none comes, from a
background thread. A ``SIGKILL`` then loses only records younger than the interval (and the footer,
which ``sdnloop recover`` rebuilds by a linear scan of the completed chunks).

Thread-safe. :meth:`RunLogWriter.close` is idempotent and may be called from a signal handler: if
the handler interrupted a ``write`` on the same thread, the close happens as soon as that write ends.
"""

from __future__ import annotations

import math
import os
import threading
import time
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer
from pydantic import BaseModel

from sdnloop import __version__
from sdnloop.errors import LogError
from sdnloop.log.contract import (
    CONTRACT_VERSION,
    MESSAGE_ENCODING,
    SCHEMA_ENCODING,
    parse_record,
    schema_bytes,
    schema_name,
)

LIBRARY = f"sdnloop/{__version__}"
DEFAULT_SOURCE = "main"
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


def wall_ns() -> int:
    """The wall clock now, Unix nanoseconds (what a record's log time is)."""
    return time.time_ns()


class RunLogWriter:
    """One MCAP run log. ``write(topic, record, log_time_ns)``; ``close()`` finalises it.

    ``flush_interval_s``: the most a killed writer loses (default 1 s); ``None`` turns timed
    flushing off (chunks are then written only when ``chunk_size`` bytes are buffered).
    ``source`` names the channel of records written without an explicit ``source``.
    ``fsync=True`` also asks the OS to put each flushed chunk on disk (survives power loss).
    """

    def __init__(self, path: str | os.PathLike[str], flush_interval_s: float | None = 1.0, *,
                 source: str = DEFAULT_SOURCE, compression: str = "zstd", chunk_size: int = 1 << 20,
                 fsync: bool = False) -> None:
        if flush_interval_s is not None and not (
                isinstance(flush_interval_s, int | float) and math.isfinite(flush_interval_s)
                and flush_interval_s > 0):
            raise LogError(f"flush_interval_s: expected a number > 0 or None, got {flush_interval_s!r}")
        if compression not in _COMPRESSION:
            raise LogError(f"compression: expected one of {sorted(_COMPRESSION)}, got {compression!r}")
        self.path = Path(path)
        self.flush_interval_s = flush_interval_s
        self.source = source
        self._fsync = fsync
        try:
            self._file = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        except OSError as exc:
            raise LogError(f"{self.path}: cannot create the log ({exc.strerror})") from None
        # data CRCs: the DataEnd record then covers every byte before it, so any corruption is detected
        self._mcap = Writer(self._file, chunk_size=chunk_size, compression=_COMPRESSION[compression],
                            enable_data_crcs=True)
        self._mcap.start(profile="", library=LIBRARY)
        self._file.flush()
        self._schemas: dict[type[BaseModel], int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self.counts: dict[str, int] = {}
        self._lock = threading.RLock()
        self._wake = threading.Condition(self._lock)
        self._pending_since: float | None = None  # monotonic time of the oldest unflushed record
        self._depth = 0  # > 0 while a write is in progress (re-entry only from a signal handler)
        self._close_requested = False
        self._closed = False
        self._flusher: threading.Thread | None = None
        if flush_interval_s is not None:
            self._flusher = threading.Thread(target=self._flush_loop, name="mcap-flusher", daemon=True)
            self._flusher.start()

    # -- writing ---------------------------------------------------------------------------------
    def write(self, topic: str, record: BaseModel | dict[str, Any], log_time_ns: int | None = None, *,
              publish_time_ns: int | None = None, source: str | None = None) -> None:
        """Append ``record`` (a contract model or its dict) on ``topic``; log time defaults to now."""
        record = parse_record(topic, record)
        log_time = wall_ns() if log_time_ns is None else int(log_time_ns)
        publish_time = log_time if publish_time_ns is None else int(publish_time_ns)
        if not (0 <= log_time < 2**63 and 0 <= publish_time < 2**63):
            raise LogError(f"{topic}: log and publish times must be Unix ns in [0, 2^63), "
                           f"got {log_time}, {publish_time}")
        data = record.model_dump_json().encode("utf-8")
        with self._lock:
            if self._closed:
                raise LogError(f"{self.path}: write after close")
            self._depth += 1
            try:
                channel = self._channel(topic, type(record), source or self.source)
                self._mcap.add_message(channel_id=channel, log_time=log_time, data=data,
                                       publish_time=publish_time, sequence=record.seq & 0xFFFFFFFF)
                self.counts[topic] = self.counts.get(topic, 0) + 1
                now = time.monotonic()
                if self._pending_since is None:
                    self._pending_since = now
                    self._wake.notify()
                elif self.flush_interval_s is not None and now - self._pending_since >= self.flush_interval_s:
                    self._flush_locked()
            finally:
                self._depth -= 1
            if self._close_requested and self._depth == 0:
                self._close_locked()

    def _channel(self, topic: str, model: type[BaseModel], source: str) -> int:
        key = (topic, source)
        channel = self._channels.get(key)
        if channel is None:
            schema = self._schemas.get(model)
            if schema is None:
                schema = self._mcap.register_schema(schema_name(model), SCHEMA_ENCODING, schema_bytes(model))
                self._schemas[model] = schema
            channel = self._mcap.register_channel(topic, MESSAGE_ENCODING, schema,
                                                  {"source": source, "contract": CONTRACT_VERSION})
            self._channels[key] = channel
        return channel

    # -- flushing --------------------------------------------------------------------------------
    def flush(self) -> None:
        """Write the chunk in progress now (a killed writer keeps everything written before)."""
        with self._lock:
            if not self._closed:
                self._flush_locked()

    def _flush_locked(self) -> None:
        self._mcap.flush()  # finalises the chunk (if it holds messages) and flushes the stream
        if self._fsync:
            os.fsync(self._file.fileno())
        self._pending_since = None

    def _flush_loop(self) -> None:
        interval = self.flush_interval_s
        assert interval is not None
        with self._wake:
            while not self._closed:
                if self._pending_since is None:
                    self._wake.wait()
                    continue
                wait = self._pending_since + interval - time.monotonic()
                if wait > 0:
                    self._wake.wait(wait)
                    continue
                if self._depth > 0:  # cannot happen while we hold the lock; never spin
                    self._wake.wait(interval / 10)
                    continue
                try:
                    self._flush_locked()
                except (OSError, ValueError):  # disk full, file closed under us: stop flushing
                    return

    # -- closing ---------------------------------------------------------------------------------
    def close(self) -> None:
        """Finalise the file (summary, indexes, footer). Safe to call twice or from a signal handler."""
        flusher = None
        with self._lock:
            if self._closed:
                return
            if self._depth > 0:  # interrupted our own write: finish it first
                self._close_requested = True
                return
            flusher = self._close_locked()
        if flusher is not None and flusher is not threading.current_thread():
            flusher.join(timeout=5.0)

    def _close_locked(self) -> threading.Thread | None:
        if self._closed:
            return None
        self._closed = True
        self._wake.notify_all()
        try:
            self._mcap.finish()
            self._file.flush()
            if self._fsync:
                os.fsync(self._file.fileno())
        except OSError as exc:
            raise LogError(f"{self.path}: cannot finalise the log ({exc.strerror})") from None
        finally:
            self._file.close()
        return self._flusher

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> RunLogWriter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __del__(self) -> None:  # a writer dropped without close() still leaves a valid file
        try:
            if not self._closed:
                self.close()
        except Exception:
            pass
