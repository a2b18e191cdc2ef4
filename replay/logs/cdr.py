"""Fixed-layout CDR (ROS 2, little-endian XCDR1) for the high-rate messages we read and write.

Hand-written because the generic decoder does ~10k Odometry/s: these views decode a whole
topic at once with numpy (all messages of one layout share offsets), and the encoders pack
with struct. mcap_ros2's generic decoder remains the path for everything else, and the tests
check these against it.
"""
from __future__ import annotations

import struct

import numpy as np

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
ODOM_USED = {"px", "py", "qx", "qy", "qz", "qw", "vx", "vy", "wz"}  # what the Odometry adapter reads (each field is a pass)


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


def decode_odometry(buf: np.ndarray, offsets: np.ndarray, length: int) -> dict[str, np.ndarray] | None:
    """Decode equal-length Odometry messages at `offsets` in `buf`, gathering only the bytes of
    the fields we use; None if their layouts differ (then the generic decoder takes over)."""
    layout = odometry_layout(buf[offsets[0]:offsets[0] + length])
    same = _same_head(buf, offsets) if layout is not None else None
    if same is None:
        return None
    head, words = same
    out = _stamps(words)
    pose = head.rows(layout["pose"], ("<f8", len(ODOM_FIELDS)))
    twist = head.rows(layout["twist"], ("<f8", len(TWIST_FIELDS) + 1))  # and the covariance's first
    for cols, names in ((pose, ODOM_FIELDS), (twist, TWIST_FIELDS)):
        for i, name in enumerate(names):
            if name in ODOM_USED:
                out[name] = cols[:, i]
    out["cov_vx"] = twist[:, len(TWIST_FIELDS)]
    out["cov_wz"] = head.get(layout["twist"] + 8 * (6 + 35), "<f8")
    return out


class Fields:
    """Fields at fixed offsets from each message's start, for many messages in one byte
    buffer; the messages' bytes are never copied whole.

    - `rows(off, dtype)`: a run of adjacent fields (the doubles of a pose, a record header)
      as one (n, ...) array: each message's bytes of the run copied as one item, about 15 ns
      a message for a run of 13 doubles (a single field costs about 6).
    - `get(off, dtype)`: one field, by numpy's index into a view of the buffer as that type,
      one view per residue of the offsets modulo 8 (messages lie at any byte): a gather and
      a scatter, cheaper than a row of one value. Each message's index in such a view is its
      offset's eighth, scaled, computed once for all fields; the field's own offset is a
      slice of the view.

    (A compiled byte copy needed numba's import, 0.3 s and 100 MiB at every start, and ran
    at 35 ns a value.)"""

    def __init__(self, buf: np.ndarray, offsets: np.ndarray):
        self.buf = buf
        self.offsets = np.asarray(offsets, dtype=np.int64)
        self.n = self.offsets.size
        self.lo = int(self.offsets.min()) if self.n else 0
        self.hi = int(self.offsets.max()) if self.n else 0
        self._groups: list | None = None
        self._bases: dict[tuple[int, int], np.ndarray] = {}

    def _check(self, lo: int, hi: int) -> None:
        if self.n and (self.lo + lo < 0 or self.hi + hi > self.buf.size):
            raise IndexError("a field lies outside the chunk")

    def rows(self, off: int, dtype) -> np.ndarray:
        """The bytes at [off, off + dtype's size) of every message as an array of `dtype` (a
        structured dtype, or a subarray such as ("<f8", 7) for (n, 7)); IndexError if one
        does not lie inside."""
        dt = np.dtype(dtype)
        width = dt.itemsize
        self._check(off, off + width)
        # every byte's next `width` bytes as one opaque item (a 1-D index copies an item in one
        # memcpy; a 2-D byte view's row index cost 2.5 times as much)
        items = np.ndarray((max(self.buf.size - width + 1, 0),), np.dtype((np.void, width)), self.buf, strides=(1,))
        block = items[self.offsets + off]
        return block.view(dt) if dt.subdtype is None else block.view(dt.subdtype[0]).reshape((self.n,) + dt.subdtype[1])

    @property
    def groups(self) -> list:
        if self._groups is None:
            res = self.offsets & 7
            if self.n and np.all(res == res[0]):  # one residue: no scatter
                self._groups = [(int(res[0]), None, self.offsets >> 3)]
            else:
                groups = [(r, np.flatnonzero(res == r)) for r in range(8)]
                self._groups = [(r, i, self.offsets[i] >> 3) for r, i in groups if i.size]
        return self._groups

    def _base(self, g: int, k: int) -> np.ndarray:
        """Group g's messages' indexes in a view of k-byte items (from a start below k)."""
        key = (g, k)
        if key not in self._bases:
            q8 = self.groups[g][2]
            self._bases[key] = q8 if k == 8 else q8 * (8 // k)
        return self._bases[key]

    def get(self, off: int, dtype: str) -> np.ndarray:
        """The field at `off` of every message (IndexError if one does not lie inside)."""
        dt = np.dtype(dtype)
        k = dt.itemsize
        self._check(off, off + k)
        if k == 1:
            return self.buf[self.offsets + off].view(dt)
        out = np.empty(self.n, dt)
        for g, (r, i, _) in enumerate(self.groups):
            s = (r + off) % k
            view = self.buf[s:s + (self.buf.size - s) // k * k].view(dt)[(r + off - s) // k:]
            if i is None:
                out[...] = view[self._base(g, k)]
            else:
                out[i] = view[self._base(g, k)]
        return out


ENCAPSULATION_U32 = int.from_bytes(ENCAPSULATION_LE, "little")


HEAD = np.dtype([("enc", "<u4"), ("sec", "<i4"), ("nsec", "<u4"), ("frame_len", "<u4")])  # ends at frame_id's text


def _same_head(buf: np.ndarray, offsets: np.ndarray) -> tuple[Fields, np.ndarray] | None:
    """The messages' fields and their header words (HEAD), or None unless all share the
    little-endian encapsulation and the frame_id length of the first (one layout)."""
    head = Fields(buf, offsets)
    words = head.rows(0, HEAD)
    enc = words["enc"]
    if int(enc[0]) & 0xFFFF != ENCAPSULATION_U32 & 0xFFFF or not np.all(enc == enc[0]):
        return None
    if not np.all(words["frame_len"] == words["frame_len"][0]):
        return None
    return head, words


def _stamps(words: np.ndarray) -> dict[str, np.ndarray]:
    return {"stamp_sec": words["sec"].astype(np.int64), "stamp_nsec": words["nsec"].astype(np.int64)}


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
    same = _same_head(buf, offsets) if layout is not None else None
    if same is None:
        return None
    head, words = same
    out = _stamps(words)
    out["status"] = head.get(layout["status"], "<i1").astype(np.float64)
    fix = head.rows(layout["lat"], ("<f8", 2))
    out["lat"], out["lon"] = fix[:, 0], fix[:, 1]
    return out


FLOAT64 = np.dtype([("enc", "<u4"), ("value", "<f8")])  # a std_msgs/Float64: encapsulation, then the double


def decode_float64(buf: np.ndarray, offsets: np.ndarray, length: int) -> np.ndarray | None:
    """The values of std_msgs/Float64 messages (4 bytes of encapsulation, then the double):
    each message's 12 bytes as one item (two `get`s took 1.7 times as long)."""
    if length != 12:
        return None
    msgs = Fields(buf, offsets).rows(0, FLOAT64)
    if not np.all(msgs["enc"] == ENCAPSULATION_U32):
        return None
    return msgs["value"].copy()
