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
