"""The post-incident replay as a pure function: canonical table in, `ReplayResult` out.

ingest (done by the caller) -> phases -> the controller that ran onboard -> the model (given,
MEDUSA, or fitted) -> re-simulation from the logged state at the fault, closed loop and open
loop, plus what-ifs -> comparison and explanations. No file I/O here; numerics live in
`sim` and `estimators`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from estimators.smoothing import savgol

from estimators.spiral import circular_mean, command_levels, solve_switch_delay, trend_before, wrap

from . import palette
from .errors import BadInputError, InsufficientDataError


@dataclass(frozen=True)
class Metrics:
    time_to_radius_s: float | None
    closest_approach_m: float
    final_radius_m: float
    last_switch_s: float | None
    switches: int  # over the whole run: once it circles the target, as chaotic as the orbit
    distance_m: float
    switches_to_radius: int | None  # on the way in, up to the radius (None: never reached)

    def to_json(self) -> dict:
        return dict(self.__dict__)


@dataclass
class Run:
    """One trajectory from the fault on: t [s since fault], x y [m], psi, u v r, a_p a_s."""

    label: str
    table: pd.DataFrame
    metrics: Metrics
    switch_times: np.ndarray
    color: tuple[int, int, int]


@dataclass
class ReplayResult:
    fault_s: float
    fault_source: str
    target: dict
    controller: dict
    model: dict
    params: object
    current: tuple[float, float]
    logged: Run
    predicted: Run
    open_loop: Run
    what_if: list[Run]
    what_if_specs: list[dict]
    position_error: pd.DataFrame
    position_rmse_m: float
    rmse_periods: int
    radius_m: float
    explanations: list[str]
    phases: list[tuple[float, str]]
    start_utc_ns: int | None
    model_description: str = ""
    current_source: str = ""
    current_ci: tuple | None = None
    warnings: list[str] = field(default_factory=list)
    log_table: pd.DataFrame = field(repr=False, default=None)

    def to_json(self) -> dict:
        return {
            "fault_s": self.fault_s,
            "target": self.target,
            "controller": self.controller,
            "model": {**self.model, "description": self.model_description},
            "current": {"n": self.current[0], "e": self.current[1], "source": self.current_source,
                        "ci": None if self.current_ci is None else {"n": list(self.current_ci[0]),
                                                                   "e": list(self.current_ci[1])}},
            "logged": self.logged.metrics.to_json(),
            "predicted": self.predicted.metrics.to_json(),
            "open_loop": self.open_loop.metrics.to_json(),
            "position_rmse_m": self.position_rmse_m,
            "what_if": [{**spec, "label": run.label, **run.metrics.to_json()}
                        for spec, run in zip(self.what_if_specs, self.what_if)],
            "explanations": list(self.explanations),
            "warnings": list(self.warnings),
        }


# --- phases ------------------------------------------------------------------------------

def detect_fault(df: pd.DataFrame, min_hold_s: float = 20.0) -> float:
    """The first time the starboard command drops to zero and stays there while port works."""
    if "a_s" not in df.columns or "a_p" not in df.columns:
        seen = ", ".join(c for c in df.columns if c != "t")
        raise BadInputError(f"no fault found: the log has no {'starboard' if 'a_p' in df.columns else 'thruster'} "
                            f"command to show it (columns seen: {seen}); pass --fault-at S")
    t = df.t.to_numpy()
    a_s = np.nan_to_num(df.a_s.to_numpy(), nan=0.0)
    a_p = np.nan_to_num(df.a_p.to_numpy(), nan=0.0)
    working = np.abs(a_s) > 0.5
    if not np.any(working):
        levels = command_levels(df.a_p.to_numpy())
        what = (f"port switching between {levels.lo:g} and {levels.hi:g} % from the start" if levels
                else f"port commands {np.unique(np.round(a_p, 1))[:6].tolist()}")
        raise BadInputError(f"no fault found: the starboard command is zero throughout ({what}); "
                            "pass --fault-at S (seconds from log start)")
    last_on = int(np.nonzero(working)[0][-1])
    if last_on + 1 >= t.size or t[-1] - t[last_on + 1] < min_hold_s or not np.any(a_p[last_on + 1:] > 0):
        raise BadInputError("no fault found: the starboard thruster works until the end of the log; "
                            "pass --fault-at S")
    return float(t[last_on + 1])


def _smooth(v: np.ndarray, dt: float, window_s: float, deriv: int = 0) -> np.ndarray:
    win = max(5, int(round(window_s / dt)) | 1)
    if win >= v.size:
        win = (v.size - 2) | 1
    return savgol(v, win, 2, deriv, dt)


def infer_onboard_dpsi(t, x, y, psi_u, a_p, target, levels, min_distance: float = 10.0) -> tuple[float, float, float]:
    """Δψ̂ the homing law (24) used, from its switching instants: there
    ψ + Δψ̂ − ψ_r(x, y) = nπ. The heading at each switch comes from its pre-switch trend and
    the delay between crossing and logged switch is solved for as in the calibration."""
    lvl = np.where(np.isclose(a_p, levels.hi, atol=0.01), 1.0, np.where(np.isclose(a_p, levels.lo, atol=0.01), -1.0, np.nan))
    ok = np.isfinite(lvl)
    tt, ll = t[ok], lvl[ok]
    ch = np.nonzero(np.diff(ll) != 0)[0] + 1
    up, dn = tt[ch][ll[ch] > 0], tt[ch][ll[ch] < 0]
    # Near the target the bearing psi_r is at the mercy of position noise (and the law grazes
    # its surface while it circles): use the switches made on the way in.
    far = lambda w: np.hypot(np.interp(w, t, x) - target[0], np.interp(w, t, y) - target[1]) > min_distance  # noqa: E731
    if np.count_nonzero(far(up)) + np.count_nonzero(far(dn)) >= 6:
        up, dn = up[far(up)], dn[far(dn)]
    if up.size + dn.size < 3:
        raise InsufficientDataError(f"the homing phase has only {up.size + dn.size} switches; Δψ̂ needs 3")

    def offsets(when):
        ps, rate = trend_before(t, psi_u, when)
        xr = np.interp(when, t, x)
        yr = np.interp(when, t, y)
        psi_r = np.arctan2(target[1] - yr, target[0] - xr)
        return wrap(psi_r - ps), rate  # = Δψ̂ - r·delay (up), Δψ̂ + π - r·delay (down)

    o_up, r_up = offsets(up)
    o_dn, r_dn = offsets(dn)
    m_up, se_up = circular_mean(o_up)
    m_dn, se_dn = circular_mean(wrap(o_dn - math.pi))
    # the offsets are Δψ̂ - r·delay: the same solve as the calibration's axis, on -offsets
    neg, se, delay = solve_switch_delay(-m_up, se_up, -m_dn, se_dn, float(np.nanmedian(r_up)), float(np.nanmedian(r_dn)))
    return float(wrap(-neg)), se, delay


# --- metrics -----------------------------------------------------------------------------

def run_metrics(t, x, y, a_p, target, radius, switch_times, smooth_dt=None) -> Metrics:
    d = np.hypot(x - target[0], y - target[1])
    ok = np.isfinite(d)
    inside = np.nonzero(ok & (d <= radius))[0]
    tail = t >= t[-1] - min(120.0, 0.25 * (t[-1] - t[0]))
    if smooth_dt:
        # A noisy fix-to-fix path is longer than the real one: smooth over 5 s and step by
        # 2 s. Every run, logged or simulated, is measured this way, so the chords' cut of
        # the turns (about 1 % on a spiral's smallest turn) is the same for all of them.
        every = max(1, int(round(2.0 / smooth_dt)))
        xs = _smooth(np.nan_to_num(x), smooth_dt, 5.0)[::every]
        ys = _smooth(np.nan_to_num(y), smooth_dt, 5.0)[::every]
    else:
        xs, ys = x, y
    step = np.hypot(np.diff(xs), np.diff(ys))
    return Metrics(
        time_to_radius_s=float(t[inside[0]]) if inside.size else None,
        closest_approach_m=float(np.nanmin(d)),
        final_radius_m=float(np.nanmean(d[tail & ok])),
        last_switch_s=float(switch_times[-1]) if switch_times.size else None,
        switches=int(switch_times.size),
        distance_m=float(np.nansum(step)),
        switches_to_radius=int(np.count_nonzero(switch_times <= t[inside[0]])) if inside.size else None,
    )


def logged_switches(t, a_p) -> np.ndarray:
    a = np.round(a_p, 2)
    ok = np.isfinite(a)
    tt, aa = t[ok], a[ok]
    return tt[1:][np.diff(aa) != 0]


# --- the pipeline ------------------------------------------------------------------------

def parse_what_if(text: str) -> dict:
    """'dpsi=-65' | 'current=0,0' | 'a0=50,da=25' -> a spec dict (degrees, m/s, %)."""
    spec: dict = {}
    s = text.strip()
    try:
        if s.startswith("current="):
            n, e = (float(v) for v in s[len("current="):].split(","))
            spec["current"] = [n, e]
        else:
            for part in s.split(","):
                k, _, v = part.partition("=")
                k = k.strip()
                if k not in ("dpsi", "a0", "da"):
                    raise ValueError
                spec[k] = float(v)
    except ValueError:
        raise BadInputError(f"--what-if {text!r}: expected dpsi=DEG, current=N,E (m/s) or a0=PCT,da=PCT") from None
    if not spec or not all(math.isfinite(v) for val in spec.values() for v in np.atleast_1d(val)):
        raise BadInputError(f"--what-if {text!r}: expected dpsi=DEG, current=N,E (m/s) or a0=PCT,da=PCT")
    return spec


# Okabe-Ito colours of mid luminance: each readable on a white and on a black background
# (the viewer's light and dark themes); one colour per run everywhere.


@dataclass
class _Homing:
    """The log's arrays and the homing phase found in them (stage "phases")."""
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    psi_u: np.ndarray
    a_p: np.ndarray
    a_s: np.ndarray
    post: np.ndarray
    dt: float
    fault_at: float
    fault_source: str
    levels: object


@dataclass
class _Model:
    """The model and the current: each fitted, given, or estimated, and where each came from."""
    params: object
    current: tuple[float, float]
    current_ci: tuple | None
    current_source: str | None
    delay: float
    fit_res: object
    fit_json: dict
    description: str
    warnings: list[str]


def _homing_phase(df: pd.DataFrame, target_ned, fault_at) -> _Homing:
    for need in ("x", "y", "psi", "a_p"):
        if need not in df.columns:
            raise BadInputError(f"the log has no {need}; replay needs position, heading and thruster commands "
                                f"(map them with --topic)")
    if target_ned is None:
        raise BadInputError("no target: give --target LAT,LON or --target-ned N,E (the log holds no auv_replay target)")
    fault_source = "--fault-at"
    if fault_at is None:
        fault_at = detect_fault(df)
        fault_source = "starboard command dropped to 0"
    t = df.t.to_numpy(float)
    if not t[0] <= fault_at < t[-1] - 30:
        raise BadInputError(f"--fault-at {fault_at:g}: must lie within the log ({t[0]:.1f} … {t[-1]:.1f} s) "
                            "and leave at least 30 s after it")
    post = t >= fault_at
    psi = df.psi.to_numpy(float)
    okp = np.isfinite(psi)
    a_p = df.a_p.to_numpy(float)
    levels = command_levels(a_p[post])
    if levels is None:
        raise InsufficientDataError("after the fault the port command never switches: no homing law to replay")
    return _Homing(t, df.x.to_numpy(float), df.y.to_numpy(float), np.interp(t, t[okp], np.unwrap(psi[okp])), a_p,
                   df.a_s.to_numpy(float) if "a_s" in df.columns else np.zeros_like(a_p), post,
                   float(np.median(np.diff(t))), float(fault_at), fault_source, levels)


def _model(df, params, model_source, current, current_source, fault_at, progress) -> _Model:
    from estimators.errors import EstimationError, TooLittleData
    from estimators.fit import fit as fit_model
    from estimators.fit import fit_current

    if params is None:
        progress("fitting the vehicle's model to the log")
        try:
            f = fit_model(df)
        except (EstimationError, TooLittleData, ArithmeticError) as exc:
            raise InsufficientDataError(f"the model fit failed: {exc}; give --model FILE.json or --vehicle medusa") from None
        return _Model(f.params, f.current, f.current_ci, "fitted with the model", f.command_delay, f, f.to_json(),
                      "fitted to this log", [f"model fit: {w}" for w in f.warnings])
    description = "MEDUSA (Table 2 of the paper), not fitted" if model_source == "medusa" else model_source
    current_ci, delay = None, 0.0
    if current is None:
        progress("estimating the current from the log, the model held fixed")
        try:
            # the homing part only: an open-loop replay of the twin-thruster transit before the
            # fault drifts off in heading (its straight line is held by the onboard heading loop;
            # open loop it is yaw-unstable), which no current explains
            cf = fit_current(df, params, t_from=fault_at)
        except (EstimationError, TooLittleData, ArithmeticError) as exc:
            raise InsufficientDataError(f"the current could not be estimated with the given model ({exc}); "
                                        "give it with --current N,E") from None
        current, current_ci, delay = cf.current, cf.current_ci, cf.command_delay
        current_source = "estimated from the log, the model held fixed"
    return _Model(params, (float(current[0]), float(current[1])), current_ci, current_source, delay, None,
                  {"params": params.to_dict(), "source": model_source}, description, [])


def _model_cycle(params, levels, controller_rate):
    """(the limit cycle or None, the model's Δψ (NaN without a cycle), its period)."""
    from sim import equilibrium, limit_cycle

    try:
        lc = limit_cycle(params, levels.a0, levels.da, controller_rate=controller_rate)
        return lc, lc.delta_psi, lc.period
    except (ArithmeticError, ValueError):
        return None, math.nan, 2 * math.pi / max(equilibrium(params, levels.a0).r, 1e-3)


def _state_at_fault(df, h: _Homing, current):
    """(start N, E, ψ; body velocities u, v, r) at the fault, from the smoothed log."""
    i0 = int(np.searchsorted(h.t, h.fault_at))
    xs, ys = _smooth(np.nan_to_num(h.x), h.dt, 2.0), _smooth(np.nan_to_num(h.y), h.dt, 2.0)
    ps = _smooth(h.psi_u, h.dt, 1.0)
    if {"u", "v"} <= set(df.columns) and np.isfinite(df.u.iloc[i0]) and np.isfinite(df.v.iloc[i0]):
        u0, v0 = float(df.u.iloc[i0]), float(df.v.iloc[i0])
    else:
        vn = _smooth(np.nan_to_num(h.x), h.dt, 2.0, 1)[i0] - current[0]
        ve = _smooth(np.nan_to_num(h.y), h.dt, 2.0, 1)[i0] - current[1]
        c, s = math.cos(ps[i0]), math.sin(ps[i0])
        u0, v0 = c * vn + s * ve, -s * vn + c * ve
    r0 = float(df.r.iloc[i0]) if "r" in df.columns and np.isfinite(df.r.iloc[i0]) else \
        float(_smooth(h.psi_u, h.dt, 1.0, 1)[i0])
    return (float(xs[i0]), float(ys[i0]), float(ps[i0])), (u0, v0, r0), float(h.t[-1] - h.t[i0])


def _what_if_specs(what_ifs, lc, model_dpsi) -> list[dict]:
    specs = [dict(s) for s in (what_ifs or [])]
    # the model's own Δψ is always tried, unless a given what-if already is that run
    if lc is not None and not any(set(s) == {"dpsi"} and abs(s["dpsi"] - math.degrees(model_dpsi)) < 0.05 for s in specs):
        specs.append({"dpsi": math.degrees(model_dpsi), "auto": "the model's own Δψ"})
    return specs


def _resimulate(df, h: _Homing, m: _Model, dpsi_hat, target_ned, radius, controller_rate, specs):
    """The predicted (closed-loop) run, the open-loop replay of the logged commands and the
    what-ifs, all from the logged state at the fault."""
    from sim import CommandLaw, HomingLaw, effective_switches, simulate

    start, nu0, duration = _state_at_fault(df, h, m.current)

    def run(label, law, cur, color, rate=controller_rate) -> Run:
        tr = simulate(m.params, law, start=start, nu0=nu0, duration=duration, current=cur,
                      controller_rate=rate, output_rate=1.0 / h.dt, t0=0.0)
        if isinstance(law, CommandLaw):
            sw = logged_switches(tr.t.to_numpy(), tr.a_p.to_numpy())
        else:
            sw = effective_switches(tr) if rate is None else np.asarray(tr.attrs["switch_events"]["t"])
        met = run_metrics(tr.t.to_numpy(), tr.x.to_numpy(), tr.y.to_numpy(), tr.a_p.to_numpy(), target_ned, radius,
                          sw, smooth_dt=h.dt)
        return Run(label, tr, met, sw, color)

    lv, post = h.levels, h.post
    predicted = run("predicted", HomingLaw(lv.a0, lv.da, dpsi_hat, target_ned), m.current, palette.PREDICTED)
    cmd_t = h.t[post] - h.fault_at - m.delay
    open_loop = run("open loop", CommandLaw(cmd_t, np.nan_to_num(h.a_p[post]), np.nan_to_num(h.a_s[post])),
                    m.current, palette.OPEN_LOOP, rate=None)
    what_if_runs = []
    for k, spec in enumerate(specs):
        a0 = spec.get("a0", lv.a0)
        da = spec.get("da", lv.da if "a0" not in spec else a0 / 2)
        try:
            wl = HomingLaw(a0, da, math.radians(spec["dpsi"]) if "dpsi" in spec else dpsi_hat, target_ned)
        except ValueError as exc:
            raise BadInputError(f"--what-if {spec}: {exc}") from None
        cur = tuple(spec["current"]) if "current" in spec else m.current
        label = spec.get("auto") and f"what if Δψ̂ = {spec['dpsi']:.1f}° ({spec['auto']})" or "what if " + ", ".join(
            f"{k}={v}" for k, v in spec.items())
        what_if_runs.append(run(label, wl, cur, palette.what_if(k)))
        spec.pop("auto", None)
    return start, predicted, open_loop, what_if_runs


def _compare(df, h: _Homing, predicted, target_ned, radius, rmse_periods, period):
    """The log from the fault on, on the simulation's clock, and the prediction's position
    error against it (its RMSE over the first periods)."""
    post = h.post
    lt = h.t[post] - h.fault_at
    logged_tab = pd.DataFrame({"t": lt, "x": h.x[post], "y": h.y[post], "psi": h.psi_u[post], "a_p": h.a_p[post],
                               "a_s": h.a_s[post]})
    for c in ("u", "v", "r"):
        if c in df.columns:
            logged_tab[c] = df[c].to_numpy()[post]
    sw_log = logged_switches(lt, h.a_p[post])
    logged = Run("logged", logged_tab, run_metrics(lt, h.x[post], h.y[post], h.a_p[post], target_ned, radius, sw_log,
                                                   smooth_dt=h.dt), sw_log, palette.LOGGED)
    px = np.interp(lt, predicted.table.t, predicted.table.x)
    py = np.interp(lt, predicted.table.t, predicted.table.y)
    err = np.hypot(px - h.x[post], py - h.y[post])
    window = lt <= rmse_periods * period
    rmse = float(np.sqrt(np.nanmean(err[window] ** 2))) if np.any(window) else math.nan
    return logged, pd.DataFrame({"t": lt, "error_m": err}), rmse


def _phase_marks(levels, logged, radius) -> list[tuple[float, str]]:
    phases = [(0.0, f"fault: starboard lost; homing a0 = {levels.a0:g} ± {levels.da:g} %")]
    if logged.metrics.time_to_radius_s is not None:
        phases.append((logged.metrics.time_to_radius_s, f"within {radius:g} m of the target"))
    if logged.metrics.last_switch_s is not None:
        phases.append((logged.metrics.last_switch_s, "last switch: the vehicle circles the target"))
    return phases


def _target_record(df, target_ned) -> dict:
    tgt = {"n": target_ned[0], "e": target_ned[1], "lat": None, "lon": None}
    origin = (df.attrs or {}).get("origin")
    if origin:
        import pymap3d

        lat, lon, _ = pymap3d.ned2geodetic(target_ned[0], target_ned[1], 0.0, origin["lat"], origin["lon"], 0.0)
        tgt["lat"], tgt["lon"] = float(lat), float(lon)
    return tgt


def replay(df: pd.DataFrame, *, target_ned: tuple[float, float] | None, fault_at: float | None = None,
           params=None, model_source: str = "fit", radius: float = 10.0, what_ifs: list[dict] | None = None,
           controller_rate: float | None = 10.0, rmse_periods: int = 3, progress=lambda msg: None,
           current: tuple[float, float] | None = None, current_source: str | None = None) -> ReplayResult:
    """Replay an incident: see the module docstring. `params` is a VehicleParams or None (fit
    the model and the current to the log). With `params` given, `current` (N, E) [m/s] is
    used as it is (`current_source` says where it came from); without it, the current is
    estimated from the log with the model held fixed.
    Stages: phases -> controller -> model -> re-simulate -> compare -> explain."""
    h = _homing_phase(df, target_ned, fault_at)
    lv, post = h.levels, h.post
    progress(f"homing from {h.fault_at:.1f} s: a0 = {lv.a0:g}, Δa = {lv.da:g}")
    dpsi_hat, dpsi_se, _ = infer_onboard_dpsi(h.t[post], h.x[post], h.y[post], h.psi_u[post], h.a_p[post], target_ned,
                                              lv)
    m = _model(df, params, model_source, current, current_source, h.fault_at, progress)
    m.fit_json["current"] = {"n": m.current[0], "e": m.current[1]}
    lc, model_dpsi, period = _model_cycle(m.params, lv, controller_rate)
    if math.isfinite(model_dpsi) and abs(wrap(dpsi_hat - model_dpsi)) > math.radians(90):
        m.warnings.append(f"the onboard Δψ̂ inferred from the switches, {math.degrees(dpsi_hat):.1f}°, is more than 90° "
                          f"from the model's Δψ = {math.degrees(model_dpsi):.1f}°: check the target (the inference "
                          "takes the bearing to it at every switch)")
    progress("re-simulating the homing: closed loop, open loop and what-ifs")
    specs = _what_if_specs(what_ifs, lc, model_dpsi)
    start, predicted, open_loop, what_if_runs = _resimulate(df, h, m, dpsi_hat, target_ned, radius, controller_rate,
                                                            specs)
    logged, position_error, rmse = _compare(df, h, predicted, target_ned, radius, rmse_periods, period)
    budget = {"start": start[:2], "target": target_ned, "radius": radius, "v_f": lc.v_f if lc is not None else math.nan}
    explanations = explain(m.current, m.current_ci, m.fit_res, dpsi_hat, dpsi_se, model_dpsi, lv, controller_rate,
                           logged, predicted, what_if_runs, m.params, budget)
    start_ns = (df.attrs or {}).get("start_utc_ns")
    return ReplayResult(
        fault_s=h.fault_at, fault_source=h.fault_source, target=_target_record(df, target_ned),
        controller={"a0": lv.a0, "da": lv.da, "dpsi_deg": math.degrees(dpsi_hat), "rate_hz": controller_rate},
        model=m.fit_json, params=m.params, current=m.current, logged=logged, predicted=predicted,
        open_loop=open_loop, what_if=what_if_runs, what_if_specs=specs, position_error=position_error,
        position_rmse_m=rmse, rmse_periods=rmse_periods, radius_m=radius, explanations=explanations,
        phases=_phase_marks(lv, logged, radius),
        start_utc_ns=None if start_ns is None else int(start_ns + h.fault_at * 1e9), log_table=df,
        model_description=m.description, current_source=m.current_source or "given", current_ci=m.current_ci,
        warnings=m.warnings,
    )


def time_budget(start, target, radius, v_f, current, dpsi_error) -> dict | None:
    """The homing's time to first order: the distance from the fault to the arrival radius
    over the net speed toward the target, which is the drift V_f turned away from the bearing
    by the Δψ̂ error (cos of it) plus the current's component along the bearing."""
    dn, de = target[0] - start[0], target[1] - start[1]
    dist = math.hypot(dn, de)
    if not (math.isfinite(v_f) and v_f > 0 and dist > 0):
        return None
    bn, be = dn / dist, de / dist
    toward = v_f * math.cos(dpsi_error)
    along = current[0] * bn + current[1] * be
    net = toward + along
    to_go = max(dist - radius, 0.0)
    return {"distance_m": dist, "to_go_m": to_go, "v_f": v_f, "toward": toward, "along": along, "net": net,
            "time_s": to_go / net if net > 0 else math.inf}


def explain(current, current_ci, fit_res, dpsi_hat, dpsi_se, model_dpsi, levels, rate, logged, predicted, what_ifs,
            params, budget: dict | None = None):
    from sim import MEDUSA

    out = []
    # the budget first: the distance and the speeds that set the time, then what each cost
    err = wrap(model_dpsi - dpsi_hat) if math.isfinite(model_dpsi) else 0.0
    b = time_budget(budget["start"], budget["target"], budget["radius"], budget["v_f"], current, float(err)) \
        if budget else None
    if b is not None:
        took = logged.metrics.time_to_radius_s
        line = (f"budget: the fault left the vehicle {b['distance_m']:.0f} m from the target ({b['to_go_m']:.0f} m to "
                f"the {budget['radius']:g} m radius); it drifts at V_f = {100 * b['v_f']:.1f} cm/s"
                + (f", {abs(math.degrees(err)):.0f}° off the bearing (the Δψ̂ error), so {100 * b['toward']:.1f} cm/s "
                   "toward the target" if abs(math.degrees(err)) >= 1 else " toward the target")
                + f"; the current adds {100 * b['along']:+.1f} cm/s along the way: {100 * b['net']:.1f} cm/s net, ")
        line += (f"about {b['time_s']:.0f} s" if math.isfinite(b["time_s"]) else "no headway: it never gets there")
        line += (f"; the vehicle took {took:.0f} s" if took is not None else "; the vehicle never got within the radius")
        if took is not None and math.isfinite(b["time_s"]) and took > 1.3 * b["time_s"]:
            line += " (the rest: the turns of the spiral and the transient after the fault)"
        out.append(line)
    speed = math.hypot(*current)
    if current_ci is not None:
        (n_lo, n_hi), (e_lo, e_hi) = current_ci
        significant = not (n_lo <= 0 <= n_hi and e_lo <= 0 <= e_hi)
    else:
        significant = speed > 0.005
    if significant and speed > 0.003:
        toward = math.degrees(math.atan2(current[1], current[0])) % 360
        out.append(f"current estimated at {100 * speed:.1f} cm/s toward {toward:.0f}° (from {(toward + 180) % 360:.0f}°)")
    if math.isfinite(model_dpsi):
        off = math.degrees(wrap(dpsi_hat - model_dpsi))
        if abs(off) > max(5.0, 2 * math.degrees(dpsi_se)):
            cal = next((w for w in what_ifs if w.label.startswith("what if Δψ̂") and "model" in w.label), None)
            line = (f"onboard Δψ̂ = {math.degrees(dpsi_hat):.1f}° is off by {off:+.1f}° from the model's "
                    f"Δψ = {math.degrees(model_dpsi):.1f}° (a0 = {levels.a0:g}, Δa = {levels.da:g}, "
                    f"{'continuous' if rate is None else f'{rate:g} Hz'})")
            if cal is not None and cal.metrics.time_to_radius_s is not None and logged.metrics.time_to_radius_s is not None:
                gain = logged.metrics.time_to_radius_s - cal.metrics.time_to_radius_s
                line += f"; with it the vehicle would have arrived {abs(gain):.0f} s {'sooner' if gain >= 0 else 'later'}"
                if gain < 0 and b is not None:
                    fixed = time_budget(budget["start"], budget["target"], budget["radius"], budget["v_f"], current, 0.0)
                    line += (f", although its drift points at the target ({100 * fixed['net']:.1f} cm/s net, about "
                             f"{fixed['time_s']:.0f} s to first order): the last metres decide, where the spiral's "
                             "own turns about the target set when the radius is first entered")
            out.append(line)
    # A weak (or fouled) thruster: with K fixed, every mass and damping term comes out larger.
    ratios = [getattr(params, k) / getattr(MEDUSA, k) for k in ("m_u", "X_uu", "Y_v", "N_rr")]
    thrust = 1.0 / float(np.exp(np.mean(np.log(ratios))))
    if thrust < 0.8 and fit_res is not None:
        out.append(f"the port thruster gives about {100 * thrust:.0f} % of the data-sheet thrust for its command "
                   "(the fitted masses and damping are uniformly larger with K fixed)")
    lt, pt = logged.metrics.time_to_radius_s, predicted.metrics.time_to_radius_s
    if lt is not None and pt is not None:
        out.append(f"the model reaches the radius at {pt:.0f} s after the fault, the vehicle did at {lt:.0f} s")
    elif lt is None and pt is not None:
        out.append(f"the vehicle never came within the radius; the model predicts it at {pt:.0f} s")
    elif lt is not None and pt is None:
        out.append(f"the vehicle came within the radius at {lt:.0f} s; the model predicts it never does")
    return out
