"""Steady-state analysis of the model: the equilibrium (7)-(9) under a constant command, the
limit cycle of law (11) by the paper's averaging procedure, and the bound D_max of Theorem 2.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import root

from .laws import ConstantLaw, DirectionLaw
from .params import VehicleParams
from .simulate import DEFAULT_CONTROLLER_RATE, DEFAULT_DT, simulate


@dataclass(frozen=True)
class Equilibrium:
    """Steady turning under constant a_p (a_s = 0): speeds [m/s, rad/s] and circle radius [m]."""

    a_p: float
    u: float
    v: float
    r: float

    @property
    def speed(self) -> float:
        return math.hypot(self.u, self.v)

    @property
    def radius(self) -> float:
        return self.speed / abs(self.r) if self.r != 0 else math.inf


def equilibrium(params: VehicleParams, a0: float) -> Equilibrium:
    """Solve (7)-(9) for the steady state under a constant port command a0 (a_s = 0): the
    one the vehicle settles into from rest."""
    p = params
    F = p.K * abs(a0) * a0
    if F == 0:
        return Equilibrium(a0, 0.0, 0.0, 0.0)
    sgn = math.copysign(1.0, F)

    def residual(z):
        u, v, r = z
        d_u = -p.X_u - p.X_uu * abs(u)
        d_v = -p.Y_v - p.Y_vv * abs(v)
        d_r = -p.N_r - p.N_rr * abs(r)
        return [
            -p.m_v * v * r + d_u * u - F,  # (7)
            p.m_u * u * r + d_v * v,  # (8)
            -p.m_uv * u * v + d_r * r - p.L * F,  # (9)
        ]

    def quad_root(lin: float, quad: float, rhs: float) -> float:
        # lin*z + quad*z^2 = rhs for z >= 0 (the drag law along one axis)
        if quad == 0:
            return rhs / lin
        return (-lin + math.sqrt(lin * lin + 4 * quad * rhs)) / (2 * quad)

    u0 = sgn * quad_root(-p.X_u, -p.X_uu, abs(F))
    r0 = sgn * quad_root(-p.N_r, -p.N_rr, p.L * abs(F))
    v0 = -sgn * quad_root(-p.Y_v, -p.Y_vv, p.m_u * abs(u0 * r0))
    scale = np.array([abs(F), abs(F), p.L * abs(F)])

    def solved(z) -> bool:  # converged to rounding, whatever the solver's own tolerance said
        return bool(np.all(np.isfinite(z)) and np.all(np.abs(residual(z)) <= 1e-9 * scale))

    sol = root(residual, [u0, v0, r0], method="hybr", options={"xtol": 1e-13})
    z = sol.x
    if not solved(z) or z[0] * sgn <= 0 or z[2] * sgn <= 0:
        # hybr can stall on a model with a nearly vanishing drag term, or land on another
        # root of (7)-(9) (one turning against the thrusters' torque, which the vehicle
        # never reaches from rest): Levenberg-Marquardt from the steady state of the ODE
        # itself, the vehicle run at a0 until it settles
        tr = simulate(params, ConstantLaw(a0), duration=200.0, output_rate=1.0, controller_rate=None)
        z0 = [float(tr.u.iloc[-1]), float(tr.v.iloc[-1]), float(tr.r.iloc[-1])]
        z = root(residual, z0, method="lm", options={"xtol": 1e-15, "ftol": 1e-15}).x
        if not solved(z):
            raise ArithmeticError(f"equilibrium (7)-(9) did not converge for a0={a0}: {sol.message}")
    u, v, r = (float(c) for c in z)
    return Equilibrium(a0, u, v, r)


@dataclass(frozen=True)
class LimitCycle:
    """Average motion under law (11)/(22) after the transient.

    delta_psi [rad] is the direction of the mean velocity relative to the switching axis;
    v_f, v_xf, v_yf [m/s] (x North, y East, for axis 0); period [s]; cycles averaged;
    transient_end [s]; v_max [m/s] and r_min [rad/s] over the cycle; d_max [m] of Theorem 2.
    """

    a0: float
    da: float
    controller_rate: float | None
    delta_psi: float
    v_f: float
    v_xf: float
    v_yf: float
    period: float
    cycles: int
    transient_end: float
    v_max: float
    r_min: float
    d_max: float


def limit_cycle(
    params: VehicleParams,
    a0: float,
    da: float,
    controller_rate: float | None = DEFAULT_CONTROLLER_RATE,
    dt: float = DEFAULT_DT,
    min_cycles: int = 40,
    current: tuple[float, float] = (0.0, 0.0),
) -> LimitCycle:
    """The paper's averaging procedure (Remark 3) applied to the model.

    Law (11) from rest; the transient ends at the first up-switch after which every
    period stays settled: within 1e-5 (relative) of the late periods' median for the
    continuous law; for a discrete one, within the band the late periods span, widened by a
    controller tick. The displacement is then averaged over whole switching periods.
    """
    if not a0 - da > 0:
        raise ValueError(f"law (11) needs a0 - da > 0 to keep turning; got a0={a0}, da={da}")
    r_hi = equilibrium(params, a0 + da).r
    r_lo = equilibrium(params, a0 - da).r
    if r_hi <= 0 or r_lo <= 0:
        raise ValueError("law (11) needs both commands to turn the vehicle clockwise")
    period_est = math.pi / r_hi + math.pi / r_lo
    duration = (min_cycles + 12) * period_est
    traj = simulate(params, DirectionLaw(a0, da, 0.0), duration=duration, current=current,
                    controller_rate=controller_rate, dt=dt, output_rate=20.0)
    ev = traj.attrs["switch_events"]
    mode = np.asarray(ev["mode"])
    up = mode > 0
    t_up = np.asarray(ev["t"])[up]
    x_up = np.asarray(ev["x"])[up]
    y_up = np.asarray(ev["y"])[up]
    if t_up.size < 6:
        raise ArithmeticError(f"law (11) produced only {t_up.size} up-switches in {duration:.0f} s")
    i0 = _settled_from(t_up, controller_rate)
    if i0 is None:
        raise ArithmeticError("law (11) did not settle into a limit cycle")
    span = t_up[-1] - t_up[i0]
    v_xf = (x_up[-1] - x_up[i0]) / span
    v_yf = (y_up[-1] - y_up[i0]) / span
    seg = traj[(traj.t >= t_up[i0]) & (traj.t <= t_up[-1])]
    v_max = float(np.max(np.hypot(seg.u, seg.v)))
    r_min = float(np.min(seg.r))
    return LimitCycle(
        a0=a0,
        da=da,
        controller_rate=controller_rate,
        delta_psi=math.atan2(v_yf, v_xf),
        v_f=math.hypot(v_xf, v_yf),
        v_xf=v_xf,
        v_yf=v_yf,
        period=span / (t_up.size - 1 - i0),
        cycles=t_up.size - 1 - i0,
        transient_end=float(t_up[i0]),
        v_max=v_max,
        r_min=r_min,
        d_max=2 * math.pi * v_max / r_min if r_min > 0 else math.inf,
    )


def d_max(params: VehicleParams, a0: float, da: float, controller_rate: float | None = DEFAULT_CONTROLLER_RATE) -> float:
    """D_max = 2 pi V_max / r_min of Theorem 2 [m]: the largest diameter of one turn."""
    return limit_cycle(params, a0, da, controller_rate).d_max


def effective_switches(traj, hold_s: float = 0.05) -> np.ndarray:
    """Switch times [s] once every command level held for less than hold_s is removed.

    A level held that briefly (a grazing contact with the switching surface, lasting
    milliseconds) cannot move the vehicle and no 10 Hz controller could see it; removing it
    drops the switch into it and the switch out of it. Sliding at step resolution is kept.
    """
    ev = traj.attrs.get("switch_events", {})
    t = [float(v) for v in ev.get("t", [])]
    i = 0
    while i < len(t) - 1:
        if t[i + 1] - t[i] < hold_s:
            del t[i:i + 2]
            i = max(i - 1, 0)
        else:
            i += 1
    return np.asarray(t)


@dataclass(frozen=True)
class CycleSummary:
    """What an onboard table needs of one limit cycle (law 11 from rest): delta_psi [rad],
    v_f [m/s], period [s], turn_radius [m] (the radius of a circle of the path length the
    vehicle swims through the water in one period), excursion [m] (the farthest it gets from
    the straight line of its mean motion: the half-width of the corridor the spiral sweeps)
    and d_max [m] (Theorem 2's bound on one turn's diameter). NaN where no cycle settled."""

    delta_psi: float
    v_f: float
    period: float
    turn_radius: float
    excursion: float
    d_max: float = math.nan


def _settled_from(t_up: np.ndarray, controller_rate: float | None) -> int | None:
    """Index of the first up-switch after which every period is settled, or None when fewer
    than 3 settled periods follow (or fewer than 6 up-switches)."""
    if t_up.size < 6:
        return None
    periods = np.diff(t_up)
    late = periods[periods.size // 2:]
    if controller_rate is None:  # a true periodic orbit: every period the same
        settled = float(np.median(late))
        bad = np.nonzero(np.abs(periods - settled) > 1e-5 * settled)[0]
    else:
        # Switching on controller ticks, the orbit is periodic only up to the ticks, and a
        # fast yaw response can spread the periods over several ticks (13.2, 13.2, 13.5 s,
        # ...): settled means inside the band the late periods span, give or take a tick.
        tick = 1.0 / controller_rate + 1e-9
        bad = np.nonzero((periods < late.min() - tick) | (periods > late.max() + tick))[0]
    i0 = int(bad[-1]) + 1 if bad.size else 0
    return i0 if t_up.size - 1 - i0 >= 3 else None


def limit_cycles(runs: list[tuple[VehicleParams, float, float]], controller_rate: float | None = DEFAULT_CONTROLLER_RATE,
                 dt: float = DEFAULT_DT, min_cycles: int = 20, block: int = 256, done=None) -> list[CycleSummary]:
    """Limit cycles of many (params, a0, da) at once: each block of runs is one parallel
    `simulate_batch` (law 11 from rest, long enough for min_cycles settled periods), and
    each run is averaged by limit_cycle's procedure over its whole settled periods.
    `done(k, n)` is told after each block how many runs of n are done."""
    from .simulate import Scenario, simulate_batch
    from .simulate import TRAJ_COLUMNS

    nan = CycleSummary(math.nan, math.nan, math.nan, math.nan, math.nan)
    out: list[CycleSummary] = [nan] * len(runs)
    est = []
    for p, a0, da in runs:
        try:
            r_hi, r_lo = equilibrium(p, a0 + da).r, equilibrium(p, a0 - da).r
            est.append(math.pi / r_hi + math.pi / r_lo if r_hi > 0 and r_lo > 0 and a0 - da > 0 else math.nan)
        except (ArithmeticError, ValueError):
            est.append(math.nan)
    col = {c: i for i, c in enumerate(TRAJ_COLUMNS)}
    order = [i for i in np.argsort(np.nan_to_num(est, nan=np.inf)) if math.isfinite(est[i])]
    for b in range(0, len(order), block):
        idx = order[b:b + block]
        duration = (min_cycles + 12) * max(est[i] for i in idx)
        rate = max(1.0, 40.0 / min(est[i] for i in idx))  # at least 40 samples a period
        res = simulate_batch([Scenario(runs[i][0], DirectionLaw(runs[i][1], runs[i][2], 0.0)) for i in idx], duration,
                             controller_rate=controller_rate, dt=dt, output_rate=rate,
                             max_events=int(4 * duration / min(est[i] for i in idx)) + 64)
        for k, i in enumerate(idx):
            n_ev = min(int(res.n_events[k]), res.events.shape[1])
            ev = res.events[k, :n_ev]
            up = ev[:, 4] > 0
            t_up, x_up, y_up = ev[up, 0], ev[up, 1], ev[up, 2]
            i0 = _settled_from(t_up, controller_rate)
            if i0 is None or res.truncated[k]:
                continue
            span = t_up[-1] - t_up[i0]
            vx, vy = (x_up[-1] - x_up[i0]) / span, (y_up[-1] - y_up[i0]) / span
            tr = res.out[k]
            sel = (tr[:, col["t"]] >= t_up[i0]) & (tr[:, col["t"]] <= t_up[-1])
            seg = tr[sel]
            speed = math.hypot(vx, vy)
            v_max = float(np.max(np.hypot(seg[:, col["u"]], seg[:, col["v"]])))
            r_min = float(np.min(seg[:, col["r"]]))
            # the mean path: the line through the settled cycles' centroid along the mean velocity
            px, py = seg[:, col["x"]], seg[:, col["y"]]
            cx, cy = float(np.mean(px)), float(np.mean(py))
            exc = float(np.max(np.abs((px - cx) * vy - (py - cy) * vx))) / speed if speed > 0 else math.nan
            period = span / (t_up.size - 1 - i0)
            mean_speed = float(np.mean(np.hypot(seg[:, col["u"]], seg[:, col["v"]])))
            out[i] = CycleSummary(math.atan2(vy, vx), speed, period, mean_speed * period / (2 * math.pi), exc,
                                  2 * math.pi * v_max / r_min if r_min > 0 else math.inf)
        if done is not None:
            done(b + len(idx), len(order))
    return out
