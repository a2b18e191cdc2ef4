"""Identification of the vehicle's model (VehicleParams) and a constant current from a log.

1. Equation error: (4)-(6) are linear in the parameters once u, v, r and their derivatives
   are known (measured, or derived from position and heading with a Savitzky-Golay
   differentiator); solved by non-negative least squares, equation by equation.
2. Output error: scipy.optimize.least_squares refines the parameters, the current and the
   command delay by re-simulating the logged commands (zero-order hold) from the logged state
   over segments (multiple shooting) with the batch simulator, matching position and heading.

Only ratios are identifiable from motion: one parameter (K by default) fixes the scale.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from scipy.optimize import least_squares, nnls

from sim import MEDUSA, PARAM_NAMES, VehicleParams, equilibrium, limit_cycle

from .current import constant_phases, current_from_circles
from .output_error import FLOOR, Prepared, _grid_starts, _Restarts, _WholeLog
from .errors import EstimationError, TooLittleData
from .smoothing import savgol
from .spiral import command_levels

@dataclass(frozen=True)
class Fit:
    params: VehicleParams
    param_stderr: dict[str, float]
    scale_fixed_by: dict[str, float]
    current: tuple[float, float]
    current_ci: tuple[tuple[float, float], tuple[float, float]]
    command_delay: float
    limit_cycle: dict | None
    turning_radius: float | None
    nrmse: dict[str, float]
    converged: bool
    message: str
    segments: int
    warnings: list[str] = field(default_factory=list)
    # covariance of the logs of the free parameters (names, matrix), the scale fixed: what
    # `levels` draws from (the standard errors alone lose how the parameters trade off)
    param_log_cov: dict | None = None

    def to_json(self) -> dict:
        return {
            "params": self.params.to_dict(),
            "param_stderr": self.param_stderr,
            "param_log_cov": self.param_log_cov,
            "scale_fixed_by": self.scale_fixed_by,
            "current": {"n": self.current[0], "e": self.current[1]},
            "current_ci": {"n": list(self.current_ci[0]), "e": list(self.current_ci[1])},
            "limit_cycle": self.limit_cycle,
            "nrmse": self.nrmse,
            "converged": bool(self.converged),
            "warnings": list(self.warnings),
        }


GAP_S = 2.0
CURRENT_MODEL_SD = 0.0010  # m/s, see fit()
FINAL_STARTS = 2  # the last stage runs from this many of the best short fits
PROBE_NFEV = 25  # evaluations a second start gets to show it is going lower
FINAL_NFEV = 200  # evaluations of the last stage at most (about 30 ms each on a 30-minute log); 80 had
# stopped 3 of 20 random vehicles' fits short of the 97-121 they needed, and their pairs went UNDETERMINED


def _sg(v: np.ndarray, dt: float, window_s: float, deriv: int = 0) -> np.ndarray:
    win = max(7, int(round(window_s / dt)) | 1)
    win = min(win, (v.size - 1) | 1 if v.size % 2 == 0 else v.size)
    return savgol(v, win, 3, deriv, dt)


def prepare(df: pd.DataFrame, t_from=None, t_to=None) -> Prepared:
    for col, role in (("x", "position"), ("y", "position"), ("psi", "heading"), ("a_p", "port")):
        if col not in df.columns:
            flag = "--topic port=TOPIC (or --topic thrusters=TOPIC)" if col == "a_p" else f"--topic {role}=TOPIC"
            raise EstimationError(f"the log has no {'thruster commands' if col == 'a_p' else role} ({col}); "
                                  f"map it with {flag} or --column {col}=COLUMN")
    w = df
    if t_from is not None:
        w = w[w.t >= t_from]
    if t_to is not None:
        w = w[w.t <= t_to]
    ok = (np.isfinite(w.x) & np.isfinite(w.y) & np.isfinite(w.psi) & np.isfinite(w.a_p)).to_numpy()
    d = w[ok]
    if len(d) < 100:
        raise TooLittleData(f"only {len(d)} samples with position, heading and command; a fit needs a few minutes")
    t0 = d.t.to_numpy()
    # 10 Hz is enough for dynamics with time constants of a second or more (GPS is slower
    # still); a faster log is resampled, which halves the work of a 20 Hz one.
    dt = max(float(np.median(np.diff(t0))), 0.1)
    t = np.arange(t0[0], t0[-1], dt)
    # a grid sample inside a gap of the log (a GPS dropout) is interpolated across it, a
    # straight line no model follows: it is simulated through but not compared
    j = np.clip(np.searchsorted(t0, t, side="right"), 1, t0.size - 1)
    valid = (t0[j] - t0[j - 1]) <= GAP_S
    interp = lambda c: np.interp(t, t0, d[c].to_numpy(float))  # noqa: E731
    x, y = interp("x"), interp("y")
    psi = np.interp(t, t0, np.unwrap(d.psi.to_numpy(float)))
    # commands from every row that has one, with or without a position
    kc = np.isfinite(w.a_p.to_numpy(float))
    tk, raw_ap = w.t.to_numpy()[kc], w.a_p.to_numpy(float)[kc]
    raw_as = np.nan_to_num(w.a_s.to_numpy(float)[kc]) if "a_s" in w.columns else np.zeros_like(raw_ap)
    at = np.clip(np.searchsorted(tk, t, side="right") - 1, 0, None)
    a_p, a_s = raw_ap[at], raw_as[at]
    change = np.r_[True, (np.diff(raw_ap) != 0) | (np.diff(raw_as) != 0)]
    win = 2.5
    xs, ys, ps = _sg(x, dt, win), _sg(y, dt, win), _sg(psi, dt, win)
    sigma_pos = float(np.sqrt(np.mean(np.r_[(x - xs)[valid], (y - ys)[valid]] ** 2))) * 1.15 + 0.02
    sigma_psi = float(np.sqrt(np.mean((psi - ps)[valid] ** 2))) * 1.15 + math.radians(0.2)
    vn, ve = _sg(x, dt, win, 1), _sg(y, dt, win, 1)
    r = _sg(psi, dt, win, 1)
    measured = "u" in d.columns and "v" in d.columns and np.isfinite(d.u).mean() > 0.8
    if measured:
        u, v = _sg(interp("u"), dt, 1.0), _sg(interp("v"), dt, 1.0)
    else:
        c, s = np.cos(ps), np.sin(ps)
        u, v = c * vn + s * ve, -s * vn + c * ve
    du, dv, dr = _sg(u, dt, 1.5, 1), _sg(v, dt, 1.5, 1), _sg(r, dt, 1.5, 1)
    return Prepared(t, x, y, psi, a_p, a_s, u, v, r, du, dv, dr, dt, sigma_pos, sigma_psi, measured,
                    tk[change], raw_ap[change], raw_as[change], valid, xs, ys, ps, vn, ve)


def with_current(p: Prepared, current: tuple[float, float]) -> Prepared:
    """`p` with its derived body velocities relative to the water under `current` (N, E)."""
    if p.measured_uv or current == (0.0, 0.0):
        return p
    c, s = np.cos(p.ps), np.sin(p.ps)
    vn, ve = p.vn - current[0], p.ve - current[1]
    u, v = c * vn + s * ve, -s * vn + c * ve
    return dataclasses.replace(p, u=u, v=v, du=_sg(u, p.dt, 1.5, 1), dv=_sg(v, p.dt, 1.5, 1))


def equation_error(p: Prepared, K: float) -> VehicleParams:
    """NNLS on (4)+(5) for masses and surge/sway damping, then on (6) for m_r, yaw damping and L."""
    F = K * (np.abs(p.a_p) * p.a_p + np.abs(p.a_s) * p.a_s)
    Ft = K * (np.abs(p.a_p) * p.a_p - np.abs(p.a_s) * p.a_s)
    u, v, r = p.u, p.v, p.r
    w5 = np.std(F) / max(np.std(u * r), 1e-9) * 0.3
    A4 = np.column_stack([p.du, -v * r, u, np.abs(u) * u, 0 * u, 0 * u])
    A5 = np.column_stack([u * r, p.dv, 0 * u, 0 * u, v, np.abs(v) * v]) * w5
    A = np.vstack([A4, A5])
    b = np.r_[F, np.zeros_like(F)]
    th, _ = nnls(A, b)
    m_u, m_v, dxu, dxuu, dyv, dyvv = th
    if m_u <= 0 or m_v <= 0:
        raise ArithmeticError("equation error gave a non-positive mass")
    A6 = np.column_stack([p.dr, r, np.abs(r) * r, -Ft])
    b6 = (m_u - m_v) * u * v
    th6, _ = nnls(A6, b6)
    m_r, dnr, dnrr, L = th6
    if m_r <= 0 or L <= 0:
        raise ArithmeticError("equation error gave a non-positive inertia or arm")
    return VehicleParams(L=L, m_u=m_u, m_v=m_v, m_r=m_r, K=K, X_u=-max(dxu, FLOOR["X_u"]), X_uu=-max(dxuu, FLOOR["X_uu"]),
                         Y_v=-max(dyv, FLOOR["Y_v"]), Y_vv=-max(dyvv, FLOOR["Y_vv"]), N_r=-max(dnr, FLOOR["N_r"]),
                         N_rr=-max(dnrr, FLOOR["N_rr"]))


def _initial_current(p: Prepared) -> tuple[float, float]:
    phases = constant_phases(p.t, p.a_p, p.a_s)
    if phases:
        c = current_from_circles(p.t, p.x, p.y, p.psi, phases)
        if c is not None:
            return c.n, c.e
    return 0.0, 0.0


MAX_DELAY_S = 5.0  # a thruster lag or logging offset is a fraction of a second, never this
MAX_DELAY_SHARE = 0.02  # nor this share of the log
MIN_RADIUS_M = 0.05  # a vehicle that turns on a spot of 5 cm at its commands is a misread log


def _cluster_covariance(J: np.ndarray, res: np.ndarray, k_seg: int) -> np.ndarray:
    """The cluster-robust (sandwich) covariance of least-squares estimates, the segments as
    clusters (see fit())."""
    n = J.shape[1]
    try:
        bread = np.linalg.pinv(J.T @ J)
        scores = np.einsum("kmn,km->kn", J.reshape(k_seg, -1, n), res.reshape(k_seg, -1))
        meat = scores.T @ scores * (k_seg / max(k_seg - 1, 1))
        return bread @ meat @ bread
    except np.linalg.LinAlgError:
        return np.full((n, n), np.inf)


def _t_quantile(df: int) -> float:
    from .smoothing import t_quantile

    return t_quantile(0.975, max(df, 1))


@dataclass(frozen=True)
class CurrentFit:
    """A constant current (N, E) [m/s] with its 95 % CI, for a model held fixed."""

    current: tuple[float, float]
    current_ci: tuple[tuple[float, float], tuple[float, float]]
    command_delay: float
    segments: int


def fit_current(df: pd.DataFrame, params: VehicleParams, segment_s: float = 120.0, burn_s: float = 3.0,
                t_from=None, t_to=None) -> CurrentFit:
    """The current (and the command delay) that make a given model's open-loop run of the
    logged commands follow the log, the model held fixed: the last stage of `fit` with only
    those three unknowns. The current enters the kinematics (1)-(2) alone, after the
    simulation, so only the delay costs runs of the model."""
    p0 = prepare(df, t_from=t_from, t_to=t_to)
    cur0 = _initial_current(p0)
    prob = _WholeLog(with_current(p0, cur0), params.K, segment_s, burn_s, arm=params.L)
    base = prob.theta0(params, cur0)
    g = len(prob.free)
    free = [g, g + 1, g + 2]

    def full(z):
        th = base.copy()
        th[free] = z
        return th

    def fun(z):
        return prob.fun(full(z))

    def jac(z):
        th = full(z)
        step = 2e-3
        paths = prob.water_paths([th, th + np.eye(th.size)[g + 2] * step])
        cur = prob.unpack(th)[1]
        r0 = prob.residuals_from(paths[0], cur)
        J = np.empty((r0.size, 3))
        for k in range(2):
            dc = [cur[0], cur[1]]
            dc[k] += 1e-4
            J[:, k] = (prob.residuals_from(paths[0], tuple(dc)) - r0) / 1e-4
        J[:, 2] = (prob.residuals_from(paths[1], cur) - r0) / step
        return np.where(np.isfinite(J), J, 0.0)

    try:
        sol = least_squares(fun, base[free], jac=jac, method="lm", max_nfev=50, ftol=1e-10, xtol=1e-10)
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise ArithmeticError(f"the current fit failed: {exc}") from None
    k_seg = len(prob.idx)
    cov = _cluster_covariance(sol.jac, sol.fun, k_seg)
    q = _t_quantile(k_seg - 1)
    cn, ce, delay = (float(v) for v in sol.x)
    cn_se, ce_se = (math.hypot(math.sqrt(max(cov[i, i], 0.0)), CURRENT_MODEL_SD) for i in (0, 1))
    return CurrentFit((cn, ce), ((cn - q * cn_se, cn + q * cn_se), (ce - q * ce_se, ce + q * ce_se)), delay, k_seg)


def _scale_parameter(fix) -> tuple[str, float]:
    fix = dict(fix or {"K": MEDUSA.K})
    if len(fix) != 1:
        raise EstimationError("fix exactly one parameter to set the scale, e.g. K=0.0036")
    (fix_name, fix_value), = fix.items()
    if fix_name not in PARAM_NAMES or fix_name == "L":
        raise EstimationError(f"--fix {fix_name}: the scale is fixed by one of "
                              f"{', '.join(n for n in PARAM_NAMES if n != 'L')}")
    return fix_name, fix_value


def _last_stage(prob, x0, max_nfev):
    return least_squares(prob.fun, x0, jac=prob.jac, method="lm", max_nfev=max_nfev, ftol=1e-10, xtol=1e-10)


def _optimise(prob, restart, short, starts, warnings, progress=None):
    """(solution, converged). Three stages, each a least-squares problem on the same
    parameters:
    1. short segments, each restarted from the logged state: the turning geometry alone, the
       widest basin (from each of the best starts of a grid), but biased, because the logged
       velocities a segment starts from carry the position noise;
    2. the same short segments cut from one run through the whole log (no restarts, no
       bias), which moves the fit little and so converges quickly;
    3. long segments of that run, which resolve the slow drift, and so the current and the
       limit cycle: from the best of the short fits, and from the next best if a probe of it
       goes lower (a vehicle whose third grid start alone reached the truth's basin ended at
       chi-square 844,908 against 515,207 with two)."""
    try:
        shorts = []
        say = progress or (lambda msg: None)
        for k, th0 in enumerate(starts, 1):
            s1 = least_squares(restart.fun, th0, jac=restart.jac, method="lm", max_nfev=15, ftol=1e-8, xtol=1e-8)
            s2 = least_squares(short.fun, s1.x, jac=short.jac, method="lm", max_nfev=15, ftol=1e-8, xtol=1e-8)
            shorts.append(s2)
            say(f"short segments from start {k} of {len(starts)}: chi-square {2 * s2.cost:,.0f}")
        # the last stage from the best of the short fits, and a probe of PROBE_NFEV evaluations
        # from the next FINAL_STARTS - 1, carried on only if it gets below the first's end: the
        # short segments rank the basins, not always the minimum within them
        say("the whole log's long segments (the drift, the current and the limit cycle)")
        ranked = sorted(shorts, key=lambda s: s.cost)[:FINAL_STARTS]
        sol = _last_stage(prob, ranked[0].x, FINAL_NFEV)
        for s2 in ranked[1:]:
            probe = _last_stage(prob, s2.x, PROBE_NFEV)
            if probe.cost < sol.cost:
                say("a second start reached lower: carried on")
                end = probe if probe.success else _last_stage(prob, probe.x, FINAL_NFEV - PROBE_NFEV)
                sol = end if end.cost < sol.cost else sol
        if sol.success:
            return sol, True
        # Out of evaluations while creeping along a flat valley (the arm, a drag term near
        # zero)? Ten more: the residuals are in units of their noise, so the cost is half a
        # chi-square, and a gain below 1 (a change of chi-square by 2, less than the 1.4-sigma
        # step along one direction) is nothing the data can tell apart; the valley shows in
        # the standard errors.
        more = least_squares(prob.fun, sol.x, jac=prob.jac, method="lm", max_nfev=10, ftol=1e-10, xtol=1e-10)
        gain = sol.cost - more.cost
        converged = bool(more.success) or gain < 1.0
        sol = more if more.cost < sol.cost else sol
        if not converged:
            warnings.append(f"the optimiser was still creeping along a flat valley when it stopped: chi-square "
                            f"fell by {2 * gain:.1f} (of {2 * sol.cost:,.0f}) over its last 10 evaluations")
        return sol, converged
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise ArithmeticError(f"the output-error optimiser failed: {exc}") from None


def _covariances(prob, sol, params, fix_name):
    """(se of theta, standard errors by name, covariance of the parameters' logs).

    The cluster-robust (sandwich) covariance with the segments as clusters: residuals within
    a segment are correlated (GPS interpolated between fixes, the model's own small misfit
    over a turn), those of different segments hardly; the plain (J'J)^-1 s^2 with an AR(1)
    inflation gave intervals for the limit cycle that covered the truth in well under half
    of the trials."""
    cov = _cluster_covariance(sol.jac, sol.fun, len(prob.idx))
    se = np.sqrt(np.clip(np.diag(cov), 0, None))
    g = len(prob.free)
    G = prob.log_params_jacobian()
    log_cov = G @ cov[:g, :g] @ G.T
    se_log = np.sqrt(np.clip(np.diag(log_cov), 0, None))
    stderr = {name: abs(getattr(params, name)) * float(se_log[i]) for i, name in enumerate(prob.free)}
    if fix_name in prob.free:  # fixing the scale subtracts the fixed parameter's log from every other but L
        T = np.eye(g)
        kf = prob.free.index(fix_name)
        for i, name in enumerate(prob.free):
            if name != "L":
                T[i, kf] -= 1.0
        log_cov = T @ log_cov @ T.T
    return se, stderr, log_cov


def _unidentified(prob, sol, params, fix_name, stderr, warnings) -> None:
    """A parameter the optimiser drove to its clamp (|log| of 30: effectively 0 or infinite),
    or one the residuals do not depend on at all, has no standard error: the pseudo-inverse
    gives it a variance of 0, which printed "X_u -9.4e-14 ± 2.1e-27". Its interval is
    one-sided, bounded by what the data allow; said so instead of a number."""
    g = len(prob.free)
    cols = np.linalg.norm(sol.jac[:, :g], axis=0)
    unidentified = [name for i, name in enumerate(prob.free)
                    if name != fix_name and (abs(math.log(abs(getattr(params, name)))) > 29.0
                                             or not cols[i] > 1e-9 * max(float(cols.max()), 1e-300))]
    for name in unidentified:
        stderr[name] = math.nan
    if unidentified:
        def what(n):
            v = getattr(params, n)
            return f"{n} ({v:.3g}, " + ("at its bound" if abs(math.log(abs(v))) > 29.0 else "driven toward 0") + ")"
        warnings.append("the log cannot identify " + ", ".join(what(n) for n in unidentified) + ": its effect on the "
                        "motion is below what the log resolves, so it has no standard error; read it as an upper "
                        "bound on the term's size, with an interval reaching 0")
    poorly = [k for k in prob.free if k != fix_name and k not in unidentified
              and stderr.get(k, 0) > 0.5 * abs(getattr(params, k))]
    if poorly:
        warnings.append("the log does not excite the model enough to identify " + ", ".join(poorly) +
                        " (standard error above half the value); the limit cycle may still be well determined")


def _nrmse(prob, sol, cur) -> dict[str, float]:
    """NRMSE per channel, after each segment's rigid motion (the residuals the fit minimised)."""
    aligned = prob.aligned(prob.water_paths([sol.x])[0], cur)
    nrmse = {}
    for name, e, obs in (("x", aligned[:, 0], prob.obs_x), ("y", aligned[:, 1], prob.obs_y), ("psi", aligned[:, 2], None)):
        rng = float(np.ptp(obs[prob.w > 0])) if obs is not None else 2 * math.pi
        nrmse[name] = float(np.sqrt(np.sum(e**2) / max(prob.w.sum(), 1)) / rng) if rng > 0 else math.nan
    return nrmse


def _cycle_and_radius(params, levels, p, warnings):
    lc_json, radius = None, None
    if levels is not None and levels.lo > 0:
        try:
            lc = limit_cycle(params, levels.a0, levels.da)
            lc_json = {"a0": levels.a0, "da": levels.da, "delta_psi_deg": math.degrees(lc.delta_psi), "v_f": lc.v_f,
                       "period_s": lc.period}
            radius = equilibrium(params, levels.a0).radius
        except (ArithmeticError, ValueError) as exc:
            warnings.append(f"the fitted model has no limit cycle at a0={levels.a0:g}, da={levels.da:g}: {exc}")
    elif p.a_p.size:
        radius = equilibrium(params, float(np.median(p.a_p))).radius
    return lc_json, radius


def check_loadable(params) -> None:
    """A parameter the optimiser drove beyond any vehicle's (MAX_PARAM_MAGNITUDE) makes a model
    file no command can load: a fit of a random vehicle's three-pair trial put the arm L at
    1.7e8 m, where the Munk moment m_uv u v / L it carries is gone, and `levels` then refused
    the file `fit -o` had just written. `fit -o` refuses to write it (TooLittleData)."""
    from sim.params import MAX_PARAM_MAGNITUDE

    for name, v in params.to_dict().items():
        if not abs(v) <= MAX_PARAM_MAGNITUDE:
            hint = ("give the arm from the geometry with --arm M" if name == "L" else
                    "fix the scale by another parameter with --fix, or fit a longer log")
            raise TooLittleData(f"the fit drove {name} to {v:.3g}, beyond any vehicle's ({MAX_PARAM_MAGNITUDE:g} in SI): "
                                f"the log cannot identify it; {hint}")


def _check_plausible(delay, radius, p, warnings) -> None:
    span = float(p.t[-1] - p.t[0]) if p.t.size else 0.0
    if abs(delay) > max(MAX_DELAY_S, MAX_DELAY_SHARE * span) or (radius is not None and not radius > MIN_RADIUS_M):
        why = (f"puts the commands {delay:,.2f} s after they are logged, in a {span:.0f} s log"
               if abs(delay) > max(MAX_DELAY_S, MAX_DELAY_SHARE * span) else
               f"gives a turning radius of {radius:.3f} m")
        raise TooLittleData(f"the fitted model {why}: the logged commands do not drive this motion (commands in "
                            "another unit than percent, the wrong channels, or a log of another vehicle); no model "
                            "to trust from this log")
    if abs(delay) > 0.3:
        warnings.append(f"the commands act {delay:.2f} s after they are logged (thruster lag or clock offset)")


def fit(df: pd.DataFrame, fix: dict[str, float] | None = None, segment_s: float = 120.0, burn_s: float = 3.0,
        t_from=None, t_to=None, initial: VehicleParams | None = None, arm: float | None = None,
        progress=None) -> Fit:
    """Fit VehicleParams, a constant current (V_N, V_E) and the command delay to a log.

    The thruster arm L is fitted (it is felt only through the m_uv u v term of (6), so it is
    the least well determined parameter; the yaw parameters are fitted per unit arm so that
    it moves alone), or held at `arm` [m] when the geometry is known.
    Stages: the log prepared, the starting candidates (equation error and a grid), the
    output-error optimisation, the covariance, the scale fixed, the checks."""
    fix_name, fix_value = _scale_parameter(fix)
    warnings: list[str] = []
    K = MEDUSA.K
    p0 = prepare(df, t_from=t_from, t_to=t_to)
    cur0 = _initial_current(p0)
    p = with_current(p0, cur0)
    levels = command_levels(p.a_p[p.a_s == 0]) if np.any(p.a_s == 0) else None
    if levels is None and np.ptp(p.a_p) == 0:
        warnings.append("the command never changes: only a turning circle is excited, the fit is poorly determined")
    if arm is not None and not (arm > 0 and math.isfinite(arm)):
        raise EstimationError(f"--arm {arm}: the thruster arm is a positive length in metres")
    prob = _WholeLog(p, K, segment_s, burn_s, arm)
    start = initial or MEDUSA
    candidates = [start if arm is None else dataclasses.replace(start, L=arm)]
    try:
        candidates.append(dataclasses.replace(equation_error(p, K), L=arm if arm is not None else start.L))
    except (ArithmeticError, ValueError) as exc:
        warnings.append(f"equation-error step failed ({exc}); started from MEDUSA's parameters")
    restart = _Restarts(p, K, min(20.0, segment_s), burn_s, arm)
    short = _WholeLog(p, K, min(20.0, segment_s), burn_s, arm)
    sol, converged = _optimise(prob, restart, short, _grid_starts(restart, candidates, cur0), warnings, progress)
    params, cur, delay = prob.unpack(sol.x)
    se, stderr, log_cov = _covariances(prob, sol, params, fix_name)
    # the scale fixed by the chosen parameter (all but L scale together); K = 0.0036 is the fit's own
    scale = abs(fix_value / getattr(params, fix_name))  # damping may be given by magnitude
    if scale != 1.0:
        params = params.scaled(**{k: scale for k in PARAM_NAMES if k != "L"})
        stderr = {k: v * scale for k, v in stderr.items()}
    stderr["K"] = 0.0
    stderr[fix_name] = 0.0
    stderr.setdefault("L", 0.0)  # held
    q = _t_quantile(len(prob.idx) - 1)  # as many independent pieces as segments
    # The current's statistical error is a few mm/s; over 20 random vehicles the estimate
    # also carried a systematic part of up to 1.6 mm/s that no spread of the residuals
    # shows (the sandwich interval covered N 85 %, E 80 %): counted as 0.7 mm/s (1 sd) at
    # first. Over 40 more vehicles from three-pair trials (bench_levels_coverage, vehicles
    # 30000+ and 40000+) that still covered 85 %, five misses just outside (1.4-3.7 mm/s, at
    # 2.0-2.3 half-widths): 1.0 mm/s covers them, checked on 20 other vehicles (50000+).
    g = len(prob.free)
    cn_se, ce_se = (math.hypot(float(se[i]), CURRENT_MODEL_SD) for i in (g, g + 1))
    _unidentified(prob, sol, params, fix_name, stderr, warnings)
    nrmse = _nrmse(prob, sol, cur)
    lc_json, radius = _cycle_and_radius(params, levels, p, warnings)
    _check_plausible(delay, radius, p, warnings)
    try:
        check_loadable(params)
    except TooLittleData as exc:
        warnings.append(str(exc))
    return Fit(
        params=params, param_stderr=stderr, scale_fixed_by={fix_name: fix_value},
        current=cur, current_ci=((cur[0] - q * cn_se, cur[0] + q * cn_se), (cur[1] - q * ce_se, cur[1] + q * ce_se)),
        command_delay=delay, limit_cycle=lc_json, turning_radius=radius, nrmse=nrmse, converged=converged,
        message=str(sol.message), segments=len(prob.idx), warnings=warnings,
        # with its degrees of freedom: as many independent pieces as segments, less one (the
        # cluster-robust covariance from few clusters is itself uncertain; levels draws from a t)
        param_log_cov={"names": list(prob.free), "matrix": log_cov.tolist(), "dof": max(len(prob.idx) - 1, 1)},
    )
