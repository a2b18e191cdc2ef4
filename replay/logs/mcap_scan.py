"""The framing walk of an MCAP file: top-level records, chunk headers with their message
indexes, the summary's chunk index, and the recovery of damage (resync, salvage of a cut
chunk, CRC checks). mcap's readers stop, or yield nothing, at the first damage, and say
nothing of where, so the walk is ours; record contents are parsed with mcap's own classes."""
from __future__ import annotations

import io
import struct

try:  # ISA-L's CRC-32: the same value as zlib's at about 4x the speed (5.5 against 1.5 GB/s here)
    from isal.isal_zlib import crc32
except ImportError:  # pragma: no cover - isal is a dependency; zlib is the fallback
    from zlib import crc32
from dataclasses import dataclass, field

import numpy as np

from ..errors import BadInputError
from .cdr import Fields
from .table import Recovery

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_MESSAGE_INDEX = 1, 2, 3, 4, 5, 6, 7
OP_METADATA, OP_DATA_END = 0x0C, 0x0F
KNOWN_OPS = set(range(1, 0x10))
_CHUNK_FIXED = struct.Struct("<QQQI")  # start, end, uncompressed size, crc
RESYNC_WINDOW = 64 << 20


@dataclass
class ChunkRef:
    offset: int
    data_off: int
    data_len: int
    uncompressed_size: int
    crc: int
    compression: str
    channels: set[int] | None = None
    counts: dict[int, int] = field(default_factory=dict)
    times: dict[int, tuple[int, int]] = field(default_factory=dict)
    truncated: bool = False
    index: dict[int, tuple[int, int]] = field(default_factory=dict)  # channel -> (file offset, count) of its index entries


@dataclass
class Scan:
    schemas: dict[int, object] = field(default_factory=dict)
    channels: dict[int, object] = field(default_factory=dict)
    chunks: list[ChunkRef] = field(default_factory=list)
    loose: list[tuple[int, int, int, int]] = field(default_factory=list)  # channel, log time, offset, length
    metadata: dict[str, dict] = field(default_factory=dict)
    recovery: Recovery = field(default_factory=Recovery)
    profile: str = ""
    footer: bool = False
    unknown: int = 0  # records of an opcode this reader does not know, skipped by their length


def _read(cls, body):
    from mcap.data_stream import ReadDataStream

    return cls.read(ReadDataStream(io.BytesIO(bytes(body))))


def _parse_chunk_header(buf, off: int, end_of_file: int, length: int | None = None) -> tuple[ChunkRef, int] | None:
    """Chunk at buf[off] (its opcode); returns the ref and the record end, or None if no chunk.
    `length` overrides the record's own length field (from an intact summary's chunk index,
    when that field is damaged). Fields after the known ones are ignored, as the spec says."""
    if off + 9 + _CHUNK_FIXED.size + 4 > end_of_file or buf[off] != OP_CHUNK:
        return None
    if length is None:
        length = struct.unpack_from("<Q", buf, off + 1)[0]
    p = off + 9
    _, _, usize, crc = _CHUNK_FIXED.unpack_from(buf, p)
    p += _CHUNK_FIXED.size
    clen = struct.unpack_from("<I", buf, p)[0]
    if clen > 16 or p + 4 + clen + 8 > end_of_file:
        return None
    try:
        comp = bytes(buf[p + 4:p + 4 + clen]).decode("ascii")
    except UnicodeDecodeError:
        return None
    if comp not in ("", "zstd", "lz4"):
        return None
    p += 4 + clen
    rlen = struct.unpack_from("<Q", buf, p)[0]
    p += 8
    if length < _CHUNK_FIXED.size + 4 + clen + 8 + rlen or usize > 1 << 34:
        return None
    rec_end = off + 9 + length
    ref = ChunkRef(off, p, rlen, usize, crc, comp)
    if rec_end > end_of_file:
        ref.truncated = True
        ref.data_len = end_of_file - p
    return ref, rec_end


def _resync(buf, start: int, size: int) -> int | None:
    """Offset of the next plausible compressed chunk after damage at `start`, if any."""
    stop = min(size, start + RESYNC_WINDOW)
    best = None
    for sig in (b"\x04\x00\x00\x00zstd", b"\x03\x00\x00\x00lz4"):
        pos = start
        while True:
            hit = buf.find(sig, pos, stop)
            if hit < 0:
                break
            cand = hit - 37
            if cand > start and _parse_chunk_header(buf, cand, size) is not None:
                best = cand if best is None else min(best, cand)
                break
            pos = hit + 1
    plain = _resync_uncompressed(buf, start + 1, best if best is not None else stop, size)
    return plain if plain is not None else best


def _resync_uncompressed(buf, start: int, stop: int, size: int) -> int | None:
    """The next uncompressed chunk (what rosbags-convert writes): no compression name to
    search for, so every chunk opcode whose compression length is 0 is a candidate, checked
    by the header's own consistency."""
    view = np.frombuffer(buf, np.uint8, count=stop - start, offset=start) if stop > start else np.zeros(0, np.uint8)
    for i in np.flatnonzero(view == OP_CHUNK)[:200_000]:
        cand = start + int(i)
        if cand + 45 <= size and bytes(buf[cand + 37:cand + 41]) == b"\x00\x00\x00\x00" \
                and _parse_chunk_header(buf, cand, size) is not None:
            return cand
    return None


def summary_chunk_offsets(buf, size: int) -> dict[int, int]:
    """Chunk start offset -> record length from an intact summary's ChunkIndex records (empty
    when the footer or the summary is missing or damaged)."""
    out: dict[int, int] = {}
    foot = size - len(MAGIC) - 29
    if foot < len(MAGIC) or bytes(buf[size - len(MAGIC):size]) != MAGIC or buf[foot] != OP_FOOTER:
        return out
    summary_start = struct.unpack_from("<Q", buf, foot + 9)[0]
    off = summary_start
    if not len(MAGIC) <= off < foot:
        return out
    while off + 9 <= foot:
        op = buf[off]
        length = struct.unpack_from("<Q", buf, off + 1)[0]
        if off + 9 + length > foot:
            return {}
        if op == 0x08 and length >= 32:  # ChunkIndex: start and end time, then offset and length
            start, clen = struct.unpack_from("<QQ", buf, off + 9 + 16)
            if start + clen <= size:
                out[int(start)] = int(clen)
        off += 9 + length
    return out


def _skip_damage(buf, off: int, size: int, rec: Recovery, why: str, index: dict[int, int] | None = None) -> int | None:
    """Record damage at `off`; the offset of the next plausible chunk, or None (reading stops).
    An intact summary's chunk index says where the next chunk starts; without it, a search."""
    rec.damaged = True
    later = [o for o in (index or {}) if o > off]
    nxt = min(later) if later else _resync(buf, off + 1, size)
    if nxt is None:
        rec.stopped_at = f"byte {off} of {size} ({why})"
    else:
        rec.details.append(f"skipped {nxt - off} damaged bytes at {off}")
    return nxt


def _message_index(buf, start: int, end: int) -> tuple[int, int, int, int] | None:
    """(channel id, entries, first and last log time) of a MessageIndex record body.

    Parsed with numpy rather than mcap's MessageIndex class, which reads each entry in Python
    (half the ingest time of a large log)."""
    if end - start < 6:
        return None
    ch, nbytes = struct.unpack_from("<HI", buf, start)
    if nbytes % 16 or start + 6 + nbytes > end:  # fields after the entries are ignored (spec)
        return None
    if nbytes == 0:
        return ch, 0, 0, 0
    entries = np.frombuffer(buf, dtype="<u8", count=nbytes // 8, offset=start + 6)
    times = entries[0::2]
    return ch, int(times.size), int(times.min()), int(times.max())


def _register(sc: "Scan", op: int, body) -> bool:
    """Add a Schema or Channel record (parsed by mcap's record classes) to the scan."""
    from mcap.records import Channel, Schema

    try:
        if op == OP_SCHEMA:
            rec = _read(Schema, body)
            sc.schemas.setdefault(rec.id, rec)
        else:
            rec = _read(Channel, body)
            sc.channels.setdefault(rec.id, rec)
    except Exception:  # any parse failure of a damaged record
        return False
    return True


def _chunk_at(sc: Scan, buf, off: int, size: int, index: dict[int, int]) -> tuple[str, int]:
    """A chunk record at `off`: ("next", its end), ("skip", where reading resumes past the
    damage, or -1 for nowhere) or ("stop", a truncated last chunk)."""
    rec = sc.recovery
    end = off + 9 + struct.unpack_from("<Q", buf, off + 1)[0]
    parsed = _parse_chunk_header(buf, off, size)
    if off in index and (parsed is None or parsed[1] != off + index[off]):
        # the chunk's own length field is damaged; the summary's chunk index knows it
        alt = _parse_chunk_header(buf, off, size, index[off] - 9)
        if alt is not None:
            parsed = alt
            rec.damaged = True
            rec.details.append(f"chunk at byte {off}: its header's length is damaged; read with the length "
                               "the summary's chunk index gives")
            end = off + index[off]
    if parsed is None:
        nxt = _skip_damage(buf, off, size, rec, "damaged chunk header", index)
        return "skip", -1 if nxt is None else nxt
    ref, _ = parsed
    if ref.truncated and _resync(buf, off + 1, size) is not None:
        # a length reaching past the end of the file, with a chunk after it: a damaged length
        # field, not the last chunk of a cut file
        nxt = _skip_damage(buf, off, size, rec, "damaged chunk length", index)
        return "skip", -1 if nxt is None else nxt
    sc.chunks.append(ref)
    if ref.truncated:
        rec.damaged = True
        rec.stopped_at = f"byte {off} of {size} (file truncated inside the last chunk)"
        return "stop", off
    return "next", end


def _index_record(chunk: ChunkRef, buf, off: int, end: int) -> None:
    """A message index after a chunk: which channels it holds, how many messages, when."""
    parsed_index = _message_index(buf, off + 9, end)
    if parsed_index is None:  # a damaged index only costs the chunk-skipping shortcut
        chunk.channels = None
        return
    ch, n, lo, hi = parsed_index
    if chunk.channels is None:
        chunk.channels = set()
    chunk.channels.add(ch)
    chunk.counts[ch] = n
    chunk.index[ch] = (off + 9 + 6, n)
    if n:
        chunk.times[ch] = (lo, hi)


def _small_record(sc: Scan, op: int, buf, off: int, end: int, length: int) -> None:
    """Schema, channel, loose message, metadata and header records."""
    from mcap.records import Metadata

    rec = sc.recovery
    if op in (OP_SCHEMA, OP_CHANNEL):
        if not _register(sc, op, buf[off + 9:end]):
            rec.details.append(f"unreadable {'schema' if op == OP_SCHEMA else 'channel'} record at byte {off}")
    elif op == OP_MESSAGE:
        if length >= 22:
            ch = struct.unpack_from("<H", buf, off + 9)[0]
            lt = struct.unpack_from("<Q", buf, off + 9 + 6)[0]
            sc.loose.append((ch, lt, off + 9 + 22, length - 22))
    elif op == OP_METADATA:
        try:
            md = _read(Metadata, buf[off + 9:end])
            sc.metadata[md.name] = dict(md.metadata)
        except Exception:
            rec.details.append(f"unreadable metadata record at byte {off}")
    elif op == OP_HEADER:
        try:
            sc.profile = bytes(buf[off + 9 + 4:end]).split(b"\x00")[0].decode(errors="replace")
        except Exception:
            pass


def _framing(sc: Scan, buf, off: int, size: int, index) -> tuple[str, int]:
    """Whether the record at `off` can be read: ("read", its end), ("skip", the offset past an
    unknown record or past damage, -1 for nowhere) or ("stop", where the file ends inside it)."""
    rec = sc.recovery
    if off + 9 > size:
        rec.damaged = True
        rec.stopped_at = f"byte {off} of {size} (file ends inside a record header)"
        return "stop", off
    op = buf[off]
    end = off + 9 + struct.unpack_from("<Q", buf, off + 1)[0]
    if op not in KNOWN_OPS and op < 0x80 and end <= size and _frames_next(buf, end, size):
        sc.unknown += 1  # a record this reader does not know: skipped by its length (spec)
        return "skip", end
    if op not in KNOWN_OPS and op < 0x80 or (end > size and op != OP_CHUNK):
        if end > size and op in KNOWN_OPS:
            rec.damaged = True
            rec.stopped_at = f"byte {off} of {size} (file truncated inside a record)"
            return "stop", off
        nxt = _skip_damage(buf, off, size, rec, "damaged record framing", index)
        return "skip", -1 if nxt is None else nxt
    return "read", end


def scan(buf, size: int, label: str) -> Scan:
    """Walk the top-level records: schemas, channels, chunk headers with their message indexes."""
    sc = Scan()
    rec = sc.recovery
    if size < len(MAGIC) or bytes(buf[:len(MAGIC)]) != MAGIC:
        raise BadInputError(f"{label}: not an MCAP file (bad magic); convert it or check the path")
    off = len(MAGIC)
    index = summary_chunk_offsets(buf, size)
    while off < size:
        what, end = _framing(sc, buf, off, size, index)
        if what == "read":
            op = buf[off]
            if op == OP_CHUNK:
                what, end = _chunk_at(sc, buf, off, size, index)
            elif op == OP_MESSAGE_INDEX:
                if sc.chunks:
                    _index_record(sc.chunks[-1], buf, off, end)
            elif op == OP_FOOTER:
                sc.footer = True
                break
            else:
                _small_record(sc, op, buf, off, end, end - off - 9)
        if what == "stop" or end < 0:
            break
        off = end
    if not sc.footer and not rec.damaged:
        rec.damaged = True
        rec.stopped_at = f"byte {size} of {size} (no footer: the writer did not finish)"
    if sc.unknown:
        rec.details.append(f"skipped {sc.unknown} record(s) of an opcode this reader does not know, by their length")
    return sc


def _frames_next(buf, off: int, size: int) -> bool:
    """Whether a record boundary at `off` is plausible: the end of the file, or a record of a
    known (or user) opcode that fits in the file."""
    if off == size or (off + len(MAGIC) == size and bytes(buf[off:size]) == MAGIC):
        return True
    if off + 9 > size:
        return False
    op = buf[off]
    return (op in KNOWN_OPS or op >= 0x80) and off + 9 + struct.unpack_from("<Q", buf, off + 1)[0] <= size


def crc_ok(ref: ChunkRef, data) -> bool:
    """Whether inflated chunk bytes match the CRC the chunk stores (none stored: they do)."""
    return not ref.crc or crc32(data) == ref.crc


def intact_records(buf, ref: ChunkRef) -> np.ndarray | None:
    """An intact chunk's record bytes (inflated, CRC-checked), or None for any chunk that is
    not (cut off, damaged, failing its CRC): `_chunk_records` then says what can be kept.
    Touches nothing but the chunk's bytes, so it runs on a thread ahead of the decode."""
    from .inflate import inflate

    if ref.truncated:
        return None
    raw = memoryview(buf)[ref.data_off:ref.data_off + ref.data_len]
    try:
        data = inflate(ref.compression, raw, ref.uncompressed_size)
        if not crc_ok(ref, data):
            return None
    except Exception:  # noqa: BLE001 (damage of any kind: the careful path sorts it out)
        return None
    return np.frombuffer(data, dtype=np.uint8)


def inflated_zstd(buf, refs: list[ChunkRef]) -> list[np.ndarray] | None:
    """Intact zstd chunks' record bytes, not yet CRC-checked (`crc_ok`), by one call of
    zstandard's multi_decompress_to_buffer, which holds no GIL for the whole run of chunks
    (one call a chunk on a thread waited for the GIL between chunks, and gained nothing); each
    output is the size the chunk declares, which `limit_for` bounds. None if any of them is
    not intact: each then goes on its own."""
    import zstandard

    from .inflate import limit_for

    try:
        for ref in refs:
            limit_for(ref.data_len, ref.uncompressed_size)
        sizes = np.array([ref.uncompressed_size for ref in refs], dtype=np.uint64)
        frames = [memoryview(buf)[ref.data_off:ref.data_off + ref.data_len] for ref in refs]
        out = zstandard.ZstdDecompressor().multi_decompress_to_buffer(frames, decompressed_sizes=sizes.tobytes(),
                                                                       threads=1)
        return [np.frombuffer(out[i], dtype=np.uint8) for i in range(len(refs))]
    except Exception:  # noqa: BLE001 (damage of any kind: each chunk alone, the careful way if need be)
        return None


def _chunk_records(buf, ref: ChunkRef, rec: Recovery) -> tuple[np.ndarray | None, bool]:
    """The chunk's record bytes, CRC-validated, and whether they are a salvage (no CRC); None
    (and counted) when nothing of it can be trusted.

    A chunk whose compressed stream breaks (the codec detects the damage) keeps what its
    intact blocks decode to, as a cut-off chunk does: one flipped byte in the only chunk of a
    log lost all of it. A chunk that inflates but fails its CRC is dropped whole: the damage
    could be anywhere in it."""
    from .inflate import InflateError, inflate

    raw = memoryview(buf)[ref.data_off:ref.data_off + ref.data_len]  # no copy of uncompressed chunks
    try:
        if ref.truncated:  # salvage: as much as decodes, bounded by the compressed size
            data = inflate(ref.compression, raw, ref.uncompressed_size, partial=True)
            return np.frombuffer(data, dtype=np.uint8), True
        data = inflate(ref.compression, raw, ref.uncompressed_size)
        if not crc_ok(ref, data):
            raise ValueError("CRC mismatch")
    except Exception as exc:  # zstd/lz4 errors, CRC mismatch: the chunk is lost, the rest is not
        rec.damaged = True
        codec_error = not isinstance(exc, (ValueError, InflateError)) or "zstd" in str(exc).lower()
        if codec_error and ref.compression not in ("", "none"):
            try:
                data = inflate(ref.compression, raw, ref.uncompressed_size, partial=True)
            except Exception:  # noqa: BLE001 (nothing decodes: dropped below)
                data = b""
            if len(data):
                rec.details.append(f"chunk at byte {ref.offset}: {type(exc).__name__}: {exc}; kept the "
                                   f"{len(data):,} of {ref.uncompressed_size:,} bytes that decode before the damage")
                return np.frombuffer(data, dtype=np.uint8), True
        rec.dropped_chunks += 1
        rec.details.append(f"dropped chunk at byte {ref.offset}: {type(exc).__name__}: {exc}")
        return None, False
    return np.frombuffer(data, dtype=np.uint8), False


GAP_RECORDS_MAX = 4096  # records between indexed messages walked in Python, at most


@dataclass
class Listing:
    """A chunk's messages as its message indexes list them (record offsets in order, their
    channels and log times), not yet checked against the chunk's bytes (`check_listings`)."""

    offs: np.ndarray
    chans: np.ndarray
    times: np.ndarray
    channels: set[int]


def index_listing(buf, ref: ChunkRef, size: int) -> Listing | None:
    """The listing of an inflated chunk of `size` bytes from its message indexes, or None when
    they cannot stand for it: a channel without an index, an offset past the chunk."""
    if ref.truncated or ref.channels is None or set(ref.index) != ref.channels:
        return None
    parts = [(ch, np.frombuffer(buf, "<u8", count=2 * n, offset=at)) for ch, (at, n) in sorted(ref.index.items())]
    entries = np.concatenate([e for _, e in parts]) if parts else np.zeros(0, np.uint64)
    offs = entries[1::2]
    if offs.size and int(offs.max()) > size - 9 - 22:
        return None
    offs = offs.astype(np.int64)
    order = np.argsort(offs, kind="stable")
    chans = np.concatenate([np.full(e.size // 2, ch, np.int64) for ch, e in parts] or [np.zeros(0, np.int64)])
    return Listing(offs[order], chans[order], entries[0::2][order].view(np.int64), set(ref.index))


# a Message record's opcode, length and the body's channel, sequence and log time, packed
MESSAGE_HEAD = np.dtype([("op", "u1"), ("len", "<u8"), ("channel", "<u2"), ("seq", "<u4"), ("log_time", "<u8")])


def check_listings(data: np.ndarray, bases: list[int], sizes: list[int], listings: list[Listing]):
    """Whether the chunks at `bases` in `data` hold what their listings say: at each listed
    offset a message record of that channel and log time, the records in order without
    overlap, and between them only whole records of other kinds (schemas, channels), so that
    the indexes left out no message. Returns each listing's record lengths and the other
    records (opcode, body offset, body length, offsets in `data`), or None.

    One pass of numpy over a whole group of chunks: a compiled walk of the records would
    need numba (0.3 s of import, 0.5 s of set-up and 100 MiB at every start), and per-chunk
    checks cost more in calls than in bytes."""
    offs = np.concatenate([lst.offs + b for lst, b in zip(listings, bases)])
    ends_of_chunk = np.concatenate([np.full(lst.offs.size, b + n, np.int64) for lst, b, n in
                                    zip(listings, bases, sizes)])
    head = Fields(data, offs).rows(0, MESSAGE_HEAD)
    lens = head["len"]
    if offs.size and (not np.all(head["op"] == OP_MESSAGE) or np.any(lens < 22)
                      or np.any(lens > (ends_of_chunk - 9 - offs).astype(np.uint64))):
        return None
    lens = lens.astype(np.int64)
    if not np.array_equal(head["channel"], np.concatenate([lst.chans for lst in listings])) \
            or not np.array_equal(head["log_time"].view(np.int64), np.concatenate([lst.times for lst in listings])):
        return None
    ends = offs + 9 + lens
    if np.any(ends[:-1] > offs[1:]):  # overlap (a chunk's records end inside it: none crosses to the next)
        return None
    # the gaps: from each chunk's start, or the record before, to each record; from each
    # chunk's last record, or its start, to its end
    counts = np.array([lst.offs.size for lst in listings])
    first = np.cumsum(counts) - counts
    prev_end = np.r_[0, ends[:-1]]
    prev_end[first[counts > 0]] = np.asarray(bases)[counts > 0]
    last_end = np.where(counts > 0, ends[np.maximum(first + counts - 1, 0)] if ends.size else 0, bases)
    starts = np.r_[prev_end, last_end]
    stops = np.r_[offs, np.asarray(bases) + np.asarray(sizes)]
    gaps = _gap_records(data, starts, stops)
    if gaps is None:
        return None
    return np.split(lens, np.cumsum(counts)[:-1]), gaps


def chunk_record_list(buf, ref: ChunkRef, data: np.ndarray, salvaged: bool):
    """(opcode, body offset, body length, channel id, log time) of each record of an inflated
    chunk, as `record_walk.walk_records` gives them: from the chunk's message indexes where
    they account for every byte of it, else by the compiled walk (numba, loaded then)."""
    listing = None if salvaged else index_listing(buf, ref, data.size)
    checked = None if listing is None else check_listings(data, [0], [data.size], [listing])
    if checked is None:
        return walk_chunk(data)
    (lens,), (g_ops, g_offs, g_lens) = checked
    at = np.argsort(np.r_[listing.offs + 9, g_offs], kind="stable")
    return (np.r_[np.full(lens.size, OP_MESSAGE, np.uint8), g_ops][at], np.r_[listing.offs + 9, g_offs][at],
            np.r_[lens, g_lens][at], np.r_[listing.chans, np.full(g_ops.size, -1, np.int64)][at],
            np.r_[listing.times, np.zeros(g_ops.size, np.int64)][at])


def walk_chunk(data: np.ndarray):
    """The records of a chunk by the compiled walk (numba, loaded on first use)."""
    from .record_walk import walk_records

    return walk_records(data, 0, data.size)[:5]


def _gap_records(data: np.ndarray, starts: np.ndarray, stops: np.ndarray):
    """The records filling each [start, stop) between indexed messages (opcode, body offset,
    body length), or None if one is a message (the index left it out) or does not end
    exactly at the next message."""
    ops, offs, lens = [], [], []
    raw = data.data if data.size else b""
    for a, b in zip(starts[starts < stops].tolist(), stops[starts < stops].tolist()):
        pos = a
        while pos < b:
            if pos + 9 > b or len(ops) >= GAP_RECORDS_MAX:
                return None
            op = int(data[pos])
            length = struct.unpack_from("<Q", raw, pos + 1)[0]
            if op == OP_MESSAGE or pos + 9 + length > b:
                return None
            ops.append(op)
            offs.append(pos + 9)
            lens.append(length)
            pos += 9 + length
    return np.array(ops, np.uint8), np.array(offs, np.int64), np.array(lens, np.int64)
