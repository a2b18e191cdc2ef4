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
from scipy.signal import savgol_filter

from sim import MEDUSA, PARAM_NAMES, CommandLaw, Scenario, VehicleParams, equilibrium, limit_cycle, simulate_batch

from .current import constant_phases, current_from_circles
from .errors import EstimationError, TooLittleData
from .spiral import command_levels, wrap

# Free parameters of the output-error step, as logs of their magnitudes.
FREE = ("m_u", "m_v", "m_r", "X_u", "X_uu", "Y_v", "Y_vv", "N_r", "N_rr")
SIGNS = {"X_u": -1, "X_uu": -1, "Y_v": -1, "Y_vv": -1, "N_r": -1, "N_rr": -1}
FLOOR = {"X_u": 1e-4, "Y_v": 1e-3, "N_r": 1e-4, "X_uu": 1e-3, "Y_vv": 1e-3, "N_rr": 1e-4}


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

    def to_json(self) -> dict:
        return {
            "params": self.params.to_dict(),
            "param_stderr": self.param_stderr,
            "scale_fixed_by": self.scale_fixed_by,  # and L, the arm, is held as geometry
            "current": {"n": self.current[0], "e": self.current[1]},
            "current_ci": {"n": list(self.current_ci[0]), "e": list(self.current_ci[1])},
            "limit_cycle": self.limit_cycle,
            "nrmse": self.nrmse,
            "warnings": list(self.warnings),
        }


@dataclass
class Prepared:
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    psi: np.ndarray
    a_p: np.ndarray
    a_s: np.ndarray
    u: np.ndarray
    v: np.ndarray
    r: np.ndarray
    du: np.ndarray
    dv: np.ndarray
    dr: np.ndarray
    dt: float
    sigma_pos: float
    sigma_psi: float
    measured_uv: bool


def _sg(v: np.ndarray, dt: float, window_s: float, deriv: int = 0) -> np.ndarray:
    win = max(7, int(round(window_s / dt)) | 1)
    win = min(win, (v.size - 1) | 1 if v.size % 2 == 0 else v.size)
    return savgol_filter(v, win, 3, deriv=deriv, delta=dt)


def prepare(df: pd.DataFrame, current0=(0.0, 0.0), t_from=None, t_to=None) -> Prepared:
    for col, role in (("x", "position"), ("y", "position"), ("psi", "heading"), ("a_p", "port")):
        if col not in df.columns:
            flag = "--topic port=TOPIC (or --topic thrusters=TOPIC)" if col == "a_p" else f"--topic {role}=TOPIC"
            raise EstimationError(f"the log has no {'thruster commands' if col == 'a_p' else role} ({col}); "
                                  f"map it with {flag} or --column {col}=COLUMN")
    d = df
    if t_from is not None:
        d = d[d.t >= t_from]
    if t_to is not None:
        d = d[d.t <= t_to]
    ok = np.isfinite(d.x) & np.isfinite(d.y) & np.isfinite(d.psi) & np.isfinite(d.a_p)
    d = d[ok.to_numpy()]
    if len(d) < 100:
        raise TooLittleData(f"only {len(d)} samples with position, heading and command; a fit needs a few minutes")
    t0 = d.t.to_numpy()
    # 10 Hz is enough for dynamics with time constants of a second or more (GPS is slower
    # still); a faster log is resampled, which halves the work of a 20 Hz one.
    dt = max(float(np.median(np.diff(t0))), 0.1)
    t = np.arange(t0[0], t0[-1], dt)
    interp = lambda c: np.interp(t, t0, d[c].to_numpy(float))  # noqa: E731
    held = lambda c: d[c].to_numpy(float)[np.clip(np.searchsorted(t0, t, side="right") - 1, 0, None)]  # noqa: E731
    x, y = interp("x"), interp("y")
    psi = np.interp(t, t0, np.unwrap(d.psi.to_numpy(float)))
    a_p = held("a_p")
    a_s = np.nan_to_num(held("a_s")) if "a_s" in d.columns else np.zeros_like(a_p)
    win = 2.5
    xs, ys, ps = _sg(x, dt, win), _sg(y, dt, win), _sg(psi, dt, win)
    sigma_pos = float(np.sqrt(np.mean(np.r_[x - xs, y - ys] ** 2))) * 1.15 + 0.02
    sigma_psi = float(np.sqrt(np.mean((psi - ps) ** 2))) * 1.15 + math.radians(0.2)
    xd, yd = _sg(x, dt, win, 1) - current0[0], _sg(y, dt, win, 1) - current0[1]
    r = _sg(psi, dt, win, 1)
    c, s = np.cos(ps), np.sin(ps)
    measured = "u" in d.columns and "v" in d.columns and np.isfinite(d.u).mean() > 0.8
    if measured:
        u, v = _sg(interp("u"), dt, 1.0), _sg(interp("v"), dt, 1.0)
    else:
        u, v = c * xd + s * yd, -s * xd + c * yd
    du, dv, dr = _sg(u, dt, 1.5, 1), _sg(v, dt, 1.5, 1), _sg(r, dt, 1.5, 1)
    return Prepared(t, x, y, psi, a_p, a_s, u, v, r, du, dv, dr, dt, sigma_pos, sigma_psi, measured)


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


class _Problem:
    """Residuals of the output-error fit over segments, simulated in one parallel batch."""

    def __init__(self, p: Prepared, K: float, segment_s: float, burn_s: float, arm: float = MEDUSA.L):
        self.p, self.K, self.arm = p, K, arm
        n_seg = int((p.t[-1] - p.t[0]) // segment_s)
        if n_seg < 1:
            n_seg, segment_s = 1, float(p.t[-1] - p.t[0])
        self.segment_s = segment_s
        self.starts = p.t[0] + segment_s * np.arange(n_seg)
        self.i0 = np.searchsorted(p.t, self.starts)
        self.n_out = int(round(segment_s / p.dt))
        self.burn = int(round(burn_s / p.dt))
        idx = self.i0[:, None] + np.arange(self.n_out + 1)[None, :]
        self.idx = np.clip(idx, 0, p.t.size - 1)
        self.obs_x, self.obs_y, self.obs_psi = p.x[self.idx], p.y[self.idx], p.psi[self.idx]
        change = np.r_[True, (np.diff(p.a_p) != 0) | (np.diff(p.a_s) != 0)]
        self.cmd_t, self.cmd_ap, self.cmd_as = p.t[change], p.a_p[change], p.a_s[change]
        ps = _sg(p.psi, p.dt, 2.5)
        self.start_state = [(float(_sg(p.x, p.dt, 2.5)[i]), float(_sg(p.y, p.dt, 2.5)[i]), float(ps[i])) for i in self.i0]
        self.start_nu = [(float(p.u[i]), float(p.v[i]), float(p.r[i])) for i in self.i0]

    N_GLOBAL = len(FREE) + 3  # parameters, current (N, E), command delay

    def theta0(self, vp: VehicleParams, cur: tuple[float, float]) -> np.ndarray:
        return np.r_[[math.log(abs(getattr(vp, n))) for n in FREE], cur[0], cur[1], 0.0]

    def unpack(self, th: np.ndarray) -> tuple[VehicleParams, tuple[float, float], float]:
        vals = {name: SIGNS.get(name, 1) * math.exp(min(v, 30.0)) for name, v in zip(FREE, th[:len(FREE)])}
        g = len(FREE)
        return VehicleParams(K=self.K, L=self.arm, **vals), (float(th[g]), float(th[g + 1])), float(th[g + 2])

    def scenarios(self, th: np.ndarray) -> list[Scenario]:
        params, cur, delay = self.unpack(th)
        law = CommandLaw(self.cmd_t - delay, self.cmd_ap, self.cmd_as)
        return [Scenario(params, law, start=s0, nu0=nu, current=cur, t0=float(self.p.t[i]))
                for s0, nu, i in zip(self.start_state, self.start_nu, self.i0)]

    def residuals_from(self, out: np.ndarray) -> np.ndarray:
        """Weighted position and heading residuals, segment by segment, after the best rigid
        motion of each simulated segment (variable projection).

        Each segment starts from the logged state, whose noise would otherwise dominate:
        errors in its start position, heading and velocities leave the path offset and
        rotated. The optimal translation and rotation (2-D Procrustes, with the heading
        residuals in the same least-squares sense) are solved in closed form per segment."""
        sl = slice(self.burn, None)
        sx, sy, sp = out[:, sl, 1], out[:, sl, 2], out[:, sl, 3]
        ox, oy, op = self.obs_x[:, sl], self.obs_y[:, sl], self.obs_psi[:, sl]
        ax, ay = sx - sx.mean(axis=1, keepdims=True), sy - sy.mean(axis=1, keepdims=True)
        bx, by = ox - ox.mean(axis=1, keepdims=True), oy - oy.mean(axis=1, keepdims=True)
        wp = 1.0 / self.p.sigma_pos**2
        wh = 1.0 / self.p.sigma_psi**2
        e = wrap(sp - op)
        sc = np.sum(ax * bx + ay * by, axis=1) * wp
        ss = np.sum(ax * by - ay * bx, axis=1) * wp
        th = np.arctan2(ss, sc)
        n = e.shape[1]
        for _ in range(4):  # Newton on f(th) = -2(sc cos th + ss sin th) + wh sum (th + e)^2
            g = 2 * (sc * np.sin(th) - ss * np.cos(th)) + 2 * wh * (n * th + e.sum(axis=1))
            h = 2 * (sc * np.cos(th) + ss * np.sin(th)) + 2 * wh * n
            th = th - g / np.where(h > 0, h, 1.0)
        c, s_ = np.cos(th)[:, None], np.sin(th)[:, None]
        rx = (c * ax - s_ * ay) - bx
        ry = (s_ * ax + c * ay) - by
        rp = wrap(e + th[:, None])
        return np.concatenate([rx / self.p.sigma_pos, ry / self.p.sigma_pos, rp / self.p.sigma_psi], axis=1).ravel()

    def run(self, thetas: list[np.ndarray]) -> np.ndarray:
        sc = [s for th in thetas for s in self.scenarios(th)]
        res = simulate_batch(sc, self.n_out * self.p.dt, controller_rate=None, dt=min(0.1, self.p.dt),
                             output_rate=1.0 / self.p.dt, max_events=1)
        k = len(self.i0)
        return res.out.reshape(len(thetas), k, res.out.shape[1], res.out.shape[2])

    def fun(self, th):
        r = self.residuals_from(self.run([th])[0])
        return np.where(np.isfinite(r), r, 1e3)

    def jac(self, th):
        """Forward differences, every perturbed run in one parallel batch."""
        steps = 1e-4 * np.maximum(1.0, np.abs(th))
        steps[-1] = 2e-3  # command delay [s]
        thetas = [th] + [th + np.eye(th.size)[i] * steps[i] for i in range(th.size)]
        outs = self.run(thetas)
        base = self.residuals_from(outs[0])
        J = np.empty((base.size, th.size))
        for i in range(th.size):
            J[:, i] = (self.residuals_from(outs[i + 1]) - base) / steps[i]
        return np.where(np.isfinite(J), J, 0.0)


GROUPS = {"surge": ("m_u", "X_u", "X_uu"), "sway": ("m_v", "Y_v", "Y_vv"), "yaw": ("m_r", "N_r", "N_rr")}
FACTORS = (0.5, 0.71, 1.0, 1.41, 2.0)


def _grid_starts(short: "_Problem", candidates: list[VehicleParams], cur0, keep: int = 2) -> list[np.ndarray]:
    """Starting points for the output error: each candidate with its surge, sway and yaw
    parameter groups scaled by factors of 0.5 to 2 (125 variants, costed in one batch);
    the `keep` cheapest. A vehicle far from MEDUSA otherwise lands in a wrong minimum."""
    import itertools

    thetas = []
    for c in candidates:
        base = short.theta0(c, cur0)
        for fs in itertools.product(FACTORS, repeat=3):
            th = base.copy()
            for f, names in zip(fs, GROUPS.values()):
                for n in names:
                    th[FREE.index(n)] += math.log(f)
            thetas.append(th)
    costs = []
    for i in range(0, len(thetas), 64):
        outs = short.run(thetas[i:i + 64])
        for out in outs:
            r = short.residuals_from(out)
            costs.append(float(np.sum(np.where(np.isfinite(r), r, 1e3) ** 2)))
    order = np.argsort(costs)
    return [thetas[i] for i in order[:keep]]


def _initial_current(df, p: Prepared) -> tuple[float, float]:
    phases = constant_phases(p.t, p.a_p, p.a_s)
    if phases:
        c = current_from_circles(p.t, p.x, p.y, p.psi, phases)
        if c is not None:
            return c.n, c.e
    return 0.0, 0.0


def fit(df: pd.DataFrame, fix: dict[str, float] | None = None, segment_s: float = 120.0, burn_s: float = 3.0,
        t_from=None, t_to=None, initial: VehicleParams | None = None, arm: float = MEDUSA.L) -> Fit:
    """Fit VehicleParams, a constant current (V_N, V_E) and the command delay to a log.

    The thruster arm L [m] is geometry and is held at `arm`: with K fixed, L scales the
    torque, and (6) is all but unchanged when L, m_r, N_r and N_rr scale together (only the
    small m_uv u v term tells them apart), so freeing L only lets the fit wander along that
    valley. A wrong L is absorbed by m_r, N_r, N_rr with nearly the same trajectories."""
    fix = dict(fix or {"K": MEDUSA.K})
    if len(fix) != 1:
        raise EstimationError("fix exactly one parameter to set the scale, e.g. K=0.0036")
    (fix_name, fix_value), = fix.items()
    if fix_name not in PARAM_NAMES or fix_name == "L":
        raise EstimationError(f"--fix {fix_name}: the scale is fixed by one of "
                              f"{', '.join(n for n in PARAM_NAMES if n != 'L')}")
    warnings: list[str] = []
    K = MEDUSA.K
    p0 = prepare(df, t_from=t_from, t_to=t_to)
    cur0 = _initial_current(df, p0)
    p = prepare(df, current0=cur0, t_from=t_from, t_to=t_to) if cur0 != (0.0, 0.0) else p0
    levels = command_levels(p.a_p[p.a_s == 0]) if np.any(p.a_s == 0) else None
    if levels is None and np.ptp(p.a_p) == 0:
        warnings.append("the command never changes: only a turning circle is excited, the fit is poorly determined")
    prob = _Problem(p, K, segment_s, burn_s, arm)
    candidates = [dataclasses.replace(initial or MEDUSA, L=arm)]
    try:
        candidates.append(dataclasses.replace(equation_error(p, K), L=arm))
    except (ArithmeticError, ValueError) as exc:
        warnings.append(f"equation-error step failed ({exc}); started from MEDUSA's parameters")

    # Short segments first: the turning geometry alone, a wide basin; then long ones, where
    # the slow drift (and so the current and the limit cycle) is resolved.
    short = _Problem(p, K, min(20.0, segment_s), burn_s, arm)
    starts = _grid_starts(short, candidates, cur0)
    try:
        best = None
        for th0 in starts:
            s1 = least_squares(short.fun, th0, jac=short.jac, method="lm", max_nfev=30, ftol=1e-8, xtol=1e-8)
            if best is None or s1.cost < best.cost:
                best = s1
        sol = least_squares(prob.fun, best.x, jac=prob.jac, method="lm", max_nfev=40, ftol=1e-10, xtol=1e-10)
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise ArithmeticError(f"the output-error optimiser failed: {exc}") from None
    params, cur, delay = prob.unpack(sol.x)
    if not sol.success:
        warnings.append(f"the optimiser stopped before converging ({sol.message})")
    # Standard errors from the Jacobian, inflated for serially correlated residuals.
    J = sol.jac
    res = sol.fun
    m, n = J.shape
    s2 = float(res @ res) / max(m - n, 1)
    rho = float(np.corrcoef(res[:-1], res[1:])[0, 1]) if res.size > 3 else 0.0
    inflate = (1 + max(rho, 0)) / (1 - min(max(rho, 0), 0.99))
    try:
        cov = np.linalg.pinv(J.T @ J) * s2 * inflate
    except np.linalg.LinAlgError:
        cov = np.full((n, n), np.inf)
    se = np.sqrt(np.clip(np.diag(cov), 0, None))
    stderr = {name: abs(getattr(params, name)) * float(se[i]) for i, name in enumerate(FREE)}
    # Fix the scale by the chosen parameter (all but L scale together); K = 0.0036 is the fit's own.
    scale = abs(fix_value / getattr(params, fix_name))  # damping may be given by magnitude
    if scale != 1.0:
        params = params.scaled(**{k: scale for k in PARAM_NAMES if k != "L"})
        stderr = {k: v * scale for k, v in stderr.items()}
    stderr["K"] = 0.0
    stderr[fix_name] = 0.0
    stderr["L"] = 0.0
    from scipy.stats import t as student

    q = float(student.ppf(0.975, max(m - n, 1)))
    g = len(FREE)
    cn_se, ce_se = float(se[g]), float(se[g + 1])
    poorly = [k for k in FREE if k != fix_name and stderr.get(k, 0) > 0.5 * abs(getattr(params, k))]
    if poorly:
        warnings.append("the log does not excite the model enough to identify " + ", ".join(poorly) +
                        " (standard error above half the value); the limit cycle may still be well determined")
    # NRMSE per channel.
    sim_out = prob.run([sol.x])[0]
    sl = slice(prob.burn, None)
    nrmse = {}
    for name, col, obs in (("x", 1, prob.obs_x), ("y", 2, prob.obs_y), ("psi", 3, prob.obs_psi)):
        e = sim_out[:, sl, col] - obs[:, sl]
        if name == "psi":
            e = wrap(e)
        rng = float(np.ptp(obs[:, sl])) if name != "psi" else 2 * math.pi
        nrmse[name] = float(np.sqrt(np.mean(e**2)) / rng) if rng > 0 else math.nan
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
    if abs(delay) > 0.3:
        warnings.append(f"the commands act {delay:.2f} s after they are logged (thruster lag or clock offset)")
    return Fit(
        params=params, param_stderr=stderr, scale_fixed_by={fix_name: fix_value},
        current=cur, current_ci=((cur[0] - q * cn_se, cur[0] + q * cn_se), (cur[1] - q * ce_se, cur[1] + q * ce_se)),
        command_delay=delay, limit_cycle=lc_json, turning_radius=radius, nrmse=nrmse, converged=bool(sol.success),
        message=str(sol.message), segments=len(prob.i0), warnings=warnings,
    )
