"""Sensor models that turn a simulated trajectory into what a vehicle would log.

GPS (rate, noise, dropouts), compass (rate, noise) and an optional DVL (u, v), each sampled
on its own clock, and the thruster command log, which is what the controller published: a
message at each of its ticks and at each switch, a few milliseconds late. Pure numpy on
tables; writing them is replay's job.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd


@dataclass(frozen=True)
class SensorConfig:
    """Rates in Hz, noise standard deviations in SI units (metres, radians, m/s)."""

    gps_rate: float = 5.0
    gps_noise_m: float = 0.5
    gps_dropout_rate_per_min: float = 0.0
    gps_dropout_mean_s: float = 5.0
    compass_rate: float = 10.0
    compass_noise_rad: float = math.radians(1.0)
    dvl_rate: float | None = None
    dvl_noise_mps: float = 0.01
    command_rate: float = 10.0


def _clock(t_start: float, t_end: float, rate: float, rng: np.random.Generator) -> np.ndarray:
    """Sample times at `rate` Hz from a random phase, with 1 % timing jitter as real drivers show."""
    period = 1.0 / rate
    n = int(math.floor((t_end - t_start) / period))
    t = t_start + rng.uniform(0, period) + period * np.arange(n)
    t = t + rng.normal(0.0, 0.01 * period, size=n)
    t = np.sort(t[(t >= t_start) & (t <= t_end)])
    return t[np.concatenate([[True], np.diff(t) > 0])] if t.size else t


def _interp(traj: pd.DataFrame, col: str, t: np.ndarray) -> np.ndarray:
    return np.interp(t, traj.t.to_numpy(), traj[col].to_numpy())


def _dropout_mask(t: np.ndarray, per_min: float, mean_s: float, rng: np.random.Generator) -> np.ndarray:
    keep = np.ones(t.size, dtype=bool)
    if per_min <= 0 or t.size == 0:
        return keep
    span = t[-1] - t[0]
    n = rng.poisson(per_min * span / 60.0)
    for start in rng.uniform(t[0], t[-1], size=n):
        keep &= ~((t >= start) & (t < start + rng.exponential(mean_s)))
    return keep


def _command_log(traj: pd.DataFrame, rate: float, rng: np.random.Generator) -> pd.DataFrame:
    """The commands as a logger records a controller's messages: one per tick at `rate` (in
    phase with the run, as the controller is) and one at every change (a continuous law
    switches between ticks), each 1-5 ms late (transport, constant) with 0.1 ms of jitter.
    Sampling the commands on a clock of their own instead would lose the one-tick pulses of
    a chattering law whenever two samples fall in one tick, which no recorder does."""
    t = traj.t.to_numpy()
    t0, t1 = float(t[0]), float(t[-1])
    ticks = t0 + np.arange(int(math.floor((t1 - t0) * rate + 1e-9)) + 1) / rate
    changed = np.r_[False, (np.diff(traj.a_p.to_numpy()) != 0) | (np.diff(traj.a_s.to_numpy()) != 0)]
    events = np.asarray(traj.attrs.get("switch_events", {}).get("t", []), float)
    events = events[(events > t0) & (events <= t1)]
    # the value published at a tick or a changed row is that row's; at a switch event
    # between rows, the next row's (the trajectory holds the old value until then)
    on_rows = np.unique(np.r_[ticks[ticks <= t1], t[changed]])
    i_rows = np.clip(np.searchsorted(t, on_rows + 1e-9, side="right") - 1, 0, t.size - 1)
    i_events = np.clip(np.searchsorted(t, events - 1e-9, side="left"), 0, t.size - 1)
    when = np.r_[on_rows, events]
    order = np.argsort(when, kind="stable")
    when, i = when[order], np.r_[i_rows, i_events][order]
    late = when + rng.uniform(0.001, 0.005) + np.abs(rng.normal(0.0, 1e-4, when.size))
    keep = np.r_[True, np.diff(late) > 0]
    return pd.DataFrame({"t": late[keep], "a_p": traj.a_p.to_numpy()[i][keep], "a_s": traj.a_s.to_numpy()[i][keep]})


def sense(traj: pd.DataFrame, config: SensorConfig, seed: int = 0) -> dict[str, pd.DataFrame]:
    """Sample `traj` (columns t x y psi u v r a_p a_s, dense) through the sensors.

    Returns tables: 'gps' (t, x, y), 'compass' (t, psi; unwrapped, radians), 'dvl' (t, u, v)
    when configured, 'commands' (t, a_p, a_s, zero-order hold of the controller's output).
    """
    rng = np.random.default_rng(seed)
    t0, t1 = float(traj.t.iloc[0]), float(traj.t.iloc[-1])
    out: dict[str, pd.DataFrame] = {}
    tg = _clock(t0, t1, config.gps_rate, rng)
    tg = tg[_dropout_mask(tg, config.gps_dropout_rate_per_min, config.gps_dropout_mean_s, rng)]
    out["gps"] = pd.DataFrame({
        "t": tg,
        "x": _interp(traj, "x", tg) + rng.normal(0, config.gps_noise_m, tg.size),
        "y": _interp(traj, "y", tg) + rng.normal(0, config.gps_noise_m, tg.size),
    })
    tc = _clock(t0, t1, config.compass_rate, rng)
    out["compass"] = pd.DataFrame({"t": tc, "psi": _interp(traj, "psi", tc) + rng.normal(0, config.compass_noise_rad, tc.size),
                                   "r": _interp(traj, "r", tc)})
    if config.dvl_rate:
        td = _clock(t0, t1, config.dvl_rate, rng)
        out["dvl"] = pd.DataFrame({"t": td, "u": _interp(traj, "u", td) + rng.normal(0, config.dvl_noise_mps, td.size),
                                   "v": _interp(traj, "v", td) + rng.normal(0, config.dvl_noise_mps, td.size)})
    out["commands"] = _command_log(traj, config.command_rate, rng)
    return out
