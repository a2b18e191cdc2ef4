"""Calibration of Δψ and V_f from a recorded spiral (paper Remark 3, Figure 7), with honest
95 % confidence intervals, the transient found by a cycle-to-cycle test, and the current
taken out when a constant-command phase in the log measures it.

Works on the canonical table (t, x, y, psi, a_p[, a_s]); knows no file formats.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from .smoothing import t_quantile

from .current import Current, constant_phases, current_from_circles
from .errors import EstimationError, TooLittleData
from .outliers import fix_interval, reject_multipath
from .regression import fit_drift, segment_centroids, slope_covariance
from .spiral import Switches, controller_tick, find_switches, switching_axis, wrap

MIN_PERIODS = 3
MAX_AXIS_SPREAD_DEG = 20.0  # up-switch headings of a spiral about a fixed axis spread by a few degrees
AXIS_TOLERANCE_DEG = 3.0  # a given axis may differ from the inferred one by 3 se plus this


class NotASpiral(TooLittleData):
    """The switching axis moves (a homing run): there is no fixed-axis spiral to calibrate."""


class NotATrial(TooLittleData):
    """The log is no spiral trial at all (no switching pattern, or a heading that does not
    turn once a period): nothing in it can be loaded onboard."""


TURN_TOLERANCE_DEG = 45.0  # a period of law (11)/(22) is one revolution: 360° give or take this
MIN_TURN_SHARE = 0.8  # of the periods, at least this share must be such revolutions
MAX_DPSI_HALF_WIDTH_DEG = 30.0  # a wider 95 % interval is no value to load
WIDE_DPSI_HALF_WIDTH_DEG = 1.5  # a wider one is said to be wide, with what would narrow it


def check_revolutions(t: np.ndarray, psi_u: np.ndarray, up: np.ndarray, source: str) -> None:
    """Refuse a log whose heading does not turn a whole revolution between consecutive
    up-switches: under law (11) or (22) the command switches once a revolution, as the heading
    crosses the axis. A stationary ROV's yaw-rate noise (which a two-level clustering still
    splits) turns by a few degrees a 'period'; a real spiral by 360° ± 3°."""
    if up.size < 2:
        return
    h = np.interp(up, t, psi_u, left=np.nan, right=np.nan)
    turn = np.abs(np.degrees(np.diff(h)))
    turn = turn[np.isfinite(turn)]
    if turn.size == 0:
        return
    ok = np.abs(turn - 360.0) <= TURN_TOLERANCE_DEG
    if ok.mean() < MIN_TURN_SHARE:
        found = "yaw-rate levels" if source == "heading" else "command switches"
        raise NotATrial(f"not a spiral trial: between its {found} the heading turns by {np.median(turn):.0f}° "
                        f"(median of {turn.size}; {100 * ok.mean():.0f} % near 360°), where a spiral under law (11) "
                        "or (22) turns one revolution a period; nothing to load onboard from this log")


@dataclass(frozen=True)
class Calibration:
    """Angles in radians, speeds in m/s, times in s (from log start)."""

    delta_psi: float
    delta_psi_ci: tuple[float, float]
    v_f: float
    v_f_ci: tuple[float, float]
    v_xf: float
    v_yf: float
    period: float
    cycles: int
    transient_end: float
    a0: float | None
    da: float | None
    axis: float
    axis_se: float
    switch_delay: float
    course: float
    current: Current | None
    switch_source: str
    window: tuple[float, float]
    warnings: list[str] = field(default_factory=list)
    # what a report draws: every up-switch time, the index of the first settled one, the
    # per-period centroids (t, x, y) and the measured drift (before any current is taken out)
    detail: dict = field(default_factory=dict, repr=False, compare=False)

    def to_json(self) -> dict:
        deg = math.degrees
        return {
            "delta_psi_deg": deg(self.delta_psi),
            "delta_psi_ci_deg": [deg(self.delta_psi_ci[0]), deg(self.delta_psi_ci[1])],
            "v_f": self.v_f,
            "v_f_ci": list(self.v_f_ci),
            "v_xf": self.v_xf,
            "v_yf": self.v_yf,
            "period_s": self.period,
            "cycles": self.cycles,
            "transient_end_s": self.transient_end,
            "a0": self.a0,
            "da": self.da,
            "switch_axis_deg": deg(self.axis),
            "current": None if self.current is None else {"n": self.current.n, "e": self.current.e},
            # without a measured current: how far each cm/s of it can move Δψ [deg], beyond the interval
            "unmeasured_current_deg_per_cm_s": None if self.current is not None or not self.v_f > 0 else
            deg(math.atan(0.01 / self.v_f)) if self.v_f > 0.01 else 90.0,
            "positions": self.positions(),
            "warnings": list(self.warnings),
        }

    def positions(self) -> dict:
        """What the window's positions held: their interval (a GPS's fix interval under an
        interpolated track), the fixes that jumped by metres (multipath) and were replaced, the
        stretches without a position, the periods dropped for it."""
        d = self.detail
        fi = d.get("fix_interval_s")
        return {"interval_s": None if fi is None or not math.isfinite(fi) else fi,
                "multipath_jumps": d.get("multipath_jumps"), "gaps": d.get("gaps"), "gap_s": d.get("gap_s"),
                "periods_dropped": d.get("periods_dropped")}

    def positions_line(self) -> str:
        g = self.positions()
        every = f"one every {g['interval_s']:.1f} s" if g["interval_s"] else "interval unknown"
        jumps = g["multipath_jumps"] or "none"
        gaps = f"{g['gaps']} gap(s) without a position ({g['gap_s']:.0f} s in all)" if g["gaps"] else "no gaps"
        dropped = f"; {g['periods_dropped']} period(s) dropped for coverage" if g["periods_dropped"] else ""
        return (f"positions: {every}; {jumps} jumped by metres (multipath) and were replaced; {gaps}" + dropped)


def _column(df: pd.DataFrame, name: str) -> np.ndarray | None:
    return df[name].to_numpy(dtype=float) if name in df.columns else None


def transient_end_index(periods: np.ndarray, resolution_s: float) -> int:
    """First period from which every period stays within tolerance of the settled one.

    Settled = median of the last half; tolerance = 4 robust sigmas of the last half's
    scatter, but at least 1.5 sampling steps and 0.5 % of the period, and never narrower
    than the band the last half's periods span (give or take a sampling step): a discrete
    controller's orbit spreads its periods over several ticks (21.5 to 21.8 s for MEDUSA at
    10 Hz), mostly on one value, which leaves the robust sigma near zero."""
    last = periods[periods.size // 2:]
    settled = float(np.median(last))
    mad = 1.4826 * float(np.median(np.abs(last - settled)))
    tol = max(4 * mad, 1.5 * resolution_s, 0.005 * settled)
    lo = min(settled - tol, float(last.min()) - resolution_s)
    hi = max(settled + tol, float(last.max()) + resolution_s)
    bad = np.nonzero((periods < lo) | (periods > hi))[0]
    return int(bad[-1]) + 1 if bad.size else 0


def rows_between(df: pd.DataFrame, t_from: float | None, t_to: float | None) -> pd.DataFrame:
    """The rows with t_from <= t <= t_to (an end left None is open)."""
    sel = np.ones(len(df), bool)
    if t_from is not None:
        sel &= df.t.to_numpy() >= t_from
    if t_to is not None:
        sel &= df.t.to_numpy() <= t_to
    return df[sel]


def _window(df: pd.DataFrame, t_from, t_to):
    for need in ("x", "y", "psi"):
        if need not in df.columns:
            role = {"x": "position", "y": "position", "psi": "heading"}[need]
            # valid input that holds too little (exit 3): a positions-only GPS track is no trial
            raise TooLittleData(f"not a spiral trial as logged: it has no {role} ({need}), which calibration needs at "
                                f"every switch; if the log holds one, map it with --topic {role}=TOPIC or --column "
                                f"{need}=COLUMN")
    d = rows_between(df, t_from, t_to)
    if len(d) < 10:
        raise TooLittleData(f"the window holds {len(d)} samples")
    return d


def _no_spiral(sw, current):
    """The refusal of a window without a switching pattern, with the current its circles give."""
    if sw.source == "commands":
        msg = "the log holds no spiral: the command never switches between two levels"
    else:
        msg = ("not a spiral trial: no switching pattern found (no thruster commands logged, and the yaw rate "
               "does not alternate between two levels)")
    partial = {}
    if current is not None:
        partial["current"] = {"n": current.n, "e": current.e}
        msg += f"; the circle drift gives a current of {100 * current.speed:.1f} cm/s"
    return (TooLittleData if sw.source == "commands" else NotATrial)(msg, partial)


def _homing_refusal(spread: float) -> NotASpiral:
    return NotASpiral(f"the headings at the up-switches spread by {math.degrees(spread):.0f}°: the switching axis is "
                      "not constant, as in a homing run (law 23-24); Δψ is calibrated from a spiral about a fixed "
                      "axis (law 11 or 22)")


def _steady_periods(t, sw, a_p, warnings):
    """(index of the first steady up-switch, the period bounds from it): the transient and
    irregular periods (a nominal phase, a long gap) left out."""
    if sw.levels is not None and sw.levels.share < 0.98:
        spiral = np.isin(np.round(a_p, 2), [round(sw.levels.lo, 2), round(sw.levels.hi, 2)])
        warnings.append(f"only {100 * spiral.mean():.0f} % of the window is under the switching law; the rest is ignored")
    up = sw.up
    periods = np.diff(up)
    if periods.size < MIN_PERIODS:
        raise TooLittleData(f"only {periods.size} whole switching period(s) in the window; calibration needs {MIN_PERIODS}")
    bad_period = periods > 3 * float(np.median(periods))
    resolution = float(np.median(np.diff(t)))
    k0 = transient_end_index(periods[~bad_period] if np.any(bad_period) else periods, resolution)
    good_idx = np.nonzero(~bad_period)[0]  # k0 mapped back when some periods were excluded
    first = int(good_idx[min(k0, good_idx.size - 1)]) if good_idx.size else 0
    if np.any(bad_period[first:]):
        warnings.append(f"{int(np.count_nonzero(bad_period))} irregular period(s) (gaps or other phases) skipped")
        first = first + int(np.nonzero(bad_period[first:])[0][-1]) + 1
    bounds = up[first:]
    if bounds.size - 1 < MIN_PERIODS:
        raise TooLittleData(f"only {bounds.size - 1} whole switching period(s) after the transient (which ends at "
                            f"{up[first]:.1f} s); calibration needs {MIN_PERIODS}")
    return first, bounds


def _current_note(current, given, vx, vy) -> str:
    if current is not None:
        return (f"current {100 * current.speed:.1f} cm/s toward "
                f"{math.degrees(math.atan2(current.e, current.n)) % 360:.0f}° measured from {current.turns} turns at "
                f"a constant command{' elsewhere in the trial' if isinstance(given, Current) else ''}, and taken out "
                "of V_f and Δψ")
    v = math.hypot(vx, vy)
    per = [math.degrees(math.atan(c / v)) if v > c else 90.0 for c in (0.01, 0.03)]
    return ("a constant current adds to the measured drift and one trial cannot separate the two: V_f and "
            f"Δψ include any current, which can move Δψ by up to atan(c / V_f): ±{per[0]:.1f}° for 1 cm/s, "
            f"±{per[1]:.1f}° for 3 cm/s, beyond the interval; log a constant-command phase (two turns or "
            "more) to measure it")


def _drift(t, x, y, bounds, warnings):
    """The period centroids and the straight-line drift through them (multipath jumps out)."""
    n_periods = bounds.size - 1
    x0, y0 = x, y
    have = np.isfinite(x0) & np.isfinite(y0)
    x, y, jumps = reject_multipath(t, x, y)
    replaced = have & ((x != x0) | (y != y0))
    if jumps:
        warnings.append(f"{jumps} GPS fix(es) jumped by metres from the track (multipath) and were left out "
                        "(the track between the fixes either side stands in) before averaging")
    cent = segment_centroids(t, x, y, bounds)
    if cent is None or cent.mid.size < MIN_PERIODS:
        raise TooLittleData("too few periods with position coverage (GPS gaps); calibration needs 3")
    if cent.mid.size < n_periods:
        warnings.append(f"{n_periods - cent.mid.size} period(s) with less than 80 % position coverage dropped")
    fx, fy = fit_drift(cent.mid, cent.x, cent.y)
    # dropouts: the stretches of the window without a position (beyond the ingest's max gap)
    missing = ~have
    starts = np.flatnonzero(missing & ~np.concatenate([[False], missing[:-1]]))
    dt = np.diff(t, append=t[-1]) if t.size else t
    data = {"fix_interval_s": fix_interval(t, x0), "multipath_jumps": int(jumps),
            "replaced_t": t[replaced], "replaced_x": x0[replaced], "replaced_y": y0[replaced],
            "gaps": int(starts.size), "gap_s": float(dt[missing].sum()),
            "periods_dropped": int(n_periods - cent.mid.size)}
    return cent, fx, fy, slope_covariance(cent.mid, fx, fy), data


def _axis(t, psi_u, sw, first, bounds, axis):
    """(σ, its se, the switch delay): inferred from the switches even when it is given, since a
    given axis the switches contradict is a typo (or radians), not a calibration.

    The solve assumes one delay at both kinds of switch. A discrete controller acts on its
    first tick after the crossing, and its orbit need not sample the tick's phase evenly, so
    the mean delays at up- and down-switches can differ by a fraction of a sample: MEDUSA's
    10 Hz orbit (law 11, a0 45, da 15) shows 0.058 s against 0.041 s, 0.17 of the interval,
    which biases sigma by 0.25 deg. A difference d moves sigma by r_lo r_hi d / (r_hi - r_lo);
    it is counted with an sd of a sixth of the log's sampling interval (the orbit's phases
    mixed over the ticks give less, a locked orbit up to interval / sqrt 6), or 0.15 s when
    the switches come from the heading, whose yaw response differs between rising and
    falling."""
    tick = controller_tick(np.r_[sw.up, sw.down]) if sw.source == "commands" else None
    ax = switching_axis(t, psi_u, Switches(sw.up[first:], sw.down[sw.down > bounds[0]], sw.source, sw.levels),
                        tick=tick)
    if ax.spread > math.radians(MAX_AXIS_SPREAD_DEG):
        raise _homing_refusal(ax.spread)
    sigma, sigma_se, delay = ax.sigma, ax.sigma_se, ax.delay_s
    r_lo, r_hi = ax.rates
    gain = abs(r_lo * r_hi / (r_hi - r_lo)) if math.isfinite(r_hi - r_lo) and abs(r_hi - r_lo) > 1e-3 else 0.0
    mismatch = 0.15 if sw.source == "heading" else float(np.median(np.diff(t))) / 6
    if tick is None:  # the tick intervals already hold the up/down difference
        sigma_se = math.hypot(sigma_se, gain * mismatch)
    if axis is None:
        return sigma, sigma_se, delay
    off = abs(float(wrap(float(axis) - sigma)))
    tol = 3 * sigma_se + math.radians(AXIS_TOLERANCE_DEG)
    if not off <= tol:
        typed = math.degrees(axis)  # the number the user gave; read as radians, it is this angle
        hint = ""
        if abs(typed) <= 2 * math.pi and abs(float(wrap(typed - sigma))) <= tol:
            hint = f"; {typed:g} looks like radians ({math.degrees(typed):.1f}°): the axis is in degrees"
        raise EstimationError(f"--axis {math.degrees(axis):g}° disagrees with the switching axis the switches show, "
                              f"{math.degrees(sigma):.2f}° ± {math.degrees(sigma_se):.2f}° (off by "
                              f"{math.degrees(off):.1f}°, more than {math.degrees(tol):.1f}°){hint}; leave --axis out "
                              "to use the inferred one")
    return float(axis), 0.0, math.nan


def _course_speed_var(vx, vy, var_x, var_y, cov):
    """The variances of the course and of the speed of a drift (vx, vy) whose components have
    the variances var_x, var_y and the covariance cov (first order)."""
    speed = math.hypot(vx, vy)
    return ((vy**2 * var_x + vx**2 * var_y - 2 * vx * vy * cov) / speed**4,
            (vx**2 * var_x + vy**2 * var_y + 2 * vx * vy * cov) / speed**2)


def _standard_errors(vx, vy, fx, fy, cov_xy, current, sigma_se, level):
    """(t quantile, se of Δψ, se of V_f): the drift's variance and the current's apart, since
    they have their own degrees of freedom. A current from a few turns has few: its part of
    each interval is widened by its own t quantile (half-widths added in quadrature), else
    the intervals of a trial whose current came from one short circle phase covered the
    truth too rarely."""
    speed = math.hypot(vx, vy)
    cur_var = (current.se_n**2, current.se_e**2) if current else (0.0, 0.0)
    var_course, var_speed = _course_speed_var(vx, vy, fx.se**2, fy.se**2, cov_xy)
    cvar_course, cvar_speed = _course_speed_var(vx, vy, *cur_var, 0.0)
    q = t_quantile(0.5 + level / 2, max(min(fx.df, fy.df), 1))
    qc = t_quantile(0.5 + level / 2, max(current.df, 1)) if current else q
    se_dpsi = math.sqrt(max(var_course, 0) + sigma_se**2 + (qc / q) ** 2 * max(cvar_course, 0))
    se_v = math.sqrt(max(var_speed, 0) + (qc / q) ** 2 * max(cvar_speed, 0))
    half = q * se_dpsi
    if not math.degrees(half) <= MAX_DPSI_HALF_WIDTH_DEG or not speed - q * se_v > 0:
        why = (f"V_f's 95 % interval reaches {100 * (speed - q * se_v):.2f} cm/s, so the drift is not resolved"
               if not speed - q * se_v > 0 else f"Δψ's 95 % interval is ±{math.degrees(half):.0f}°")
        raise NotATrial(f"no drift this log can resolve: {why}; a longer trial (more periods) or a steadier one "
                        "would; nothing to load onboard from this log")
    return q, se_dpsi, se_v


def _wide_interval_note(q, se_dpsi, vx, vy, fx, fy, cov_xy, current, periods: int, period: float) -> str | None:
    """What a 95 % interval of Δψ wider than ±WIDE_DPSI_HALF_WIDTH_DEG comes from, and what
    would narrow it: more periods when the drift's scatter dominates (the slope's standard
    error over n evenly spaced centroids falls as n^-1.5, so n (h / 1.5)^(2/3) periods would
    do), longer circles when the current's does."""
    half = math.degrees(q * se_dpsi)
    if half <= WIDE_DPSI_HALF_WIDTH_DEG:
        return None
    drift_var = _course_speed_var(vx, vy, fx.se**2, fy.se**2, cov_xy)[0]
    cur_var = _course_speed_var(vx, vy, current.se_n**2, current.se_e**2, 0.0)[0] if current else 0.0
    head = f"Δψ's 95 % interval is ±{half:.1f}°"
    if cur_var > drift_var:
        return (f"{head}, mostly from the current ({current.turns} turns at a constant command): longer circles "
                "would narrow it")
    need = math.ceil(periods * (half / WIDE_DPSI_HALF_WIDTH_DEG) ** (2 / 3))
    return (f"{head} from the scatter of {periods} period centroids: about {need} periods "
            f"({need * period / 60:.0f} min of spiral) would bring it near ±{WIDE_DPSI_HALF_WIDTH_DEG:g}°")


def calibrate(df: pd.DataFrame, t_from: float | None = None, t_to: float | None = None,
              axis: float | None = None, level: float = 0.95, current: Current | None | bool = None) -> Calibration:
    """Δψ, V_f (and their CIs), period and command levels from a spiral run under law (11)/(22).

    `axis` [rad] is the switching axis σ if known; by default it is inferred from the headings
    at the switches, with the switch delay solved for (see `spiral.switching_axis`).
    `current`: None measures it from the window's constant-command phases; a Current (from a
    multi-phase trial's other phases) is used as given; False means none is known.
    Stages: the window, the switches, the current, the steady periods, the drift of their
    centroids, the switching axis, the intervals."""
    warnings: list[str] = []
    d = _window(df, t_from, t_to)
    t = d.t.to_numpy(float)
    x, y = d.x.to_numpy(float), d.y.to_numpy(float)
    psi = d.psi.to_numpy(float)
    okp = np.isfinite(psi)
    psi_u = np.interp(t, t[okp], np.unwrap(psi[okp]))
    a_p, a_s = _column(d, "a_p"), _column(d, "a_s")
    if a_p is None:
        warnings.append("no thruster commands logged: switching instants found from the yaw rate, a0 and da unknown")
    sw = find_switches(t, psi_u, a_p)
    # the current, from any phase where the command holds one value (or as given)
    given = current
    current = given if isinstance(given, Current) else None
    phases = constant_phases(t, a_p, a_s) if a_p is not None and given is None else []
    if phases:
        current = current_from_circles(t, x, y, psi_u, phases)
    if sw.up.size < 2 or (sw.levels is None and sw.source == "commands"):
        raise _no_spiral(sw, current)
    if sw.up.size >= MIN_PERIODS + 1 and sw.source == "commands":  # a homing run is told as such
        ax_all = switching_axis(t, psi_u, sw)
        if ax_all.spread > math.radians(2 * MAX_AXIS_SPREAD_DEG):
            raise _homing_refusal(ax_all.spread)
    check_revolutions(t, psi_u, sw.up, sw.source)
    first, bounds = _steady_periods(t, sw, a_p, warnings)
    cent, fx, fy, cov_xy, data = _drift(t, x, y, bounds, warnings)
    vx, vy = fx.slope, fy.slope
    if current is not None:
        vx, vy = vx - current.n, vy - current.e
    warnings.append(_current_note(current, given, vx, vy))
    speed = math.hypot(vx, vy)
    if speed == 0:
        raise TooLittleData("the spiral does not drift at all")
    course = math.atan2(vy, vx)
    sigma, sigma_se, delay = _axis(t, psi_u, sw, first, bounds, axis)
    dpsi = float(wrap(course - sigma))
    q, se_dpsi, se_v = _standard_errors(vx, vy, fx, fy, cov_xy, current, sigma_se, level)
    period = float((bounds[-1] - bounds[0]) / (bounds.size - 1))
    wide = _wide_interval_note(q, se_dpsi, vx, vy, fx, fy, cov_xy, current, int(cent.mid.size), period)
    if wide:
        warnings.append(wide)
    if sw.source == "heading":
        warnings.append("switch delay and axis from the yaw-rate response; a logged command would be more exact")
    lv = sw.levels
    return Calibration(
        delta_psi=dpsi, delta_psi_ci=(dpsi - q * se_dpsi, dpsi + q * se_dpsi),
        v_f=speed, v_f_ci=(speed - q * se_v, speed + q * se_v),
        v_xf=speed * math.cos(dpsi), v_yf=speed * math.sin(dpsi),
        period=period,
        cycles=int(cent.mid.size), transient_end=float(bounds[0]),
        a0=lv.a0 if lv else None, da=lv.da if lv else None,
        axis=float(sigma), axis_se=float(sigma_se), switch_delay=float(delay),
        course=course, current=current, switch_source=sw.source, window=(float(t[0]), float(t[-1])),
        warnings=warnings + ([] if float(cent.mid[-1] - cent.mid[0]) > 0 else ["degenerate period timing"]),
        detail={"up": np.asarray(sw.up, float), "first": int(first), "centroid_t": cent.mid, "centroid_x": cent.x,
                "centroid_y": cent.y, "drift": (fx.slope, fy.slope), **data},
    )
