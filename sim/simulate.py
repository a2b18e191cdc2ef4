"""Single and batch simulation of the model under a law; results as named-column DataFrames.

Owns the translation from law objects to the numba kernels in `sim._core`; never does I/O.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numba
import numpy as np
import pandas as pd

from . import _core
from .laws import CommandLaw, Mission
from .params import VehicleParams

DEFAULT_CONTROLLER_RATE = 10.0
DEFAULT_DT = 0.1
TRAJ_COLUMNS = list(_core.OUT_COLS)


@dataclass(frozen=True)
class Scenario:
    """Everything one run needs besides the time grid. Angles in radians, SI units."""

    params: VehicleParams
    law: object
    start: tuple[float, float, float] = (0.0, 0.0, 0.0)
    nu0: tuple[float, float, float] = (0.0, 0.0, 0.0)
    current: tuple[float, float] = (0.0, 0.0)
    t0: float = 0.0
    thrust_lag: float = 0.0  # [s] the thrusters act this long after a command (discrete controllers)


def _law_parts(law) -> tuple[int, np.ndarray, float, int, np.ndarray, CommandLaw | None]:
    """(pre code, pre params, fault time, post code, post params, command law if any)."""
    commands = None
    if isinstance(law, Mission):
        pre, post, fault = law.nominal, law.emergency, float(law.fault_at)
    else:
        pre, post, fault = law, law, math.inf
    for part in (pre, post):
        if isinstance(part, CommandLaw):
            commands = part
        if not hasattr(part, "encode"):
            raise TypeError(f"not a control law: {part!r}")
    pre_code, pre_lp = pre.encode()
    post_code, post_lp = post.encode()
    return pre_code, pre_lp, fault, post_code, post_lp, commands


def _ctrl_dt(controller_rate: float | None) -> float:
    if controller_rate is None:
        return -1.0
    if not (controller_rate > 0 and math.isfinite(controller_rate)):
        raise ValueError(f"controller_rate must be a positive rate in Hz or None, got {controller_rate}")
    return 1.0 / float(controller_rate)


def _grid(duration: float, output_rate: float) -> tuple[int, float]:
    if not (duration > 0 and math.isfinite(duration)):
        raise ValueError(f"duration must be positive, got {duration}")
    if not (output_rate > 0 and math.isfinite(output_rate)):
        raise ValueError(f"output_rate must be positive, got {output_rate}")
    out_dt = 1.0 / float(output_rate)
    return int(math.floor(duration / out_dt + 1e-9)) + 1, out_dt


def _step(dt: float, ctrl_dt: float) -> float:
    if not (dt > 0 and math.isfinite(dt)):
        raise ValueError(f"dt must be positive, got {dt}")
    if ctrl_dt > 0:
        # Whole steps per controller period, so ticks fall on step boundaries.
        return ctrl_dt / math.ceil(ctrl_dt / dt - 1e-9)
    return dt


@dataclass(frozen=True)
class BatchResult:
    """Arrays of a batch run: out[i] is scenario i's (n_out, 9) trajectory in TRAJ_COLUMNS order."""

    out: np.ndarray
    events: np.ndarray
    n_events: np.ndarray
    sliding: np.ndarray
    n_sliding: np.ndarray
    truncated: np.ndarray
    diverged: np.ndarray  # the state left the finite numbers: the trajectory is NaN from there

    def trajectory(self, i: int) -> pd.DataFrame:
        df = pd.DataFrame(self.out[i], columns=TRAJ_COLUMNS)
        k = min(int(self.n_events[i]), self.events.shape[1])
        ev = self.events[i, :k]
        m = min(int(self.n_sliding[i]), self.sliding.shape[1])
        df.attrs["switches"] = int(self.n_events[i])
        df.attrs["switch_events"] = {c: ev[:, j].tolist() for j, c in enumerate(_core.EVENT_COLS)}
        df.attrs["sliding_intervals"] = [tuple(map(float, row)) for row in self.sliding[i, :m]]
        df.attrs["events_truncated"] = bool(self.truncated[i])
        df.attrs["diverged"] = bool(self.diverged[i])
        return df


def simulate_batch(
    scenarios: Sequence[Scenario],
    duration: float,
    controller_rate: float | None = DEFAULT_CONTROLLER_RATE,
    dt: float = DEFAULT_DT,
    output_rate: float = 1.0,
    max_events: int = 4096,
    max_sliding: int = 64,
    zeno_dwell: float | None = None,
) -> BatchResult:
    """Run N scenarios over the same time grid in parallel over the cores.

    Each scenario starts at its own t0 and runs `duration` seconds; outputs are sampled at
    `output_rate` Hz. `controller_rate=None` selects continuous switching with exact event
    location; a switching law that slides (switches closer than `zeno_dwell`, default half a
    step, three times running) chatters at step resolution and the interval is reported.
    """
    n = len(scenarios)
    if n == 0:
        raise ValueError("simulate_batch needs at least one scenario")
    n_out, out_dt = _grid(duration, output_rate)
    ctrl_dt = _ctrl_dt(controller_rate)
    h = _step(dt, ctrl_dt)
    P = np.empty((n, 11))
    S0 = np.empty((n, 6))
    T0 = np.empty(n)
    CUR = np.empty((n, 2))
    PRE_CODE = np.empty(n, dtype=np.int64)
    POST_CODE = np.empty(n, dtype=np.int64)
    PRE_LP = np.empty((n, 8))
    POST_LP = np.empty((n, 8))
    FAULT = np.empty(n)
    LAG = np.zeros(n)
    cmd_t, cmd_ap, cmd_as = [], [], []
    # scenario i replays the commands cmd[CMD[i, 0]:CMD[i, 1]]; scenarios that share a law
    # object (a fit's segments, a Jacobian's perturbed runs) share its parts and one copy of
    # its commands
    CMD = np.zeros((n, 2), dtype=np.int64)
    parts: dict[int, tuple] = {}
    where: dict[int, tuple[int, int]] = {}
    end = 0
    for i, sc in enumerate(scenarios):
        P[i] = sc.params.as_array()
        S0[i, :3] = sc.start
        S0[i, 3:] = sc.nu0
        T0[i] = sc.t0
        CUR[i] = sc.current
        LAG[i] = sc.thrust_lag
        law_parts = parts.get(id(sc.law))
        if law_parts is None:
            law_parts = parts[id(sc.law)] = _law_parts(sc.law)
        PRE_CODE[i], PRE_LP[i], FAULT[i], POST_CODE[i], POST_LP[i], cmds = law_parts
        if cmds is not None:
            if id(cmds) not in where:
                cmd_t.append(cmds.t)
                cmd_ap.append(cmds.a_p)
                cmd_as.append(cmds.a_s)
                where[id(cmds)] = (end, end + cmds.t.size)
                end += cmds.t.size
            CMD[i] = where[id(cmds)]
    if not np.all(np.isfinite(S0)) or not np.all(np.isfinite(CUR)):
        raise ValueError("start, initial velocity and current must be finite")
    if not np.all(np.isfinite(LAG)) or np.any(LAG < 0) or (np.any(LAG > 0) and ctrl_dt <= 0):
        raise ValueError("thrust_lag must be finite and >= 0, and needs a discrete controller (controller_rate)")
    cat = lambda parts: np.concatenate(parts) if parts else np.zeros(1)  # noqa: E731
    OUT = np.empty((n, n_out, _core.N_OUT_COLS))
    EV = np.empty((n, max(1, max_events), _core.N_EVENT_COLS))
    SL = np.empty((n, max(1, max_sliding), 2))
    COUNTS = np.zeros((n, 3), dtype=np.int64)
    # Scenarios are handed to the threads one at a time (dynamic scheduling), not in two fixed
    # halves: with the other core busy, a fixed half waited on the busy core and 2 threads
    # lost to 1 (benchmarks/bench_threads.py). Each scenario writes only its own rows, so the
    # result is the same under any schedule.
    with numba.parallel_chunksize(1):
        _core.run_batch(P, S0, T0, n_out, out_dt, h, ctrl_dt, CUR, PRE_CODE, PRE_LP, FAULT, POST_CODE, POST_LP,
                        cat(cmd_t), cat(cmd_ap), cat(cmd_as), CMD,
                        0.5 * h if zeno_dwell is None else float(zeno_dwell), LAG, OUT, EV, SL, COUNTS)
    return BatchResult(OUT, EV, COUNTS[:, 0], SL, COUNTS[:, 1], COUNTS[:, 2] == _core.STATUS_EVENTS_TRUNCATED,
                       COUNTS[:, 2] == _core.STATUS_DIVERGED)


def simulate(
    params: VehicleParams,
    law,
    start: tuple[float, float, float] = (0.0, 0.0, 0.0),
    duration: float = 600.0,
    current: tuple[float, float] = (0.0, 0.0),
    controller_rate: float | None = DEFAULT_CONTROLLER_RATE,
    nu0: tuple[float, float, float] = (0.0, 0.0, 0.0),
    dt: float = DEFAULT_DT,
    output_rate: float = 10.0,
    t0: float = 0.0,
    max_events: int | None = None,
    thrust_lag: float = 0.0,
) -> pd.DataFrame:
    """Simulate one run; returns columns t x y psi u v r a_p a_s (NED, SI, psi unwrapped).

    start = (N, E, psi0 [rad]); current = (V_N, V_E) [m/s]; controller_rate in Hz, or None
    for the continuous law. attrs: switches, switch_events, sliding_intervals, scenario.
    """
    if max_events is None:
        max_events = int(duration / _step(dt, _ctrl_dt(controller_rate))) + 64
    sc = Scenario(params, law, tuple(map(float, start)), tuple(map(float, nu0)), tuple(map(float, current)), float(t0),
                  float(thrust_lag))
    res = simulate_batch([sc], duration, controller_rate, dt, output_rate, max_events=max_events)
    df = res.trajectory(0)
    df.attrs["scenario"] = {
        "law": law.describe(),
        "params": params.to_dict(),
        "start": list(sc.start),
        "nu0": list(sc.nu0),
        "current": list(sc.current),
        "controller_rate": controller_rate,
        "thrust_lag": sc.thrust_lag,
        "dt": _step(dt, _ctrl_dt(controller_rate)),
    }
    return df
