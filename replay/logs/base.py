"""What every reader shares: topic listing, choosing which topic feeds each role, and turning
the decoded streams into the canonical table (geodesy, units, cleaning, merge, attrs)."""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import BadInputError
from . import geo
from .adapters import ADAPTERS, PORT_RE, STARBOARD_RE, Float64Adapter
from .table import (BOUNDS, DEFAULT_MAX_GAP_S, Recovery, Stream, clean_times, detect_heading_units, drop_nonphysical,
                    find_time_reset, merge, source_digest)

UTC_EPOCH_FLOOR_NS = 946_684_800 * 10**9  # 2000-01-01: earlier "UTC" starts are relative clocks
UNITS = {"x": "m", "y": "m", "psi": "rad", "u": "m/s", "v": "m/s", "r": "rad/s", "a_p": "%", "a_s": "%",
         "lat": "deg", "lon": "deg"}

log = logging.getLogger("auv_replay")

ROLES = ("position", "heading", "velocity", "yaw_rate", "gps", "port", "starboard", "thrusters")
ROLE_QUANTITIES = {
    "position": ("x", "y"), "heading": ("psi",), "velocity": ("u", "v"), "yaw_rate": ("r",),
    "gps": ("lat", "lon"), "port": ("a_p",), "starboard": ("a_s",), "thrusters": ("a_p", "a_s"),
}
_KIND_PRIORITY = {
    "position": ("nav", "pose", "gps"), "heading": ("nav", "pose", "compass", "imu"), "velocity": ("nav", "dvl"),
    "yaw_rate": ("nav", "imu", "compass"), "gps": ("gps", "nav"), "port": ("command",), "starboard": ("command",),
    "thrusters": ("command",),
}


@dataclass
class Overrides:
    """User overrides from the CLI; roles map to topics (logs) or columns (CSV)."""

    topics: dict[str, str] = field(default_factory=dict)
    columns: dict[str, str] = field(default_factory=dict)
    heading_units: str = "auto"
    time_units: str = "auto"
    origin: tuple[float, float] | None = None
    utm_zone: str | None = None
    max_gap_s: float = DEFAULT_MAX_GAP_S
    pwm: tuple[float, float, float] | None = None  # µs of full reverse, stop, full ahead (CSV PWM columns)


@dataclass
class TopicInfo:
    name: str
    type: str
    count: int
    first_ns: int | None = None
    last_ns: int | None = None
    roles: list[str] = field(default_factory=list)
    read: int | None = None  # messages actually read (count is what the index or header says)
    decoded: str | None = None  # how: "fixed layout (numpy)", "generic (rosbags)", ...

    @property
    def rate_hz(self) -> float | None:
        if self.count < 2 or self.first_ns is None or self.last_ns is None or self.last_ns <= self.first_ns:
            return None
        return (self.count - 1) / ((self.last_ns - self.first_ns) / 1e9)


def number_pair(v) -> bool:
    """Two finite numbers (booleans are no numbers), as a log's metadata gives a position."""
    return isinstance(v, (list, tuple)) and len(v) == 2 and all(
        isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)


def parse_role_map(items: tuple[str, ...] | list[str], option: str, allowed=ROLES) -> dict[str, str]:
    out = {}
    for item in items or ():
        role, sep, target = str(item).partition("=")
        role = role.strip().lower()
        if not sep or not target.strip():
            raise BadInputError(f"{option}: expected ROLE=NAME, got {item!r}")
        if role not in allowed:
            raise BadInputError(f"{option}: unknown role {role!r}; roles are {', '.join(allowed)}")
        out[role] = target.strip()
    return out


def adapter_provides(type_name: str, topic: str, role: str) -> bool:
    ad = ADAPTERS.get(type_name)
    if ad is None:
        return False
    if role == "position":
        p = set(ad.provides)
        return {"x", "y"} <= p or {"lat", "lon"} <= p or {"utm_n", "utm_e"} <= p
    if isinstance(ad, Float64Adapter):
        if role == "port":
            return bool(PORT_RE.search(topic))
        if role == "starboard":
            return bool(STARBOARD_RE.search(topic)) and not PORT_RE.search(topic)
        return False
    if role == "thrusters":
        return ad.provides == ("a_p", "a_s")
    if role in ("port", "starboard"):
        return False
    return set(ROLE_QUANTITIES[role]) <= set(ad.provides)


SEEN_TOPICS = 12  # topics an error names; a log of thousands gets their count


def topics_seen(topics, label=lambda t: f"{t.name} [{t.type}]") -> str:
    """The topics a log holds, for an error that found none of use: the first few and a count
    (a bag of 40,000 topics made a one-line error of 1.2 MB)."""
    if not topics:
        return "no topics"
    names = [label(t) for t in topics[:SEEN_TOPICS]]
    more = f", and {len(topics) - SEEN_TOPICS:,} more" if len(topics) > SEEN_TOPICS else ""
    return "topics: " + ", ".join(names) + more


def plan_roles(topics: list[TopicInfo], overrides: Overrides, path_label: str) -> tuple[dict[str, str], list[str]]:
    """Choose the topic for each role; returns (role -> topic, warnings)."""
    by_name = {t.name: t for t in topics}
    plan: dict[str, str] = {}
    warnings: list[str] = []
    for role, topic in overrides.topics.items():
        if topic not in by_name:
            raise BadInputError(f"{path_label}: --topic {role}={topic}: no such topic; topics are "
                                f"{', '.join(sorted(by_name)) or '(none)'}")
        if not adapter_provides(by_name[topic].type, topic, role) and not (
                role in ("port", "starboard") and isinstance(ADAPTERS.get(by_name[topic].type), Float64Adapter)):
            raise BadInputError(f"{path_label}: --topic {role}={topic}: a {by_name[topic].type} cannot give the "
                                f"{role}; readable types are {', '.join(sorted({n for n in ADAPTERS if '/msg/' in n or '.' in n}))}")
        plan[role] = topic
    for role in ROLES:
        if role in plan:
            continue
        cands = [t for t in topics if t.count > 0 and adapter_provides(t.type, t.name, role)]
        if not cands:
            continue
        prio = _KIND_PRIORITY[role]
        rank = lambda t: (prio.index(ADAPTERS[t.type].kind) if ADAPTERS[t.type].kind in prio else len(prio), -t.count)  # noqa: E731
        cands.sort(key=rank)
        best = cands[0]
        same = [t.name for t in cands[1:] if rank(t)[0] == rank(best)[0]]
        if same:
            warnings.append(f"several topics can give the {role}: using {best.name} ({best.count} messages), not "
                            f"{', '.join(same)}; choose with --topic {role}=TOPIC")
        plan[role] = best.name
    if "thrusters" in plan and ("port" in overrides.topics or "starboard" in overrides.topics):
        del plan["thrusters"]
    elif "thrusters" in plan:
        plan.pop("port", None)
        plan.pop("starboard", None)
    for t in topics:
        t.roles = [r for r, name in plan.items() if name == t.name]
    return plan, warnings


def _pick(streams_by_topic: dict[str, Stream], plan: dict[str, str], role: str) -> Stream | None:
    topic = plan.get(role)
    return streams_by_topic.get(topic) if topic else None


class _Assembly:
    """The stages of `assemble`, sharing what they find: the columns fed so far and their
    sources, the origin, the local frame's fit, the heading's units, the warnings."""

    def __init__(self, label: str, overrides: Overrides, warnings: list[str]):
        self.label, self.ov, self.warnings = label, overrides, warnings
        self.feeds: dict[str, Stream] = {}
        self.sources: dict[str, str] = {}
        self.origin = overrides.origin
        self.frame_fit = None
        self.rotated_source = None
        self.units_used = None

    def feed(self, col: str, st: Stream, values: np.ndarray, role: str) -> None:
        reset = find_time_reset(st.t_ns)
        if reset is not None:
            raise BadInputError(f"{self.label}: {st.source}: time jumps back by {reset[1]:,.1f} s at sample {reset[0]} "
                                "(a clock reset: two runs on overlapping clocks), so the log is refused rather "
                                f"than merged; split it at that sample and read each part")
        values, n_bad = drop_nonphysical(col, st.t_ns, values)
        if n_bad:
            self.warnings.append(f"{st.source}: {n_bad} non-physical {col} sample(s) dropped (infinite, beyond "
                                 f"{BOUNDS[col]:g} {UNITS[col]}, or a position spike)")
        if not np.any(np.isfinite(values)):
            return  # the message carries the field but the vehicle did not measure it
        self.feeds[col] = Stream(st.source, st.kind, st.t_ns, {col: values})
        self.sources[col] = st.source
        self.sources.setdefault(f"role:{role}", st.source)

    # --- position ---------------------------------------------------------------------

    def positions(self, pos, latlon_st, metadata, frame_origin) -> None:
        if latlon_st is not None and self.origin is None:
            self.origin = geo.first_fix(latlon_st.data["lat"], latlon_st.data["lon"])
        if pos is not None:
            d = pos.data
            if "x" in d:
                px, py = self.local_frame(pos, latlon_st, metadata, frame_origin)
                self.feed("x", pos, px, "position")
                self.feed("y", pos, py, "position")
            elif "lat" in d and np.any(np.isfinite(d["lat"]) & (d["lat"] != 0)) and self.origin is not None:
                n, e = geo.ned_from_geodetic(d["lat"], d["lon"], self.origin)
                self.feed("x", pos, n, "position")
                self.feed("y", pos, e, "position")
            elif "utm_n" in d:
                n, e = self.utm(pos, latlon_st)
                self.feed("x", pos, n, "position")
                self.feed("y", pos, e, "position")
        if latlon_st is not None and "lat" not in self.feeds:
            self.feed("lat", latlon_st, latlon_st.data["lat"], "gps")
            self.feed("lon", latlon_st, latlon_st.data["lon"], "gps")

    def local_frame(self, pos, latlon_st, metadata, frame_origin):
        """A local navigation frame: its geodetic origin is what the log says, or --origin;
        failing both, where the GPS fixes logged at the same time place it."""
        md_origin = (metadata or {}).get("origin")
        md_ok = number_pair(md_origin) and abs(md_origin[0]) <= 90 and abs(md_origin[1]) <= 180
        if md_origin is not None and not md_ok and self.ov.origin is None:
            raise BadInputError(f"{self.label}: the log's auv_replay metadata field 'origin' is {md_origin!r}, not "
                                "[latitude, longitude] in degrees; give it with --origin LAT,LON")
        origin = tuple(float(v) for v in md_origin) if md_ok else self.ov.origin
        self.origin = origin or frame_origin  # the log's own statement of its frame (PX4's ref_lat/ref_lon)
        px, py = pos.data["x"], pos.data["y"]
        if self.origin is None and latlon_st is not None and latlon_st is not pos:
            px, py = self.place_frame(pos, latlon_st, px, py)
        return px, py

    def place_frame(self, pos, latlon_st, px, py):
        fit = geo.fit_local_frame(pos.t_ns, px, py, latlon_st.t_ns, latlon_st.data["lat"], latlon_st.data["lon"],
                                  self.ov.max_gap_s * 1e9)
        if fit is None:
            return px, py
        self.frame_fit, self.origin, th = fit, fit["origin"], fit["rotation"]
        # turned only when the fit is trustworthy: a frame that drifts against the GPS (or a
        # GPS that is not this vehicle's) gets its origin, not a rotation
        rotate = abs(th) > max(math.radians(geo.ROTATION_MIN_DEG), 3 * fit["rotation_se"]) and not fit["drift"]
        fit["rotated"] = rotate
        fit["source"] = f"{pos.source} placed by {latlon_st.source}"
        if rotate:
            c, s_ = math.cos(th), math.sin(th)
            px, py = c * px - s_ * py, s_ * px + c * py
            self.rotated_source = pos.source
        self.warnings.append(
            f"{pos.source}: a local frame without a geodetic origin, placed by {fit['fixes']} GPS fixes of "
            f"{latlon_st.source}: origin {self.origin[0]:.7f}, {self.origin[1]:.7f}, rotation "
            f"{math.degrees(th):+.2f}° ± {math.degrees(fit['rotation_se']):.2f}°"
            f"{' (applied)' if rotate else ' (not significant, not applied)'}, residual RMS "
            f"{fit['rms_m']:.2f} m, {fit['outliers']} outlier fix(es)")
        if fit["drift"]:
            self.warnings.append(f"{pos.source}: drifts against the GPS (residual RMS {fit['rms_m']:.1f} m, "
                                 f"{fit['outliers']} of {fit['fixes']} fixes beyond 3 m): dead reckoning? positions "
                                 "far from the start may be off by that much")
        return px, py

    def utm(self, pos, latlon_st):
        d = pos.data
        zone = self.ov.utm_zone or getattr(pos, "utm_zone", None) or \
            (geo.utm_zone_of(*self.origin) if self.origin else None)
        if not zone:
            ok = np.isfinite(d["utm_n"]) & np.isfinite(d["utm_e"])
            i0 = int(np.argmax(ok))
            self.warnings.append(f"{pos.source}: absolute UTM positions without a zone; used them relative to the "
                                 "first fix, so grid convergence (up to a few degrees of heading) is uncorrected; "
                                 "pass --utm-zone ZONE or --origin LAT,LON")
            return d["utm_n"] - d["utm_n"][i0], d["utm_e"] - d["utm_e"][i0]
        try:
            lat, lon = geo.geodetic_from_utm(d["utm_n"], d["utm_e"], zone)
        except ValueError as exc:
            raise BadInputError(f"{self.label}: {exc}; pass --utm-zone like 29N") from None
        if self.origin is None:
            self.origin = geo.first_fix(lat, lon)
        if latlon_st is None:
            self.feeds["lat"] = Stream(pos.source, pos.kind, pos.t_ns, {"lat": lat})
            self.feeds["lon"] = Stream(pos.source, pos.kind, pos.t_ns, {"lon": lon})
        return geo.ned_from_geodetic(lat, lon, self.origin)

    # --- heading, velocity, yaw rate, thrusters --------------------------------------

    def heading(self, head, heading_units_default) -> None:
        """Scalar headings (MEDUSA, FAROL, CSV) may be degrees or radians whatever the message
        comment says: detected from the values unless forced. Quaternions are radians."""
        if head.zero_quaternions:
            self.warnings.append(f"{head.source}: {head.zero_quaternions} zero quaternion(s) taken as no orientation "
                                 "(no heading there)")
        documented = (heading_units_default or {}).get(head.source)
        psi, n_absurd = drop_nonphysical("psi", head.t_ns, head.data["psi"])
        if n_absurd:  # before the unit detection, which one absurd value would sway
            self.warnings.append(f"{head.source}: {n_absurd} non-physical heading sample(s) dropped (infinite or "
                                 f"beyond {BOUNDS['psi']:g})")
        self.units_used = "rad"
        if documented is not None:
            try:
                self.units_used = detect_heading_units(psi, self.ov.heading_units, head.source,
                                                       hint=documented if documented in ("deg", "rad") else None)
            except ValueError as exc:
                raise BadInputError(f"{self.label}: {exc}") from None
            if self.ov.heading_units == "auto" and documented in ("deg", "rad") and self.units_used != documented:
                self.warnings.append(f"{head.source}: heading read as {self.units_used} from its values, although "
                                     f"this message type is documented in {documented}; force with --heading-units")
            if self.units_used == "deg":
                psi = np.radians(psi)
        if self.rotated_source is not None and head.source == self.rotated_source:
            psi = psi + self.frame_fit["rotation"]  # the heading of the rotated local frame, now from true North
        self.feed("psi", head, psi, "heading")

    def motion(self, streams_by_topic, plan, head) -> None:
        vel = _pick(streams_by_topic, plan, "velocity")
        if vel is not None and "u" in vel.data:
            self.feed("u", vel, vel.data["u"], "velocity")
            self.feed("v", vel, vel.data["v"], "velocity")
        yr = _pick(streams_by_topic, plan, "yaw_rate")
        if yr is not None and "r" in yr.data:
            r = yr.data["r"]
            if yr is head and self.units_used == "deg":
                r = np.radians(r)
            self.feed("r", yr, r, "yaw_rate")
        thr = _pick(streams_by_topic, plan, "thrusters")
        if thr is not None:
            self.feed("a_p", thr, thr.data["a_p"], "thrusters")
            self.feed("a_s", thr, thr.data["a_s"], "thrusters")
        for role, col in (("port", "a_p"), ("starboard", "a_s")):
            st = _pick(streams_by_topic, plan, role)
            if st is not None:
                self.feed(col, st, st.data.get(col, next(iter(st.data.values()))), role)
        for col in ("a_p", "a_s"):
            if col in self.feeds:
                v = self.feeds[col].data[col]
                peak = float(np.nanmax(np.abs(v))) if np.any(np.isfinite(v)) else 0.0
                if peak > 100.5:
                    raise BadInputError(f"{self.label}: {self.feeds[col].source}: thruster commands reach {peak:g}, "
                                        "outside the ±100 % a command takes (PWM in µs, or RPM?); log them in percent "
                                        "of full thrust, or convert them before reading")

    def require_navigation(self, fmt, recovery, seen) -> None:
        if "x" in self.feeds or "psi" in self.feeds:
            return
        damage = ""
        if recovery is not None and recovery.damaged:  # say where and why reading stopped
            damage = f"; the log is damaged: {recovery.summary(None)}"
            if recovery.details:
                damage += f" ({recovery.details[0]})"
        how = "--column x=COLUMN --column y=COLUMN" if fmt == "csv" else "--topic position=TOPIC"
        raise BadInputError(f"{self.label}: no navigation data (position or heading) found; "
                            f"{seen or 'nothing readable'}{damage}; map one with {how}")

    # --- cleaning and the table ------------------------------------------------------

    def cleaned(self, warn_empty: bool) -> dict[str, Stream]:
        """Each column's samples sorted, deduplicated and without empty values; the fed
        streams are let go (a long log's streams are most of the ingest's memory)."""
        cleaned: dict[str, Stream] = {}
        said: dict[tuple, dict[str, list[str]]] = {}  # one warning per finding and count, naming every source
        for col, st in self.feeds.items():
            t, data, reordered, empty = clean_times(st.t_ns, st.data)
            if reordered:
                said.setdefault(("reordered", reordered), {}).setdefault(st.source, []).append(col)
            if empty and warn_empty and col not in ("a_p", "a_s"):
                said.setdefault(("empty", empty), {}).setdefault(st.source, []).append(col)
            if t.size:
                cleaned[col] = Stream(st.source, st.kind, t, data)
        for (what, n), by_source in said.items():
            names = ", ".join(by_source)
            if what == "reordered":
                self.warnings.append(f"{names}: {n} out-of-order or duplicate timestamps sorted and dropped")
            else:
                cols = ", ".join(c for cs in by_source.values() for c in cs)
                self.warnings.append(f"{names}: {n} sample(s) without a value dropped ({cols})")
        position_source = {k: self.feeds[k].source for k in ("x", "y") if k in self.feeds}
        self.feeds.clear()
        for k in ("x", "y"):
            if k in position_source and k not in cleaned:
                raise BadInputError(f"{self.label}: the position stream {position_source[k]} holds no valid sample")
        for a, b in (("x", "y"), ("lat", "lon"), ("u", "v")):
            if (a in cleaned) != (b in cleaned):
                cleaned.pop(a, None)
                cleaned.pop(b, None)
        return cleaned

    def attrs(self, df, paths, fmt, plan, vehicle, metadata, recovery, utc_ns) -> dict:
        return {
            "format": fmt,
            "sources": [{"path": str(p), "sha256": source_digest(p)} for p in paths],
            "start_utc_ns": utc_ns,
            "origin": {"lat": self.origin[0], "lon": self.origin[1]} if self.origin else None,
            "roles": {col: src for col, src in self.sources.items() if not col.startswith("role:")},
            "topics": {r: t for r, t in plan.items()},
            "vehicle": vehicle,
            "metadata": metadata or {},
            "recovery": recovery.summary(float(df.t.iloc[-1]) if len(df) else None)
            if recovery and recovery.damaged else None,
            "warnings": self.warnings,
            "heading_units": self.units_used,
            "frame_fit": None if self.frame_fit is None else {k: (list(v) if isinstance(v, tuple) else v)
                                                              for k, v in self.frame_fit.items()},
        }


def assemble(
    paths: list[Path],
    fmt: str,
    streams_by_topic: dict[str, Stream],
    plan: dict[str, str],
    overrides: Overrides,
    *,
    metadata: dict | None = None,
    vehicle: str | None = None,
    recovery: Recovery | None = None,
    warnings: list[str] | None = None,
    heading_units_default: dict[str, str] | None = None,
    label: str = "",
    seen: str = "",
    warn_empty: bool = True,
    clock_utc: bool = True,
    frame_origin: tuple[float, float] | None = None,
) -> pd.DataFrame:
    """Canonical table from decoded streams; `plan` says which stream feeds which role.
    Stages: positions (local frame, geodetic or UTM), heading, velocity, yaw rate and
    thrusters, the navigation check, cleaning, the merge onto one time base, the attrs."""
    job = _Assembly(label or str(paths[0]), overrides, list(warnings or []))
    pos = _pick(streams_by_topic, plan, "position")
    gps = _pick(streams_by_topic, plan, "gps")
    latlon_st = gps if gps is not None and "lat" in gps.data else (pos if pos is not None and "lat" in pos.data else None)
    job.positions(pos, latlon_st, metadata, frame_origin)
    head = _pick(streams_by_topic, plan, "heading")
    if head is not None and "psi" in head.data:  # a type that may carry a heading (LocationFix) may not
        job.heading(head, heading_units_default)
    job.motion(streams_by_topic, plan, head)
    job.require_navigation(fmt, recovery, seen)
    pos = gps = latlon_st = head = None  # noqa: F841 (their samples, let go)
    cleaned = job.cleaned(warn_empty)
    streams_by_topic.clear()
    df, start_ns = merge(cleaned, overrides.max_gap_s)
    utc_ns: int | None = int(start_ns) if clock_utc else None  # a CSV of relative times knows it
    if utc_ns is not None and utc_ns < UTC_EPOCH_FLOOR_NS:  # record times near 0: a clock since boot, not UTC
        job.warnings.append(f"{job.label}: its clock starts at {start_ns / 1e9:.1f} s, not a UTC time (a clock since "
                            "boot or since the start); times are relative")
        utc_ns = None
    for w in job.warnings:
        log.warning("%s", w)
    df.attrs.update(job.attrs(df, paths, fmt, plan, vehicle, metadata, recovery, utc_ns))
    return df
