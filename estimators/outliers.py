"""GPS multipath jumps taken out of a position track before the drift is averaged: a fix that
leaves the local path by metres, out and back, is no motion (a 6-25 m jump at 1 Hz moves that
period's centroid by metres, and a trial's Δψ by degrees with a tight interval).

Works on the canonical table's arrays, where each fix has been interpolated onto the rows."""
from __future__ import annotations

import math

import numpy as np
import pandas as pd
from pandas.api.indexers import BaseIndexer

MIN_JUMP_M = 4.0  # below this a departure is GPS noise or the spiral's own curve
NOISE_SIGMAS = 6.0
WINDOW_S = 3.0


def fix_interval(t: np.ndarray, x: np.ndarray) -> float:
    """The interval [s] between the fixes behind an interpolated track: the rows between two
    fixes lie on a straight line in time, so the changes of slope mark the fixes. (Slopes in
    time, not second differences of the rows: rows at jittered times, or at the command
    switches, make a straight line's second differences nonzero, and every row looked like a
    fix.) A fix between two rows bends the line at both of them: the pair counts once."""
    ok = np.isfinite(x)
    tt, xx = t[ok], x[ok]
    if tt.size < 5:
        return float("nan")
    dt = np.diff(tt)
    step = dt > 0
    slope = np.diff(xx)[step] / dt[step]
    ends = tt[1:][step]  # the row at the end of each segment
    scale = max(float(np.median(np.abs(slope))), 1e-9)
    at = np.flatnonzero(np.abs(np.diff(slope)) > 1e-6 * scale)
    # a fix between two rows bends the line at both: a pair of adjacent kinks is one fix (a
    # longer run is a track that bends at every row, a position every row)
    run = np.cumsum(np.diff(at, prepend=at[:1]) > 1)  # which run of adjacent kinks each is in
    first = np.diff(run, prepend=-1) != 0
    keep = first | (np.bincount(run)[run] != 2)
    kinks = ends[:-1][at[keep]]
    if kinks.size < 3:
        return float(np.median(dt))
    return float(np.median(np.diff(kinks)))


class _Windows(BaseIndexer):
    """pandas' rolling windows given as row bounds [lo, hi)."""

    def get_window_bounds(self, num_values=0, min_periods=None, center=None, closed=None, step=None):
        return self.lo, self.hi


def _running_median(t: np.ndarray, v: np.ndarray, half: float) -> np.ndarray:
    """The median of the finite values of `v` within ±half of each sample's time (NaN where
    there are none): pandas' rolling median (a sorted skip list, rows in and out as the window
    slides) over each row's window of times. The middle value, or the mean of the middle two,
    as np.nanmedian gives; numpy's padded windows took 1.3 s of a 16 h calibrate."""
    lo = np.searchsorted(t, t - half, side="left").astype(np.int64)
    hi = np.searchsorted(t, t + half, side="right").astype(np.int64)
    return pd.Series(np.asarray(v, float)).rolling(_Windows(lo=lo, hi=hi), min_periods=1).median().to_numpy()


PARALLEL_ROWS = 100_000  # above this, the two running medians run side by side


def _running_medians(t: np.ndarray, x: np.ndarray, y: np.ndarray, half: float) -> tuple[np.ndarray, np.ndarray]:
    """The running medians of x and of y. On a long track, x's on a second thread while y's
    runs here: pandas' median releases the GIL, and the two are independent, so the result
    is the same as one after the other (0.13 s of a 16 h calibrate's 0.3 s)."""
    if t.size < PARALLEL_ROWS:
        return _running_median(t, x, half), _running_median(t, y, half)
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(1, thread_name_prefix="auv-replay-median") as pool:
        mx = pool.submit(_running_median, t, x, half)
        my = _running_median(t, y, half)
        return mx.result(), my


def reject_multipath(t: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """x, y with the rows that a jumped fix pulled away replaced by the track between the
    fixes either side (as if the jumped fix had not been taken), and how many fixes jumped. A
    jump is a departure from the running median of the track over WINDOW_S beyond
    max(MIN_JUMP_M, NOISE_SIGMAS robust sigmas of the departures); the rows within one fix
    interval of it (the interpolation's triangle) go with it.

    The rows were replaced by the running median itself before; at 1 Hz a 3 s window holds
    the jump's whole triangle (two thirds of its rows), and its median, pulled metres toward
    the jump, went into the period's centroid: on sim.trials' seeds 0-59 the worst Δψ error
    was 3.72° (seed 4: +2.43° from its 5 jumps alone), on seeds 60-119 3.72°; interpolated
    between the fixes either side, 3.55° and 2.58° (medians 0.37 -> 0.30° and 0.46 ->
    0.36°)."""
    t = np.asarray(t, float)
    x, y = np.asarray(x, float).copy(), np.asarray(y, float).copy()
    if t.size < 20:
        return x, y, 0
    mx, my = _running_medians(t, x, y, WINDOW_S / 2)
    dev = np.hypot(x - mx, y - my)
    finite = dev[np.isfinite(dev)]
    if finite.size == 0:
        return x, y, 0
    sigma = 1.4826 * float(np.median(finite))
    limit = max(MIN_JUMP_M, NOISE_SIGMAS * sigma)
    bad = np.isfinite(dev) & (dev > limit)
    if not bad.any():
        return x, y, 0
    step = fix_interval(t, x)
    reach = step if math.isfinite(step) else 0.0
    # one jumped fix is one run of bad rows; its triangle reaches a fix interval either side
    idx = np.flatnonzero(bad)
    runs = np.split(idx, np.flatnonzero(np.diff(t[idx]) > max(reach, 1e-9) * 1.01) + 1)
    mask = np.zeros(t.size, bool)
    for run in runs:
        a, b = t[run[0]] - reach, t[run[-1]] + reach
        mask |= (t > a) & (t < b)
    ok = ~mask & np.isfinite(x) & np.isfinite(y)
    if np.count_nonzero(ok) >= 2:
        x[mask] = np.interp(t[mask], t[ok], x[ok])
        y[mask] = np.interp(t[mask], t[ok], y[ok])
    else:  # nothing left to interpolate from: the local median path
        x[mask], y[mask] = mx[mask], my[mask]
    return x, y, len(runs)


__all__ = ["reject_multipath", "fix_interval"]
