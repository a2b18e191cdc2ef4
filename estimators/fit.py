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
    # the commands as logged: the instants they change and the values from then on (exact
    # times, not rounded to the resampled grid: a 0.1 s error in a switch is a degree of yaw)
    cmd_t: np.ndarray
    cmd_ap: np.ndarray
    cmd_as: np.ndarray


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
    raw_ap = d.a_p.to_numpy(float)
    raw_as = np.nan_to_num(d.a_s.to_numpy(float)) if "a_s" in d.columns else np.zeros_like(raw_ap)
    change = np.r_[True, (np.diff(raw_ap) != 0) | (np.diff(raw_as) != 0)]
    return Prepared(t, x, y, psi, a_p, a_s, u, v, r, du, dv, dr, dt, sigma_pos, sigma_psi, measured,
                    t0[change], raw_ap[change], raw_as[change])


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


def _align(sx, sy, sp, ox, oy, op, tt, cur, sigma_pos, sigma_psi):
    """Residuals (north, east, heading) of simulated paths through the water (sx, sy, sp;
    segments by samples) against observed ones, after each segment's best rigid motion:
    2-D Procrustes with the heading residuals in the same weighted least-squares sense, the
    current's drift cur*tt (fixed in the world frame) added after the rotation."""
    ax, ay = sx - sx.mean(axis=1, keepdims=True), sy - sy.mean(axis=1, keepdims=True)
    dt_c = tt - tt.mean(axis=1, keepdims=True)
    bx = ox - ox.mean(axis=1, keepdims=True) - cur[0] * dt_c
    by = oy - oy.mean(axis=1, keepdims=True) - cur[1] * dt_c
    wp, wh = 1.0 / sigma_pos**2, 1.0 / sigma_psi**2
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
    return (c * ax - s_ * ay) - bx, (s_ * ax + c * ay) - by, wrap(e + th[:, None])


class _Problem:
    """Residuals of the output-error fit: one open-loop run of the logged commands through the
    whole log, compared with the log segment by segment after each segment's best rigid motion.

    The body velocities (u, v, r) of (4)-(6) depend on the commands alone, not on where the
    vehicle is or where it points, and they forget their initial value within seconds. So
    they are simulated once through the whole log from its first state: no segment starts
    from a velocity derived from noisy positions (which biased the drift, and so V_f). What
    the integration of a slightly wrong model accumulates, the pose, is taken out per
    segment: the optimal translation and rotation of the path through the water (2-D
    Procrustes, with the heading residuals in the same least-squares sense), in closed form.
    The current's drift is fixed in the world frame and is added after the rotation."""

    def __init__(self, p: Prepared, K: float, segment_s: float, burn_s: float, arm: float = MEDUSA.L):
        self.p, self.K, self.arm = p, K, arm
        span = float(p.t[-1] - p.t[0])
        self.burn = int(round(burn_s / p.dt))  # the first state's error dies out in the burn
        usable = span - burn_s
        n_seg = int(usable // segment_s)
        if n_seg < 1:
            n_seg, segment_s = 1, usable
        self.segment_s = segment_s
        self.n_t = p.t.size
        self.i0 = self.burn + int(round(segment_s / p.dt)) * np.arange(n_seg)
        n_len = int(round(segment_s / p.dt))
        self.idx = np.clip(self.i0[:, None] + np.arange(n_len)[None, :], 0, self.n_t - 1)
        self.obs_x, self.obs_y, self.obs_psi = p.x[self.idx], p.y[self.idx], p.psi[self.idx]
        self.tt = p.t[self.idx] - p.t[self.idx[:, :1]]
        self.cmd_t, self.cmd_ap, self.cmd_as = p.cmd_t, p.cmd_ap, p.cmd_as
        self.nu0 = (float(p.u[0]), float(p.v[0]), float(p.r[0]))

    N_GLOBAL = len(FREE) + 3  # parameters, current (N, E), command delay
    CURRENT = slice(len(FREE), len(FREE) + 2)

    def theta0(self, vp: VehicleParams, cur: tuple[float, float]) -> np.ndarray:
        return np.r_[[math.log(abs(getattr(vp, n))) for n in FREE], cur[0], cur[1], 0.0]

    def unpack(self, th: np.ndarray) -> tuple[VehicleParams, tuple[float, float], float]:
        vals = {name: SIGNS.get(name, 1) * math.exp(min(v, 30.0)) for name, v in zip(FREE, th[:len(FREE)])}
        g = len(FREE)
        return VehicleParams(K=self.K, L=self.arm, **vals), (float(th[g]), float(th[g + 1])), float(th[g + 2])

    def scenario(self, th: np.ndarray) -> Scenario:
        params, _, delay = self.unpack(th)
        law = CommandLaw(self.cmd_t - delay, self.cmd_ap, self.cmd_as)
        return Scenario(params, law, start=(0.0, 0.0, float(self.p.psi[0])), nu0=self.nu0, t0=float(self.p.t[0]))

    def aligned(self, out: np.ndarray, cur: tuple[float, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unweighted residuals (north, east, heading), each (segments, samples), of the
        whole-log run `out` (samples, columns) after each segment's best rigid motion."""
        return _align(out[self.idx, 1], out[self.idx, 2], out[self.idx, 3], self.obs_x, self.obs_y, self.obs_psi,
                      self.tt, cur, self.p.sigma_pos, self.p.sigma_psi)

    def residuals_from(self, out: np.ndarray, cur: tuple[float, float]) -> np.ndarray:
        rx, ry, rp = self.aligned(out, cur)
        r = np.concatenate([rx / self.p.sigma_pos, ry / self.p.sigma_pos, rp / self.p.sigma_psi], axis=1).ravel()
        return np.where(np.isfinite(r), r, 1e3)

    def run(self, thetas: list[np.ndarray]) -> np.ndarray:
        """Whole-log runs, (len(thetas), samples, columns), in one parallel batch."""
        res = simulate_batch([self.scenario(th) for th in thetas], float(self.p.t[-1] - self.p.t[0]),
                             controller_rate=None, dt=min(0.1, self.p.dt), output_rate=1.0 / self.p.dt, max_events=1)
        out = res.out[:, :self.n_t]
        if out.shape[1] < self.n_t:  # the grid's last sample fell just short: hold it
            out = np.concatenate([out, np.repeat(out[:, -1:], self.n_t - out.shape[1], axis=1)], axis=1)
        return out

    def fun(self, th):
        return self.residuals_from(self.run([th])[0], self.unpack(th)[1])

    def jac(self, th):
        """Forward differences, every perturbed run in one parallel batch (the current needs
        no run of its own: it enters after the simulation)."""
        steps = 1e-4 * np.maximum(1.0, np.abs(th))
        steps[-1] = 2e-3  # command delay [s]
        cur_i = set(range(th.size)[self.CURRENT])
        sim_i = [i for i in range(th.size) if i not in cur_i]
        thetas = [th] + [th + np.eye(th.size)[i] * steps[i] for i in sim_i]
        outs = self.run(thetas)
        cur = self.unpack(th)[1]
        base = self.residuals_from(outs[0], cur)
        J = np.empty((base.size, th.size))
        for k, i in enumerate(sim_i):
            J[:, i] = (self.residuals_from(outs[k + 1], cur) - base) / steps[i]
        for i in cur_i:
            c2 = self.unpack(th + np.eye(th.size)[i] * steps[i])[1]
            J[:, i] = (self.residuals_from(outs[0], c2) - base) / steps[i]
        return np.where(np.isfinite(J), J, 0.0)


class _RestartProblem:
    """Short segments, each started from the logged state: the basin finder."""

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
        self.cmd_t, self.cmd_ap, self.cmd_as = p.cmd_t, p.cmd_ap, p.cmd_as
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

    def residuals_from(self, out: np.ndarray, cur: tuple[float, float]) -> np.ndarray:
        """As _Problem's, each segment's simulation (which carries the current) re-expressed
        as the path through the water first."""
        sl = slice(self.burn, None)
        tt = out[:, sl, 0] - out[:, sl.start:sl.start + 1, 0]
        water = out[:, sl].copy()
        water[:, :, 1] -= cur[0] * tt
        water[:, :, 2] -= cur[1] * tt
        rx, ry, rp = _align(water[:, :, 1], water[:, :, 2], water[:, :, 3], self.obs_x[:, sl], self.obs_y[:, sl],
                            self.obs_psi[:, sl], tt, cur, self.p.sigma_pos, self.p.sigma_psi)
        r = np.concatenate([rx / self.p.sigma_pos, ry / self.p.sigma_pos, rp / self.p.sigma_psi], axis=1).ravel()
        return np.where(np.isfinite(r), r, 1e3)

    def run(self, thetas: list[np.ndarray]) -> np.ndarray:
        sc = [s for th in thetas for s in self.scenarios(th)]
        res = simulate_batch(sc, self.n_out * self.p.dt, controller_rate=None, dt=min(0.1, self.p.dt),
                             output_rate=1.0 / self.p.dt, max_events=1)
        k = len(self.i0)
        return res.out.reshape(len(thetas), k, res.out.shape[1], res.out.shape[2])

    def fun(self, th):
        return self.residuals_from(self.run([th])[0], self.unpack(th)[1])

    def jac(self, th):
        """Forward differences, every perturbed run in one parallel batch."""
        steps = 1e-4 * np.maximum(1.0, np.abs(th))
        steps[-1] = 2e-3  # command delay [s]
        thetas = [th] + [th + np.eye(th.size)[i] * steps[i] for i in range(th.size)]
        outs = self.run(thetas)
        base = self.residuals_from(outs[0], self.unpack(th)[1])
        J = np.empty((base.size, th.size))
        for i in range(th.size):
            J[:, i] = (self.residuals_from(outs[i + 1], self.unpack(thetas[i + 1])[1]) - base) / steps[i]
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
        for th, out in zip(thetas[i:i + 64], outs):
            costs.append(float(np.sum(short.residuals_from(out, short.unpack(th)[1]) ** 2)))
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

    # Three stages, each a least-squares problem on the same parameters:
    # 1. short segments, each restarted from the logged state: the turning geometry alone,
    #    the widest basin (from the best of a grid of starts), but biased, because the
    #    logged velocities a segment starts from carry the position noise;
    # 2. the same short segments cut from one run through the whole log (no restarts, no
    #    bias), which moves the fit little and so converges quickly;
    # 3. long segments of that run, which resolve the slow drift, and so the current and
    #    the limit cycle, from the better of the two candidates.
    restart = _RestartProblem(p, K, min(20.0, segment_s), burn_s, arm)
    short = _Problem(p, K, min(20.0, segment_s), burn_s, arm)
    starts = _grid_starts(restart, candidates, cur0)
    try:
        best = None
        for th0 in starts:
            s1 = least_squares(restart.fun, th0, jac=restart.jac, method="lm", max_nfev=15, ftol=1e-8, xtol=1e-8)
            s2 = least_squares(short.fun, s1.x, jac=short.jac, method="lm", max_nfev=15, ftol=1e-8, xtol=1e-8)
            if best is None or s2.cost < best.cost:
                best = s2
        sol = least_squares(prob.fun, best.x, jac=prob.jac, method="lm", max_nfev=80, ftol=1e-10, xtol=1e-10)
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
    # NRMSE per channel, after each segment's rigid motion (the residuals the fit minimised).
    aligned = prob.aligned(prob.run([sol.x])[0], cur)
    nrmse = {}
    for name, e, obs in (("x", aligned[0], prob.obs_x), ("y", aligned[1], prob.obs_y), ("psi", aligned[2], None)):
        rng = float(np.ptp(obs)) if obs is not None else 2 * math.pi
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
