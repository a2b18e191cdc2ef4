"""The averaging of the paper's Remark 3 done with all the samples: the time-average position
over each whole period (its centroid) advances by exactly the mean velocity times the period,
so a line through the centroids gives the drift; its standard error is made honest under
serial correlation with a Newey-West (Bartlett, lag 2) covariance."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Centroids:
    mid: np.ndarray
    x: np.ndarray
    y: np.ndarray
    coverage: np.ndarray


def _time_average(t, v, a, b):
    sel = (t >= a) & (t <= b)
    ts, vs = t[sel], v[sel]
    ok = np.isfinite(vs)
    ts, vs = ts[ok], vs[ok]
    if ts.size < 2:
        return math.nan, 0.0
    # include the interpolated end points so each period is weighted exactly
    va, vb = np.interp([a, b], ts, vs)
    ts = np.r_[a, ts, b]
    vs = np.r_[va, vs, vb]
    covered = float(np.sum(np.diff(ts)[np.diff(ts) < 5 * np.median(np.diff(ts)) + 1e-9])) / (b - a)
    return float(np.trapezoid(vs, ts) / (b - a)), covered


def segment_centroids(t, x, y, bounds, min_coverage: float = 0.8) -> Centroids | None:
    mids, cx, cy, cov = [], [], [], []
    for a, b in zip(bounds[:-1], bounds[1:]):
        mx, kx = _time_average(t, x, a, b)
        my, ky = _time_average(t, y, a, b)
        if math.isfinite(mx) and math.isfinite(my) and min(kx, ky) >= min_coverage:
            mids.append(0.5 * (a + b))
            cx.append(mx)
            cy.append(my)
            cov.append(min(kx, ky))
    if not mids:
        return None
    return Centroids(np.asarray(mids), np.asarray(cx), np.asarray(cy), np.asarray(cov))


@dataclass(frozen=True)
class LineFit:
    slope: float
    se: float
    df: int
    residuals: np.ndarray


def _hac_slope(tm: np.ndarray, v: np.ndarray, groups: np.ndarray | None, lags: int = 2) -> tuple[LineFit, np.ndarray]:
    n = tm.size
    if groups is None:
        groups = np.zeros(n, dtype=int)
    ug = np.unique(groups)
    X = np.column_stack([tm - tm.mean()] + [(groups == g).astype(float) for g in ug])
    beta, *_ = np.linalg.lstsq(X, v, rcond=None)
    res = v - X @ beta
    df = n - X.shape[1]
    XtX_inv = np.linalg.pinv(X.T @ X)
    scores = X * res[:, None]
    S = scores.T @ scores
    for lag in range(1, lags + 1):
        w = 1.0 - lag / (lags + 1.0)
        G = scores[lag:].T @ scores[:-lag]
        S += w * (G + G.T)
    cov = XtX_inv @ S @ XtX_inv * (n / max(df, 1))
    se_hac = math.sqrt(max(cov[0, 0], 0.0))
    s2 = float(res @ res) / max(df, 1)
    se_ols = math.sqrt(max(s2 * XtX_inv[0, 0], 0.0))
    return LineFit(float(beta[0]), max(se_hac, se_ols), max(df, 1), res), scores[:, 0]


def fit_drift(mid, cx, cy, groups=None) -> tuple[LineFit, LineFit]:
    """Slopes of centroid position over time, North and East [m/s]."""
    fx, _ = _hac_slope(np.asarray(mid, float), np.asarray(cx, float), groups)
    fy, _ = _hac_slope(np.asarray(mid, float), np.asarray(cy, float), groups)
    return fx, fy


def slope_covariance(mid, fx: LineFit, fy: LineFit) -> float:
    """Covariance of the two slopes from their residuals (same design, lag-0)."""
    tm = np.asarray(mid, float) - np.mean(mid)
    sxx = float(tm @ tm)
    if sxx <= 0:
        return 0.0
    return float(np.sum(tm * tm * fx.residuals * fy.residuals)) / sxx**2 * (tm.size / max(fx.df, 1))
