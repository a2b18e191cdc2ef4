"""PX4 ULog (.ulg) through pyulog, PX4's own reader: vehicle_global_position (degrees),
vehicle_local_position (NED metres about ref_lat/ref_lon), vehicle_gps_position /
sensor_gps, vehicle_attitude (Hamilton quaternion w, x, y, z, FRD body to NED),
vehicle_angular_velocity (FRD, rad/s) and actuator_motors (normalised, -1..1).

Times: `timestamp` (µs, since boot) placed in UTC by the GPS's time_utc_usec; a log whose
timestamps are already UTC (some simulators) is taken as it is. A damaged log is read as far
as pyulog resyncs (its `file_corruption` flag)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import BadInputError
from .base import Overrides, assemble, topics_seen
from .fields import Source, channel_override, has_magic, interp_time_base, plan_sources, roles_on_topics
from .table import Recovery

ULOG_MAGIC = b"ULog\x01\x12\x35"
TOPICS = ["vehicle_global_position", "vehicle_local_position", "vehicle_gps_position", "sensor_gps",
          "vehicle_attitude", "vehicle_angular_velocity", "actuator_motors", "actuator_outputs"]
PRIORITY = {
    "position": ("vehicle_global_position", "vehicle_local_position", "vehicle_gps_position", "sensor_gps"),
    "gps": ("vehicle_gps_position", "sensor_gps", "vehicle_global_position"),
    "heading": ("vehicle_attitude", "vehicle_local_position"),
    "yaw_rate": ("vehicle_angular_velocity",),
    "thrusters": ("actuator_motors",),
}
UTC_FLOOR_US = 946_684_800 * 10**6
ROVER_DIFFERENTIAL = 6  # CA_AIRFRAME: motor 1 left (+yaw torque), motor 2 right


def is_ulog(path: Path) -> bool:
    return has_magic(path, ULOG_MAGIC)


def yaw_from_frd_quaternion(w, x, y, z):
    """ψ (NED, rad) of PX4's attitude quaternion, normalised first; a zero quaternion is NaN."""
    w, x, y, z = (np.asarray(a, dtype=float) for a in (w, x, y, z))
    n = np.sqrt(w * w + x * x + y * y + z * z)
    with np.errstate(invalid="ignore", divide="ignore"):
        w, x, y, z = w / n, x / n, y / n, z / n
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    yaw[~(n > 1e-6)] = np.nan
    return yaw


def _field(d: dict, *names):
    for n in names:
        if n in d:
            return np.asarray(d[n], dtype=float)
    return None


def _clock(data) -> tuple[int, str | None]:
    """(offset [µs] from PX4's time since boot to UTC, what the clock is; None: since boot)."""
    for gname in ("vehicle_gps_position", "sensor_gps"):
        g = data.get(gname)
        if g is not None and "time_utc_usec" in g:
            ts = np.asarray(g["timestamp"], dtype=np.int64)
            utc = np.asarray(g["time_utc_usec"], dtype=np.int64)
            ok = utc > UTC_FLOOR_US
            if np.any(ok):
                if np.median(ts[ok]) > UTC_FLOOR_US:
                    return 0, "UTC (the log's timestamps are UTC already)"
                return interp_time_base(ts[ok] * 1000, utc[ok] * 1000) // 1000, f"GPS time ({gname}.time_utc_usec)"
    if any(np.median(np.asarray(v["timestamp"], dtype=np.int64)) > UTC_FLOOR_US
           for v in data.values() if len(v["timestamp"])):
        return 0, "UTC (the log's timestamps are UTC already)"
    return 0, None


def _position_sources(data, t_of, sources) -> tuple[float, float] | None:
    """Global, local and GPS positions as sources; the local frame's origin if it states one."""
    frame_origin = None
    g = data.get("vehicle_global_position")
    if g is not None:
        sources["vehicle_global_position"] = Source("vehicle_global_position", "ULog vehicle_global_position (deg)",
                                                    "nav", t_of(g), {"lat": _field(g, "lat"), "lon": _field(g, "lon")})
    lp = data.get("vehicle_local_position")
    if lp is not None:
        x, y = _field(lp, "x"), _field(lp, "y")
        valid = _field(lp, "xy_valid")
        if valid is not None:
            x, y = np.where(valid > 0, x, np.nan), np.where(valid > 0, y, np.nan)
        d = {"x": x, "y": y}
        hd = _field(lp, "heading")
        if hd is not None:
            d["psi"] = hd
        sources["vehicle_local_position"] = Source("vehicle_local_position", "ULog vehicle_local_position (NED m)",
                                                   "nav", t_of(lp), d)
        rl, ro = _field(lp, "ref_lat"), _field(lp, "ref_lon")
        if rl is not None and ro is not None:
            ok = np.isfinite(rl) & np.isfinite(ro) & ((rl != 0) | (ro != 0))
            if np.any(ok):
                frame_origin = (float(rl[ok][-1]), float(ro[ok][-1]))
    for gname in ("vehicle_gps_position", "sensor_gps"):
        gp = data.get(gname)
        if gp is None:
            continue
        lat = _field(gp, "latitude_deg")
        lon = _field(gp, "longitude_deg")
        if lat is None:  # older PX4: 1e-7 degrees as integers
            lat, lon = _field(gp, "lat") / 1e7, _field(gp, "lon") / 1e7
        fix = _field(gp, "fix_type")
        if fix is not None:
            lat, lon = np.where(fix >= 2, lat, np.nan), np.where(fix >= 2, lon, np.nan)
        sources[gname] = Source(gname, f"ULog {gname} (deg, fix ≥ 2D)", "gps", t_of(gp), {"lat": lat, "lon": lon})
    return frame_origin


def _attitude_sources(data, t_of, sources, label, warnings) -> None:
    att = data.get("vehicle_attitude")
    if att is not None:
        q = [_field(att, f"q[{i}]") for i in range(4)]
        yaw = yaw_from_frd_quaternion(*q)
        zero = int(np.count_nonzero(np.isnan(yaw)))
        if zero:
            warnings.append(f"{label}: vehicle_attitude: {zero} zero quaternion(s) taken as no orientation")
        sources["vehicle_attitude"] = Source("vehicle_attitude", "ULog vehicle_attitude (quaternion)", "nav",
                                             t_of(att), {"psi": yaw})
    av = data.get("vehicle_angular_velocity")
    if av is not None:
        sources["vehicle_angular_velocity"] = Source("vehicle_angular_velocity", "ULog vehicle_angular_velocity (rad/s)",
                                                     "imu", t_of(av), {"r": _field(av, "xyz[2]")})


def _thruster_source(data, params, t_of, sources, overrides, label, warnings) -> list[str]:
    """actuator_motors as the thrusters: channels as given, or motor 1 port and motor 2
    starboard on a differential rover or boat (CA_AIRFRAME 6); the notes that say which."""
    chosen = channel_override(overrides.topics, label)
    am = data.get("actuator_motors")
    airframe = params.get("CA_AIRFRAME")
    if not (chosen or (am is not None and airframe == ROVER_DIFFERENTIAL)):
        if am is not None:
            warnings.append(f"{label}: actuator_motors logged, but CA_AIRFRAME "
                            f"{airframe if airframe is not None else '(none)'} is not a differential rover or boat "
                            "(6): thruster commands not read; name them with --topic port=actuator_motors.control[0] "
                            "--topic starboard=actuator_motors.control[1]")
        return []
    sides = chosen or {"port": ("actuator_motors", "control[0]"), "starboard": ("actuator_motors", "control[1]")}
    cols = {}
    t = None
    for side, (msg, fld) in sides.items():
        d = data.get(msg)
        if d is None or fld not in d:
            raise BadInputError(f"{label}: --topic {side}={msg}.{fld}: no such field; thruster fields are "
                                "actuator_motors.control[0] … [11]")
        if msg != "actuator_motors":
            raise BadInputError(f"{label}: --topic {side}={msg}.{fld}: only actuator_motors (normalised "
                                "-1..1) is read as thruster commands")
        cols["a_p" if side == "port" else "a_s"] = np.clip(_field(d, fld) * 100.0, -100, 100)
        t = t_of(d)
    how = "as given with --topic" if chosen else "CA_AIRFRAME 6 Rover (Differential): motor 1 left = port, 2 right"
    sources["actuator_motors"] = Source("actuator_motors", "ULog actuator_motors (-1..1 → %)", "command", t,
                                        {k: np.nan_to_num(v, nan=0.0) for k, v in cols.items()})
    return [f"{side} = {m}.{f}" for side, (m, f) in sides.items()] + [f"channels from {how}"]


def read_ulog(path: Path, overrides: Overrides):
    """The canonical table of a PX4 ULog (pyulog): the clock to UTC by the GPS time, positions,
    attitude and yaw rate, the thrusters where the airframe says which they are."""
    from pyulog import ULog

    label = str(path)
    rec = Recovery()
    warnings: list[str] = []
    try:
        ulog = ULog(str(path), TOPICS, True)
    except Exception as exc:
        raise BadInputError(f"{label}: not a readable ULog ({type(exc).__name__}: {exc})") from None
    if ulog.file_corruption:
        rec.damaged = True
        rec.details.append("pyulog found corrupt data and resynchronised past it (ULog file_corruption flag)")
    data = {d.name: d.data for d in ulog.data_list if d.multi_id == 0 and d.name in TOPICS}  # first instances
    rec.messages = int(sum(len(v["timestamp"]) for v in data.values()))
    offset_us, clock = _clock(data)

    def t_of(d):
        return (np.asarray(d["timestamp"], dtype=np.int64) + offset_us) * 1000

    sources: dict[str, Source] = {}
    frame_origin = _position_sources(data, t_of, sources)
    _attitude_sources(data, t_of, sources, label, warnings)
    thruster_notes = _thruster_source(data, dict(ulog.initial_parameters), t_of, sources, overrides, label, warnings)
    if not sources:
        raise BadInputError(f"{label}: no navigation topic ({', '.join(TOPICS[:5])}) in this ULog")
    topics = [s.topic() for s in sources.values()]
    topic_over = {k: v for k, v in overrides.topics.items() if k not in ("port", "starboard")}
    plan = plan_sources(sources, PRIORITY, topic_over, label)
    roles_on_topics(topics, plan)
    if clock is None:
        warnings.append(f"{label}: no GPS time in the log: times are PX4's time since boot")
    streams = {name: s.stream() for name, s in sources.items() if name in plan.values()}
    seen = topics_seen(topics, lambda t: f"{t.name} ({t.count})")
    df = assemble([path], "ulog", streams, plan, overrides, recovery=rec, warnings=warnings, label=label, seen=seen,
                  clock_utc=clock is not None, frame_origin=frame_origin)
    df.attrs["clock"] = clock or "time since boot"
    df.attrs["thruster_channels"] = thruster_notes
    return df, topics, rec


__all__ = ["read_ulog", "is_ulog", "yaw_from_frd_quaternion"]
