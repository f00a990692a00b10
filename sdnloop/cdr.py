"""ROS 2 CDR (XCDR1, little-endian) for flat ros2msg layouts, from the schema text alone.

    message  = 00 01 00 00 (encapsulation: CDR_LE, options 0) | body
    body     = each field in order, each primitive aligned to its size counted from the body's start:
               bool, uint8 (1) | uint16 (2) | uint32, int32 (4) | uint64, int64, float64 (8)
    float64[] = uint32 n | (if n > 0: pad to 8) | n x float64
    string   = uint32 (len(utf-8) + 1) | utf-8 bytes | 00

This is what a ROS 2 middleware (Fast DDS) writes for a message of those fields and what Foxglove
reads with the schema (MCAP schema encoding ``ros2msg``, message encoding ``cdr``). A layout is
compiled once from its ``ros2msg`` text (``type name`` a line, ``#`` comments) into one
:class:`struct.Struct` per run of fixed fields and per alignment the run can start at, so a record
is a few ``struct`` calls. Only flat messages (no nested types, no fixed arrays, no constants) are
supported: exactly what the log's hot records need. The decoder is strict: the header, a bool that
is 0 or 1, a string's NUL, and no byte left over; anything else is a :class:`CdrError`.
"""

from __future__ import annotations

import struct
from functools import lru_cache
from typing import Any

#: The encapsulation header of little-endian plain CDR.
HEADER = b"\x00\x01\x00\x00"
_SCALARS: dict[str, tuple[str, int]] = {
    "bool": ("B", 1), "uint8": ("B", 1), "uint16": ("H", 2), "uint32": ("I", 4), "int32": ("i", 4),
    "uint64": ("Q", 8), "int64": ("q", 8), "float64": ("d", 8),
}
_U32 = struct.Struct("<I")
_FIXED, _F64_SEQ, _STRING = 0, 1, 2
#: The most elements or bytes a sequence or string may claim (far above any record).
MAX_LENGTH = 1 << 20


class CdrError(ValueError):
    """Bytes that are not a message of the layout, or values that do not fit it."""


def _pad(offset: int, size: int) -> int:
    return -offset % size


class CdrLayout:
    """The codec of one flat ros2msg message: :meth:`encode` a mapping, :meth:`decode` to a dict."""

    def __init__(self, text: str) -> None:
        self.text = text
        self.fields: list[tuple[str, str]] = []
        for line in text.splitlines():
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            parts = line.split()
            if len(parts) != 2 or not (parts[0] in _SCALARS or parts[0] in ("float64[]", "string")):
                raise CdrError(f"ros2msg: unsupported line {line!r} (flat scalars, float64[], string)")
            self.fields.append((parts[1], parts[0]))
        self.names = tuple(name for name, _ in self.fields)
        # segments: a run of scalars (one struct per start alignment), or a sequence, or a string
        self._segments: list[tuple[int, tuple[tuple[str, str], ...]]] = []
        run: list[tuple[str, str]] = []
        for name, kind in self.fields:
            if kind in _SCALARS:
                run.append((name, kind))
                continue
            if run:
                self._segments.append((_FIXED, tuple(run)))
                run = []
            self._segments.append((_F64_SEQ if kind == "float64[]" else _STRING, ((name, kind),)))
        if run:
            self._segments.append((_FIXED, tuple(run)))
        self._bools = frozenset(name for name, kind in self.fields if kind == "bool")
        self._structs: dict[tuple[int, int], struct.Struct] = {}
        self.encode, self.decode = self._compiled()  # type: ignore[method-assign]

    def _compiled(self) -> tuple[Any, Any]:
        """An encoder and a decoder specialised to this layout (one ``struct`` format to encode, one
        call a segment to decode, the alignment worked out here), for every message whose
        sequences are not empty; any other message (an empty sequence, a string, bytes that do not
        fit) takes the generic code, which handles it or names what is wrong."""
        if any(kind == _STRING for kind, _ in self._segments):
            return self.encode_any, self.decode_any
        enc_fmt, enc_args, enc_lines = ["<4s"], ["HEADER"], []
        counts: list[str] = []
        dec_lines: list[str] = []
        base, offset = "4", 0  # a field's place: base (a number, or where a sequence ended) + offset
        names: list[str] = []
        for i, (kind, fields) in enumerate(self._segments):
            if kind == _FIXED:
                unpacker = self._struct(i, offset)  # offsets after a sequence are 0 mod 8: exact
                enc_fmt.append(unpacker.format[1:])
                enc_args += [f"v[{name!r}]" for name, _ in fields]
                targets = "".join(f"f_{name}, " for name, _ in fields)
                dec_lines.append(f"{targets}= unpack_from({unpacker.format!r}, data, {base} + {offset})")
                names += [name for name, _ in fields]
                offset += unpacker.size
                continue
            name, n = fields[0][0], f"n{len(counts)}"
            counts.append(n)
            enc_lines += [f"f_{name} = v[{name!r}]", f"{n} = len(f_{name})"]
            pad4 = _pad(offset, 4)
            pad8 = _pad(offset + pad4 + 4, 8)
            enc_fmt.append(f"{pad4}xI{pad8}x{{{n}}}d")
            enc_args += [n, f"*f_{name}"]
            start = offset + pad4 + 4 + pad8
            dec_lines += [f"{n}, = unpack_from('<I', data, {base} + {offset + pad4})",
                          f"if not {n}:", "    return slow_decode(data)",
                          f"f_{name} = list(unpack_from(f'<{{{n}}}d', data, {base} + {start}))",
                          f"e{n} = {base} + {start} + 8 * {n}"]
            names.append(name)
            base, offset = f"e{n}", 0
        body = [f"        {line}" for line in enc_lines]
        if counts:
            body += [f"        if not ({' and '.join(counts)}):", "            return slow_encode(v)"]
        enc = ["def encode(v):", "    try:", *body,
               f"        return pack(f{''.join(enc_fmt)!r}, {', '.join(enc_args)})",
               "    except (struct.error, KeyError, TypeError):", "        return slow_encode(v)"]
        dec = ["def decode(data):", "    if data[:4] != HEADER:", "        return slow_decode(data)",
               "    try:", *(f"        {line}" for line in dec_lines),
               "    except struct.error:", "        return slow_decode(data)",
               f"    if len(data) != {base} + {offset}:", "        return slow_decode(data)"]
        for name in names:
            if name in self._bools:
                dec += [f"    if f_{name} > 1:", "        return slow_decode(data)"]
        values = [f"{name!r}: f_{name} == 1" if name in self._bools else f"{name!r}: f_{name}"
                  for name in names]
        dec.append("    return {" + ", ".join(values) + "}")
        scope: dict[str, Any] = {"HEADER": HEADER, "pack": struct.pack, "unpack_from": struct.unpack_from,
                                 "struct": struct, "slow_encode": self.encode_any,
                                 "slow_decode": self.decode_any}
        exec("\n".join(enc) + "\n\n" + "\n".join(dec), scope)  # code made from the layout alone
        return scope["encode"], scope["decode"]

    def _struct(self, segment: int, offset: int) -> struct.Struct:
        """The struct of scalar run ``segment`` starting at body offset ``offset`` (mod 8)."""
        key = (segment, offset % 8)
        found = self._structs.get(key)
        if found is None:
            fmt, at = "<", offset % 8
            for _, kind in self._segments[segment][1]:
                code, size = _SCALARS[kind]
                pad = _pad(at, size)
                fmt += f"{pad}x{code}" if pad else code
                at += pad + size
            found = self._structs[key] = struct.Struct(fmt)
        return found

    def encode_any(self, values: Any) -> bytes:
        """The message of ``values`` (a mapping with every field); CdrError if one does not fit."""
        parts = [HEADER]
        offset = 0
        try:
            for i, (kind, fields) in enumerate(self._segments):
                if kind == _FIXED:
                    packer = self._struct(i, offset)
                    parts.append(packer.pack(*[values[name] for name, _ in fields]))
                    offset += packer.size
                elif kind == _F64_SEQ:
                    seq = values[fields[0][0]]
                    n = len(seq)
                    pad = _pad(offset, 4)
                    head = b"\x00" * pad + _U32.pack(n)
                    offset += pad + 4
                    if n:
                        pad = _pad(offset, 8)
                        head += b"\x00" * pad
                        offset += pad + 8 * n
                        parts.append(head)
                        parts.append(struct.pack(f"<{n}d", *seq))
                    else:
                        parts.append(head)
                else:
                    raw = values[fields[0][0]].encode("utf-8") + b"\x00"
                    pad = _pad(offset, 4)
                    parts.append(b"\x00" * pad + _U32.pack(len(raw)) + raw)
                    offset += pad + 4 + len(raw)
        except (struct.error, KeyError, TypeError, AttributeError) as exc:
            raise CdrError(f"cannot encode: {exc}") from None
        return b"".join(parts)

    def decode_any(self, data: bytes | memoryview) -> dict[str, Any]:
        """The fields of one message; CdrError if ``data`` is not exactly one message of the layout."""
        if data[:4] != HEADER:
            raise CdrError("not little-endian CDR (encapsulation header 00 01 00 00)")
        out: dict[str, Any] = {}
        offset = 0
        size = len(data) - 4
        try:
            for i, (kind, fields) in enumerate(self._segments):
                if kind == _FIXED:
                    unpacker = self._struct(i, offset)
                    out.update(zip([name for name, _ in fields], unpacker.unpack_from(data, 4 + offset),
                                   strict=True))
                    offset += unpacker.size
                    continue
                offset += _pad(offset, 4)
                n = _U32.unpack_from(data, 4 + offset)[0]
                offset += 4
                if n > MAX_LENGTH:
                    raise CdrError(f"{fields[0][0]}: length {n} is beyond {MAX_LENGTH}")
                if kind == _F64_SEQ:
                    if n:
                        offset += _pad(offset, 8)
                        out[fields[0][0]] = list(struct.unpack_from(f"<{n}d", data, 4 + offset))
                        offset += 8 * n
                    else:
                        out[fields[0][0]] = []
                else:
                    raw = bytes(data[4 + offset:4 + offset + n])
                    if n == 0 or len(raw) != n or raw[-1] != 0:
                        raise CdrError(f"{fields[0][0]}: a string must end with its NUL")
                    out[fields[0][0]] = raw[:-1].decode("utf-8")
                    offset += n
        except struct.error:
            raise CdrError(f"truncated: {size} bytes are too few for the layout") from None
        except UnicodeDecodeError:
            raise CdrError("a string is not UTF-8") from None
        if offset != size:
            raise CdrError(f"{size - offset} trailing bytes after the message")
        for name in self._bools:
            value = out[name]
            if value > 1:
                raise CdrError(f"{name}: a bool is 0 or 1, got {value}")
            out[name] = value == 1
        return out


@lru_cache(maxsize=64)
def layout_of(text: str) -> CdrLayout:
    """The compiled layout of a ros2msg text (cached: a log has a few schemas)."""
    return CdrLayout(text)
