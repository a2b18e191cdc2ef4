"""Mission logs we write: ROS 2 MCAP with nav_msgs/Odometry (REP-103 ENU/FLU), NavSatFix,
std_msgs/Float64 thruster commands and an `auv_replay` metadata record.

`MissionLogWriter` streams: onboard code can call it message by message. It closes a chunk at
least every `chunk_seconds` (of wall clock or of log time), so a crash loses at most that much.
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from . import cdr, geo
from .msgdefs import definition

ODOM_TYPE = "nav_msgs/msg/Odometry"
FIX_TYPE = "sensor_msgs/msg/NavSatFix"
F64_TYPE = "std_msgs/msg/Float64"


def enu_quaternion_from_ned_yaw(psi: float) -> tuple[float, float, float, float]:
    yaw_enu = math.pi / 2 - psi
    return 0.0, 0.0, math.sin(yaw_enu / 2), math.cos(yaw_enu / 2)


class MissionLogWriter:
    """Stream a mission to MCAP. Times are UTC ns; positions NED metres about `origin` (lat, lon)."""

    def __init__(self, path: str | Path, vehicle: str = "medusa", origin: tuple[float, float] = (38.70, -9.20),
                 chunk_seconds: float = 1.0, compression: str = "zstd"):
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.vehicle = vehicle
        self.origin = origin
        self.chunk_seconds = float(chunk_seconds)
        self._file = open(self.path, "wb")
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
        self._w = Writer(self._file, chunk_size=4 << 20, compression=comp)
        self._w.start(profile="ros2", library="auv-replay")
        # the frame's origin, so that a reader places the NED positions exactly (not by
        # fitting them to the GPS fixes); repeated in every later auv_replay record
        self._auv_replay = {"origin": json.dumps([float(origin[0]), float(origin[1])])}
        self._w.add_metadata("auv_replay", self._auv_replay)
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._last_flush_wall = time.monotonic()
        self._last_flush_log: int | None = None
        self._closed = False

    def _channel(self, topic: str, type_name: str) -> int:
        if topic not in self._channels:
            if type_name not in self._schemas:
                self._schemas[type_name] = self._w.register_schema(type_name, "ros2msg", definition(type_name).encode())
            self._channels[topic] = self._w.register_channel(topic, "cdr", self._schemas[type_name])
        return self._channels[topic]

    def _write(self, topic: str, type_name: str, t_ns: int, data: bytes) -> None:
        ch = self._channel(topic, type_name)
        self._w.add_message(ch, log_time=int(t_ns), data=data, publish_time=int(t_ns))
        if self._last_flush_log is None:
            self._last_flush_log = int(t_ns)
        now = time.monotonic()
        if now - self._last_flush_wall >= self.chunk_seconds or t_ns - self._last_flush_log >= self.chunk_seconds * 1e9:
            self._w.flush()
            self._last_flush_wall = now
            self._last_flush_log = int(t_ns)

    def odometry(self, t_ns: int, x: float, y: float, psi: float, u: float = math.nan, v: float = math.nan,
                 r: float = math.nan) -> None:
        """Navigation state in NED/FRD, written as REP-103 ENU/FLU. A NaN u/v or r is written
        with twist covariance -1 on its diagonal (vx at [0], wz at [35]): not measured."""
        q = enu_quaternion_from_ned_yaw(psi)
        has_vel = math.isfinite(u) and math.isfinite(v)
        linear = (u, -v, 0.0) if has_vel else (0.0, 0.0, 0.0)
        angular = (0.0, 0.0, -r if math.isfinite(r) else 0.0)
        cov = np.zeros(36)
        cov[0] = cov[7] = 0.0 if has_vel else -1.0  # -1: not measured (as REP-145 marks an absent estimate)
        cov[35] = 0.0 if math.isfinite(r) else -1.0
        data = cdr.encode_odometry(int(t_ns), "odom", "base_link", (y, x, 0.0), q, linear, angular, twist_cov=cov)
        self._write(f"/{self.vehicle}/odom", ODOM_TYPE, t_ns, data)

    def gps(self, t_ns: int, lat: float, lon: float, sigma_m: float = 0.5) -> None:
        self._write(f"/{self.vehicle}/gps", FIX_TYPE, t_ns,
                    cdr.encode_navsatfix(int(t_ns), "gps", lat, lon, 0.0, sigma_m * sigma_m))

    def gps_ned(self, t_ns: int, x: float, y: float, sigma_m: float = 0.5) -> None:
        import pymap3d

        lat, lon, _ = pymap3d.ned2geodetic(x, y, 0.0, self.origin[0], self.origin[1], 0.0)
        self.gps(t_ns, float(lat), float(lon), sigma_m)

    def thrusters(self, t_ns: int, port: float, starboard: float) -> None:
        self._write(f"/{self.vehicle}/thrusters/port", F64_TYPE, t_ns, cdr.encode_float64(port))
        self._write(f"/{self.vehicle}/thrusters/starboard", F64_TYPE, t_ns, cdr.encode_float64(starboard))

    def metadata(self, name: str, data: dict) -> None:
        """A metadata record; values that are not text are written as JSON. An `auv_replay`
        record keeps the origin (and what earlier ones said) unless it gives its own."""
        values = {k: v if isinstance(v, str) else json.dumps(v) for k, v in data.items()}
        if name == "auv_replay":
            self._auv_replay = values = {**self._auv_replay, **values}
        self._w.add_metadata(name, values)

    def close(self) -> None:
        if not self._closed:
            self._w.finish()
            self._file.close()
            self._closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def write_mission_mcap(path: Path, sensed: dict, start_utc_ns: int, vehicle: str, origin: tuple[float, float],
                       scenario: dict, gps_sigma_m: float) -> None:
    """Write sensor tables from `sim.sensors.sense` as a mission MCAP, in time order."""
    gps_t = sensed["gps"].t.to_numpy()
    gps_x = sensed["gps"].x.to_numpy()
    gps_y = sensed["gps"].y.to_numpy()
    comp = sensed["compass"]
    dvl = sensed.get("dvl")
    events: list[tuple[float, int, tuple]] = []
    lat, lon = _latlon(gps_x, gps_y, origin)
    for i, t in enumerate(gps_t):
        events.append((t, 1, ("gps", lat[i], lon[i])))
    # The navigation filter publishes at the compass rate, with the latest GPS positions
    # interpolated, while a fix is at most one second old.
    ct = comp.t.to_numpy()
    if gps_t.size:
        xi = np.interp(ct, gps_t, gps_x)
        yi = np.interp(ct, gps_t, gps_y)
        j = np.clip(np.searchsorted(gps_t, ct), 1, max(gps_t.size - 1, 1))
        near = np.minimum(np.abs(ct - gps_t[j - 1]), np.abs(ct - gps_t[np.minimum(j, gps_t.size - 1)]))
        ok = (near <= 1.0) & (ct >= gps_t[0]) & (ct <= gps_t[-1])
    else:
        xi = yi = np.full(ct.size, np.nan)
        ok = np.zeros(ct.size, bool)
    du = np.interp(ct, dvl.t, dvl.u) if dvl is not None else np.full(ct.size, np.nan)
    dv = np.interp(ct, dvl.t, dvl.v) if dvl is not None else np.full(ct.size, np.nan)
    # columns taken out once: each read of a DataFrame's column copies its attrs
    cpsi, cr = comp.psi.to_numpy(), comp.r.to_numpy()
    for i in np.nonzero(ok)[0]:
        events.append((ct[i], 0, ("odom", xi[i], yi[i], cpsi[i], du[i], dv[i], cr[i])))
    cmd = sensed["commands"]
    for t, ap, a_s in zip(cmd.t.to_numpy(), cmd.a_p.to_numpy(), cmd.a_s.to_numpy()):
        events.append((t, 2, ("thr", ap, a_s)))
    events.sort(key=lambda e: (e[0], e[1]))
    with MissionLogWriter(path, vehicle=vehicle, origin=origin, chunk_seconds=30.0) as w:
        w.metadata("auv_replay", {"scenario": json.dumps(scenario)})
        for t, _, ev in events:
            t_ns = start_utc_ns + int(round(t * 1e9))
            if ev[0] == "odom":
                w.odometry(t_ns, *ev[1:])
            elif ev[0] == "gps":
                w.gps(t_ns, ev[1], ev[2], gps_sigma_m)
            else:
                w.thrusters(t_ns, ev[1], ev[2])


def _latlon(x: np.ndarray, y: np.ndarray, origin: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    import pymap3d

    lat, lon, _ = pymap3d.ned2geodetic(x, y, np.zeros_like(x), origin[0], origin[1], 0.0)
    return np.asarray(lat), np.asarray(lon)


__all__ = ["MissionLogWriter", "write_mission_mcap", "geo"]
