"""ROS 2 bags as `ros2 bag record` leaves them: a folder with metadata.yaml and one or more
.db3 (sqlite3, rosbag2's default storage through Humble) or .mcap files, split or compressed
per file. Read with rosbags' rosbag2 Reader, which follows metadata.yaml's file order; the
message types are built from the definitions stored in the bag (ROS 2 Humble's own types
where a bag stores none)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import BadInputError
from .adapters import ADAPTERS, Float64Adapter
from .base import Overrides, TopicInfo, assemble, plan_roles
from .mcaplog import heading_units_by_source, vehicle_from_topics
from .table import Recovery


def is_rosbag2(folder: Path) -> bool:
    return folder.is_dir() and (folder / "metadata.yaml").is_file()


def _typestore(connections):
    from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    warnings = []
    for c in connections:
        md = getattr(c, "msgdef", None)
        text = getattr(md, "data", "") if md is not None else ""
        if not text or c.msgtype in store.types:
            continue
        try:
            fmt = str(getattr(md, "format", "msg")).lower()
            store.register(get_types_from_idl(text) if "idl" in fmt else get_types_from_msg(text, c.msgtype))
        except Exception as exc:  # a stored definition that does not parse: its topics are skipped
            warnings.append(f"{c.msgtype}: its stored definition does not parse ({type(exc).__name__}); its topics "
                            "are skipped")
    return store, warnings


def read_rosbag2(folder: Path, overrides: Overrides):
    from rosbags.rosbag2 import Reader

    label = str(folder)
    rec = Recovery()
    try:
        reader = Reader(folder)
        reader.open()
    except Exception as exc:
        raise BadInputError(f"{label}: cannot open as a ROS 2 bag ({type(exc).__name__}: {exc})") from None
    try:
        counts: dict[str, int] = {}
        types: dict[str, str] = {}
        for c in reader.connections:
            counts[c.topic] = counts.get(c.topic, 0) + int(c.msgcount)
            types.setdefault(c.topic, c.msgtype)
        topics = [TopicInfo(t, types[t], counts[t]) for t in sorted(types)]
        plan, warnings = plan_roles(topics, overrides, label)
        store, type_warnings = _typestore(reader.connections)
        warnings += type_warnings
        wanted_topics = set(plan.values())
        wanted = [c for c in reader.connections if c.topic in wanted_topics and c.msgtype in store.types]
        role_of = {}
        for role, topic in plan.items():
            role_of.setdefault(topic, role)
        msgs: dict[str, list] = {t: [] for t in wanted_topics}
        times: dict[str, list] = {t: [] for t in wanted_topics}
        bad: dict[str, int] = {}
        n_read = 0
        try:
            for conn, t_ns, raw in reader.messages(connections=wanted) if wanted else ():
                n_read += 1
                try:
                    msgs[conn.topic].append(store.deserialize_cdr(raw, conn.msgtype))
                    times[conn.topic].append(t_ns)
                except Exception:
                    bad[conn.topic] = bad.get(conn.topic, 0) + 1
        except Exception as exc:  # a damaged storage file: keep what was read before it
            rec.damaged = True
            rec.stopped_at = f"{type(exc).__name__}: {exc}"
        # what the sources' SHA-256 covers: the metadata and every storage file
        paths = [folder / "metadata.yaml"] + sorted(p for p in folder.iterdir() if p.suffix in (".db3", ".mcap", ".zstd"))
    finally:
        reader.close()
    for topic, n in bad.items():
        rec.details.append(f"{topic}: {n} message(s) failed to decode and were dropped")
    rec.messages = n_read
    streams = {}
    for topic in wanted_topics:
        if not msgs.get(topic):
            continue
        ad = ADAPTERS[types[topic]]
        log_ns = np.asarray(times[topic], dtype=np.int64)
        ti = next(t for t in topics if t.name == topic)
        ti.first_ns, ti.last_ns = int(log_ns.min()), int(log_ns.max())
        ti.read = int(log_ns.size)
        ti.decoded = "generic (rosbags)"
        if isinstance(ad, Float64Adapter):
            streams[topic] = ad.from_messages(topic, log_ns, msgs[topic],
                                              side="a_s" if role_of[topic] == "starboard" else "a_p")
        else:
            streams[topic] = ad.from_messages(topic, log_ns, msgs[topic])
        msgs[topic] = []  # the decoded objects go as soon as their columns exist
    seen = "topics: " + ", ".join(f"{t.name} [{t.type}]" for t in topics) if topics else "no topics"
    df = assemble(paths, "rosbag2", streams, plan, overrides, vehicle=vehicle_from_topics(topics), recovery=rec,
                  warnings=warnings, heading_units_default=heading_units_by_source(topics), label=label, seen=seen)
    return df, topics, rec
