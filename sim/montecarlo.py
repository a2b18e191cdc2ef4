"""Monte Carlo of the homing (law 23-24): blocks of random scenarios through one
`simulate_batch` each, with the metrics an operator asks for ("will it get home, and when?").

A block is a pure function of (its inputs, the sweep's seed, its index): each block draws
from its own generator, seeded by (seed, index), so the table is the same whatever runs the
blocks and in whatever order. Knows no files, CLIs or engines.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from .laws import HomingLaw
from .params import VehicleParams
from .simulate import TRAJ_COLUMNS, Scenario, simulate_batch


@dataclass(frozen=True)
class SweepSpec:
    """Ranges are (lo, hi), drawn uniformly; angles in radians, speeds in m/s, times in s."""

    params: VehicleParams
    a0: float
    da: float
    dpsi: float  # the onboard Δψ̂
    current_speed: tuple[float, float] = (0.0, 0.0)
    current_dir: tuple[float, float] = (0.0, 2 * math.pi)
    dpsi_error_sd: float = 0.0  # Δψ̂ loaded onboard = dpsi + N(0, sd)
    start_distance: tuple[float, float] = (100.0, 100.0)
    start_heading: tuple[float, float] = (0.0, 2 * math.pi)
    start_bearing: tuple[float, float] = (0.0, 2 * math.pi)  # where it starts, seen from the target (from North)
    duration: float = 2000.0
    radius: float = 10.0
    deadline: float | None = None  # success: within radius by then (default: the duration)
    controller_rate: float | None = 10.0
    log_cov: dict | None = None  # the model's uncertainty: covariance of the logs of its parameters
    param_sd: float = 0.0  # or a relative sd of every parameter
    output_rate: float = 1.0


def _draw_params(spec: SweepSpec, rng: np.random.Generator, n: int) -> list[VehicleParams]:
    base = spec.params.to_dict()
    if spec.log_cov and spec.log_cov.get("names"):
        names = [k for k in spec.log_cov["names"] if k in base]
        C = np.asarray(spec.log_cov["matrix"], float)
        w, V = np.linalg.eigh((C + C.T) / 2)
        z = rng.normal(size=(n, len(names))) @ (V * np.sqrt(np.clip(w, 0, None))).T
        return [dataclasses.replace(spec.params, **{k: base[k] * math.exp(z[i, j]) for j, k in enumerate(names)})
                for i in range(n)]
    if spec.param_sd > 0:
        names = [k for k, v in base.items() if v != 0 and k != "K"]
        z = rng.normal(0.0, spec.param_sd, size=(n, len(names)))
        return [dataclasses.replace(spec.params, **{k: base[k] * math.exp(z[i, j]) for j, k in enumerate(names)})
                for i in range(n)]
    return [spec.params] * n


def run_block(spec: SweepSpec, seed: int, index: int, n: int) -> pd.DataFrame:
    """`n` scenarios of block `index`: their inputs and metrics, one row each."""
    rng = np.random.default_rng([seed, index])
    u = lambda r: rng.uniform(r[0], r[1], n) if r[1] > r[0] else np.full(n, float(r[0]))  # noqa: E731
    c_speed, c_dir = u(spec.current_speed), u(spec.current_dir)
    dpsi_err = rng.normal(0.0, spec.dpsi_error_sd, n) if spec.dpsi_error_sd > 0 else np.zeros(n)
    dist, heading = u(spec.start_distance), u(spec.start_heading)
    bearing = u(spec.start_bearing)  # where the vehicle starts, seen from the target (the default: the same draws)
    params = _draw_params(spec, rng, n)
    x0, y0 = dist * np.cos(bearing), dist * np.sin(bearing)
    scen = [Scenario(params[i], HomingLaw(spec.a0, spec.da, spec.dpsi + float(dpsi_err[i]), (0.0, 0.0)),
                     start=(float(x0[i]), float(y0[i]), float(heading[i])),
                     current=(float(c_speed[i] * math.cos(c_dir[i])), float(c_speed[i] * math.sin(c_dir[i]))))
            for i in range(n)]
    res = simulate_batch(scen, spec.duration, controller_rate=spec.controller_rate, output_rate=spec.output_rate)
    col = {c: i for i, c in enumerate(TRAJ_COLUMNS)}
    t = res.out[0, :, col["t"]]
    d = np.hypot(res.out[:, :, col["x"]], res.out[:, :, col["y"]])
    inside = d <= spec.radius
    first = np.where(inside.any(axis=1), inside.argmax(axis=1), -1)
    t_radius = np.where(first >= 0, t[np.clip(first, 0, None)], np.nan)
    deadline = spec.deadline if spec.deadline is not None else spec.duration
    tail = t >= t[-1] - max(0.1 * spec.duration, 60.0)
    # home: reached the radius by the deadline and still within it over the run's last tenth
    # (a current stronger than V_f can carry a vehicle past the target once)
    stays = d[:, tail].max(axis=1) <= spec.radius
    reached = np.isfinite(t_radius) & (np.nan_to_num(t_radius, nan=np.inf) <= deadline)
    return pd.DataFrame({
        "block": index, "scenario": np.arange(n), "current_speed": c_speed, "current_dir_deg": np.degrees(c_dir),
        "dpsi_error_deg": np.degrees(dpsi_err), "start_distance": dist, "start_bearing_deg": np.degrees(bearing),
        "start_heading_deg": np.degrees(heading), "time_to_radius_s": t_radius,
        "reached": reached, "success": reached & stays,
        "closest_m": d.min(axis=1), "final_radius_m": d[:, tail].mean(axis=1), "distance_at_end_m": d[:, -1],
    })


def summary(table: pd.DataFrame, level: float = 0.95) -> dict:
    """P(success) (reached the radius by the deadline and stayed) with its Clopper-Pearson interval; quantiles of time to radius and final
    orbit radius; the worst cases (farthest at the end)."""
    from scipy.special import betaincinv

    n, k = len(table), int(table.success.sum())
    a = 1 - level
    lo = 0.0 if k == 0 else float(betaincinv(k, n - k + 1, a / 2))
    hi = 1.0 if k == n else float(betaincinv(k + 1, n - k, 1 - a / 2))
    q = [0.05, 0.5, 0.95]
    ttr = table.time_to_radius_s.dropna()
    worst = table.nlargest(5, "distance_at_end_m")
    return {
        "n": n, "successes": k, "p_success": k / n if n else math.nan, "p_success_ci": [lo, hi],
        "time_to_radius_quantiles_s": {str(p): float(ttr.quantile(p)) for p in q} if len(ttr) else None,
        "time_to_radius_n": int(len(ttr)),  # the quantiles are of these runs only: those that got there
        "final_radius_quantiles_m": {str(p): float(table.final_radius_m.quantile(p)) for p in q},
        "worst": worst[["block", "scenario", "current_speed", "current_dir_deg", "dpsi_error_deg", "start_distance",
                        "distance_at_end_m"]].to_dict("records"),
    }


SWEEP_COLUMNS = 12  # float64 columns a simulated run keeps per sample (state, commands, events)


def block_bytes(duration: float, block: int, output_rate: float = 1.0) -> float:
    """Bytes one block's runs hold at once (they are simulated together)."""
    return block * (duration * output_rate + 1.0) * SWEEP_COLUMNS * 8


def largest_block(duration: float, budget: float, output_rate: float = 1.0) -> int:
    """The largest block whose runs fit in `budget` bytes (at least 1)."""
    return max(1, int(budget // block_bytes(duration, 1, output_rate)))
