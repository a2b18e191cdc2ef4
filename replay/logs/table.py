"""The canonical table every reader returns, and the merge of multi-rate streams onto it.

Columns (absent when not logged): t [s from log start], x y [m NED], psi [rad, unwrapped],
u v [m/s body], r [rad/s], a_p a_s [%], lat lon [deg]. Merge rules, in one place:
  * the timeline is the timestamps of the position stream, or of the heading stream when that
    one is faster (and within the position span);
  * continuous channels are interpolated linearly (heading after unwrapping);
  * commands are held (zero-order hold: the last command at or before t);
  * a channel's value is NaN wherever its own samples are further apart than `max_gap_s`:
    gaps are kept, never bridged.
"""
from __future__ import annotations

import contextvars
import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

CANONICAL_COLUMNS = ("t", "x", "y", "psi", "u", "v", "r", "a_p", "a_s", "lat", "lon")
CONTINUOUS = ("x", "y", "psi", "u", "v", "r", "lat", "lon")
HELD = ("a_p", "a_s")
DEFAULT_MAX_GAP_S = 2.0


@dataclass
class Stream:
    """One source's samples: integer ns times and SI/NED columns (psi in radians, lat/lon deg)."""

    source: str
    kind: str
    t_ns: np.ndarray
    data: dict[str, np.ndarray]
    zero_quaternions: int = 0  # orientations logged as (0, 0, 0, 0): no heading there (said once, as a warning)

    def __post_init__(self) -> None:
        self.t_ns = np.asarray(self.t_ns, dtype=np.int64)
        self.data = {k: np.asarray(v, dtype=np.float64) for k, v in self.data.items()}


@dataclass
class Recovery:
    """What a damaged log yielded: counts, span and where reading stopped."""

    damaged: bool = False
    messages: int = 0
    dropped_chunks: int = 0
    salvaged_messages: int = 0
    stopped_at: str | None = None
    details: list[str] = field(default_factory=list)

    def summary(self, span_s: float | None) -> str:
        parts = [f"recovered {self.messages} messages of the topics read"]
        if span_s is not None:
            parts.append(f"spanning {span_s:.1f} s")
        if self.dropped_chunks:
            parts.append(f"dropped {self.dropped_chunks} corrupt chunk(s)")
        if self.salvaged_messages:
            parts.append(f"salvaged {self.salvaged_messages} from a damaged or partly written chunk (no CRC)")
        if self.stopped_at:
            parts.append(f"stopped at {self.stopped_at}")
        return ", ".join(parts)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


_HASHES: dict = {}


def start_hashing(paths) -> None:
    """Hash the input files on a background thread (hashlib releases the GIL), so a large log
    is hashed while it is parsed. Regular files only, and a daemon thread: it never keeps the
    process alive after the command has ended (an error included)."""
    import threading
    from concurrent.futures import Future

    todo = []
    for p in paths:
        p = Path(p)
        if not p.is_file():
            continue
        st = p.stat()
        key = (str(p), st.st_mtime_ns, st.st_size)
        if key not in _HASHES:
            fut: Future = Future()
            _HASHES[key] = fut
            todo.append((p, fut))

    def work():
        for p, fut in todo:
            try:
                fut.set_result(_sha256(p))
            except BaseException as exc:  # noqa: BLE001 (handed to the reader of the future)
                fut.set_exception(exc)

    if todo:
        threading.Thread(target=work, name="auv-replay-sha256", daemon=True).start()


def sha256(path: Path) -> str:
    key = (str(path), Path(path).stat().st_mtime_ns, Path(path).stat().st_size)
    fut = _HASHES.pop(key, None)
    return fut.result() if fut is not None else _sha256(Path(path))


# whether the log being read records its files' digests (open_log's `digests`): a command that
# records none does not hash (a 771 MB log's SHA-256 took 0.42 s of a core, longer than its parse)
DIGESTS: contextvars.ContextVar[bool] = contextvars.ContextVar("auv_replay_digests", default=True)


def source_digest(path: Path) -> str | None:
    """The SHA-256 the table's attrs["sources"] records for `path`: None where the read was
    asked for no digests."""
    return sha256(path) if DIGESTS.get() else None


# Physical bounds of the canonical columns (SI, after unit conversion; the heading also
# before it, in either unit). A sample outside them is a logging fault, never motion: a
# position of 1e20 m moved a calibrated Δψ by 26° with a tight interval.
BOUNDS = {"x": 1e7, "y": 1e7, "psi": 1e6, "u": 50.0, "v": 50.0, "r": 50.0, "a_p": 1e4, "a_s": 1e4,
          "lat": 90.0, "lon": 180.0}
# A position sample further than this from both neighbours, out and back, is a spike no
# vehicle flies (GPS multipath jumps of 5-30 m are noise and stay).
SPIKE_M = 100.0
SPIKE_SPEED = 20.0  # m/s


def drop_nonphysical(col: str, t_ns: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, int]:
    """`v` with non-physical samples (inf, beyond BOUNDS, position spikes) set to NaN, and
    how many there were."""
    bad = np.isinf(v)
    lim = BOUNDS.get(col)
    if lim is not None:
        with np.errstate(invalid="ignore"):
            bad |= np.abs(v) > lim
    if col in ("x", "y") and v.size >= 3:
        ok = np.nonzero(np.isfinite(v) & ~bad)[0]
        if ok.size >= 3:
            w, tw = v[ok], t_ns[ok].astype(np.float64) / 1e9
            d1, d2 = w[1:-1] - w[:-2], w[1:-1] - w[2:]
            l1 = SPIKE_M + SPIKE_SPEED * np.abs(tw[1:-1] - tw[:-2])
            l2 = SPIKE_M + SPIKE_SPEED * np.abs(tw[2:] - tw[1:-1])
            spike = (np.abs(d1) > l1) & (np.abs(d2) > l2) & (np.sign(d1) == np.sign(d2))
            bad[ok[1:-1][spike]] = True
    n = int(np.count_nonzero(bad))
    if n:
        v = v.copy()
        v[bad] = np.nan
    return v, n


RESET_BACK_S = 1.0


def find_time_reset(t_ns: np.ndarray) -> tuple[int, float] | None:
    """(sample index, seconds) of a clock reset: the times, in the order the log holds them,
    jump back by more than RESET_BACK_S once or twice and run forward otherwise. A log whose
    samples are merely out of order (many small or scattered steps back) is no reset: it is
    sorted as before."""
    if t_ns.size < 3:
        return None
    d = np.diff(t_ns)
    back = np.nonzero(d < -RESET_BACK_S * 1e9)[0]
    if back.size == 0 or back.size > 2 or np.count_nonzero(d < 0) > max(2, t_ns.size // 100):
        return None
    i = int(back[0])
    return i + 1, float(-d[i] / 1e9)


def clean_times(t_ns: np.ndarray, data: dict[str, np.ndarray]) -> tuple[np.ndarray, dict[str, np.ndarray], int, int]:
    """Sort by time, drop duplicates and rows whose values are all NaN.

    Returns (t, data, n_reordered_or_duplicate, n_empty). A stream already in order, with
    a value in every row, is returned as it is (no copies: a long log's streams are most of
    the ingest's memory)."""
    if t_ns.size and bool(np.all(t_ns[1:] > t_ns[:-1])):
        finite = np.zeros(t_ns.size, bool)
        for v in data.values():
            finite |= np.isfinite(v)
        if not data or finite.all():
            return t_ns, data, 0, 0
    unsorted = int(np.count_nonzero(np.diff(t_ns) < 0))
    if unsorted:  # else already in order (a CSV's columns share one clock with blank cells): no copy
        order = np.argsort(t_ns, kind="stable")
        t_ns = t_ns[order]
        data = {k: v[order] for k, v in data.items()}
    keep = np.concatenate([[True], np.diff(t_ns) > 0]) if t_ns.size else np.zeros(0, bool)
    dup = int(np.count_nonzero(~keep))
    if data:
        finite = np.zeros(t_ns.size, bool)
        for v in data.values():
            finite |= np.isfinite(v)
    else:
        finite = np.ones(t_ns.size, bool)
    empty = int(np.count_nonzero(keep & ~finite))
    keep &= finite
    return t_ns[keep], {k: v[keep] for k, v in data.items()}, unsorted + dup, empty


def _interp_with_gaps(t_src: np.ndarray, v: np.ndarray, t_dst: np.ndarray, max_gap_ns: float,
                      memo: dict | None = None) -> np.ndarray:
    """v at the instants t_dst, linear between its samples, NaN across a gap longer than
    max_gap_ns and outside its span. `memo` keeps the gap mask of a clock all of whose values
    are finite, for the next column on that clock (GPS latitude and longitude)."""
    ok = np.isfinite(v)
    every = bool(ok.all())
    if not every:
        t_src, v = t_src[ok], v[ok]
    if t_src.size == 0:
        return np.full(t_dst.size, np.nan)
    if t_src.size == 1:
        out = np.full(t_dst.size, np.nan)
        out[np.abs(t_dst - t_src[0]) <= max_gap_ns] = v[0]
        return out
    key = ("interp", id(t_src)) if every and memo is not None else None
    if key is not None and key in memo and memo[key][0] is t_src:
        _, ts, td, bad = memo[key]
    else:
        ts = (t_src - t_src[0]).astype(np.float64)
        td = (t_dst - t_src[0]).astype(np.float64)
        i = np.clip(np.searchsorted(ts, td, side="right"), 1, ts.size - 1)
        gap = ts[i] - ts[i - 1]
        near = np.minimum(np.abs(td - ts[i - 1]), np.abs(td - ts[i]))
        bad = (gap > max_gap_ns) & (near > 0)
        bad |= (td < ts[0]) | (td > ts[-1])
        if key is not None:
            memo[key] = (t_src, ts, td, bad)  # the clock itself held: its id is no later array's
    out = np.interp(td, ts, v)
    out[bad] = np.nan
    return out


LEVEL_SHARE = 0.01


def _with_switch_instants(t_base: np.ndarray, streams: dict[str, Stream]) -> np.ndarray:
    """The timeline plus the instants a thruster command switches between two of its levels
    (values it holds in at least LEVEL_SHARE of its samples: a switching law's a0 ± Δa, a
    dead thruster's 0), so that a switch keeps its logged time instead of moving to the next
    position or heading sample. At 10 Hz that is up to 0.1 s, a degree of yaw at a spiral's
    turning rate, and a chattering law's one-tick pulses would vanish between two samples.
    A command that takes a new value at every sample (a PD loop) adds nothing: its timing is
    no coarser than the timeline's, and it would only multiply the rows."""
    extra = []
    for name in HELD:
        if name not in streams:
            continue
        st = streams[name]
        v = st.data[name]
        ok = np.isfinite(v)
        t, v = st.t_ns[ok], v[ok]
        if t.size < 2:
            continue
        values, counts = np.unique(v, return_counts=True)
        levels = values[counts >= max(LEVEL_SHARE * v.size, 3)]
        change = np.nonzero(np.diff(v) != 0)[0] + 1
        if change.size == 0 or levels.size < 2:
            continue
        keep = change[np.isin(v[change], levels) & np.isin(v[change - 1], levels)]
        extra.append(t[keep])
    if not extra:
        return t_base
    add = np.concatenate(extra)
    add = add[(add > t_base[0]) & (add < t_base[-1])]
    if not add.size:
        return t_base
    # t_base is sorted and unique: insert the new instants in place (np.union1d re-sorts all)
    add = np.unique(add)
    pos = np.searchsorted(t_base, add)
    add = add[t_base[np.minimum(pos, t_base.size - 1)] != add]
    return np.insert(t_base, np.searchsorted(t_base, add), add) if add.size else t_base


def _held_values(t_src: np.ndarray, v: np.ndarray, t_dst: np.ndarray, max_gap_ns: float,
                 memo: dict | None = None) -> np.ndarray:
    """The last value of v at or before each instant of t_dst, held for max_gap_ns at most
    (NaN beyond). `memo` as in `_interp_with_gaps` (port and starboard commands)."""
    ok = np.isfinite(v)
    every = bool(ok.all())
    if not every:
        t_src, v = t_src[ok], v[ok]
    out = np.full(t_dst.size, np.nan)
    if t_src.size == 0:
        return out
    key = ("held", id(t_src)) if every and memo is not None else None
    if key is not None and key in memo and memo[key][0] is t_src:
        _, i, valid = memo[key]
    else:
        i = np.searchsorted(t_src, t_dst, side="right") - 1
        valid = (i >= 0) & (t_dst - t_src[np.clip(i, 0, None)] <= max_gap_ns)
        i = i[valid]
        if key is not None:
            memo[key] = (t_src, i, valid)
    out[valid] = v[i]
    return out


def rate_hz(t_ns: np.ndarray) -> float:
    if t_ns.size < 2:
        return 0.0
    return float(1e9 / np.median(np.diff(t_ns)))


def merge(streams: dict[str, Stream], max_gap_s: float = DEFAULT_MAX_GAP_S) -> tuple[pd.DataFrame, int]:
    """Merge per-quantity streams (keys: column names) onto one timeline.

    `streams` maps each canonical column to the stream that feeds it; it is emptied as the
    columns are built. Returns the table with t in seconds from its start and the start time
    in ns.
    """
    pos_key = "x" if "x" in streams else ("lat" if "lat" in streams else None)
    if pos_key is None and "psi" not in streams:
        raise ValueError("no position or heading stream")
    base = streams[pos_key] if pos_key else streams["psi"]
    t_base = base.t_ns
    if "psi" in streams and pos_key is not None:
        hs = streams["psi"]
        if rate_hz(hs.t_ns) > 1.2 * rate_hz(t_base) and hs.t_ns.size:
            t_base = hs.t_ns[(hs.t_ns >= t_base[0]) & (hs.t_ns <= t_base[-1])]
    t_base = _with_switch_instants(t_base, streams)
    max_gap_ns = max_gap_s * 1e9
    cols: dict[str, np.ndarray] = {}
    memo: dict = {}  # per clock, for the columns that share it
    for name in list(streams):
        st = streams.pop(name)  # consumed: each stream goes once its column is built
        v = st.data[name]
        if name == "psi":
            ok = np.isfinite(v)
            v = v.copy()
            v[ok] = np.unwrap(v[ok])
        if st.t_ns.size == t_base.size and (st.t_ns is t_base or np.array_equal(st.t_ns, t_base)):
            cols[name] = v  # the timeline is this stream's own clock: its values, as they are
        elif name in HELD:
            cols[name] = _held_values(st.t_ns, v, t_base, max_gap_ns, memo)
        else:
            cols[name] = _interp_with_gaps(st.t_ns, v, t_base, max_gap_ns, memo)
    start = int(t_base[0])
    # the columns as they are, not copied in one by one (0.17 s of a 40 h CSV's ingest)
    table = {"t": (t_base - start) / 1e9} | {name: cols[name] for name in CANONICAL_COLUMNS[1:] if name in cols}
    return pd.DataFrame(table, copy=False), start


def detect_heading_units(psi: np.ndarray, units: str, source: str, hint: str | None = None) -> str:
    """'deg' or 'rad' for a scalar heading, from deg|rad|auto; refuses a forced unit that the
    values contradict.

    Evidence, strongest first: wraps of about 360 between samples mean degrees; a heading that
    stays within ±2π while turning many times means radians; beyond that, values above 2π mean
    degrees unless the name says radians (`hint`, e.g. the canonical, unwrapped `psi`).
    """
    finite = psi[np.isfinite(psi)]
    if finite.size == 0:
        return units if units != "auto" else (hint or "rad")
    peak = float(np.max(np.abs(finite)))
    steps = np.abs(np.diff(finite))
    wraps_deg = bool(np.any((steps > 300) & (steps < 420)))
    within_2pi = peak <= 2 * math.pi + 0.05
    turns_rad = within_2pi and finite.size > 20 and float(np.ptp(np.unwrap(finite))) > 4 * math.pi
    if units == "auto":
        if wraps_deg:
            return "deg"
        if within_2pi:
            return "rad"
        return hint or "deg"
    if units == "rad" and (wraps_deg or (peak > 2 * math.pi + 0.05 and hint != "rad" and np.max(steps, initial=0) > math.pi)):
        raise ValueError(f"{source}: heading reaches {peak:.1f} and wraps by 360, which is degrees, not radians; "
                         "use --heading-units deg or auto")
    if units == "deg" and turns_rad:
        raise ValueError(f"{source}: heading stays within ±2π while turning many times, which is radians, "
                         "not degrees; use --heading-units rad or auto")
    return units
