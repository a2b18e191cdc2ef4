"""One small adapter per message type: field access and frame conversion to NED, nothing else.

Each adapter turns decoded messages (objects with attributes, or dicts from JSON) of one type
into a Stream of canonical quantities. Registered by schema name in ADAPTERS.
"""
from __future__ import annotations

import math
import re

import numpy as np

from .table import Stream

MAX_STAMP_SKEW_NS = 3600 * 1_000_000_000


def get(obj, path: str, default=None):
    """obj.a.b or obj['a']['b'], with `default` when any part is missing."""
    for part in path.split("."):
        if obj is None:
            return default
        if isinstance(obj, dict):
            obj = obj.get(part, None)
        else:
            obj = getattr(obj, part, None)
    return default if obj is None else obj


def first_of(obj, *paths, default=None):
    for p in paths:
        v = get(obj, p)
        if v is not None:
            return v
    return default


def stamp_ns(msg) -> int:
    st = get(msg, "header.stamp")
    if st is None:
        st = get(msg, "timestamp")
    if st is None:
        return 0
    sec = first_of(st, "sec", "secs", "seconds", default=0)
    nsec = first_of(st, "nanosec", "nsec", "nsecs", "nanos", default=0)
    return int(sec) * 1_000_000_000 + int(nsec)


def pick_times(stamps: np.ndarray, log_ns: np.ndarray) -> tuple[np.ndarray, int]:
    """Header stamps where they are set and within an hour of the record time, else record time."""
    stamps = np.asarray(stamps, dtype=np.int64)
    log_ns = np.asarray(log_ns, dtype=np.int64)
    ok = (stamps > 0) & (np.abs(stamps - log_ns) < MAX_STAMP_SKEW_NS)
    return np.where(ok, stamps, log_ns), int(np.count_nonzero(~ok))


def yaw_enu_from_quaternion(x, y, z, w):
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def is_ned_frame(frame_id: str) -> bool:
    return bool(re.search(r"(^|_)ned$", str(frame_id or "").lower()))


def pose_to_ned(px, py, qx, qy, qz, qw, ned: bool):
    """REP-103 ENU (N = y, E = x, psi = pi/2 - yaw_enu) unless the frame is *_ned."""
    yaw = yaw_enu_from_quaternion(qx, qy, qz, qw)
    if ned:
        return px, py, yaw
    return py, px, math.pi / 2 - yaw


class Adapter:
    schema_names: tuple[str, ...] = ()
    kind = ""
    provides: tuple[str, ...] = ()

    def from_messages(self, topic: str, log_ns: np.ndarray, msgs: list) -> Stream:
        raise NotImplementedError


class OdometryAdapter(Adapter):
    schema_names = ("nav_msgs/msg/Odometry", "nav_msgs/Odometry")
    kind = "nav"
    provides = ("x", "y", "psi", "u", "v", "r")

    def from_columns(self, topic: str, t_ns: np.ndarray, c: dict[str, np.ndarray], ned: bool) -> Stream:
        n, e, psi = pose_to_ned(c["px"], c["py"], c["qx"], c["qy"], c["qz"], c["qw"], ned)
        sign = 1.0 if ned else -1.0  # FLU -> FRD: v and r change sign
        u, v, r = c["vx"].copy(), sign * c["vy"], sign * c["wz"]
        if "cov_vx" in c:  # a -1 variance marks a twist component that was not measured
            u[c["cov_vx"] == -1] = np.nan
            v[c["cov_vx"] == -1] = np.nan
            r[c["cov_wz"] == -1] = np.nan
        return Stream(topic, self.kind, t_ns, {"x": n, "y": e, "psi": psi, "u": u, "v": v, "r": r})

    def from_messages(self, topic, log_ns, msgs):
        cols = {k: np.array([get(m, p, np.nan) for m in msgs], dtype=float) for k, p in (
            ("px", "pose.pose.position.x"), ("py", "pose.pose.position.y"),
            ("qx", "pose.pose.orientation.x"), ("qy", "pose.pose.orientation.y"),
            ("qz", "pose.pose.orientation.z"), ("qw", "pose.pose.orientation.w"),
            ("vx", "twist.twist.linear.x"), ("vy", "twist.twist.linear.y"), ("wz", "twist.twist.angular.z"))}
        covs = [list(get(m, "twist.covariance", [])) for m in msgs]
        cols["cov_vx"] = np.array([cv[0] if len(cv) == 36 else 0.0 for cv in covs], dtype=float)
        cols["cov_wz"] = np.array([cv[35] if len(cv) == 36 else 0.0 for cv in covs], dtype=float)
        t, _ = pick_times([stamp_ns(m) for m in msgs], log_ns)
        ned = bool(msgs) and is_ned_frame(get(msgs[0], "header.frame_id", ""))
        return self.from_columns(topic, t, cols, ned)


class PoseStampedAdapter(Adapter):
    schema_names = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/PoseStamped", "foxglove.PoseInFrame")
    kind = "pose"
    provides = ("x", "y", "psi")

    def from_messages(self, topic, log_ns, msgs):
        g = lambda p: np.array([get(m, p, np.nan) for m in msgs], dtype=float)  # noqa: E731
        frame = get(msgs[0], "header.frame_id", None) if msgs else None
        if frame is None and msgs:
            frame = get(msgs[0], "frame_id", "")
        n, e, psi = pose_to_ned(g("pose.position.x"), g("pose.position.y"), g("pose.orientation.x"),
                                g("pose.orientation.y"), g("pose.orientation.z"), g("pose.orientation.w"),
                                is_ned_frame(frame))
        t, _ = pick_times([stamp_ns(m) for m in msgs], log_ns)
        return Stream(topic, self.kind, t, {"x": n, "y": e, "psi": psi})


class NavSatFixAdapter(Adapter):
    schema_names = ("sensor_msgs/msg/NavSatFix", "sensor_msgs/NavSatFix", "foxglove.LocationFix")
    kind = "gps"
    provides = ("lat", "lon")

    def from_columns(self, topic: str, t_ns: np.ndarray, c: dict[str, np.ndarray]) -> Stream:
        bad = c["status"] < 0  # STATUS_NO_FIX
        lat, lon = c["lat"].copy(), c["lon"].copy()
        lat[bad] = np.nan
        lon[bad] = np.nan
        return Stream(topic, self.kind, t_ns, {"lat": lat, "lon": lon})

    def from_messages(self, topic, log_ns, msgs):
        c = {"lat": np.array([get(m, "latitude", np.nan) for m in msgs], dtype=float),
             "lon": np.array([get(m, "longitude", np.nan) for m in msgs], dtype=float),
             "status": np.array([get(m, "status.status", 0) for m in msgs], dtype=float)}
        t, _ = pick_times([stamp_ns(m) for m in msgs], log_ns)
        return self.from_columns(topic, t, c)


class ImuAdapter(Adapter):
    schema_names = ("sensor_msgs/msg/Imu", "sensor_msgs/Imu")
    kind = "imu"
    provides = ("psi", "r")

    def from_messages(self, topic, log_ns, msgs):
        g = lambda p: np.array([get(m, p, np.nan) for m in msgs], dtype=float)  # noqa: E731
        yaw = yaw_enu_from_quaternion(g("orientation.x"), g("orientation.y"), g("orientation.z"), g("orientation.w"))
        cov0 = np.array([(list(get(m, "orientation_covariance", [0.0])) or [0.0])[0] for m in msgs], dtype=float)
        ned = bool(msgs) and is_ned_frame(get(msgs[0], "header.frame_id", ""))
        psi = yaw if ned else math.pi / 2 - yaw
        psi[cov0 == -1] = np.nan  # REP-145: -1 means no orientation estimate
        r = g("angular_velocity.z") * (1.0 if ned else -1.0)
        t, _ = pick_times([stamp_ns(m) for m in msgs], log_ns)
        return Stream(topic, self.kind, t, {"psi": psi, "r": r})


PORT_RE = re.compile(r"(port|left|_p$|/p$)", re.I)
STARBOARD_RE = re.compile(r"(starboard|stbd|right|_s$|/s$)", re.I)


class Float64Adapter(Adapter):
    """A thruster command on a std_msgs/Float64 topic; port or starboard by the topic name."""

    schema_names = ("std_msgs/msg/Float64", "std_msgs/Float64")
    kind = "command"
    provides = ("a_p", "a_s")

    def from_messages(self, topic, log_ns, msgs, side: str = "a_p"):
        v = np.array([get(m, "data", np.nan) for m in msgs], dtype=float)
        return Stream(topic, self.kind, log_ns, {side: v})


class ThrusterArrayAdapter(Adapter):
    """dsor_msgs/Thruster: value[] in % as [port, starboard]; the header is never stamped."""

    schema_names = ("dsor_msgs/msg/Thruster", "dsor_msgs/Thruster")
    kind = "command"
    provides = ("a_p", "a_s")

    def from_messages(self, topic, log_ns, msgs):
        vals = [list(get(m, "value", [])) for m in msgs]
        a_p = np.array([v[0] if len(v) > 0 else np.nan for v in vals], dtype=float)
        a_s = np.array([v[1] if len(v) > 1 else np.nan for v in vals], dtype=float)
        return Stream(topic, self.kind, log_ns, {"a_p": a_p, "a_s": a_s})


class MedusaNavigationStatusAdapter(Adapter):
    """auv_msgs/NavigationStatus as the MEDUSA stack writes it: yaw in degrees [0, 360),
    rates in deg/s, position.north/east in absolute UTM metres (zone not stored)."""

    schema_names = ("auv_msgs/msg/NavigationStatus", "auv_msgs/NavigationStatus")
    kind = "nav"
    provides = ("utm_n", "utm_e", "psi", "u", "v", "r", "lat", "lon")
    heading_units = "deg"

    def from_messages(self, topic, log_ns, msgs):
        g = lambda p: np.array([get(m, p, np.nan) for m in msgs], dtype=float)  # noqa: E731
        u, v = g("body_velocity.x"), g("body_velocity.y")
        missing = (u == 0) & (v == 0)  # zero when the stack lacked a transform
        u[missing] = np.nan
        v[missing] = np.nan
        data = {"utm_n": g("position.north"), "utm_e": g("position.east"), "psi": g("orientation.z"),
                "u": u, "v": v, "r": g("orientation_rate.z")}
        lat, lon = g("global_position.latitude"), g("global_position.longitude")
        if np.any(np.isfinite(lat) & (lat != 0)):
            data["lat"], data["lon"] = lat, lon
        t, _ = pick_times([stamp_ns(m) for m in msgs], log_ns)
        return Stream(topic, self.kind, t, data)


class FarolNavigationStateAdapter(Adapter):
    """farol_msgs/NavigationState (FAROL2, ROS 2): lat/lon in degrees, UTM with its zone,
    orientation in radians (NED)."""

    schema_names = ("farol_msgs/msg/NavigationState", "farol_msgs/NavigationState")
    kind = "nav"
    provides = ("lat", "lon", "utm_n", "utm_e", "psi", "r")
    heading_units = "rad"

    def from_messages(self, topic, log_ns, msgs):
        g = lambda *p: np.array([first_of(m, *p, default=np.nan) for m in msgs], dtype=float)  # noqa: E731
        data = {
            "lat": g("global_position.latitude", "global_position.lat"),
            "lon": g("global_position.longitude", "global_position.lon"),
            "utm_n": g("utm_position.northing", "utm_position.north"),
            "utm_e": g("utm_position.easting", "utm_position.east"),
            "psi": g("orientation.z", "orientation.yaw"),
            "r": g("orientation_rate.z", "orientation_rate.yaw"),
        }
        zone = first_of(msgs[0], "utm_position.utm_zone", "utm_position.zone", default=None) if msgs else None
        t, _ = pick_times([stamp_ns(m) for m in msgs], log_ns)
        st = Stream(topic, self.kind, t, data)
        st.utm_zone = str(zone) if zone not in (None, "") else None  # type: ignore[attr-defined]
        return st


ADAPTERS: dict[str, Adapter] = {}
for _cls in (OdometryAdapter, PoseStampedAdapter, NavSatFixAdapter, ImuAdapter, Float64Adapter,
             ThrusterArrayAdapter, MedusaNavigationStatusAdapter, FarolNavigationStateAdapter):
    _a = _cls()
    for _name in _cls.schema_names:
        ADAPTERS[_name] = _a
