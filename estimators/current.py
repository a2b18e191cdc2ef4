"""Ocean current from circling under a constant command: the circle is closed in the water, so
the ground track is the water track, which the heading and a constant speed draw, plus the
current times the time."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .regression import LineFit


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
    """The current from every constant-command phase of two whole turns or more, by dead
    reckoning: under one command, once settled, the vehicle moves through the water at a
    constant speed U and sideslip β along its heading ψ(t) (the compass's: a constant bias is
    part of β), so its ground track is

        p(t) = p0 + c (t - t̄) + U R(β) ∫ (cos ψ, sin ψ) dt,

    linear in the start p0 and (U cos β, U sin β) of each phase and in the current c shared
    by all. One least-squares fit of every position row (`_dead_reckoned`).

    Before, the current was the drift of per-turn centroids. Over the circle phases of
    sim.trials' seeds 0-59 (26) its error was 0.098 cm/s median and 0.211 at the 90th
    percentile; dead reckoned, 0.063 and 0.100; on seeds 60-119 (29, not looked at while
    writing this), 0.113 and 0.292 against 0.067 and 0.171. A turn's centroid counts its fixes
    unevenly (1-2 Hz fixes against a 10-30 s turn) and its boundary from an interpolated
    heading, and a phase of 3 turns left 1 degree of freedom; the fit uses each fix where it
    was taken, with the heading between."""
    blocks, turns = [], 0
    for i, j in phases:
        tt, xx, yy, pp = t[i:j], x[i:j], y[i:j], psi_unwrapped[i:j]
        keep = (tt >= tt[0] + settle_s) & np.isfinite(pp)
        tt, xx, yy, pp = tt[keep], xx[keep], yy[keep], pp[keep]
        if tt.size < 2:
            continue
        # the water track from every heading row, positions or not: across a GPS gap the
        # heading still turns (a 63 s gap in 300 s of circles, integrated from its two ends,
        # put the current 13.6 standard errors off)
        dt = np.diff(tt)
        cs = np.r_[0.0, np.cumsum(0.5 * (np.cos(pp[1:]) + np.cos(pp[:-1])) * dt)]
        sn = np.r_[0.0, np.cumsum(0.5 * (np.sin(pp[1:]) + np.sin(pp[:-1])) * dt)]
        ok = np.isfinite(xx) & np.isfinite(yy)
        if np.count_nonzero(ok) < 10:
            continue
        tt, xx, yy, pp, cs, sn = tt[ok], xx[ok], yy[ok], pp[ok], cs[ok], sn[ok]
        direction = 1.0 if pp[-1] >= pp[0] else -1.0
        whole = math.floor(direction * pp[-1] / (2 * math.pi)) - math.ceil(direction * pp[0] / (2 * math.pi))
        if whole < 2:  # the heading must turn for the current to part from the vehicle's own speed
            continue
        turns += whole
        blocks.append((tt, xx, yy, cs, sn))
    if turns < 3:
        return None
    return _dead_reckoned(blocks, turns)


OUTLIER_SIGMAS = 4.0  # a position row this many robust sigmas off the fit is a multipath jump


def _dead_reckoned(blocks, turns: int) -> Current | None:
    """The fit of `current_from_circles` over blocks (t, x, y, ∫cos ψ dt, ∫sin ψ dt), each
    phase's rows with a position. Each phase's own unknowns (start, U cos β, U sin β) are
    projected out of its rows (Frisch-Waugh: the same least squares), so memory is a few
    columns of the rows, whatever the number of phases. The rows that lie more than
    OUTLIER_SIGMAS robust sigmas off (multipath jumps, which the canonical table spreads over
    the rows between their neighbours) are left out and the fit repeated. The positions are fixes interpolated onto
    the rows, so the rows' errors are correlated within a fix interval: the current's
    covariance sums the scores over each fix interval and takes a Newey-West (Bartlett, 3
    lags) over those sums, within each phase; its degrees of freedom are those of the fixes."""
    from .outliers import fix_interval

    t_mid = float(np.mean(np.concatenate([bl[0] for bl in blocks])))
    designs = [_phase_design(tt, cs, sn, t_mid) for tt, _, _, cs, sn in blocks]
    obs = [np.column_stack([xx, yy]) for _, xx, yy, _, _ in blocks]
    keep = [np.ones(bl[0].size, bool) for bl in blocks]
    for rounds in range(6, 0, -1):
        parts = [_projected(L, G, ob, k) for (L, G), ob, k in zip(designs, obs, keep)]
        gtg = sum(gt.T @ gt for gt, _, _ in parts)
        if not np.linalg.cond(gtg) < 1e12:  # nothing left that parts the current from the circles
            return None
        c = np.linalg.solve(gtg, sum(gt.T @ bt for gt, bt, _ in parts))
        # every row's residual under the phase's own unknowns at this current
        res = [ob - np.einsum("nij,j->ni", L, coef[:, 2] - coef[:, :2] @ c) - np.einsum("nij,j->ni", G, c)
               for (L, G), ob, (_, _, coef) in zip(designs, obs, parts)]
        sigma = 1.4826 * float(np.median(np.abs(np.concatenate([r[k] for r, k in zip(res, keep)]))))
        new = [np.max(np.abs(r), axis=1) <= OUTLIER_SIGMAS * max(sigma, 1e-9) for r in res]
        if rounds == 1 or all(np.array_equal(a, b) for a, b in zip(new, keep)):
            break  # (the last round's rows are the ones its fit used)
        keep = new
    fix_s = float(np.nanmedian([fix_interval(bl[0], bl[1]) for bl in blocks]))
    row_s = float(np.median(np.concatenate([np.diff(bl[0]) for bl in blocks])))
    fix_s = fix_s if math.isfinite(fix_s) and fix_s > 0 else row_s
    meat = np.zeros((2, 2))
    for (tt, *_), (gt, _, _), r, k in zip(blocks, parts, res, keep):
        # a row's N and E together; the kept rows' residuals are the projected ones (Frisch-Waugh)
        scores = (gt * r[k].reshape(-1, 1)).reshape(-1, 2, 2).sum(axis=1)
        bins = np.floor((tt[k] - tt[0]) / fix_s).astype(np.int64)
        per_fix = np.zeros((int(bins[-1]) + 1 if bins.size else 0, 2))
        np.add.at(per_fix, bins, scores)
        meat += per_fix.T @ per_fix
        for lag in (1, 2, 3):
            if per_fix.shape[0] > lag:
                g = per_fix[lag:].T @ per_fix[:-lag]
                meat += (1.0 - lag / 4.0) * (g + g.T)
    bread = np.linalg.inv(gtg)
    cov = bread @ meat @ bread
    n_fixes = sum(float(bl[0][-1] - bl[0][0]) for bl in blocks) / fix_s + len(blocks)
    df = max(int(n_fixes) - 2 - 4 * len(blocks), 1)
    se_n, se_e = (math.hypot(math.sqrt(max(cov[i, i], 0.0)), CIRCLE_MODEL_SD) for i in (0, 1))
    span = (float(blocks[0][0][0]), float(blocks[-1][0][-1]))
    return Current(float(c[0]), float(c[1]), se_n, se_e, turns, span, df=df)


def _phase_design(tt, cs, sn, t_mid):
    """(L, G): a phase's rows (n, 2 equations, unknowns) for its own unknowns (x0, y0,
    U cos β, U sin β) and for the current (c_n, c_e); cs, sn: the integrals of cos ψ and
    sin ψ since the phase's first row."""
    L = np.zeros((tt.size, 2, 4))
    L[:, 0, 0] = L[:, 1, 1] = 1.0
    L[:, 0, 2], L[:, 0, 3], L[:, 1, 2], L[:, 1, 3] = cs, -sn, sn, cs
    G = np.zeros((tt.size, 2, 2))
    G[:, 0, 0] = G[:, 1, 1] = tt - t_mid
    return L, G


def _projected(L, G, ob, keep):
    """The kept rows' current columns and observations with the phase's own unknowns
    projected out, and the coefficients of that projection (4 x 3: of G's two columns and
    of the observations)."""
    Lk, Gk, bk = L[keep].reshape(-1, 4), G[keep].reshape(-1, 2), ob[keep].reshape(-1)
    M = np.column_stack([Gk, bk])
    coef, *_ = np.linalg.lstsq(Lk, M, rcond=None)
    M = M - Lk @ coef
    return M[:, :2], M[:, 2], coef


CIRCLE_MODEL_SD = 0.0004  # m/s


__all__ = ["Current", "constant_phases", "current_from_circles", "LineFit"]
