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


def _cumulative(t: np.ndarray, v: np.ndarray, max_step: float):
    """Running trapezoid integral of v over its valid samples, and of the time they cover
    (steps longer than max_step are gaps: neither integrated nor covered)."""
    ok = np.isfinite(v)
    ts, vs = t[ok], v[ok]
    dt = np.diff(ts)
    inside = dt <= max_step
    area = np.r_[0.0, np.cumsum(np.where(inside, 0.5 * (vs[1:] + vs[:-1]) * dt, 0.0))]
    covered = np.r_[0.0, np.cumsum(np.where(inside, dt, 0.0))]
    return ts, area, covered


def segment_centroids(t, x, y, bounds, min_coverage: float = 0.8) -> Centroids | None:
    """Time-average position over each [bounds[k], bounds[k+1]], from running integrals."""
    bounds = np.asarray(bounds, float)
    if bounds.size < 2:
        return None
    step = float(np.median(np.diff(t))) * 5 + 1e-9
    out, cover = [], []
    for v in (x, y):
        ts, area, covered = _cumulative(t, v, step)
        if ts.size < 2:
            return None
        A = np.interp(bounds, ts, area)
        C = np.interp(bounds, ts, covered)
        span = np.diff(bounds)
        out.append(np.diff(A) / np.where(span > 0, span, np.nan))
        cover.append(np.diff(C) / np.where(span > 0, span, np.nan))
    cov = np.minimum(cover[0], cover[1])
    # interp clamps outside the data: an interval that leaves the data is not covered
    inside = (bounds[:-1] >= max(np.nanmin(t[np.isfinite(x)]), np.nanmin(t[np.isfinite(y)]))) & \
             (bounds[1:] <= min(np.nanmax(t[np.isfinite(x)]), np.nanmax(t[np.isfinite(y)])))
    keep = inside & np.isfinite(out[0]) & np.isfinite(out[1]) & (cov >= min_coverage)
    if not np.any(keep):
        return None
    mids = 0.5 * (bounds[:-1] + bounds[1:])
    return Centroids(mids[keep], out[0][keep], out[1][keep], cov[keep])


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
