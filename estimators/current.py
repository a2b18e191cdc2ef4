"""Ocean current from circling under a constant command: the circle is closed in the water, so
the ground-track centroid of each whole turn drifts with the current."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .regression import LineFit, fit_drift, segment_centroids


@dataclass(frozen=True)
class Current:
    n: float
    e: float
    se_n: float
    se_e: float
    turns: int
    span: tuple[float, float]
    df: int = 1

    @property
    def speed(self) -> float:
        return math.hypot(self.n, self.e)

    def ci(self, level: float = 0.95) -> tuple[tuple[float, float], tuple[float, float]]:
        from .smoothing import t_quantile

        q = t_quantile(0.5 + level / 2, max(self.df, 1))
        return (self.n - q * self.se_n, self.n + q * self.se_n), (self.e - q * self.se_e, self.e + q * self.se_e)


def constant_phases(t: np.ndarray, a_p: np.ndarray, a_s: np.ndarray | None, min_s: float = 30.0) -> list[tuple[int, int]]:
    """Index ranges [i, j) where the port command holds one value (and starboard is off)."""
    if a_p is None:
        return []
    a = np.round(a_p, 2)
    ok = np.isfinite(a) & (a > 0)
    if a_s is not None:
        ok &= ~(np.abs(np.nan_to_num(a_s, nan=0.0)) > 0)
    key = np.where(ok, a, np.nan)
    # run-length encoding of the held value
    change = np.r_[True, ~((key[1:] == key[:-1]) | (np.isnan(key[1:]) & np.isnan(key[:-1])))]
    starts = np.nonzero(change)[0]
    ends = np.r_[starts[1:], a.size]
    return [(int(i), int(j)) for i, j in zip(starts, ends) if ok[i] and t[j - 1] - t[i] >= min_s]


def current_from_circles(t, x, y, psi_unwrapped, phases: list[tuple[int, int]], settle_s: float = 15.0) -> Current | None:
    """Fit the drift of per-turn centroids over every constant-command phase."""
    mids, cx, cy, weights = [], [], [], []
    spans = []
    for i, j in phases:
        tt, xx, yy, pp = t[i:j], x[i:j], y[i:j], psi_unwrapped[i:j]
        keep = tt >= tt[0] + settle_s
        tt, xx, yy, pp = tt[keep], xx[keep], yy[keep], pp[keep]
        ok = np.isfinite(pp) & np.isfinite(xx) & np.isfinite(yy)
        if np.count_nonzero(ok) < 10:
            continue
        tt, xx, yy, pp = tt[ok], xx[ok], yy[ok], pp[ok]
        direction = 1.0 if pp[-1] >= pp[0] else -1.0
        k0 = math.ceil(direction * pp[0] / (2 * math.pi))
        k1 = math.floor(direction * pp[-1] / (2 * math.pi))
        if k1 - k0 < 2:
            continue
        bounds = np.interp(direction * 2 * math.pi * np.arange(k0, k1 + 1), direction * pp, tt)
        c = segment_centroids(tt, xx, yy, bounds)
        if c is None:
            continue
        mids.extend(c.mid)
        cx.extend(c.x)
        cy.extend(c.y)
        spans.append((float(bounds[0]), float(bounds[-1])))
        weights.extend([len(phases)] * len(c.mid))
    if len(mids) < 3:
        return None
    # one line per phase would be exact; a common slope with per-phase offsets is the same
    # drift: fit it with phase dummies
    fx, fy = fit_drift(np.asarray(mids), np.asarray(cx), np.asarray(cy), groups=_groups(mids, spans))
    # Beyond the centroids' scatter, a few turns after a change of command carry the
    # vehicle's speed transient and 1 Hz fixes alias with the turn: over 32 simulated
    # circle phases (tests/test_phases.py's vehicle) the errors were 1.4-1.7 times the
    # scatter's standard error. An extra 0.4 mm/s (1 sd) is counted: with it the V_f
    # intervals of 40 three-phase trials covered the truth in 94 %, and in 99 % of 40 others
    # (seeds 40-79) that were not used to choose it; without it, in 88 %.
    se_n, se_e = math.hypot(fx.se, CIRCLE_MODEL_SD), math.hypot(fy.se, CIRCLE_MODEL_SD)
    return Current(fx.slope, fy.slope, se_n, se_e, len(mids), (spans[0][0], spans[-1][1]), df=fx.df)


CIRCLE_MODEL_SD = 0.0004  # m/s


def _groups(mids, spans) -> np.ndarray:
    g = np.zeros(len(mids), dtype=int)
    for k, (a, b) in enumerate(spans):
        for i, m in enumerate(mids):
            if a <= m <= b:
                g[i] = k
    return g


__all__ = ["Current", "constant_phases", "current_from_circles", "LineFit"]
