"""ROS 1 bags (what the MEDUSA stack records): one bag or a split set, decoding custom types
(auv_msgs, dsor_msgs) from the definitions stored in the bag (rosbags' typestore).

Every bag is read by one linear walk of its records, up to where it is intact: rosbags'
indexed Reader refuses a crash-truncated bag ("Bag index looks damaged") and spends most of
its time parsing record headers in Python. Chunks are inflated with bounds; the records
inside a chunk are walked by a compiled loop; connection records are parsed with rosbags'
own header reader; each topic's messages are decoded at once with numpy when they share
one layout (ros1_layout), else one by one with rosbags' deserialize_ros1.
"""
from __future__ import annotations

import functools
import io
import struct
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import BadInputError
from .adapters import ADAPTERS, Float64Adapter
from .base import Overrides, TopicInfo, assemble, plan_roles, topics_seen
from .mcaplog import heading_units_by_source, vehicle_from_topics
from .inflate import inflate
from .ros1_layout import columnar
from .table import Recovery


@dataclass
class _Conn:
    topic: str
    msgtype: str
    msgdef: str


@dataclass
class _FileData:
    conns: dict[int, _Conn] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    first: dict[str, int] = field(default_factory=dict)
    last: dict[str, int] = field(default_factory=dict)
    raw: dict[str, list[tuple[int, bytes]]] = field(default_factory=lambda: defaultdict(list))


@functools.cache
def _walker():
    """The record walk inside an inflated chunk, compiled: rosbags' reader parses each record
    header in Python (about 10 us a message, 70 % of reading a bag). A record is a uint32
    header length, header fields (uint32 length, `name=value`), a uint32 data length and the
    data; this returns, per record, its op, conn, time and where its data lies, and stops at
    the first record that does not frame (the rest of the chunk is then read the careful way)."""
    import numba

    @numba.njit(cache=True, nogil=True)
    def walk(buf):
        n = buf.size
        cap = n // 16 + 1
        op = np.full(cap, -1, np.int16)
        conn = np.full(cap, -1, np.int64)
        sec = np.zeros(cap, np.int64)
        nsec = np.zeros(cap, np.int64)
        hstart = np.zeros(cap, np.int64)
        dstart = np.zeros(cap, np.int64)
        dlen = np.zeros(cap, np.int64)
        k = 0
        pos = 0
        while pos + 4 <= n and k < cap:
            hl = buf[pos] | (buf[pos + 1] << 8) | (buf[pos + 2] << 16) | (np.int64(buf[pos + 3]) << 24)
            h0 = pos + 4
            h1 = h0 + hl
            if h1 + 4 > n:
                break
            q = h0
            good = True
            while q < h1:
                if q + 4 > h1:
                    good = False
                    break
                fl = buf[q] | (buf[q + 1] << 8) | (buf[q + 2] << 16) | (np.int64(buf[q + 3]) << 24)
                f0 = q + 4
                f1 = f0 + fl
                if f1 > h1 or fl < 2:
                    good = False
                    break
                # name=value: op=, conn=, time=
                if fl == 4 and buf[f0] == 111 and buf[f0 + 1] == 112 and buf[f0 + 2] == 61:
                    op[k] = buf[f0 + 3]
                elif fl == 9 and buf[f0] == 99 and buf[f0 + 1] == 111 and buf[f0 + 2] == 110 and buf[f0 + 3] == 110 \
                        and buf[f0 + 4] == 61:
                    conn[k] = buf[f0 + 5] | (buf[f0 + 6] << 8) | (buf[f0 + 7] << 16) | (np.int64(buf[f0 + 8]) << 24)
                elif fl == 13 and buf[f0] == 116 and buf[f0 + 1] == 105 and buf[f0 + 2] == 109 and buf[f0 + 3] == 101 \
                        and buf[f0 + 4] == 61:
                    sec[k] = buf[f0 + 5] | (buf[f0 + 6] << 8) | (buf[f0 + 7] << 16) | (np.int64(buf[f0 + 8]) << 24)
                    nsec[k] = buf[f0 + 9] | (buf[f0 + 10] << 8) | (buf[f0 + 11] << 16) | (np.int64(buf[f0 + 12]) << 24)
                q = f1
            if not good:
                break
            dl = buf[h1] | (buf[h1 + 1] << 8) | (buf[h1 + 2] << 16) | (np.int64(buf[h1 + 3]) << 24)
            if h1 + 4 + dl > n:
                break
            hstart[k] = pos
            dstart[k] = h1 + 4
            dlen[k] = dl
            k += 1
            pos = h1 + 4 + dl
        return op[:k], conn[:k], sec[:k], nsec[:k], hstart[:k], dstart[:k], dlen[:k], pos

    return walk


def _records(src, end):
    """(header, data, cut off, offset) of each record from `src` up to `end`; EOFError at a
    record that does not frame (a chunk cut off is still yielded, once)."""
    from rosbags.rosbag1.reader import Header, ReaderError

    while src.tell() < end:
        start = src.tell()
        try:
            header = Header.read(src)
            n = struct.unpack("<I", src.read(4))[0]
        except (ReaderError, struct.error) as exc:
            raise EOFError(f"byte {start}: {exc}") from None
        data = src.read(n)
        if len(data) < n:
            if header.get_uint8("op") == 5:  # the chunk being written when power went
                yield header, data, True, start
            raise EOFError(f"byte {start}: record data cut off")
        yield header, data, False, start


def _handle(header, data, fd: _FileData, rec: Recovery) -> None:
    """A connection or message record, framed the careful way."""
    from rosbags.rosbag1.reader import Header
    from rosbags.typesys.msg import normalize_msgtype

    op = header.get_uint8("op")
    if op == 7:  # connection
        inner = Header.read(io.BytesIO(struct.pack("<I", len(data)) + data))
        conn = _Conn(header.get_string("topic"), normalize_msgtype(inner.get_string("type")),
                     inner.get_string("message_definition"))
        fd.conns.setdefault(header.get_uint32("conn"), conn)
    elif op == 2:  # message data
        c = fd.conns.get(header.get_uint32("conn"))
        if c is None:
            return
        t = header.get_time("time")
        fd.counts[c.topic] += 1
        fd.first.setdefault(c.topic, t)
        fd.last[c.topic] = t
        if c.msgtype in ADAPTERS:
            fd.raw[c.topic].append((t, data))
        rec.messages += 1


def _chunk(path, header, data, partial, start, fd, rec) -> bool:
    """A chunk's records, decompressed and walked; False when it was dropped."""
    from rosbags.rosbag1.reader import ReaderError

    comp = header.get_string("compression")
    try:
        declared = header.get_uint32("size")
    except ReaderError:
        declared = None
    try:
        inner = bytes(inflate(comp, data, declared, partial=partial))
    except Exception as exc:
        rec.dropped_chunks += 1
        rec.damaged = True
        rec.details.append(f"{path.name}: dropped a chunk at byte {start}: {type(exc).__name__}: {exc}")
        return False
    before = rec.messages
    done = _walk_chunk(inner, fd, rec)
    src = io.BytesIO(inner)
    src.seek(done)
    try:  # whatever the compiled walk did not frame, the careful way
        for h2, d2, _, _ in _records(src, len(inner)):
            _handle(h2, d2, fd, rec)
    except EOFError as exc:
        if not partial:
            rec.details.append(f"{path.name}: chunk cut short at {exc}")
    if partial:
        rec.salvaged_messages += rec.messages - before
    return True


def _scan_bag(path: Path, rec: Recovery) -> _FileData:
    """Linear scan of a bag v2.0: chunks, connections and message records in file order."""
    fd = _FileData()
    size = path.stat().st_size
    with open(path, "rb") as f:
        _check_magic(path, f)
        try:
            for header, data, partial, start in _records(f, size):
                op = header.get_uint8("op")
                if op == 5:  # chunk: its records, decompressed
                    if not _chunk(path, header, data, partial, start, fd, rec):
                        if partial:
                            break
                        continue
                elif op in (2, 7):
                    _handle(header, data, fd, rec)
                if partial:
                    rec.damaged = True
                    rec.stopped_at = f"{path.name} byte {start} of {size} (cut inside a chunk; its first " \
                                     f"{rec.salvaged_messages} message(s) salvaged)"
                    break
        except EOFError as exc:
            rec.stopped_at = f"{path.name} {exc}"
    return fd


def _walk_chunk(inner: bytes, fd: _FileData, rec: Recovery) -> int:
    """The records of an inflated chunk by the compiled walk; returns how far it framed."""
    from rosbags.rosbag1.reader import Header
    from rosbags.typesys.msg import normalize_msgtype

    buf = np.frombuffer(inner, dtype=np.uint8)
    op, conn, sec, nsec, hstart, dstart, dlen, end = _walker()(buf)
    for i in np.flatnonzero(op == 7):  # connections: a few, parsed as rosbags does
        header = Header.read(io.BytesIO(inner[hstart[i]:dstart[i] - 4]))
        data = inner[dstart[i]:dstart[i] + dlen[i]]
        inner_h = Header.read(io.BytesIO(struct.pack("<I", len(data)) + data))
        fd.conns.setdefault(header.get_uint32("conn"),
                            _Conn(header.get_string("topic"), normalize_msgtype(inner_h.get_string("type")),
                                  inner_h.get_string("message_definition")))
    msg = np.flatnonzero(op == 2)
    t_ns = sec[msg] * 1_000_000_000 + nsec[msg]
    for cid in np.unique(conn[msg]):
        c = fd.conns.get(int(cid))
        if c is None:
            continue
        sel = msg[conn[msg] == cid]
        ts = t_ns[conn[msg] == cid]
        fd.counts[c.topic] += sel.size
        fd.first.setdefault(c.topic, int(ts[0]))
        fd.last[c.topic] = int(ts[-1])
        if c.msgtype in ADAPTERS:
            raw = fd.raw[c.topic]
            for t, a, n in zip(ts.tolist(), dstart[sel].tolist(), dlen[sel].tolist()):
                raw.append((t, inner[a:a + n]))
        rec.messages += int(sel.size)
    return int(end)


MAGIC = b"#ROSBAG V2.0\n"


def _check_magic(path: Path, f) -> None:
    """A bounded look at the magic (a readline on a sparse or binary file reads gigabytes)."""
    if f.read(len(MAGIC)) != MAGIC:
        raise BadInputError(f"{path}: not a ROS 1 bag v2.0 (bad magic)")


def missing_splits(paths: list[Path]) -> list[str]:
    """The files a split set (NAME_0.bag, NAME_1.bag, ...) lacks between the first and the
    last given."""
    import re

    groups: dict[tuple[Path, str], set[int]] = {}
    for p in paths:
        m = re.fullmatch(r"(.*)_(\d+)\.bag", p.name)
        if m:
            groups.setdefault((p.parent, m.group(1)), set()).add(int(m.group(2)))
    out = []
    for (_, prefix), idx in groups.items():
        out += [f"{prefix}_{i}.bag" for i in range(min(idx), max(idx) + 1) if i not in idx]
    return out


def bag_paths(paths: list[Path]) -> list[Path]:
    out: list[Path] = []
    for p in paths:
        if p.is_dir():
            out.extend(sorted(p.glob("*.bag")))
        else:
            out.append(p)
    if not out:
        raise BadInputError(f"{paths[0]}: no .bag files found")
    return out


def read_ros1(paths: list[Path], overrides: Overrides):
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    paths = bag_paths(paths)
    rec = Recovery()
    missing = missing_splits(paths)
    if missing:
        rec.damaged = True
        rec.details.append(f"the split set is missing {', '.join(missing)} (rosbag record --split numbers its "
                           "files): the log has a gap there")
    # Every bag is read by one linear walk of its records (chunks inflated with bounds, the
    # records inside a chunk walked by compiled code): intact, crash-truncated and damaged
    # bags alike, without trusting the index. rosbags' indexed Reader took 70 % of the time in
    # per-record Python and refuses a bag whose index is damaged.
    files = [_scan_bag(p, rec) for p in paths]
    topics: dict[str, TopicInfo] = {}
    types: dict[str, str] = {}
    msgdefs: dict[str, str] = {}
    for fd in files:
        for c in fd.conns.values():
            types.setdefault(c.topic, c.msgtype)
            if c.msgdef:
                msgdefs.setdefault(c.msgtype, c.msgdef)
        for topic, n in fd.counts.items():
            ti = topics.setdefault(topic, TopicInfo(topic, types.get(topic, "?"), 0))
            ti.count += n
            if topic in fd.first:
                ti.first_ns = fd.first[topic] if ti.first_ns is None else min(ti.first_ns, fd.first[topic])
                ti.last_ns = fd.last[topic] if ti.last_ns is None else max(ti.last_ns, fd.last[topic])
    for topic in types:
        topics.setdefault(topic, TopicInfo(topic, types[topic], 0))
    topic_list = sorted(topics.values(), key=lambda t: t.name)
    label = str(paths[0]) if len(paths) == 1 else f"{paths[0].parent}/ ({len(paths)} bags)"
    plan, warnings = plan_roles(topic_list, overrides, label)
    store = get_typestore(Stores.EMPTY)
    typs = {}
    for mt, md in msgdefs.items():
        try:
            typs.update(get_types_from_msg(md, mt))
        except Exception as exc:
            warnings.append(f"{mt}: its stored definition does not parse ({type(exc).__name__}); its topics are skipped")
    store.register(typs)
    streams = {}
    rec.messages = 0  # of the topics read, as for every format
    for role, topic in plan.items():
        if topic in streams:
            continue
        mt = types[topic]
        items = [x for fd in files for x in fd.raw.get(topic, [])]
        if any(items[i][0] > items[i + 1][0] for i in range(len(items) - 1)):
            items.sort(key=lambda x: x[0])
        rec.messages += len(items)
        topics[topic].read = len(items)
        ad = ADAPTERS[mt]
        kw = {"side": "a_s" if role == "starboard" else "a_p"} if isinstance(ad, Float64Adapter) else {}
        fields = columnar(store, mt, [raw for _, raw in items]) if mt in store.fielddefs else None
        if fields is not None:  # one layout: every field of every message at once
            streams[topic] = ad.from_fields(topic, np.fromiter((t for t, _ in items), np.int64, len(items)), fields,
                                            **kw)
            topics[topic].decoded = "fixed layout (numpy)"
            continue
        topics[topic].decoded = "generic (rosbags)"
        msgs, log_ns, bad = [], [], 0
        for t, raw in items:
            try:
                msgs.append(store.deserialize_ros1(raw, mt))
                log_ns.append(t)
            except Exception:
                bad += 1
        if bad:
            rec.details.append(f"{topic}: {bad} message(s) failed to decode and were dropped")
            rec.damaged = True  # not "intact": a message was lost
        if not msgs:
            continue
        streams[topic] = ad.from_messages(topic, np.asarray(log_ns, dtype=np.int64), msgs, **kw)
    seen = topics_seen(topic_list)
    df = assemble(paths, "ros1", streams, plan, overrides, vehicle=vehicle_from_topics(topic_list), recovery=rec,
                  warnings=warnings, heading_units_default=heading_units_by_source(topic_list), label=label, seen=seen)
    return df, topic_list, rec
