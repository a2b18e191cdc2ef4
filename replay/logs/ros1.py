"""ROS 1 bags (what the MEDUSA stack records): one bag or a split set, read through rosbags,
decoding custom types (auv_msgs, dsor_msgs) from the definitions stored in the bag.

rosbags refuses a crash-truncated bag ("Bag index looks damaged" / not indexed); such a bag
is read by a linear scan of its records, parsed with rosbags' own record-header reader, up
to where it is intact.
"""
from __future__ import annotations

import io
import struct
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import BadInputError
from .adapters import ADAPTERS, Float64Adapter
from .base import Overrides, TopicInfo, assemble, plan_roles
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


def _scan_bag(path: Path, rec: Recovery) -> _FileData:
    """Linear scan of a bag v2.0: chunks, connections and message records in file order."""
    from rosbags.rosbag1.reader import Header, ReaderError
    from rosbags.typesys.msg import normalize_msgtype

    fd = _FileData()
    size = path.stat().st_size
    with open(path, "rb") as f:
        _check_magic(path, f)

        def records(src, end):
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

        def handle(header, data):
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

        try:
            for header, data, partial, start in records(f, size):
                op = header.get_uint8("op")
                if op == 5:  # chunk: its records, decompressed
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
                        rec.details.append(f"{path.name}: dropped a chunk at byte {start}: "
                                           f"{type(exc).__name__}: {exc}")
                        if partial:
                            break
                        continue
                    src = io.BytesIO(inner)
                    before = rec.messages
                    try:
                        for h2, d2, _, _ in records(src, len(inner)):
                            handle(h2, d2)
                    except EOFError as exc:
                        if not partial:
                            rec.details.append(f"{path.name}: chunk cut short at {exc}")
                    if partial:
                        rec.salvaged_messages += rec.messages - before
                elif op in (2, 7):
                    handle(header, data)
                if partial:
                    rec.damaged = True
                    rec.stopped_at = f"{path.name} byte {start} of {size} (cut inside a chunk; its first " \
                                     f"{rec.salvaged_messages} message(s) salvaged)"
                    break
        except EOFError as exc:
            rec.stopped_at = f"{path.name} {exc}"
    return fd


MAGIC = b"#ROSBAG V2.0\n"


def _check_magic(path: Path, f) -> None:
    """A bounded look at the magic (a readline on a sparse or binary file reads gigabytes)."""
    if f.read(len(MAGIC)) != MAGIC:
        raise BadInputError(f"{path}: not a ROS 1 bag v2.0 (bad magic)")


def _indexed_bag(path: Path, rec: Recovery) -> _FileData:
    from rosbags.rosbag1 import Reader

    fd = _FileData()
    with open(path, "rb") as f:
        _check_magic(path, f)
    with Reader(path) as reader:
        # rosbags inflates a chunk in one call, unbounded: a bz2 chunk of a few kilobytes
        # took 8 GB. Its chunks get our bounded decompression instead.
        reader.chunks = {pos: ch._replace(decompressor=_bounded(ch.decompressor)) for pos, ch in reader.chunks.items()}
        for c in reader.connections:
            fd.conns[c.id] = _Conn(c.topic, c.msgtype, c.msgdef.data)
        wanted = [c for c in reader.connections if c.msgtype in ADAPTERS]
        for c in reader.connections:
            fd.counts[c.topic] += c.msgcount
        for conn, t, raw in reader.messages(connections=wanted) if wanted else ():
            fd.raw[conn.topic].append((t, raw))
            fd.first.setdefault(conn.topic, t)
            fd.last[conn.topic] = t
        rec.messages += sum(c.msgcount for c in reader.connections)
    return fd


def _bounded(decompressor):
    from rosbags.rosbag1.reader import decompressors

    comp = next((k for k, v in decompressors.items() if v is decompressor), "none")
    return lambda data: bytes(inflate(comp, data))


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
    files = []
    for p in paths:
        try:
            files.append(_indexed_bag(p, rec))
        except BadInputError:
            raise
        except Exception as exc:  # a damaged index or chunk, whatever rosbags or a codec raises
            rec.damaged = True
            rec.details.append(f"{p.name}: {type(exc).__name__}: {exc}; read by a linear scan instead")
            files.append(_scan_bag(p, rec))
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
        if not msgs:
            continue
        streams[topic] = ad.from_messages(topic, np.asarray(log_ns, dtype=np.int64), msgs, **kw)
    seen = "topics: " + ", ".join(f"{t.name} [{t.type}]" for t in topic_list) if topic_list else "no topics"
    df = assemble(paths, "ros1", streams, plan, overrides, vehicle=vehicle_from_topics(topic_list), recovery=rec,
                  warnings=warnings, heading_units_default=heading_units_by_source(topic_list), label=label, seen=seen)
    return df, topic_list, rec
