"""Fixed-layout CDR (ROS 2, little-endian XCDR1) for the high-rate messages we read and write.

Hand-written because the generic decoder does ~10k Odometry/s: these views decode a whole
topic at once with numpy (all messages of one layout share offsets), and the encoders pack
with struct. mcap_ros2's generic decoder remains the path for everything else, and the tests
check these against it.
"""
from __future__ import annotations

import struct

import numba
import numpy as np
from numba import njit

ENCAPSULATION_LE = b"\x00\x01\x00\x00"


def _pad(n: int, align: int) -> int:
    return (-n) % align


def _cdr_string(body: bytearray, text: str) -> None:
    body += _align_bytes(len(body), 4)
    raw = text.encode() + b"\x00"
    body += struct.pack("<I", len(raw)) + raw


def _align_bytes(n: int, align: int) -> bytes:
    return b"\x00" * _pad(n, align)


def _header(body: bytearray, stamp_ns: int, frame_id: str) -> None:
    body += struct.pack("<iI", stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000)
    _cdr_string(body, frame_id)


def encode_odometry(stamp_ns: int, frame_id: str, child_frame_id: str, position, orientation, linear, angular,
                    pose_cov=None, twist_cov=None) -> bytes:
    body = bytearray()
    _header(body, stamp_ns, frame_id)
    _cdr_string(body, child_frame_id)
    body += _align_bytes(len(body), 8)
    body += struct.pack("<7d", *position, *orientation)
    body += struct.pack("<36d", *(pose_cov if pose_cov is not None else np.zeros(36)))
    body += struct.pack("<6d", *linear, *angular)
    body += struct.pack("<36d", *(twist_cov if twist_cov is not None else np.zeros(36)))
    return ENCAPSULATION_LE + bytes(body)


def encode_navsatfix(stamp_ns: int, frame_id: str, lat: float, lon: float, alt: float, var_m2: float,
                     status: int = 0) -> bytes:
    body = bytearray()
    _header(body, stamp_ns, frame_id)
    body += struct.pack("<b", status)
    body += _align_bytes(len(body), 2) + struct.pack("<H", 1)
    body += _align_bytes(len(body), 8)
    cov = (var_m2, 0.0, 0.0, 0.0, var_m2, 0.0, 0.0, 0.0, 4 * var_m2)
    body += struct.pack("<3d9dB", lat, lon, alt, *cov, 2)
    return ENCAPSULATION_LE + bytes(body)


def encode_float64(value: float) -> bytes:
    return ENCAPSULATION_LE + struct.pack("<d", value)


# --- decoding -----------------------------------------------------------------------------

ODOM_FIELDS = ("px", "py", "pz", "qx", "qy", "qz", "qw")
TWIST_FIELDS = ("vx", "vy", "vz", "wx", "wy", "wz")


def _u32(buf: np.ndarray, off: int) -> int:
    return int(buf[off]) | int(buf[off + 1]) << 8 | int(buf[off + 2]) << 16 | int(buf[off + 3]) << 24


def odometry_layout(msg: np.ndarray) -> dict[str, int] | None:
    """Byte offsets (from the start of the message, encapsulation included) in one Odometry."""
    if msg.size < 16 or msg[0] != 0 or msg[1] != 1:
        return None
    off = 4 + 8
    flen = _u32(msg, off)
    off += 4 + flen
    off += _pad(off - 4, 4)
    if off + 4 > msg.size:
        return None
    clen = _u32(msg, off)
    off += 4 + clen
    off += _pad(off - 4, 8)
    pose = off
    twist = pose + 8 * (7 + 36)
    if twist + 8 * (6 + 36) != msg.size:
        return None
    return {"frame_len": flen, "child_len": clen, "pose": pose, "twist": twist}


def _column(block: np.ndarray, off: int, dtype: str) -> np.ndarray:
    width = np.dtype(dtype).itemsize
    return np.ascontiguousarray(block[:, off:off + width]).view(dtype).ravel()


def decode_odometry_block(block: np.ndarray) -> dict[str, np.ndarray] | None:
    """Decode an (n, L) uint8 array of equal-length Odometry messages; None if layouts differ."""
    layout = odometry_layout(block[0])
    if layout is None:
        return None
    if not (np.all(block[:, 0:4] == block[0, 0:4]) and np.all(block[:, 12:16] == block[0, 12:16])):
        return None
    out = {"stamp_sec": _column(block, 4, "<i4").astype(np.int64), "stamp_nsec": _column(block, 8, "<u4").astype(np.int64)}
    for i, name in enumerate(ODOM_FIELDS):
        out[name] = _column(block, layout["pose"] + 8 * i, "<f8")
    for i, name in enumerate(TWIST_FIELDS):
        out[name] = _column(block, layout["twist"] + 8 * i, "<f8")
    out["cov_vx"] = _column(block, layout["twist"] + 8 * 6, "<f8")
    out["cov_wz"] = _column(block, layout["twist"] + 8 * (6 + 35), "<f8")
    return out


def decode_odometry(buf: np.ndarray, offsets: np.ndarray, length: int) -> dict[str, np.ndarray] | None:
    """Decode equal-length Odometry messages at `offsets` in `buf`, gathering only the bytes of
    the fields we use; None if their layouts differ (then the generic decoder takes over)."""
    layout = odometry_layout(buf[offsets[0]:offsets[0] + length])
    head = _same_head(buf, offsets) if layout is not None else None
    if head is None:
        return None

    def col(off: int, dtype: str = "<f8") -> np.ndarray:
        return gather(buf, offsets + off, np.dtype(dtype).itemsize).view(dtype).ravel()

    out = _stamps(head)
    for i, name in enumerate(ODOM_FIELDS):
        out[name] = col(layout["pose"] + 8 * i)
    for i, name in enumerate(TWIST_FIELDS):
        out[name] = col(layout["twist"] + 8 * i)
    out["cov_vx"] = col(layout["twist"] + 8 * 6)
    out["cov_wz"] = col(layout["twist"] + 8 * (6 + 35))
    return out


def _same_head(buf: np.ndarray, offsets: np.ndarray) -> np.ndarray | None:
    """The first 16 bytes of each message (encapsulation, stamp, frame_id length), or None
    unless all share the little-endian encapsulation and the frame_id length (one layout)."""
    head = gather(buf, offsets, 16)
    if not (np.all(head[:, 0:4] == head[0, 0:4]) and np.all(head[:, 12:16] == head[0, 12:16])):
        return None
    if head[0, 0] != 0 or head[0, 1] != 1:
        return None
    return head


def _stamps(head: np.ndarray) -> dict[str, np.ndarray]:
    return {"stamp_sec": head[:, 4:8].copy().view("<i4").ravel().astype(np.int64),
            "stamp_nsec": head[:, 8:12].copy().view("<u4").ravel().astype(np.int64)}


def navsatfix_layout(msg: np.ndarray) -> dict[str, int] | None:
    """Byte offsets in one NavSatFix: header, status (int8 status, uint16 service), then
    latitude, longitude, altitude, 9 covariances and the covariance type."""
    if msg.size < 16 or msg[0] != 0 or msg[1] != 1:
        return None
    off = 4 + 8
    flen = _u32(msg, off)
    off += 4 + flen
    status = off
    off += 1
    off += _pad(off - 4, 2) + 2
    off += _pad(off - 4, 8)
    if off + 8 * 12 + 1 != msg.size:
        return None
    return {"status": status, "lat": off}


def decode_navsatfix(buf: np.ndarray, offsets: np.ndarray, length: int) -> dict[str, np.ndarray] | None:
    """Stamp, status, latitude and longitude of equal-length NavSatFix messages at `offsets`;
    None if their layouts differ."""
    layout = navsatfix_layout(buf[offsets[0]:offsets[0] + length])
    head = _same_head(buf, offsets) if layout is not None else None
    if head is None:
        return None
    out = _stamps(head)
    out["status"] = gather(buf, offsets + layout["status"], 1).view("<i1").ravel().astype(np.float64)
    out["lat"] = gather(buf, offsets + layout["lat"], 8).view("<f8").ravel()
    out["lon"] = gather(buf, offsets + layout["lat"] + 8, 8).view("<f8").ravel()
    return out


def decode_float64(buf: np.ndarray, offsets: np.ndarray, length: int) -> np.ndarray | None:
    """The values of std_msgs/Float64 messages (4 bytes of encapsulation, then the double)."""
    if length != 12:
        return None
    enc = gather(buf, offsets, 4)
    if not np.all(enc == np.frombuffer(ENCAPSULATION_LE, np.uint8)):
        return None
    return gather(buf, offsets + 4, 8).view("<f8").ravel()


@njit(cache=True)
def walk_records(buf, start, end):
    """Records of an MCAP chunk's record region buf[start:end].

    Returns (opcode, body offset, body length, channel id, log time) arrays; channel id and log
    time are only meaningful for Message records (opcode 5). Stops at the first record that
    does not fit, and returns its offset as the last value (== end when all records fit).
    """
    n_max = (end - start) // 9 + 1
    ops = np.empty(n_max, np.uint8)
    offs = np.empty(n_max, np.int64)
    lens = np.empty(n_max, np.int64)
    chans = np.empty(n_max, np.int64)
    times = np.empty(n_max, np.int64)
    k = 0
    pos = start
    while pos + 9 <= end:
        op = buf[pos]
        length = np.int64(0)
        for i in range(8):
            length |= np.int64(buf[pos + 1 + i]) << (8 * i)
        if length < 0 or pos + 9 + length > end:
            break
        body = pos + 9
        ch = np.int64(-1)
        lt = np.int64(0)
        if op == 5:
            if length < 22:
                break
            ch = np.int64(buf[body]) | (np.int64(buf[body + 1]) << 8)
            for i in range(8):
                lt |= np.int64(buf[body + 6 + i]) << (8 * i)
        ops[k] = op
        offs[k] = body
        lens[k] = length
        chans[k] = ch
        times[k] = lt
        k += 1
        pos = body + length
    return ops[:k], offs[:k], lens[:k], chans[:k], times[:k], pos


def gather(buf: np.ndarray, offsets: np.ndarray, length: int) -> np.ndarray:
    """(n, length) block of equal-length byte strings starting at offsets (IndexError if one
    does not lie inside `buf`). A compiled copy: numpy's 2-D fancy index built an index
    array 8x the size of the bytes and cost a quarter of an Odometry log's ingest."""
    offsets = np.asarray(offsets, dtype=np.int64)
    if offsets.size and (int(offsets.min()) < 0 or int(offsets.max()) + length > buf.size):
        raise IndexError("a field lies outside the chunk")
    return _gather(buf, offsets, length)


@numba.njit(cache=True, nogil=True)
def _gather(buf, offsets, length):
    out = np.empty((offsets.size, length), np.uint8)
    for i in range(offsets.size):
        o = offsets[i]
        for j in range(length):
            out[i, j] = buf[o + j]
    return out
