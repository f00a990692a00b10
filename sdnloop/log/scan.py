"""A linear scan of an MCAP file: every schema, channel and message, front to back.

The run logs of :mod:`sdnloop.log.contract` record the paper's loop (Section III-A); this module
only knows the container. It reads the MCAP records in file order (magic, header, chunks, data end,
summary, footer, magic; see the MCAP specification) without using the summary section, so one code
path serves both a cleanly closed file and one whose writer was killed:

- ``strict=True`` (reading a finished log): the file must end with a footer and the magic, the
  data-section CRC in DataEnd, the summary CRC in the footer and every chunk's CRC must match;
  anything else is a :class:`~sdnloop.errors.LogError` naming the byte offset;
- ``strict=False`` (recovering): the scan keeps every complete record up to the first one that
  runs past the end of the file; a chunk whose CRC or compression is broken is skipped and counted,
  and the readable prefix of a truncated chunk is salvaged.

Struct layouts are little-endian as the MCAP specification states. Hand-rolled (rather than the
``mcap`` package's reader) because it is several times faster per message, and speed matters:
``sdnloop check`` must read at least 100k records per second.
"""

from __future__ import annotations

import contextlib
import io
import struct
import zlib
from dataclasses import dataclass, field
from typing import BinaryIO

import lz4.frame
import numpy as np
import zstandard

from sdnloop.errors import LogError

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_DATA_END = 0x0F
#: A chunk claiming to decompress to more than this is treated as corrupt.
MAX_CHUNK_BYTES = 1 << 30

_RECORD_HEAD = struct.Struct("<BQ")
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_CHUNK_HEAD = struct.Struct("<QQQI")  # message start/end time, uncompressed size, uncompressed crc
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
#: The fixed head of a message record (as _MESSAGE_HEAD), for reading all of a chunk's at once.
_MESSAGE_FIELDS = np.dtype([("cid", "<u2"), ("sequence", "<u4"), ("log_time", "<u8"),
                            ("publish_time", "<u8")])


class _Malformed(Exception):
    """A record whose fields do not fit inside it (internal; becomes LogError or a skip)."""


@dataclass
class ChannelInfo:
    id: int
    schema_id: int
    topic: str
    message_encoding: str
    metadata: dict[str, str]


@dataclass
class SchemaInfo:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass
class ChannelMessages:
    """One channel's messages in file order: parallel lists."""

    log_time: list[int] = field(default_factory=list)
    publish_time: list[int] = field(default_factory=list)
    sequence: list[int] = field(default_factory=list)
    data: list[bytes] = field(default_factory=list)


@dataclass
class ScanResult:
    """What a scan found; ``complete`` iff the file ended with a valid footer and magic."""

    library: str | None = None
    profile: str | None = None
    schemas: dict[int, SchemaInfo] = field(default_factory=dict)
    channels: dict[int, ChannelInfo] = field(default_factory=dict)
    messages: dict[int, ChannelMessages] = field(default_factory=dict)
    complete: bool = False
    size: int = 0
    good_until: int = 0  # byte offset after the last complete record kept
    stopped: str | None = None  # why a non-strict scan stopped early
    chunks: int = 0
    chunks_skipped: list[str] = field(default_factory=list)
    salvaged_messages: int = 0  # messages rescued from the readable prefix of a truncated chunk
    orphans: int = 0  # messages on a channel never declared (dropped)

    @property
    def message_count(self) -> int:
        return sum(len(m.data) for m in self.messages.values())


def scan_file(path: str | BinaryIO, *, strict: bool) -> ScanResult:
    """Scan the MCAP file at ``path`` (or a binary stream, seekable or not, e.g. a pipe).

    :class:`LogError` if missing, not MCAP, or (strict) broken.
    """
    if hasattr(path, "read"):
        name = getattr(path, "name", "<stream>")
        try:
            data = path.read()  # type: ignore[union-attr]
        except OSError as exc:
            raise LogError(f"{name}: cannot read ({exc.strerror})") from None
        if not isinstance(data, bytes):
            raise LogError(f"{name}: expected a binary stream")
        return scan_bytes(data, strict=strict, name=str(name))
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except FileNotFoundError:
        raise LogError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise LogError(f"{path}: is a directory, expected an MCAP file") from None
    except OSError as exc:
        raise LogError(f"{path}: cannot read ({exc.strerror})") from None
    return scan_bytes(data, strict=strict, name=str(path))


def scan_bytes(data: bytes, *, strict: bool, name: str = "log") -> ScanResult:
    """Scan MCAP bytes (see the module docstring for strict and non-strict)."""
    buf = memoryview(data)
    if len(buf) < len(MAGIC) or bytes(buf[:8]) != MAGIC:
        raise LogError(f"{name}: not an MCAP file (bad magic)")
    result = ScanResult(size=len(buf), good_until=8)
    try:
        _scan_records(buf, result, strict, name)
    except _Malformed as exc:
        if strict:
            raise LogError(f"{name}: corrupt MCAP ({exc})") from None
        result.stopped = str(exc)
    return result


def _fail(strict: bool, result: ScanResult, name: str, reason: str) -> None:
    if strict:
        raise LogError(f"{name}: {reason}")
    result.stopped = reason


def _scan_records(buf: memoryview, result: ScanResult, strict: bool, name: str) -> None:
    size = len(buf)
    pos = 8
    in_summary = False
    while True:
        if pos + 9 > size:
            _fail(strict, result, name, f"incomplete log: ends at byte {size} without a footer "
                  "(the writer did not finish; run `sdnloop recover`)")
            return
        opcode, length = _RECORD_HEAD.unpack_from(buf, pos)
        body = pos + 9
        end = body + length
        if end > size:
            if opcode == OP_CHUNK and not in_summary and not strict:
                _salvage_chunk(buf[body:], result)
            _fail(strict, result, name, f"incomplete log: record at byte {pos} runs past the end "
                  f"of the file ({size} bytes; the writer did not finish; run `sdnloop recover`)")
            return
        rec = buf[body:end]
        if opcode == OP_CHUNK:
            if not in_summary:
                _read_chunk(rec, pos, result, strict, name)
        elif opcode == OP_MESSAGE:
            if not in_summary:
                _add_message(rec, result)
        elif opcode == OP_SCHEMA:
            _add_schema(rec, result)
        elif opcode == OP_CHANNEL:
            _add_channel(rec, result)
        elif opcode == OP_HEADER:
            profile, p = _string(rec, 0)
            library, _ = _string(rec, p)
            result.profile, result.library = profile, library
        elif opcode == OP_DATA_END:
            if strict and length >= 4:
                crc = _U32.unpack_from(rec, 0)[0]
                if crc != 0 and zlib.crc32(buf[:pos]) != crc:
                    raise LogError(f"{name}: corrupt MCAP (data section CRC mismatch)")
            in_summary = True
        elif opcode == OP_FOOTER:
            if strict and not in_summary:  # the spec requires DataEnd; its CRC is what covers the data
                raise LogError(f"{name}: corrupt MCAP (no DataEnd record before the footer at byte {pos})")
            _check_footer(buf, pos, rec, strict, name)
            if end + len(MAGIC) != size or bytes(buf[end:]) != MAGIC:
                _fail(strict, result, name, f"corrupt MCAP (footer at byte {pos} is not followed by the "
                      "closing magic at the end of the file)")
                return
            result.complete = True
            result.good_until = size
            return
        pos = end
        if not in_summary:
            result.good_until = pos


def _check_footer(buf: memoryview, pos: int, rec: memoryview, strict: bool, name: str) -> None:
    if len(rec) != 20:
        raise _Malformed(f"footer at byte {pos} has length {len(rec)}, expected 20")
    summary_start, _, summary_crc = struct.unpack_from("<QQI", rec, 0)
    if not strict or summary_crc == 0:
        return
    start = summary_start if summary_start else pos
    if not 8 <= start <= pos:
        raise LogError(f"{name}: corrupt MCAP (footer's summary start {summary_start} is outside the file)")
    if zlib.crc32(buf[start:pos + 25]) != summary_crc:
        raise LogError(f"{name}: corrupt MCAP (summary CRC mismatch)")


def _string(rec: memoryview, p: int) -> tuple[str, int]:
    if p + 4 > len(rec):
        raise _Malformed("string length past the end of its record")
    n = _U32.unpack_from(rec, p)[0]
    p += 4
    if p + n > len(rec):
        raise _Malformed("string past the end of its record")
    try:
        return str(rec[p:p + n], "utf-8"), p + n
    except UnicodeDecodeError:
        raise _Malformed("string is not UTF-8") from None


def _add_schema(rec: memoryview, result: ScanResult) -> None:
    if len(rec) < 2:
        raise _Malformed("schema record too short")
    sid = _U16.unpack_from(rec, 0)[0]
    sname, p = _string(rec, 2)
    encoding, p = _string(rec, p)
    if p + 4 > len(rec):
        raise _Malformed("schema data length past the end of its record")
    n = _U32.unpack_from(rec, p)[0]
    if p + 4 + n > len(rec):
        raise _Malformed("schema data past the end of its record")
    result.schemas.setdefault(sid, SchemaInfo(sid, sname, encoding, bytes(rec[p + 4:p + 4 + n])))


def _add_channel(rec: memoryview, result: ScanResult) -> None:
    if len(rec) < 4:
        raise _Malformed("channel record too short")
    cid, sid = struct.unpack_from("<HH", rec, 0)
    topic, p = _string(rec, 4)
    encoding, p = _string(rec, p)
    if p + 4 > len(rec):
        raise _Malformed("channel metadata length past the end of its record")
    n = _U32.unpack_from(rec, p)[0]
    p += 4
    stop = p + n
    if stop > len(rec):
        raise _Malformed("channel metadata past the end of its record")
    meta: dict[str, str] = {}
    sub = rec[:stop]
    while p < stop:
        key, p = _string(sub, p)
        value, p = _string(sub, p)
        meta[key] = value
    if cid not in result.channels:
        result.channels[cid] = ChannelInfo(cid, sid, topic, encoding, meta)
        result.messages[cid] = ChannelMessages()


def _add_message(rec: memoryview, result: ScanResult) -> None:
    if len(rec) < 22:
        raise _Malformed("message record too short")
    cid, seq, log_time, publish_time = _MESSAGE_HEAD.unpack_from(rec, 0)
    msgs = result.messages.get(cid)
    if msgs is None:
        result.orphans += 1
        return
    msgs.log_time.append(log_time)
    msgs.publish_time.append(publish_time)
    msgs.sequence.append(seq)
    msgs.data.append(bytes(rec[22:]))


def _chunk_payload(rec: memoryview) -> tuple[int, int, str, memoryview]:
    """(uncompressed size, crc, compression, compressed bytes — possibly cut short)."""
    if len(rec) < _CHUNK_HEAD.size + 4:
        raise _Malformed("chunk header too short")
    _, _, usize, crc = _CHUNK_HEAD.unpack_from(rec, 0)
    compression, p = _string(rec, _CHUNK_HEAD.size)
    if p + 8 > len(rec):
        raise _Malformed("chunk data length past the end of its record")
    n = _U64.unpack_from(rec, p)[0]
    return usize, crc, compression, rec[p + 8:p + 8 + n]


def _decompress(compression: str, data: memoryview, usize: int) -> bytes:
    if usize > MAX_CHUNK_BYTES:
        raise _Malformed(f"chunk claims {usize} uncompressed bytes")
    if compression == "":
        return bytes(data)
    if compression == "zstd":
        declared = zstandard.frame_content_size(bytes(data[:18]))
        if declared > usize:  # -1 if the frame does not say; never allocate more than the chunk claims
            raise _Malformed(f"zstd frame claims {declared} bytes, chunk {usize}")
        return zstandard.ZstdDecompressor().decompress(bytes(data), max_output_size=max(usize, 1))
    if compression == "lz4":  # bounded: never more than the chunk claims (plus one byte to notice)
        return lz4.frame.LZ4FrameDecompressor().decompress(bytes(data), max_length=usize + 1)
    raise _Malformed(f"unsupported chunk compression {compression!r}")


def _read_chunk(rec: memoryview, pos: int, result: ScanResult, strict: bool, name: str) -> None:
    try:
        usize, crc, compression, payload = _chunk_payload(rec)
        raw = _decompress(compression, payload, usize)
        if len(raw) != usize:
            raise _Malformed(f"uncompressed size {len(raw)} != {usize} declared")
        if crc != 0 and zlib.crc32(raw) != crc:
            raise _Malformed("CRC mismatch")
        staged = ScanResult(schemas=dict(result.schemas), channels=dict(result.channels),
                            messages={c: ChannelMessages() for c in result.channels})
        _read_inner(raw, staged)
    except (_Malformed, zstandard.ZstdError, RuntimeError, ValueError, MemoryError) as exc:
        if strict:
            raise LogError(f"{name}: corrupt chunk at byte {pos} ({exc})") from None
        result.chunks_skipped.append(f"chunk at byte {pos}: {exc}")
        return
    _merge(staged, result)
    result.chunks += 1


def _read_inner(raw: bytes, result: ScanResult) -> None:
    """The records inside a decompressed chunk (schemas, channels, messages). The hot loop.

    The Python loop only walks the record lengths; the message headers are then read for all
    messages at once with numpy. On a malformed record, everything before it is kept (the salvage
    of a cut chunk relies on that) and :class:`_Malformed` is raised.
    """
    size = len(raw)
    starts: list[int] = []
    append = starts.append
    unpack_length = _U64.unpack_from
    p = 0
    problem = None
    try:
        while p < size:
            append(p)
            p += 9 + unpack_length(raw, p + 1)[0]
    except struct.error:
        problem = "record header cut at the end of the chunk"
    if problem is None and p > size:
        problem = "record runs past the end of the chunk"
    bounds = starts if problem else [*starts, size]
    if len(bounds) < 2:
        if problem:
            raise _Malformed(problem)
        return
    edges = np.array(bounds, dtype=np.int64)
    begin, end = edges[:-1], edges[1:]
    buf = np.frombuffer(raw, dtype=np.uint8)
    ops = buf[begin]
    limit = len(begin)  # records [0, limit) are well-formed
    is_msg = ops == OP_MESSAGE
    short = np.nonzero(is_msg & (end - begin - 9 < 22))[0]
    if short.size:
        limit, problem = int(short[0]), "message record too short"
    known = set(result.channels)
    declared: dict[int, int] = {}  # channel declared in this chunk -> index of its record
    view = memoryview(raw)
    for index in np.nonzero(~is_msg[:limit] & ((ops[:limit] == OP_SCHEMA) | (ops[:limit] == OP_CHANNEL)))[0]:
        i = int(index)
        body, stop = int(begin[i]) + 9, int(end[i])
        try:
            if ops[i] == OP_SCHEMA:
                _add_schema(view[body:stop], result)
            else:
                _add_channel(view[body:stop], result)
                cid = _U16.unpack_from(raw, body)[0]
                if cid not in known and cid not in declared:
                    declared[cid] = i
        except _Malformed as exc:
            limit, problem = i, str(exc)
            break
    idx = np.nonzero(is_msg[:limit])[0]
    if idx.size:
        bodies = begin[idx] + 9
        heads = buf[bodies[:, None] + np.arange(22)].view(_MESSAGE_FIELDS).reshape(-1)
        cids = heads["cid"]
        data_begin, data_end = (bodies + 22).tolist(), end[idx].tolist()
        for cid in np.unique(cids).tolist():
            sel = np.nonzero(cids == cid)[0]
            if cid not in known:  # a message before its channel's declaration is an orphan
                first = declared.get(cid)
                keep = sel[idx[sel] > first] if first is not None else sel[:0]
                result.orphans += len(sel) - len(keep)
                sel = keep
            if not len(sel):
                continue
            msgs = result.messages[cid]
            picked = heads[sel]
            msgs.log_time += picked["log_time"].tolist()
            msgs.publish_time += picked["publish_time"].tolist()
            msgs.sequence += picked["sequence"].tolist()
            msgs.data += [raw[data_begin[j]:data_end[j]] for j in sel.tolist()]
    if problem:
        raise _Malformed(problem)


def _merge(staged: ScanResult, result: ScanResult) -> None:
    result.schemas.update(staged.schemas)
    for cid, info in staged.channels.items():
        if cid not in result.channels:
            result.channels[cid] = info
            result.messages[cid] = ChannelMessages()
    for cid, msgs in staged.messages.items():
        into = result.messages[cid]
        into.log_time += msgs.log_time
        into.publish_time += msgs.publish_time
        into.sequence += msgs.sequence
        into.data += msgs.data
    result.orphans += staged.orphans


def _zstd_prefix(data: bytes, limit: int) -> bytes:
    """What a cut zstd frame decompresses to, never more than ``limit`` bytes (no zip bombs)."""
    reader = zstandard.ZstdDecompressor().stream_reader(io.BytesIO(data))
    out = bytearray()
    try:
        while len(out) < limit:
            block = reader.read(min(1 << 16, limit - len(out)))
            if not block:
                break
            out += block
    except zstandard.ZstdError:
        pass  # the cut: keep what came before it
    return bytes(out)


def _salvage_chunk(rec: memoryview, result: ScanResult) -> None:
    """Keep the complete records in the readable prefix of a chunk cut by the end of the file."""
    try:
        usize, _, compression, payload = _chunk_payload(rec)
        if usize > MAX_CHUNK_BYTES:
            return
        if compression == "zstd":
            raw = _zstd_prefix(bytes(payload), usize)
        elif compression == "lz4":
            raw = lz4.frame.LZ4FrameDecompressor().decompress(bytes(payload), max_length=usize)
        elif compression == "":
            raw = bytes(payload)
        else:
            return
    except (_Malformed, zstandard.ZstdError, RuntimeError, ValueError, MemoryError):
        return
    staged = ScanResult(schemas=dict(result.schemas), channels=dict(result.channels),
                        messages={c: ChannelMessages() for c in result.channels})
    with contextlib.suppress(_Malformed):  # the cut is inside a record: keep the records before it
        _read_inner(raw, staged)
    before = result.message_count
    _merge(staged, result)
    result.salvaged_messages += result.message_count - before
