"""Random calibration trials for checking the estimators beyond the sample vehicle: a random
vehicle (MEDUSA's parameters scaled), a discrete controller of law (11)/(22) at 5, 10 or
20 Hz, an unmodelled thrust lag of 0.05-0.3 s in a third of them, an optional
constant-command phase under a current, a compass with noise and bias,
GPS at 1-5 Hz with noise and multipath jumps, and the truth from a long noiseless run of the
same law from the same state without current.

The truth is what the onboard law needs: the cycle-averaged drift direction relative to the
commanded axis, as the controller (on its own, biased compass) switches. A compass bias b
makes the controller switch when the true heading crosses axis - b, so the truth is the
drift's course minus the commanded axis, and the logged heading carries the same bias.

Pure numpy and the simulator; no file formats (the canonical table is built here the way
ingest builds it: the compass's timeline plus each command switch, GPS interpolated,
commands held)."""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from .laws import ConstantLaw, DirectionLaw
from .params import MEDUSA, VehicleParams
from .simulate import simulate

RATES = (5.0, 10.0, 20.0)
GPS_RATES = (1.0, 2.0, 5.0)


@dataclass(frozen=True)
class Trial:
    seed: int
    params: VehicleParams
    a0: float
    da: float
    rate: float
    axis: float  # commanded switching axis [rad]
    compass_bias: float  # [rad]
    current: tuple[float, float]  # [m/s]
    circle_s: float  # constant-command phase before the spiral (0: none)
    gps_rate: float
    gps_noise: float
    multipath: float  # share of fixes with a jump
    compass_noise: float  # [rad]
    truth_dpsi: float  # [rad], relative to the commanded axis
    truth_vf: float  # [m/s]
    period: float  # [s]
    table: pd.DataFrame = dataclasses.field(repr=False, compare=False)
    thrust_lag: float = 0.0  # [s] the thrusters act this long after each command (unmodelled)

    @property
    def current_measurable(self) -> bool:
        return self.circle_s > 0 or self.current == (0.0, 0.0)


def random_vehicle(rng: np.random.Generator) -> VehicleParams:
    s = lambda lo, hi: float(np.exp(rng.uniform(math.log(lo), math.log(hi))))  # noqa: E731
    p = MEDUSA
    return dataclasses.replace(p, L=p.L * s(0.7, 1.4), m_u=p.m_u * s(0.6, 1.8), m_v=p.m_v * s(0.6, 1.8),
                               m_r=p.m_r * s(0.5, 2.0), X_u=p.X_u * s(0.5, 2.0), X_uu=p.X_uu * s(0.5, 2.0),
                               Y_v=p.Y_v * s(0.5, 2.0), Y_vv=p.Y_vv * s(0.5, 2.0), N_r=p.N_r * s(0.5, 2.0),
                               N_rr=p.N_rr * s(0.5, 2.0))


def _truth(params, law, state, nu, t0, rate, periods: float, axis: float, bias: float,
           lag: float = 0.0) -> tuple[float, float, float]:
    """Drift course relative to the commanded axis, V_f and the period from a long noiseless
    run without current: the displacement between up-switches many whole periods apart."""
    run = simulate(params, law, start=state, nu0=nu, duration=periods, t0=t0, controller_rate=rate, output_rate=5.0,
                   thrust_lag=lag)
    ev = run.attrs["switch_events"]
    t, x, y, mode = (np.asarray(ev[k], float) for k in ("t", "x", "y", "mode"))
    up = np.nonzero(mode > 0)[0]  # to the high command
    up = up[t[up] > t0 + 0.3 * (t[-1] - t0)]  # settled: the last 70 % of the run
    start, m = _settled_cycle(np.diff(t[up]))
    up = up[start:]
    n = (up.size - 1) // m * m  # whole repeating units: a cycle of m switching periods (m = 2: a long
    i, j = int(up[0]), int(up[n])  # and a short one in turn) is measured from a unit's start to another's
    dx, dy, dt = x[j] - x[i], y[j] - y[i], t[j] - t[i]
    course = math.atan2(dy, dx)
    dpsi = math.remainder(course - axis, 2 * math.pi)
    return dpsi, math.hypot(dx, dy) / dt, dt / n


def _settled_cycle(intervals: np.ndarray, most: int = 6) -> tuple[int, int]:
    """(first up-switch, m) of the run's settled cycle: the longest tail of the intervals
    between up-switches that repeats every m switching periods (to 2 % of a period), the
    smallest m of the longest. A vehicle can take a while to settle (a run of 60 s periods
    before a 26 s / 34 s pair sets in), and a cycle of two unequal periods measured over an
    odd number of them puts the truth's drift direction degrees off.

    A tail shorter than half the intervals is no settled cycle: the orbit is quasi-periodic
    (seed 28: four or five 9.2 s periods between 9.0 s ones), and the tail that repeated was
    its last few periods (5 of 340, Δψ 38.6° where the run drifts at 39.8°). Then, as when
    nothing repeats, everything with m = 1: over hundreds of periods that is the average."""
    tol = 0.02 * float(np.median(intervals))
    best = (intervals.size, 1)  # (start of the tail, m); nothing repeats: everything, m = 1
    for m in range(1, most + 1):
        if intervals.size <= 3 * m:
            break
        same = np.abs(intervals[m:] - intervals[:-m]) < tol
        k = same.size  # the tail of `same` that holds throughout
        while k > 0 and same[k - 1]:
            k -= 1
        if same.size - k >= 3 * m and k < best[0]:
            best = (k, m)
    if best[0] == intervals.size or intervals.size - best[0] < intervals.size // 2:
        return 0, 1
    return best


TRUTH_PERIODS = 480


def random_trial(seed: int, current_kind: str | None = None) -> Trial:
    """One random trial. current_kind: 'none', 'measured' (a circle phase of 200-320 s
    measures it) or 'unmeasured' (a current and no such phase); random when None."""
    from .analysis import limit_cycle

    rng = np.random.default_rng(10_000 + seed)
    for _ in range(50):
        params = random_vehicle(rng)
        rate = float(rng.choice(RATES))
        da = float(rng.integers(10, 31))
        a0 = float(rng.integers(int(da) + 5, int(100 - da) + 1))
        try:
            lc = limit_cycle(params, a0, da, controller_rate=rate, min_cycles=10)
        except (ArithmeticError, ValueError):
            continue
        if 7.0 <= lc.period <= 40.0 and lc.v_f > 0.02:
            break
    kind = current_kind or str(rng.choice(["none", "measured", "unmeasured"], p=[0.45, 0.45, 0.10]))
    cur = (0.0, 0.0)
    if kind != "none":
        speed, ang = rng.uniform(0.05, 0.35) * lc.v_f, rng.uniform(0, 2 * math.pi)
        cur = (speed * math.cos(ang), speed * math.sin(ang))
    # a whole number of controller ticks: the controller runs on through both phases
    circle_s = float(round(rng.uniform(200, 320) * rate) / rate) if kind == "measured" else 0.0
    bias = math.radians(rng.uniform(-3, 3)) if rng.random() < 0.5 else 0.0
    axis = float(rng.choice([0.0, math.radians(rng.uniform(-180, 180))]))
    gps_rate = float(rng.choice(GPS_RATES))
    gps_noise = float(rng.uniform(0.3, 1.5))
    multipath = float(rng.uniform(0.0, 0.02))
    compass_noise = math.radians(rng.uniform(0.5, 2.0))
    n_periods = float(rng.uniform(12, 30))
    # a thrust lag in a third of the trials, up to 0.3 s; drawn on a stream of its own, so the
    # rest of each trial is what it was before the lag was added
    lag_rng = np.random.default_rng(20_000 + seed)
    lag = float(lag_rng.uniform(0.05, 0.3)) if lag_rng.random() < 1 / 3 else 0.0
    law = DirectionLaw(a0, da, axis - bias)  # the controller's compass reads true + bias
    state, nu, t0 = (0.0, 0.0, float(rng.uniform(0, 2 * math.pi))), (0.0, 0.0, 0.0), 0.0
    parts = []
    if circle_s:
        circ = simulate(params, ConstantLaw(a0), start=state, duration=circle_s, current=cur, controller_rate=rate,
                        output_rate=20.0, thrust_lag=lag)
        parts.append(circ)
        last = circ.iloc[-1]
        state, nu, t0 = (last.x, last.y, last.psi), (last.u, last.v, last.r), float(last.t)
    spiral = simulate(params, law, start=state, nu0=nu, duration=n_periods * lc.period, current=cur, t0=t0,
                      controller_rate=rate, output_rate=20.0, thrust_lag=lag)
    parts.append(spiral.iloc[1:] if parts else spiral)
    truth = pd.concat(parts, ignore_index=True)
    truth.attrs["switch_events"] = spiral.attrs["switch_events"]
    # 480 periods: a discrete controller's orbit can be quasi-periodic, its tick phase slipping
    # through episodes of other periods (seed 47, 5 Hz: 60 periods of 34.6 s, then 25 of 33.8 s,
    # Δψ 2° apart, and again); over 60 periods the truth was whichever episode the run ended in
    dpsi, vf, period = _truth(params, law, state, nu, t0, rate, TRUTH_PERIODS * lc.period, axis, bias, lag)
    table = _as_logged(truth, rng, rate, bias, gps_rate, gps_noise, multipath, compass_noise)
    return Trial(seed, params, a0, da, rate, axis, bias, cur, circle_s, gps_rate, gps_noise, multipath, compass_noise,
                 dpsi, vf, period, table, thrust_lag=lag)


def _clock(t0: float, t1: float, rate: float, rng) -> np.ndarray:
    n = int((t1 - t0) * rate)
    t = t0 + rng.uniform(0, 1 / rate) + np.arange(n) / rate + rng.normal(0, 0.01 / rate, n)
    return np.sort(t[(t >= t0) & (t <= t1)])


def _as_logged(truth: pd.DataFrame, rng, rate, bias, gps_rate, gps_noise, multipath, compass_noise) -> pd.DataFrame:
    """The canonical table a field logger's CSV ingests to: 10 Hz compass rows (noise and
    bias), the controller's command at each of its ticks (a few ms late), GPS fixes with
    noise and multipath jumps, interpolated onto the rows; a row at every command switch."""
    t, x, y, psi, ap = (truth[k].to_numpy() for k in ("t", "x", "y", "psi", "a_p"))
    t0, t1 = float(t[0]), float(t[-1])
    tc = _clock(t0, t1, 10.0, rng)
    pc = np.interp(tc, t, psi) + bias + rng.normal(0, compass_noise, tc.size)
    tg = _clock(t0, t1, gps_rate, rng)
    gx = np.interp(tg, t, x) + rng.normal(0, gps_noise, tg.size)
    gy = np.interp(tg, t, y) + rng.normal(0, gps_noise, tg.size)
    jump = rng.random(tg.size) < multipath
    ang, r = rng.uniform(0, 2 * math.pi, tg.size), rng.uniform(6, 25, tg.size)
    gx[jump] += (r * np.cos(ang))[jump]
    gy[jump] += (r * np.sin(ang))[jump]
    ticks = t0 + np.arange(int((t1 - t0) * rate) + 1) / rate
    i = np.clip(np.searchsorted(t, ticks + 1e-9, side="right") - 1, 0, t.size - 1)
    cmd = ap[i]
    late = ticks + rng.uniform(0.001, 0.005)
    switch = late[1:][np.diff(cmd) != 0]
    rows = np.union1d(tc, switch)
    rows = rows[(rows >= max(tc[0], tg[0])) & (rows <= min(tc[-1], tg[-1]))]
    j = np.clip(np.searchsorted(late, rows, side="right") - 1, 0, None)
    return pd.DataFrame({"t": rows - rows[0], "x": np.interp(rows, tg, gx), "y": np.interp(rows, tg, gy),
                         "psi": np.interp(rows, tc, pc), "a_p": cmd[j], "a_s": np.zeros(rows.size)})


__all__ = ["Trial", "random_trial", "random_vehicle"]
