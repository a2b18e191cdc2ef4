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
from .base import Overrides, TopicInfo, assemble, plan_roles, topics_seen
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


def has_db3_only(folder: Path) -> bool:
    """A folder of rosbag2 sqlite3 files without its metadata.yaml (a recording that was
    killed, or the reindex tests' input)."""
    return folder.is_dir() and not (folder / "metadata.yaml").is_file() and any(folder.glob("*.db3"))


class _Db3Connection:
    """What rosbags' Reader gives per topic, for the sqlite fallback."""

    def __init__(self, topic: str, msgtype: str, msgcount: int, msgdef: str = ""):
        self.topic, self.msgtype, self.msgcount = topic, msgtype, msgcount
        self.msgdef = type("Def", (), {"data": msgdef, "format": "msg"})() if msgdef else None


def _storage_files(folder: Path, suffix: str = ".db3") -> list[Path]:
    """The bag's storage files of one kind, in metadata.yaml's order (else in name order)."""
    meta = folder / "metadata.yaml"
    if meta.is_file():
        import re

        names = re.findall(rf"^\s*-\s*(\S+{re.escape(suffix)})\s*$", meta.read_text(errors="replace")[:1 << 20], re.M)
        files = [folder / Path(n).name for n in dict.fromkeys(names) if (folder / Path(n).name).is_file()]
        if files:
            return files
    return sorted(folder.glob(f"*{suffix}"), key=lambda p: (len(p.name), p.name))


DB3_BLOCK = 2000


class Db3Rows:
    """rosbag2 sqlite3 storage read by sqlite itself, row by row where a page is damaged:
    rosbags refuses a bag whose database reports itself malformed, although sqlite can still
    read most of its rows (4,674 of 4,695 with one flipped byte)."""

    def __init__(self, folder: Path):
        import sqlite3

        self.files = _storage_files(folder)
        self.cons = []
        self.bad_rows = 0
        topics: dict[str, list] = {}
        self.topic_ids: list[dict[int, str]] = []
        for f in self.files:
            con = sqlite3.connect(f"file:{f}?mode=ro&immutable=1", uri=True)
            self.cons.append(con)
            ids = {}
            try:
                rows = con.execute("SELECT id, name, type FROM topics").fetchall()
            except sqlite3.DatabaseError:
                rows = []
            defs = {}
            try:
                defs = {t: d for t, d in con.execute(
                    "SELECT topic_type, encoded_message_definition FROM message_definitions")}
            except sqlite3.DatabaseError:
                pass
            for tid, name, typ in rows:
                ids[int(tid)] = name
                topics.setdefault(name, [typ, 0, defs.get(typ, "")])
            try:
                counts = dict(con.execute("SELECT topic_id, count(*) FROM messages GROUP BY topic_id").fetchall())
            except sqlite3.DatabaseError:  # a damaged index: count by walking the rows
                counts = {}
                for (tid,) in self._rows(con, "topic_id", (), count_bad=False):
                    counts[tid] = counts.get(tid, 0) + 1
            for tid, n in counts.items():
                if int(tid) in ids:
                    topics[ids[int(tid)]][1] += int(n)
            self.topic_ids.append(ids)
        if not topics:
            raise BadInputError(f"{folder}: its .db3 files hold no readable topics table (not rosbag2 sqlite3 storage, "
                                "or damaged beyond reading)")
        self.connections = [_Db3Connection(t, v[0], v[1], v[2]) for t, v in sorted(topics.items())]

    def _rows(self, con, columns: str, tids: tuple, count_bad: bool = True):
        """The messages table's rows in id order, a block at a time, and one by one within a
        block that a damaged page makes unreadable (each unreadable row counted)."""
        import sqlite3

        where = f" AND topic_id IN ({','.join('?' * len(tids))})" if tids else ""
        top = None
        for sql in ("SELECT max(id) FROM messages", "SELECT id FROM messages ORDER BY id DESC LIMIT 1"):
            try:
                top = con.execute(sql).fetchone()[0]
                break
            except sqlite3.DatabaseError:
                continue
        if top is None:
            self.bad_rows += int(count_bad)
            return
        for lo in range(1, int(top) + 1, DB3_BLOCK):
            hi = lo + DB3_BLOCK - 1
            try:
                rows = con.execute(f"SELECT {columns} FROM messages WHERE id BETWEEN ? AND ?{where} ORDER BY id",
                                   (lo, hi, *tids)).fetchall()
            except sqlite3.DatabaseError:  # a damaged page: each row on its own
                rows = []
                for i in range(lo, hi + 1):
                    try:
                        r = con.execute(f"SELECT {columns} FROM messages WHERE id = ?{where}", (i, *tids)).fetchone()
                    except sqlite3.DatabaseError:
                        self.bad_rows += int(count_bad)
                        continue
                    if r is not None:
                        rows.append(r)
            yield from rows

    inflate: str | None = None  # a bag compressed per message: each message's codec

    def messages(self, connections):
        from .inflate import inflate

        wanted = {c.topic for c in connections}
        conn_of = {c.topic: c for c in connections}
        for con, ids in zip(self.cons, self.topic_ids):
            tids = tuple(i for i, name in ids.items() if name in wanted)
            if not tids:
                continue
            for tid, t_ns, data in self._rows(con, "topic_id, timestamp, data", tids):
                if self.inflate:
                    try:
                        data = bytes(inflate(self.inflate, data, None))
                    except Exception:  # noqa: BLE001 (a bomb or damage: the message is dropped, counted)
                        self.bad_rows += 1
                        continue
                yield conn_of[ids[int(tid)]], int(t_ns), data

    def close(self):
        for con in self.cons:
            con.close()


MAX_METADATA_BYTES = 4 << 20  # a bag of thousands of topics and files has a few hundred KiB


def _compression(text: str) -> tuple[str, str, str] | None:
    """(format, mode, storage) from metadata.yaml's text when the bag is compressed, else None."""
    import re

    fmt_ = re.search(r"^\s*compression_format:\s*['\"]?(\w*)", text, re.M)
    mode = re.search(r"^\s*compression_mode:\s*['\"]?(\w*)", text, re.M)
    storage = re.search(r"^\s*storage_identifier:\s*['\"]?(\w*)", text, re.M)
    if not fmt_ or not fmt_.group(1) or not mode or mode.group(1).lower() not in ("file", "message"):
        return None
    return fmt_.group(1).lower(), mode.group(1).lower(), (storage.group(1).lower() if storage else "sqlite3")


TMP_PREFIX = "auv-replay-rosbag2."


def _inflate_files(folder: Path, fmt_: str, label: str, suffix: str = ".db3"):
    """The bag's compressed storage files inflated, each within the bounded inflate's limits,
    into a temporary folder (removed by the caller on every exit; one named with this
    process's id, so a batch parent that kills it removes it too)."""
    import os
    import tempfile

    from .inflate import inflate

    tmp = tempfile.TemporaryDirectory(prefix=f"{TMP_PREFIX}{os.getpid()}.")
    try:
        files = _storage_files(folder, f"{suffix}.{fmt_}")
        if not files:
            raise BadInputError(f"{label}: metadata.yaml says {fmt_} per file, but no *{suffix}.{fmt_} file is there")
        for f in files:
            data = inflate(fmt_, f.read_bytes(), None)
            (Path(tmp.name) / f.name[: -(len(fmt_) + 1)]).write_bytes(data)
    except BaseException:
        tmp.cleanup()
        raise
    return tmp


def _open_reader(folder: Path, label: str, rec: Recovery, comp):
    """(the reader, a temporary folder to remove after it or None): rosbags' Reader, or
    sqlite row by row (no metadata, damaged, or compressed storage)."""
    from rosbags.rosbag2 import Reader

    if comp is not None and comp[2] == "sqlite3":
        # rosbags inflates compressed bags unbounded (a 98 KB message to 6.1 GB, a 1.4 MB
        # .db3.zstd to 3.2 GB of temp file): the storage is read by sqlite and inflated by
        # the project's bounded inflate instead
        fmt_, mode, _ = comp
        rec.details.append(f"{fmt_} compression per {mode}: inflated within the same bounds as every other log")
        if mode == "file":
            tmpdir = _inflate_files(folder, fmt_, label)
            return Db3Rows(Path(tmpdir.name)), tmpdir
        reader = Db3Rows(folder)
        reader.inflate = fmt_
        return reader, None
    if has_db3_only(folder):
        rec.details.append("no metadata.yaml beside the .db3 files: read them directly, in name order")
        return Db3Rows(folder), None
    try:
        reader = Reader(folder)
        reader.open()
        return reader, None
    except Exception as exc:
        if not any(folder.glob("*.db3")):
            raise BadInputError(f"{label}: cannot open as a ROS 2 bag ({type(exc).__name__}: {exc})") from None
        rec.details.append(f"rosbags cannot open it ({type(exc).__name__}: {exc}); read row by row with sqlite")
        rec.damaged = "malformed" in str(exc) or "corrupt" in str(exc).lower()
        return Db3Rows(folder), None


def _messages(reader, wanted, store, rec):
    """(decoded messages and their log times per topic, failures per topic, messages read)."""
    msgs: dict[str, list] = {c.topic: [] for c in wanted}
    times: dict[str, list] = {c.topic: [] for c in wanted}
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
    return msgs, times, bad, n_read


def _streams(msgs, times, types, topics, plan) -> dict:
    role_of = {}
    for role, topic in plan.items():
        role_of.setdefault(topic, role)
    streams = {}
    for topic in set(plan.values()):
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
    return streams


def _is_mcap_storage(folder: Path, meta_text: str | None, comp) -> bool:
    if comp is not None:
        return comp[2] == "mcap"
    if meta_text is not None:
        import re

        storage = re.search(r"^\s*storage_identifier:\s*['\"]?(\w*)", meta_text, re.M)
        if storage and storage.group(1):
            return storage.group(1).lower() == "mcap"
    return not any(folder.glob("*.db3")) and any(folder.glob("*.mcap"))


def _merged_topics(logs) -> list[TopicInfo]:
    """One topic list over the bag's storage files (a split bag repeats its topics)."""
    merged: dict[str, TopicInfo] = {}
    for log_ in logs:
        for t in log_.topics():
            m = merged.get(t.name)
            if m is None:
                merged[t.name] = TopicInfo(t.name, t.type, t.count, t.first_ns, t.last_ns)
                continue
            if m.type != t.type:
                continue  # as within one file: the topic's first type is read
            m.count += t.count
            m.first_ns = t.first_ns if m.first_ns is None else min(m.first_ns, t.first_ns or m.first_ns)
            m.last_ns = t.last_ns if m.last_ns is None else max(m.last_ns, t.last_ns or m.last_ns)
    return sorted(merged.values(), key=lambda t: t.name)


def _merge_recovery(rec: Recovery, name: str, part: Recovery) -> None:
    rec.damaged |= part.damaged
    rec.dropped_chunks += part.dropped_chunks
    rec.salvaged_messages += part.salvaged_messages
    rec.messages += part.messages
    if part.stopped_at and not rec.stopped_at:
        rec.stopped_at = f"{name}: {part.stopped_at}"
    rec.details.extend(f"{name}: {d}" for d in part.details)


def _read_mcap_storage(folder: Path, overrides: Overrides, label: str, rec: Recovery, comp):
    """A bag stored as MCAP, read by the project's own MCAP reader, file by file: its chunks
    inflated within the bounds every MCAP gets (rosbags' reader inflates without bound: a
    101 KB storage file took 6.1 GB), compressed files inflated bounded into a temporary
    folder, compressed messages inflated bounded one by one."""
    from .mcaplog import McapLog, _time_ordered, concat_streams, decoded_label

    meta = folder / "metadata.yaml"
    tmpdir, codec = None, None
    if comp is not None:
        rec.details.append(f"{comp[0]} compression per {comp[1]}: inflated within the same bounds as every other log")
        if comp[1] == "file":
            tmpdir = _inflate_files(folder, comp[0], label, ".mcap")
        else:
            codec = comp[0]
    logs = []
    try:
        files = _storage_files(Path(tmpdir.name) if tmpdir else folder, ".mcap")
        if not files:
            raise BadInputError(f"{label}: metadata.yaml names MCAP storage, but no .mcap file is there")
        for f in files:
            logs.append(McapLog(f))
            logs[-1].message_codec = codec
        topics = _merged_topics(logs)
        plan, warnings = plan_roles(topics, overrides, label)
        wanted: dict[str, str] = {}
        for role, topic in plan.items():
            wanted.setdefault(topic, role)
        pieces: dict[str, list] = {}
        how: dict[str, dict[str, int]] = {}
        for f, log_ in zip(files, logs):
            streams, _ = log_.read_topics(wanted)
            for topic, st in streams.items():
                pieces.setdefault(topic, []).append(st)
            for topic, kinds in log_.how.items():
                merged = how.setdefault(topic, {})
                for k, v in kinds.items():
                    merged[k] = merged.get(k, 0) + v
            _merge_recovery(rec, f.name, log_.scan.recovery)
            for t in topics:
                if t.name in wanted:
                    t.read = (t.read or 0) + log_.read_counts.get(t.name, 0)
    finally:
        for log_ in logs:
            log_.close()
        if tmpdir is not None:
            tmpdir.cleanup()
    for t in topics:
        t.decoded = decoded_label(how.get(t.name) or {})
    streams = {t: _time_ordered(concat_streams(p)) for t, p in pieces.items()}
    paths = ([meta] if meta.is_file() else []) + sorted(p for p in folder.iterdir() if p.is_file() and (
        p.suffix == ".mcap" or p.name.endswith(".mcap.zstd")))
    seen = topics_seen(topics)
    df = assemble(paths, "rosbag2", streams, plan, overrides, vehicle=vehicle_from_topics(topics), recovery=rec,
                  warnings=warnings, heading_units_default=heading_units_by_source(topics), label=label, seen=seen)
    return df, topics, rec


def read_rosbag2(folder: Path, overrides: Overrides):
    """The canonical table of a rosbag2 folder: topics planned to roles, the wanted ones
    decoded (rosbags' typestore, with the bag's own message definitions), then assembled."""
    label = str(folder)
    rec = Recovery()
    meta = folder / "metadata.yaml"
    if meta.is_file() and meta.stat().st_size > MAX_METADATA_BYTES:  # before a byte of it is read
        raise BadInputError(f"{meta}: {meta.stat().st_size / 2**20:.0f} MiB, more than a rosbag2 metadata.yaml holds "
                            f"({MAX_METADATA_BYTES >> 20} MiB at most); not read")
    meta_text = meta.read_text(errors="replace") if meta.is_file() else None  # read once, for both storages
    comp = _compression(meta_text) if meta_text is not None else None
    if _is_mcap_storage(folder, meta_text, comp):
        return _read_mcap_storage(folder, overrides, label, rec, comp)
    reader, tmpdir = _open_reader(folder, label, rec, comp)
    try:
        counts: dict[str, int] = {}
        types: dict[str, str] = {}
        for c in reader.connections:
            counts[c.topic] = counts.get(c.topic, 0) + int(c.msgcount)
            types.setdefault(c.topic, c.msgtype)
        topics = [TopicInfo(t, types[t], counts[t]) for t in sorted(types)]
        plan, warnings = plan_roles(topics, overrides, label)
        # only the planned topics' definitions are parsed: a bag of 40,000 topics with their
        # definitions took 5 minutes registering types it never read
        planned = [c for c in reader.connections if c.topic in set(plan.values())]
        store, type_warnings = _typestore(planned)
        warnings += type_warnings
        wanted = [c for c in planned if c.msgtype in store.types]
        msgs, times, bad, n_read = _messages(reader, wanted, store, rec)
        # what the sources' SHA-256 covers: the metadata and every storage file
        paths = ([folder / "metadata.yaml"] if (folder / "metadata.yaml").is_file() else []) + sorted(
            p for p in folder.iterdir() if p.suffix in (".db3", ".mcap", ".zstd"))
    finally:
        reader.close()
        if tmpdir is not None:
            tmpdir.cleanup()
    if isinstance(reader, Db3Rows) and reader.bad_rows:
        rec.damaged = True
        rec.details.append(f"{reader.bad_rows} row(s) of the .db3 storage unreadable (damaged pages) and skipped")
    for topic, n in bad.items():
        rec.details.append(f"{topic}: {n} message(s) failed to decode and were dropped")
        rec.damaged = True  # not "intact": a message was lost
    rec.messages = n_read
    streams = _streams(msgs, times, types, topics, plan)
    seen = topics_seen(topics)
    df = assemble(paths, "rosbag2", streams, plan, overrides, vehicle=vehicle_from_topics(topics), recovery=rec,
                  warnings=warnings, heading_units_default=heading_units_by_source(topics), label=label, seen=seen)
    return df, topics, rec
