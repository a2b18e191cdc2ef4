"""Geodesy at ingest: lat/lon to local NED (pymap3d) and UTM to lat/lon (pyproj)."""
from __future__ import annotations

import math
import re

import numpy as np


def ned_from_geodetic(lat: np.ndarray, lon: np.ndarray, origin: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """North and East [m] of lat/lon [deg] about origin (lat0, lon0), on the WGS84 ellipsoid."""
    import pymap3d

    n, e, _ = pymap3d.geodetic2ned(lat, lon, np.zeros_like(lat), origin[0], origin[1], 0.0)
    return np.asarray(n, dtype=float), np.asarray(e, dtype=float)


def first_fix(lat: np.ndarray, lon: np.ndarray) -> tuple[float, float] | None:
    ok = np.isfinite(lat) & np.isfinite(lon) & (np.abs(lat) <= 90) & (np.abs(lon) <= 180) & ~((lat == 0) & (lon == 0))
    if not np.any(ok):
        return None
    i = int(np.argmax(ok))
    return float(lat[i]), float(lon[i])


def utm_zone_of(lat: float, lon: float) -> str:
    zone = int((lon + 180) // 6) + 1
    return f"{zone}{'N' if lat >= 0 else 'S'}"


def parse_zone(zone: str) -> tuple[int, bool]:
    m = re.fullmatch(r"\s*(\d{1,2})\s*([A-Za-z]?)\s*", str(zone))
    if not m or not 1 <= int(m.group(1)) <= 60:
        raise ValueError(f"UTM zone {zone!r} is not like '29N' or '29S'")
    letter = m.group(2).upper()
    # A bare hemisphere letter N/S, or a latitude band C-X (N and beyond are northern).
    north = letter == "" or letter >= "N"
    return int(m.group(1)), north


def geodetic_from_utm(northing: np.ndarray, easting: np.ndarray, zone: str) -> tuple[np.ndarray, np.ndarray]:
    from pyproj import Transformer

    number, north = parse_zone(zone)
    epsg = (32600 if north else 32700) + number
    tr = Transformer.from_crs(f"EPSG:{epsg}", "EPSG:4326", always_xy=True)
    lon, lat = tr.transform(np.asarray(easting, float), np.asarray(northing, float))
    return np.asarray(lat), np.asarray(lon)


def looks_like_utm(north: np.ndarray, east: np.ndarray) -> bool:
    """Absolute UTM: easting within (100 km, 900 km) and northing beyond 100 km."""
    n = north[np.isfinite(north)]
    e = east[np.isfinite(east)]
    return bool(n.size and e.size and np.median(np.abs(n)) > 1e5 and 1e5 < np.median(e) < 9e5)


def parse_latlon(text: str, option: str) -> tuple[float, float]:
    try:
        lat, lon = (float(p) for p in str(text).split(","))
    except ValueError:
        raise ValueError(f"{option}: expected LAT,LON in degrees, got {text!r}") from None
    if not (math.isfinite(lat) and math.isfinite(lon) and abs(lat) <= 90 and abs(lon) <= 180):
        raise ValueError(f"{option}: {text!r} is not a latitude,longitude in degrees")
    return lat, lon


MIN_FIXES = 20
DRIFT_RMS_M = 5.0  # a residual beyond this after the fit: the local frame drifts against GPS
ROTATION_MIN_DEG = 0.5


def fit_local_frame(t_pos: np.ndarray, n: np.ndarray, e: np.ndarray, t_gps: np.ndarray, lat: np.ndarray,
                    lon: np.ndarray, max_gap_ns: float = 2e9) -> dict | None:
    """Where a local navigation frame (an odometry's `odom` or `map`) sits on the Earth, from
    the GPS fixes logged at the same time: the geodetic position of its origin and its yaw
    against true North, by a robust (Huber) least-squares fit of the rigid motion that takes
    the local positions onto the fixes. GPS multipath jumps of 5-30 m are outliers the Huber
    loss (scale 1 m) down-weights. None when fewer than MIN_FIXES fixes overlap.

    Returns origin (lat, lon), rotation [rad] (local axes -> NED: n_true = cos·n - sin·e …),
    rotation_se [rad], rms_m (of the inliers' residuals), fixes used, outliers (residual
    beyond 3 m), and drift (True when the inlier residual says the local frame drifts)."""
    from scipy.optimize import least_squares

    ok_g = np.isfinite(lat) & np.isfinite(lon) & (np.abs(lat) <= 90) & (np.abs(lon) <= 180) & ~((lat == 0) & (lon == 0))
    ok_p = np.isfinite(n) & np.isfinite(e)
    if ok_g.sum() < MIN_FIXES or ok_p.sum() < 2:
        return None
    tg, la, lo = t_gps[ok_g], lat[ok_g], lon[ok_g]
    tp, pn, pe = t_pos[ok_p], n[ok_p], e[ok_p]
    inside = (tg >= tp[0]) & (tg <= tp[-1])
    j = np.clip(np.searchsorted(tp, tg, side="right"), 1, tp.size - 1)
    inside &= (tp[j] - tp[j - 1]) <= max_gap_ns
    if inside.sum() < MIN_FIXES:
        return None
    tg, la, lo = tg[inside], la[inside], lo[inside]
    rel = (tp - tp[0]).astype(np.float64)
    q = (tg - tp[0]).astype(np.float64)
    ln, le = np.interp(q, rel, pn), np.interp(q, rel, pe)
    ref = (float(la[0]), float(lo[0]))
    gn, ge = ned_from_geodetic(la, lo, ref)
    # closed-form start (Procrustes), then the robust fit
    mln, mle, mgn, mge = ln.mean(), le.mean(), gn.mean(), ge.mean()
    a_n, a_e, b_n, b_e = ln - mln, le - mle, gn - mgn, ge - mge
    th0 = math.atan2(float(np.sum(a_n * b_e - a_e * b_n)), float(np.sum(a_n * b_n + a_e * b_e)))

    def resid(x):
        th, cn, ce = x
        c, s = math.cos(th), math.sin(th)
        return np.r_[c * ln - s * le + cn - gn, s * ln + c * le + ce - ge]

    c0, s0 = math.cos(th0), math.sin(th0)
    x0 = [th0, mgn - (c0 * mln - s0 * mle), mge - (s0 * mln + c0 * mle)]
    sol = least_squares(resid, x0, loss="huber", f_scale=1.0)
    th, cn, ce = (float(v) for v in sol.x)
    r = sol.fun.reshape(2, -1)
    dist = np.hypot(r[0], r[1])
    inl = dist <= 3.0
    rms = float(np.sqrt(np.mean(dist[inl] ** 2))) if inl.any() else float("inf")
    # the rotation's standard error from the inliers' spread and the path's extent
    spread = float(np.sqrt(np.mean(a_n[inl] ** 2 + a_e[inl] ** 2))) if inl.any() else 0.0
    th_se = rms / max(spread, 1e-9) / math.sqrt(max(int(inl.sum()), 1))
    import pymap3d

    lat0, lon0, _ = pymap3d.ned2geodetic(cn, ce, 0.0, ref[0], ref[1], 0.0)
    return {"origin": (float(lat0), float(lon0)), "rotation": th, "rotation_se": th_se, "rms_m": rms,
            "fixes": int(dist.size), "outliers": int((~inl).sum()),
            "drift": bool(rms > DRIFT_RMS_M or inl.mean() < 0.8)}
