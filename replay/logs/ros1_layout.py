"""ROS 1 messages of one topic decoded all at once with numpy, when they share one layout.

ROS 1 serialises a message as its fields back to back, little-endian, unaligned; a string or
a sequence is a uint32 length and its elements. A topic's messages nearly always share one
byte layout (the same frame_id, the same array lengths), so after the first message has been
walked with the type's field definitions (rosbags' typestore), every scalar field of every
message is a fixed column of one (messages x length) byte array. The layout is checked on
every message (equal sizes, equal length prefixes); a topic where it does not hold is
decoded message by message with rosbags instead. No library does this: rosbags and genpy
deserialise one message at a time into Python objects (about 10 us a message).
"""
from __future__ import annotations

import struct

import numpy as np

from .adapters import MessageFields

PRIMITIVES = {
    "bool": "<u1", "byte": "<u1", "char": "<u1", "int8": "<i1", "uint8": "<u1", "int16": "<i2", "uint16": "<u2",
    "int32": "<i4", "uint32": "<u4", "int64": "<i8", "uint64": "<u8", "float32": "<f4", "float64": "<f8",
}
BASE, NAME, ARRAY, SEQUENCE = 1, 2, 3, 4


class LayoutError(Exception):
    pass


def walk(store, msgtype: str, buf: bytes):
    """(fields, checks, size): fields maps a dotted path ("a.b", "a.b.3" for an element) to
    (offset, dtype); checks are (offset, value) pairs of the uint32 length prefixes this
    message has (each must hold in every other message); strings are kept by value from the
    first message only (`strings`)."""
    fields: dict[str, tuple[int, str]] = {}
    checks: list[tuple[int, int]] = []
    strings: dict[str, str] = {}

    def u32(pos: int) -> int:
        if pos + 4 > len(buf):
            raise LayoutError("message shorter than its layout")
        return struct.unpack_from("<I", buf, pos)[0]

    def one(path: str, node, pos: int) -> int:
        kind, spec = int(node[0]), node[1]
        if kind == BASE:
            typ = spec[0]
            if typ == "string":
                n = u32(pos)
                checks.append((pos, n))
                strings[path] = bytes(buf[pos + 4:pos + 4 + n]).decode("utf-8", "replace")
                return pos + 4 + n
            if typ in ("time", "duration"):  # ROS 1 builtins: two 32-bit fields
                fields[path + ".sec"] = (pos, "<u4" if typ == "time" else "<i4")
                fields[path + ".nanosec"] = (pos + 4, "<u4" if typ == "time" else "<i4")
                return pos + 8
            dt = PRIMITIVES.get(typ)
            if dt is None:
                raise LayoutError(f"unknown primitive {typ}")
            fields[path] = (pos, dt)
            return pos + np.dtype(dt).itemsize
        if kind == NAME:
            return msg(path, spec, pos)
        if kind in (ARRAY, SEQUENCE):
            elem, count = spec
            if kind == SEQUENCE:
                count = u32(pos)
                checks.append((pos, count))
                pos += 4
            if count > 4096:
                raise LayoutError("long array")
            for i in range(count):
                pos = one(f"{path}.{i}", elem, pos)
            return pos
        raise LayoutError(f"node kind {kind}")

    def msg(prefix: str, typ: str, pos: int) -> int:
        defs = store.fielddefs.get(typ)
        if defs is None:
            raise LayoutError(f"no definition of {typ}")
        for name, node in defs[1]:
            pos = one(f"{prefix}.{name}" if prefix else name, node, pos)
        return pos

    size = msg("", msgtype, 0)
    if size != len(buf):
        raise LayoutError(f"layout covers {size} of {len(buf)} bytes")
    return fields, checks, strings


class LayoutFields(MessageFields):
    """MessageFields over a (messages x length) byte array of one layout."""

    def __init__(self, rows: np.ndarray, fields, strings):
        self.rows = rows
        self.fields = fields
        self.strings = strings
        self.n = rows.shape[0]

    def _col(self, path: str):
        f = self.fields.get(path)
        if f is None:
            return None
        off, dt = f
        size = np.dtype(dt).itemsize
        return np.ascontiguousarray(self.rows[:, off:off + size]).view(dt).ravel()

    def num(self, path: str, default=np.nan) -> np.ndarray:
        c = self._col(path)
        return np.full(self.n, default, dtype=float) if c is None else c.astype(float)

    def num_of(self, *paths: str) -> np.ndarray:
        for p in paths:
            if p in self.fields:
                return self.num(p)
        return np.full(self.n, np.nan)

    def item(self, path: str, i: int, length: int | None = None, default=np.nan) -> np.ndarray:
        if length is not None and (f"{path}.{length - 1}" not in self.fields or f"{path}.{length}" in self.fields):
            return np.full(self.n, default, dtype=float)  # not of the required length
        return self.num(f"{path}.{i}", default)

    def first(self, *paths: str, default=None):
        for p in paths:
            if p in self.strings:
                return self.strings[p]
            if p in self.fields:
                return self._col(p)[0].item()
        return default

    def stamps(self) -> np.ndarray:
        for p in ("header.stamp", "timestamp"):
            sec, nsec = self._col(p + ".sec"), self._col(p + ".nanosec")
            if sec is not None and nsec is not None:
                return sec.astype(np.int64) * 1_000_000_000 + nsec.astype(np.int64)
        return np.zeros(self.n, dtype=np.int64)


def columnar(store, msgtype: str, raws: list[bytes]) -> LayoutFields | None:
    """The topic's messages as LayoutFields, or None when they do not share one layout."""
    if not raws:
        return None
    size = len(raws[0])
    if size == 0 or any(len(r) != size for r in raws):
        return None
    try:
        fields, checks, strings = walk(store, msgtype, raws[0])
    except (LayoutError, KeyError, TypeError, ValueError, IndexError):
        return None
    rows = np.frombuffer(b"".join(raws), dtype=np.uint8).reshape(len(raws), size)
    for off, val in checks:
        if not np.all(np.ascontiguousarray(rows[:, off:off + 4]).view("<u4").ravel() == val):
            return None
    return LayoutFields(rows, fields, strings)
