"""Bounded decompression of log chunks (MCAP zstd/lz4, ROS 1 bz2/lz4).

A chunk is untrusted: its declared size may be a lie, and a few hundred kilobytes of zstd
or bz2 can inflate to gigabytes. Every chunk is inflated in bounded pieces into a buffer no
larger than what it may honestly hold: its declared size when it declares one, and never
more than MAX_RATIO times its compressed size. A chunk that breaks either bound is damage
(`InflateError`, a ValueError): the reader drops it, counts it and goes on.

Written by hand because neither zstandard, lz4 nor bz2 offers a one-call decompression with
an output bound that holds whatever the frame header claims; each offers the streaming
pieces this module puts together.
"""
from __future__ import annotations

# Honest navigation data compresses 3-10x, a run of constant commands perhaps 100x.
MAX_RATIO = 500
FLOOR = 1 << 20  # a small chunk may inflate to 1 MiB whatever its ratio
PIECE = 1 << 20  # output per step of the streaming decompressors
SALVAGE_INPUT = 1024  # compressed bytes per step when salvaging a cut-off zstd frame


class InflateError(ValueError):
    """A chunk that inflates beyond what it declares or could honestly hold."""


def limit_for(compressed: int, declared: int | None = None) -> int:
    """The most bytes a chunk of `compressed` bytes may inflate to."""
    cap = max(FLOOR, MAX_RATIO * compressed)
    if declared is None:
        return cap
    if declared < 0 or declared > cap:
        raise InflateError(f"declares {declared:,} bytes from {compressed:,} compressed, a ratio beyond {MAX_RATIO}")
    return declared


def inflate(compression: str, data, declared: int | None = None, partial: bool = False) -> bytes | memoryview:
    """The chunk's bytes. `declared` is the size its header gives (None: unknown); with
    `partial`, the chunk was cut off and as much as decodes is returned (never more than
    the bound). Raises InflateError on a bound broken, or the codec's own error on damage."""
    n_in = len(data)
    if partial:  # a cut chunk holds less than it declared: bounded by both
        limit = limit_for(n_in) if declared is None else min(max(declared, 0), limit_for(n_in))
    else:
        limit = limit_for(n_in, declared)
    if compression in ("", "none"):
        if declared is not None and n_in != declared and not partial:
            raise InflateError(f"holds {n_in:,} bytes, its header says {declared:,}")
        return data
    if compression == "zstd":
        import zstandard

        if partial:
            return _salvage_zstd(zstandard.ZstdDecompressor().decompressobj(), data, limit)
        reader = zstandard.ZstdDecompressor().stream_reader(data)
        return _fill(lambda view: reader.readinto(view), limit, declared)
    if compression in ("lz4", "bz2"):
        if compression == "lz4":
            import lz4.frame

            d = lz4.frame.LZ4FrameDecompressor()
        else:
            import bz2

            d = bz2.BZ2Decompressor()
        return _drain(d, bytes(data), limit, declared, partial)
    raise InflateError(f"unknown compression {compression!r}")


def _fill(readinto, limit: int, declared: int | None) -> memoryview:
    out = bytearray(limit + 1)
    view = memoryview(out)
    pos = 0
    while True:
        n = readinto(view[pos:min(pos + PIECE, limit + 1)])
        if n == 0:
            break
        pos += n
        if pos > limit:
            raise InflateError(f"inflates beyond {limit:,} bytes"
                               + (" (its declared size)" if declared is not None else f" ({MAX_RATIO}x its size)"))
    if declared is not None and pos != declared:
        raise InflateError(f"holds {pos:,} bytes, its header says {declared:,}")
    return view[:pos]


def _drain(d, data: bytes, limit: int, declared: int | None, partial: bool) -> bytes:
    """lz4.frame and bz2 decompressors, PIECE bytes of output at a time."""
    parts, total = [], 0
    chunk = d.decompress(data, max_length=PIECE)
    while True:
        total += len(chunk)
        if total > limit:
            if partial:
                parts.append(chunk[:len(chunk) - (total - limit)])
                break
            raise InflateError(f"inflates beyond {limit:,} bytes"
                               + (" (its declared size)" if declared is not None else f" ({MAX_RATIO}x its size)"))
        parts.append(chunk)
        if d.eof or (not chunk and d.needs_input):
            break
        chunk = d.decompress(b"", max_length=PIECE)
    out = b"".join(parts)
    if not partial and not d.eof:
        raise InflateError("the compressed stream ends early")
    if declared is not None and not partial and len(out) != declared:
        raise InflateError(f"holds {len(out):,} bytes, its header says {declared:,}")
    return out


def _salvage_zstd(dobj, data, limit: int) -> bytes:
    """A cut-off zstd frame, fed a kilobyte at a time so that one call's output stays
    bounded (zstd's largest ratio is about 32,000: 1 KiB in, at most ~32 MiB out)."""
    parts, total = [], 0
    view = memoryview(data)
    for i in range(0, len(view), SALVAGE_INPUT):
        try:
            chunk = dobj.decompress(bytes(view[i:i + SALVAGE_INPUT]))
        except Exception:  # the damage itself: keep what came before it
            break
        total += len(chunk)
        if total > limit:
            parts.append(chunk[:len(chunk) - (total - limit)])
            break
        parts.append(chunk)
    return b"".join(parts)
