"""CSV logs: columns recognised by common names (case-insensitive, units in brackets or
suffixes understood), any time unit or ISO-8601, heading in degrees or radians, position as
NED metres, lat/lon or absolute UTM. The README lists the names."""
from __future__ import annotations

import csv
import io
import math
import re
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import BadInputError
from .base import Overrides, TopicInfo, assemble
from .table import Recovery, Stream

ALIASES: dict[str, tuple[str, ...]] = {
    "t": ("t", "time", "timestamp", "stamp", "time_s", "times", "sec", "secs", "seconds", "epoch", "utc", "datetime",
          "date_time", "time_utc", "timeus", "time_us", "time_ms", "time_ns", "%time", "field.header.stamp", "t_s"),
    "x": ("x", "n", "north", "pos_n", "north_m", "x_m", "position_north", "position.north", "p_n",
          "local_position_ned.x", "xkf1.pn", "nkf1.pn", "pn"),
    "y": ("y", "e", "east", "pos_e", "east_m", "y_m", "position_east", "position.east", "p_e",
          "local_position_ned.y", "xkf1.pe", "nkf1.pe", "pe"),
    "northing": ("northing", "utm_n", "utm_northing", "utm_north"),
    "easting": ("easting", "utm_e", "utm_easting", "utm_east"),
    "lat": ("lat", "latitude", "gps_lat", "lat_deg", "gps.lat", "latitude_deg", "global_position_int.lat", "pos.lat",
            "gps_raw_int.lat", "vehicle_global_position.lat"),
    "lon": ("lon", "lng", "long", "longitude", "gps_lon", "lon_deg", "gps.lon", "gps_lng", "longitude_deg",
            "global_position_int.lon", "pos.lng", "gps.lng", "gps_raw_int.lon", "vehicle_global_position.lon"),
    "psi": ("psi", "yaw", "heading", "hdg", "compass", "yaw_deg", "heading_deg", "psi_deg", "yaw_rad", "heading_rad",
            "psi_rad", "orientation.z", "true_heading", "attitude.yaw", "att.yaw", "xkf1.yaw", "nkf1.yaw",
            "global_position_int.hdg"),
    "u": ("u", "surge", "surge_speed", "vel_u", "u_mps", "body_velocity.x"),
    "v": ("v", "sway", "sway_speed", "vel_v", "v_mps", "body_velocity.y"),
    "r": ("r", "yaw_rate", "yawrate", "psi_dot", "r_rad_s", "gyro_z", "orientation_rate.z", "attitude.yawspeed",
          "yawspeed"),
    "a_p": ("a_p", "port", "thruster_port", "port_cmd", "cmd_port", "a_port", "left", "port_thruster", "thr_port"),
    "a_s": ("a_s", "starboard", "stbd", "thruster_starboard", "starboard_cmd", "cmd_starboard", "a_stbd", "right",
            "starboard_thruster", "thr_starboard", "thr_stbd"),
}
COLUMN_ROLES = tuple(ALIASES)
# Units the tools that write these names document (mavlogdump of MAVLink and DataFlash, ulog2csv)
KNOWN_UNITS = {"attitude.yaw": "rad", "attitude.yawspeed": "rad", "yawspeed": "rad", "att.yaw": "deg",
               "xkf1.yaw": "deg", "nkf1.yaw": "deg", "global_position_int.hdg": "cdeg"}
PWM_NAME_RE = re.compile(r"(servo\d+_raw|rcou\.c\d+|^c\d+$|pwm)")
PWM_DEFAULT = (1100.0, 1500.0, 1900.0)
TIME_UNITS = {"s": 1_000_000_000, "ms": 1_000_000, "us": 1_000, "ns": 1}


def _normalise(name: str) -> tuple[str, str | None]:
    """'Heading [deg]' -> ('heading', 'deg'); 'time_ms' keeps its suffix, the unit is noted."""
    raw = str(name).strip().strip('"').lstrip("#").strip().lower()
    unit = None
    m = re.search(r"[\[(]\s*([^\])]+?)\s*[\])]\s*$", raw)
    if m:
        unit = m.group(1).replace("°", "deg").replace("degrees", "deg").replace("µs", "us")
        raw = raw[:m.start()].strip()
    raw = re.sub(r"\s+", "_", raw)
    m = re.fullmatch(r"(.+?)[_.](s|sec|ms|us|ns|deg|degrees|rad|m|mps|m_s|rad_s|deg_s|dps|pct|percent)", raw)
    if m and unit is None:
        unit = m.group(2).replace("degrees", "deg")
    return raw, unit


def _base(name: str) -> str:
    m = re.fullmatch(r"(.+?)[_.](s|sec|ms|us|ns|deg|degrees|rad|m|mps|m_s|rad_s|deg_s|dps|pct|percent)", name)
    return m.group(1) if m else name


def _unit_hint(name: str, unit: str | None) -> str | None:
    text = f"{name} {unit or ''}"
    if re.search(r"(deg|degree)", text):
        return "deg"
    if re.search(r"rad", text):
        return "rad"
    return None


def match_columns(columns: list[str], overrides: dict[str, str], label: str) -> tuple[dict[str, str], dict[str, str | None]]:
    """role -> column name, and the unit noted for each role's column."""
    found: dict[str, str] = {}
    units: dict[str, str | None] = {}
    norm = {c: _normalise(c) for c in columns}
    for role, col in overrides.items():
        if role not in COLUMN_ROLES:
            raise BadInputError(f"{label}: --column {role}={col}: unknown role; roles are {', '.join(COLUMN_ROLES)}")
        if col not in columns and col.strip() in columns:
            col = col.strip()
        if col not in columns:
            raise BadInputError(f"{label}: --column {role}={col}: no such column; columns are {', '.join(columns)}")
        found[role] = col
        units[role] = norm[col][1]
    taken = set(found.values())
    for role, names in ALIASES.items():
        if role in found:
            continue
        for alias in names:
            hits = [c for c in columns if c not in taken and alias in (norm[c][0], _base(norm[c][0]))]
            if hits:
                found[role] = hits[0]
                units[role] = norm[hits[0]][1]
                taken.add(hits[0])
                break
    return found, units


MAX_HEADER_BYTES = 65536
MAX_COLUMNS = 1000
MAX_LINE_BYTES = 1 << 20
NEWLINE_SLICE = 1 << 19  # half the longest line: a longer line holds a whole aligned slice (memchr finds none)


def _check_shape(path: Path, label: str) -> None:
    """Caps on what a log's CSV can honestly be, checked with bounded reads before pandas
    sees the file: a 12 MB header of a million columns took 99 s and 1.4 GB, one 1 GiB line
    7.3 GB, a sparse file of zeros 14 GB."""
    try:
        with open(path, "rb") as f:
            head = f.read(MAX_HEADER_BYTES)
            if b"\x00" in head:
                raise BadInputError(f"{label}: holds NUL bytes: a binary file, not a CSV")
            nl = head.find(b"\n")
            if nl < 0 and len(head) == MAX_HEADER_BYTES:
                raise BadInputError(f"{label}: the header line is longer than {MAX_HEADER_BYTES // 1024} KiB: not a "
                                    "log's CSV")
            header = head[:nl if nl >= 0 else len(head)]
            n_cols = max(header.count(sep) for sep in (b",", b";", b"\t")) + 1
            if n_cols > MAX_COLUMNS:
                raise BadInputError(f"{label}: the header has {n_cols:,} columns, more than a log's {MAX_COLUMNS:,}")
            # the longest line, in one bounded pass over the file
            f.seek(0)
            carry = 0  # bytes of the line still open at the end of the last block
            while True:
                block = f.read(1 << 24)
                if not block:
                    break
                if all(block.find(b"\n", a, a + NEWLINE_SLICE) >= 0 for a in range(0, len(block), NEWLINE_SLICE)):
                    # a newline in every aligned slice: no line reaches 2 slices (< MAX_LINE_BYTES)
                    carry = len(block) - block.rfind(b"\n") - 1
                    continue
                idx = np.flatnonzero(np.frombuffer(block, dtype=np.uint8) == 10)
                if idx.size:
                    longest = carry + int(idx[0])
                    if idx.size > 1:
                        longest = max(longest, int(np.diff(idx).max()) - 1)
                    carry = len(block) - int(idx[-1]) - 1
                else:
                    longest = carry = carry + len(block)
                if max(longest, carry) > MAX_LINE_BYTES:
                    raise BadInputError(f"{label}: a line is longer than {MAX_LINE_BYTES // 1024} KiB: not a log's CSV")
    except OSError as exc:
        raise BadInputError(f"{label}: cannot read ({exc.strerror})") from None


def _read_frame(path: Path, label: str) -> pd.DataFrame:
    _check_shape(path, label)
    try:
        with open(path, "r", newline="", errors="replace") as f:
            head = f.read(65536)
    except OSError as exc:
        raise BadInputError(f"{label}: cannot read ({exc.strerror})") from None
    if not head.strip():
        raise BadInputError(f"{label}: the file is empty")
    try:
        dialect = csv.Sniffer().sniff(head.split("\n", 1)[0] + "\n", delimiters=",;\t ")
        sep = dialect.delimiter
    except csv.Error:
        sep = ","
    df = _read_arrow(path, sep)
    if df is None:  # the careful path: bad bytes replaced, spaces after separators skipped
        try:
            df = pd.read_csv(path, sep=sep, comment=None, skipinitialspace=True, on_bad_lines="skip",
                             encoding_errors="replace", low_memory=False)
        except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError, ValueError) as exc:
            raise BadInputError(f"{label}: not a readable CSV ({str(exc).splitlines()[0]})") from None
    df.columns = [str(c).strip() for c in df.columns]  # EuRoC writes a space after each comma
    return df


def _read_arrow(path: Path, sep: str) -> pd.DataFrame | None:
    """The file read by pyarrow's multithreaded CSV reader (ISO-8601 times parsed as it goes),
    or None when anything in it wants the careful path: bytes that are not UTF-8, a row of
    the wrong width, a header pyarrow reads otherwise. pandas' `encoding_errors="replace"`
    alone made its reader 5x slower on every file."""
    import pyarrow as pa
    import pyarrow.csv as pv

    try:
        table = pv.read_csv(path, read_options=pv.ReadOptions(block_size=1 << 24),
                            parse_options=pv.ParseOptions(delimiter=sep),
                            convert_options=pv.ConvertOptions(check_utf8=True, strings_can_be_null=True,
                                                              quoted_strings_can_be_null=True))
    except (pa.ArrowInvalid, pa.ArrowTypeError, pa.ArrowNotImplementedError, UnicodeDecodeError, OSError, ValueError):
        return None
    names = [str(c) for c in table.column_names]
    if len(set(names)) < len(names) or any(not n.strip() for n in names):
        return None  # duplicate or blank header names: pandas' reader names them
    cols = {}
    for name, col in zip(names, table.columns):
        typ = col.type
        if pa.types.is_timestamp(typ):
            arr = col.cast(pa.timestamp("ns", tz="UTC")) if typ.tz is None else col.cast(pa.timestamp("ns", tz=typ.tz))
            cols[name] = pd.Series(arr.to_pandas(), copy=False)
        elif pa.types.is_integer(typ) or pa.types.is_floating(typ):
            cols[name] = pd.Series(col.to_numpy(zero_copy_only=False).astype(float, copy=False), copy=False)
        elif pa.types.is_null(typ):
            cols[name] = pd.Series(np.full(len(col), np.nan), copy=False)
        elif pa.types.is_string(typ) or pa.types.is_large_string(typ):
            cols[name] = pd.Series(col.to_pandas(), dtype=object).str.strip()
        else:  # booleans, dates, times: as text, as pandas' reader would give them
            cols[name] = pd.Series(col.cast(pa.string()).to_pandas(), dtype=object)
    return pd.DataFrame(cols, copy=False)


def _numeric(s: pd.Series) -> np.ndarray:
    if s.dtype == np.float64:
        return s.to_numpy()
    return pd.to_numeric(s, errors="coerce").to_numpy(dtype=float)


EPOCH_S = (9.5e8, 4.1e9)  # 2000 to 2100: a time in this range (in some unit) is an epoch time


def _time_unit_from_values(v: np.ndarray) -> str:
    """The unit of a numeric time column, from its sample spacing and its magnitude together.

    The candidates are the units in which the median step is a plausible sample interval
    (1 ms to 10 s). Of those, one whose magnitude reads as an epoch time (2000 to 2100) wins;
    else the magnitude rule's unit, else the one whose step is nearest 0.1 s. So PX4's
    `timestamp` (microseconds since boot, a median near 1e8 or, an hour after boot, 4e9) is
    microseconds, not seconds since 1973 or 2096."""
    if v.size == 0:
        return "s"
    mag = float(np.median(np.abs(v)))
    by_mag = "ns" if mag > 1e17 else "us" if mag > 1e14 else "ms" if mag > 1e11 else "s"
    steps = np.diff(np.unique(v))
    units = ("ns", "us", "ms", "s")
    if steps.size:
        step = float(np.median(steps))
        ok = [u for u in units if 1e-3 <= step * TIME_UNITS[u] / 1e9 <= 10.0] or list(units)
    else:
        step, ok = None, list(units)
    for unit in ok:
        if EPOCH_S[0] <= mag * TIME_UNITS[unit] / 1e9 <= EPOCH_S[1]:
            return unit
    if by_mag in ok or step is None:
        return by_mag
    return min(ok, key=lambda u: abs(math.log10(step * TIME_UNITS[u] / 1e9 / 0.1)))


def parse_time(col: pd.Series, name: str, unit_note: str | None, units: str, label: str) -> tuple[np.ndarray, bool, str]:
    """Integer ns and whether they are absolute (UTC)."""
    if pd.api.types.is_datetime64_any_dtype(col):  # parsed as ISO-8601 by the reader already
        ts = col if getattr(col.dt, "tz", None) is not None else col.dt.tz_localize("UTC")
        ns = ts.dt.tz_convert("UTC").to_numpy(dtype="datetime64[ns]").astype("int64").astype(float)
        ns[col.isna().to_numpy()] = np.nan
        return ns, True, "iso8601"
    if pd.api.types.is_numeric_dtype(col):
        values = col.to_numpy(dtype=float)
    else:
        # the column's kind from a sample first: to_numeric over a column of a million ISO
        # times costs seconds, only to find that they are not numbers
        sample = col.dropna().head(1000)
        values = _numeric(col) if sample.size and np.isfinite(_numeric(sample)).mean() >= 0.5 else np.full(len(col), np.nan)
    numeric_share = np.isfinite(values).mean() if values.size else 0.0
    if numeric_share < 0.5:
        try:
            ts = pd.to_datetime(col, utc=True, errors="coerce", format="ISO8601")
        except (ValueError, TypeError):
            ts = pd.to_datetime(col, utc=True, errors="coerce")
        ns = ts.to_numpy(dtype="datetime64[ns]").astype("int64").astype(float)
        ns[ts.isna().to_numpy()] = np.nan
        if ns.size == 0 or np.isfinite(ns).mean() < 0.5:
            raise BadInputError(f"{label}: time column {name!r} is neither numbers nor ISO-8601 times; "
                                "name the right one with --column t=COLUMN")
        return ns, True, "iso8601"
    finite = values[np.isfinite(values)]
    if units == "auto":
        text = f"{name} {unit_note or ''}".lower()
        m = re.search(r"(?:^|[_\s.\[(])(ns|us|ms|s)\b", text)
        if "timeus" in text or "time_us" in text:
            units = "us"
        elif m:
            units = m.group(1)
        else:
            units = _time_unit_from_values(finite)
    mag_s = float(np.median(np.abs(finite))) * TIME_UNITS[units] / 1e9 if finite.size else 0.0
    absolute = mag_s > 3e8  # later than 1979: epoch time
    return values * TIME_UNITS[units], absolute, units


def _commands(v: np.ndarray, name: str, unit: str | None, overrides: Overrides, label: str,
              warnings: list[str]) -> np.ndarray:
    """Thruster commands in percent of full thrust; PWM [µs] converted when the column says so
    (a servo output's name, `pwm`, a µs unit) or --pwm gives the mapping; anything else beyond
    ±100 % refused, naming the column and the likely unit."""
    from .fields import pwm_to_percent

    finite = v[np.isfinite(v)]
    peak = float(np.max(np.abs(finite))) if finite.size else 0.0
    if peak <= 100.5:
        return v
    pwm_like = bool(finite.size) and bool(np.all((finite == 0) | ((finite >= 500) & (finite <= 2600))))
    named = bool(PWM_NAME_RE.search(_normalise(name)[0])) or unit in ("us", "µs")
    if pwm_like and (named or overrides.pwm is not None):
        lo, trim, hi = overrides.pwm or PWM_DEFAULT
        warnings.append(f"{label}: column {name!r} is PWM in µs ({finite.min():g} … {finite.max():g}); mapped "
                        f"{lo:g}/{trim:g}/{hi:g} µs to -100/0/+100 %"
                        + ("" if overrides.pwm else " (ArduPilot's usual range; set yours with --pwm MIN,TRIM,MAX)"))
        return pwm_to_percent(v, lo, trim, hi, False)
    hint = ("PWM in µs? pass --pwm MIN,TRIM,MAX (e.g. 1100,1500,1900) to map it" if pwm_like else
            "RPM or another unit? log the commands in percent of full thrust, -100 … 100")
    raise BadInputError(f"{label}: column {name!r} reaches {peak:g}, outside the ±100 % of a thruster command: {hint}")


class _Streams:
    """The CSV's columns as streams, one per role: a field logger's columns share one clock,
    each blank where its sensor was silent, so each stream keeps only its own rows."""

    def __init__(self, cols, t_ns):
        self.cols, self.t_ns = cols, t_ns
        self.streams: dict[str, Stream] = {}
        self.plan: dict[str, str] = {}

    def add(self, role: str, kind: str, keys: tuple[str, ...], data: dict[str, np.ndarray]) -> None:
        name = "+".join(self.cols[r] for r in keys)
        has = np.zeros(self.t_ns.size, bool)
        for v in data.values():
            has |= np.isfinite(v)
        if not has.all():
            data = {k: v[has] for k, v in data.items()}
        self.streams[name] = Stream(name, kind, self.t_ns if has.all() else self.t_ns[has], data)
        self.plan[role] = name


def _positions(out: _Streams, frame, cols, label, warnings) -> None:
    if "x" in cols and "y" in cols:
        from .geo import looks_like_utm

        if looks_like_utm(frame["x"], frame["y"]) and "northing" not in cols:
            out.add("position", "nav", ("x", "y"), {"utm_n": frame["x"], "utm_e": frame["y"]})
        else:
            out.add("position", "nav", ("x", "y"), {"x": frame["x"], "y": frame["y"]})
    elif "northing" in cols and "easting" in cols:
        out.add("position", "nav", ("northing", "easting"), {"utm_n": frame["northing"], "utm_e": frame["easting"]})
    if "lat" in cols and "lon" in cols:
        lat, lon = frame["lat"], frame["lon"]
        fl, fo = lat[np.isfinite(lat)], lon[np.isfinite(lon)]
        if fl.size and np.median(np.abs(fl)) > 90:
            if np.all(np.abs(fl) <= 90e7) and np.all(np.abs(fo) <= 180e7) and np.median(np.abs(fl)) > 1e4:
                # PX4's vehicle_gps_position (and MAVLink) give degrees x 1e7 as integers
                lat, lon = lat / 1e7, lon / 1e7
                warnings.append(f"{label}: columns {cols['lat']!r}/{cols['lon']!r} are in 1e-7 degrees (e.g. "
                                f"{fl[0]:.0f}); converted to degrees")
            else:
                raise BadInputError(f"{label}: column {cols['lat']!r} reaches {np.max(np.abs(fl)):g}, which is no "
                                    "latitude in degrees (nor in 1e-7 degrees); name the right column with "
                                    "--column lat=COLUMN")
        out.add("gps", "gps", ("lat", "lon"), {"lat": lat, "lon": lon})
        if "position" not in out.plan:
            out.plan["position"] = out.plan["gps"]


def _heading(out: _Streams, frame, cols, overrides, label, warnings) -> dict[str, str]:
    """The heading stream; its documented units by source (for the detection)."""
    psi = frame["psi"]
    known = KNOWN_UNITS.get(_normalise(cols["psi"])[0])
    finite = psi[np.isfinite(psi)]
    peak = float(np.max(np.abs(finite))) if finite.size else 0.0
    if known == "cdeg" or (known is None and overrides.heading_units == "auto" and 720.0 < peak <= 36000.0
                           and finite.min() >= 0):
        psi = np.where(psi == 65535, np.nan, psi) / 100.0  # MAVLink's hdg: centidegrees, UINT16_MAX unknown
        warnings.append(f"{label}: column {cols['psi']!r} reaches {peak:g}: centidegrees "
                        f"{'(as MAVLink defines hdg)' if known else '(360 x 100)'}, read as degrees / 100")
        known = "deg"
    out.add("heading", "compass", ("psi",), {"psi": psi})
    hint = known or _unit_hint(*_normalise(cols["psi"])) or ("rad" if _normalise(cols["psi"])[0] == "psi" else None)
    return {cols["psi"]: hint or "auto"}


def _times_and_values(df, cols, units, overrides, label, warnings):
    """(time [ns] of the rows with one, whether it is UTC, its units, the numeric columns)."""
    t_ns, absolute, t_units = parse_time(df[cols["t"]], cols["t"], units.get("t"), overrides.time_units, label)
    ok_t = np.isfinite(t_ns) & (np.abs(t_ns) < 9.2e18)  # beyond int64 ns is no time at all
    if not np.all(ok_t):
        warnings.append(f"{label}: {int(np.count_nonzero(~ok_t))} row(s) with no readable time dropped")
    every = bool(np.all(ok_t))
    frame = {}
    for role, c in cols.items():
        if role == "t":
            continue
        v = _numeric(df[c])
        frame[role] = v if every else v[ok_t]
        if df[c].dtype.kind in "fiub":
            continue  # numbers already: nothing was read as missing
        bad = int(np.count_nonzero(~np.isfinite(frame[role]) & df[c][ok_t].notna().to_numpy()))
        if bad:
            warnings.append(f"{label}: column {c!r}: {bad} non-numeric value(s) read as missing")
    return t_ns[ok_t].astype(np.int64), absolute, t_units, frame


def read_csv(path: Path, overrides: Overrides):
    """The canonical table of a CSV log: columns matched to roles (or named with --column),
    times parsed, units detected, one stream per role, then the shared assembly."""
    label = str(path)
    df = _read_frame(path, label)
    cols, units = match_columns(list(df.columns), overrides.columns, label)
    found_list = ", ".join(df.columns[:30]) + ("…" if len(df.columns) > 30 else "")
    if "t" not in cols:
        raise BadInputError(f"{label}: no time column recognised among: {found_list}; name it with --column t=COLUMN")
    has_pos = ("x" in cols and "y" in cols) or ("lat" in cols and "lon" in cols) or ("northing" in cols and "easting" in cols)
    if not has_pos:
        raise BadInputError(f"{label}: no position columns (x/y, lat/lon or northing/easting) recognised among: "
                            f"{found_list}; name them with --column x=COLUMN --column y=COLUMN")
    warnings: list[str] = []
    t_ns, absolute, t_units, frame = _times_and_values(df, cols, units, overrides, label, warnings)
    out = _Streams(cols, t_ns)
    _positions(out, frame, cols, label, warnings)
    heading_units_default = _heading(out, frame, cols, overrides, label, warnings) if "psi" in cols else {}
    if "u" in cols and "v" in cols:
        out.add("velocity", "dvl", ("u", "v"), {"u": frame["u"], "v": frame["v"]})
    if "r" in cols:
        r = frame["r"]
        if KNOWN_UNITS.get(_normalise(cols["r"])[0], _unit_hint(*_normalise(cols["r"]))) == "deg":
            r = np.radians(r)
        out.add("yaw_rate", "compass", ("r",), {"r": r})
    for role, side in (("a_p", "port"), ("a_s", "starboard")):
        if role in cols:
            out.add(side, "command", (role,), {role: _commands(frame[role], cols[role], units.get(role), overrides,
                                                               label, warnings)})
    has_value = np.zeros(t_ns.size, bool)
    for v in frame.values():
        has_value |= np.isfinite(v)
    empty_rows = int(np.count_nonzero(~has_value)) if frame and t_ns.size else 0
    if empty_rows:
        warnings.append(f"{label}: {empty_rows} row(s) with a time but no value dropped")
    topics = [TopicInfo(c, f"csv column ({role})", int(np.count_nonzero(np.isfinite(frame[role]))) if role in frame
                        else int(t_ns.size), int(t_ns.min()) if t_ns.size else None, int(t_ns.max()) if t_ns.size else None,
                        [role]) for role, c in cols.items()]
    if t_ns.size == 0:
        raise BadInputError(f"{label}: no row with a readable time")
    table = assemble([path], "csv", out.streams, out.plan, overrides, warnings=warnings, label=label,
                     heading_units_default=heading_units_default, seen=f"columns: {found_list}", warn_empty=False,
                     clock_utc=absolute)
    table.attrs["time_units"] = t_units
    if not absolute:
        table.attrs["start_utc_ns"] = None
    return table, topics, Recovery()


def write_field_csv(path: Path, sensed: dict, start_utc_ns: int, origin: tuple[float, float]) -> None:
    """A CSV as a field logger writes it: ISO-8601 UTC time, lat/lon from GPS, heading in degrees
    [0, 360) from the compass and the thruster commands, each on its own clock (blank elsewhere)."""
    import pymap3d

    g, c, k = sensed["gps"], sensed["compass"], sensed["commands"]
    lat, lon, _ = pymap3d.ned2geodetic(g.x.to_numpy(), g.y.to_numpy(), np.zeros(len(g)), origin[0], origin[1], 0.0)
    parts = [
        pd.DataFrame({"t": g.t, "lat": np.round(lat, 8), "lon": np.round(lon, 8)}),
        pd.DataFrame({"t": c.t, "heading_deg": np.round(np.degrees(c.psi.to_numpy()) % 360.0, 2)}),
        pd.DataFrame({"t": k.t, "port": k.a_p, "starboard": k.a_s}),
    ]
    table = pd.concat(parts, ignore_index=True).sort_values("t", kind="stable")
    stamps = pd.to_datetime(start_utc_ns + np.round(table.t.to_numpy() * 1e9).astype(np.int64), utc=True)
    table.insert(0, "time", stamps.strftime("%Y-%m-%dT%H:%M:%S.%fZ"))
    table = table.drop(columns="t")
    buf = io.StringIO()
    table.to_csv(buf, index=False)
    path.write_text(buf.getvalue())


__all__ = ["read_csv", "write_field_csv", "ALIASES", "COLUMN_ROLES", "math"]
