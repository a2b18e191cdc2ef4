"""Finding the switching structure of a logged spiral: command levels, switch instants, the
switching axis, and whole periods. Shared by calibration and by the replay's controller
inference. Works on canonical-table arrays (SI, radians)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .smoothing import savgol

from .errors import EstimationError


def wrap(a):
    """Angles to [-pi, pi] (rint, not %, which costs ten times as much on arrays)."""
    a = np.asarray(a)
    with np.errstate(invalid="ignore"):  # an infinite angle is NaN, as it should be
        return a - (2 * np.pi) * np.rint(a * (0.5 / np.pi))


def circular_mean(a: np.ndarray) -> tuple[float, float]:
    """Mean angle and its standard error [rad] (from the mean resultant length)."""
    a = np.asarray(a, float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return math.nan, math.nan
    c, s = np.mean(np.cos(a)), np.mean(np.sin(a))
    R = min(math.hypot(c, s), 1.0)
    spread = math.sqrt(max(-2 * math.log(R), 0.0)) if R > 0 else math.pi
    return math.atan2(s, c), spread / math.sqrt(a.size)


@dataclass(frozen=True)
class Levels:
    lo: float
    hi: float
    share: float  # fraction of samples at one of the two levels

    @property
    def a0(self) -> float:
        return 0.5 * (self.hi + self.lo)

    @property
    def da(self) -> float:
        return 0.5 * (self.hi - self.lo)


def command_levels(a_p: np.ndarray) -> Levels | None:
    """The two command levels the law switches between: of the frequent levels, the pair with
    the most transitions between them (a constant phase at a third level does not count).
    None when the command never alternates."""
    a = np.round(a_p[np.isfinite(a_p)], 2)
    if a.size == 0:
        return None
    vals, counts = np.unique(a, return_counts=True)
    frequent = vals[counts >= 0.02 * a.size]
    change = np.nonzero(np.diff(a) != 0)[0]
    pairs: dict[tuple[float, float], int] = {}
    for i in change:
        p, q = a[i], a[i + 1]
        if p in frequent and q in frequent:
            key = (min(p, q), max(p, q))
            pairs[key] = pairs.get(key, 0) + 1
    if not pairs:
        return None
    (lo, hi), n = max(pairs.items(), key=lambda kv: kv[1])
    if n < 3:
        return None
    share = float(np.count_nonzero((a == lo) | (a == hi)) / a.size)
    return Levels(float(lo), float(hi), share)


@dataclass(frozen=True)
class Switches:
    """Switch instants [s]: up (low -> high command) and down, with how they were found."""

    up: np.ndarray
    down: np.ndarray
    source: str  # "commands" or "heading"
    levels: Levels | None


def switches_from_commands(t: np.ndarray, a_p: np.ndarray, levels: Levels) -> Switches:
    lvl = np.full(a_p.shape, np.nan)
    lvl[np.isclose(a_p, levels.lo, atol=0.01)] = -1.0
    lvl[np.isclose(a_p, levels.hi, atol=0.01)] = 1.0
    ok = np.isfinite(lvl)
    tt, ll = t[ok], lvl[ok]
    change = np.nonzero(np.diff(ll) != 0)[0] + 1
    when, to = drop_blips(tt[change], ll[change])
    return Switches(when[to > 0], when[to < 0], "commands", levels)


BLIP_SHARE = 0.15  # a level held for less than this share of the median hold is a grazing re-crossing


def drop_blips(when: np.ndarray, to: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Switch instants with the grazing re-crossings taken out: just after a switch the
    heading can cross back over the surface for a tick or two (the turn rate dips as the
    thrust changes), and the discrete law switches back and forth. Such a blip, a level held
    for under BLIP_SHARE of the median hold, is no switching period: the first switch of the
    burst is the one the law made."""
    when, to = np.asarray(when, float), np.asarray(to, float)
    if when.size < 4:
        return when, to
    holds = np.diff(when)
    entered = to[:-1]  # the level each hold is at
    short = np.zeros(holds.size, bool)
    for level in (-1.0, 1.0):  # each level against its own holds: the fast turn's half is short
        sel = entered == level
        if np.count_nonzero(sel) >= 2:
            short[sel] = holds[sel] < BLIP_SHARE * float(np.percentile(holds[sel], 75))
    if not short.any():
        return when, to
    keep = np.ones(when.size, bool)
    i = 0
    while i < holds.size:
        if short[i] and keep[i]:
            # the level entered at i+1 is a blip: drop it and the switch that ends it
            keep[i + 1] = False
            if i + 2 < when.size:
                keep[i + 2] = False
            i += 2
        else:
            i += 1
    w, l = when[keep], to[keep]
    # what is left must alternate; a repeat keeps its first instant
    alt = np.r_[True, l[1:] != l[:-1]]
    return w[alt], l[alt]


def yaw_rate(t: np.ndarray, psi: np.ndarray, window_s: float = 2.0) -> np.ndarray:
    """Smoothed derivative of the unwrapped heading (Savitzky-Golay on a uniform grid)."""
    ok = np.isfinite(psi)
    tt, pp = t[ok], np.unwrap(psi[ok])
    if tt.size < 7:
        return np.full(t.shape, np.nan)
    dt = float(np.median(np.diff(tt)))
    grid = np.arange(tt[0], tt[-1], dt)
    g = np.interp(grid, tt, pp)
    win = max(5, int(round(window_s / dt)) | 1)
    if win >= grid.size:
        win = (grid.size - 1) | 1
        if win < 5:
            return np.full(t.shape, np.nan)
    r = savgol(g, win, 2, 1, dt)
    return np.interp(t, grid, r, left=np.nan, right=np.nan)


def switches_from_heading(t: np.ndarray, psi: np.ndarray) -> Switches:
    """Without logged commands: the yaw rate has two levels; a switch is where it crosses their
    midpoint (with hysteresis), lagging the command by the rate's response time."""
    r = yaw_rate(t, psi, window_s=1.0)
    ok = np.isfinite(r)
    if np.count_nonzero(ok) < 20:
        raise EstimationError("too few heading samples to find the switches")
    rv = r[ok]
    lo, hi = np.percentile(rv, 10), np.percentile(rv, 90)
    for _ in range(20):  # two-means on the yaw rate
        mid = 0.5 * (lo + hi)
        a, b = rv[rv < mid], rv[rv >= mid]
        if a.size == 0 or b.size == 0:
            break
        lo, hi = float(a.mean()), float(b.mean())
    if hi - lo < 0.2 * max(abs(hi), abs(lo), 1e-9):
        return Switches(np.zeros(0), np.zeros(0), "heading", None)
    band = 0.25 * (hi - lo)
    mid = 0.5 * (lo + hi)
    state = 0
    up, down = [], []
    tt = t[ok]
    for ti, ri in zip(tt, rv):
        if ri > mid + band and state <= 0:
            if state < 0:
                up.append(ti)
            state = 1
        elif ri < mid - band and state >= 0:
            if state > 0:
                down.append(ti)
            state = -1
    # The rate crosses the midpoint about half way through its response: refine each
    # instant to the midpoint crossing itself.
    def refine(ts, rising):
        out = []
        for ti in ts:
            i = np.searchsorted(tt, ti)
            j = i
            while j > 0 and ((rv[j - 1] > mid) if rising else (rv[j - 1] < mid)):
                j -= 1
            if 0 < j < tt.size:
                r0, r1 = rv[j - 1], rv[j]
                out.append(tt[j - 1] + (mid - r0) / (r1 - r0) * (tt[j] - tt[j - 1]) if r1 != r0 else tt[j])
            else:
                out.append(ti)
        return np.asarray(out)

    return Switches(refine(up, True), refine(down, False), "heading", None)


def find_switches(t: np.ndarray, psi: np.ndarray, a_p: np.ndarray | None) -> Switches:
    if a_p is not None and np.any(np.isfinite(a_p)):
        levels = command_levels(a_p)
        if levels is None:
            return Switches(np.zeros(0), np.zeros(0), "commands", None)
        return switches_from_commands(t, a_p, levels)
    return switches_from_heading(t, psi)


def heading_at(t: np.ndarray, psi_unwrapped: np.ndarray, when: np.ndarray) -> np.ndarray:
    return np.interp(when, t, psi_unwrapped, left=np.nan, right=np.nan)


TREND_BLOCK_CELLS = 1 << 20  # window cells held at once by trend_before (8 MiB of float64 an array)


def trend_before(t: np.ndarray, psi_unwrapped: np.ndarray, when: np.ndarray, gap_s: float = 0.4,
                 span_s: float = 1.5) -> tuple[np.ndarray, np.ndarray]:
    """Heading and turn rate at each instant, extrapolated from the heading's straight-line
    trend over [when - gap - span, when - gap] (a least-squares line through the finite
    headings there, four at least).

    The trend ends before the command actually changed (at most gap_s before it was logged),
    so its value at the logged instant is sigma + r * delay exactly: the heading's curvature
    after the real switch, which would bias a plain reading, never enters.

    Every window at once, in closed form on the centred times and headings (a 16 h trial's
    16,000 np.polyfit calls took 1.2 s); a block of windows at a time, each padded to the
    longest."""
    when = np.asarray(when, float)
    psi = np.full(when.shape, np.nan)
    rate = np.full(when.shape, np.nan)
    lo = np.searchsorted(t, when - gap_s - span_s, side="left")
    hi = np.searchsorted(t, when - gap_s, side="right")
    width = int(np.max(hi - lo, initial=0))
    if width < 4:
        return psi, rate
    t_pad, p_pad = np.r_[t, np.nan], np.r_[psi_unwrapped, np.nan]  # index t.size: the padding
    offs = np.arange(width)
    step = max(1, TREND_BLOCK_CELLS // width)
    for a in range(0, when.size, step):
        b = min(a + step, when.size)
        idx = lo[a:b, None] + offs[None, :]
        idx = np.where(idx < hi[a:b, None], idx, t.size)
        tt, pp = t_pad[idx] - when[a:b, None], p_pad[idx]
        ok = np.isfinite(pp) & np.isfinite(tt)
        n = ok.sum(axis=1)
        nn = np.maximum(n, 1)[:, None]
        t_mean = np.where(ok, tt, 0.0).sum(axis=1, keepdims=True) / nn
        p_mean = np.where(ok, pp, 0.0).sum(axis=1, keepdims=True) / nn
        dt = np.where(ok, tt - t_mean, 0.0)
        dp = np.where(ok, pp - p_mean, 0.0)
        sxx = (dt * dt).sum(axis=1)
        good = (n >= 4) & (sxx > 0)
        slope = (dt * dp).sum(axis=1) / np.where(good, sxx, 1.0)
        rate[a:b][good] = slope[good]
        psi[a:b][good] = (p_mean[:, 0] - slope * t_mean[:, 0])[good]
    return psi, rate


@dataclass(frozen=True)
class Axis:
    """Switching axis sigma [rad] with its standard error, and the switch delay [s]: the time
    from the heading crossing sigma (or sigma + pi) to the logged switch."""

    sigma: float
    sigma_se: float
    delay_s: float
    spread: float  # circular spread of the headings at up-switches [rad]
    rates: tuple[float, float] = (math.nan, math.nan)  # turn rates before up- and down-switches [rad/s]


def switching_axis(t, psi_unwrapped, sw: Switches, tick: float | None = None) -> Axis:
    """sigma from the headings at the switches. A switch is logged a little after the heading
    crossed the surface (controller sampling, logging clock, resampling): with the heading
    read off its pre-switch trend (`trend_before`), the up-switches sit at sigma + r_lo * delay
    and the down-switches at sigma + pi + r_hi * delay, r_lo and r_hi being the turn rates
    before them; the two together give sigma and the delay. With a discrete controller's
    `tick` [s] known (`controller_tick`), sigma comes from the tick intervals instead
    (`axis_from_ticks`), and the delay reported is the mean of the intervals' positions."""
    psi_up, rate_up = trend_before(t, psi_unwrapped, sw.up)
    psi_dn, rate_dn = trend_before(t, psi_unwrapped, sw.down)
    m_up, se_up = circular_mean(psi_up)
    m_dn, se_dn = circular_mean(wrap(psi_dn - math.pi))
    spread_up = se_up * math.sqrt(max(np.count_nonzero(np.isfinite(psi_up)), 1))
    r_lo, r_hi = float(np.nanmedian(rate_up)), float(np.nanmedian(rate_dn))
    if tick is not None and np.count_nonzero(np.isfinite(psi_up)) >= 3:
        # the real switch is at most a tick (and the transport delay) before the logged one:
        # the trend may end that close, and is extrapolated less far
        gap = tick + TICK_GAP_S
        pu, ru = trend_before(t, psi_unwrapped, sw.up, gap_s=gap)
        pd_, rd = trend_before(t, psi_unwrapped, sw.down, gap_s=gap)
        noise = heading_trend_error(t, psi_unwrapped, gap_s=gap)
        sigma, se = axis_from_ticks(pu, ru, pd_, rd, tick, noise)
        se = math.hypot(se, TREND_MODEL_SD)
        delay = float(wrap(m_up - sigma)) / r_lo if math.isfinite(r_lo) and abs(r_lo) > 1e-6 else math.nan
        return Axis(sigma, se, delay, spread_up, (r_lo, r_hi))
    sigma, se, delay = solve_switch_delay(m_up, se_up, m_dn, se_dn, r_lo, r_hi)
    return Axis(sigma, se, delay, spread_up, (r_lo, r_hi))


def heading_trend_error(t: np.ndarray, psi_unwrapped: np.ndarray, gap_s: float = 0.4, span_s: float = 1.5) -> float:
    """The standard error [rad] of `trend_before`'s heading at a switch: the compass's own
    noise (from successive differences, the turn taken out) through a straight-line fit of
    span_s extrapolated gap_s + span_s / 2 from its centre."""
    ok = np.isfinite(psi_unwrapped)
    tt, pp = t[ok], psi_unwrapped[ok]
    if tt.size < 10:
        return math.radians(1.0)
    d = np.diff(pp)
    dt = np.diff(tt)
    keep = dt > 1e-6
    rate = d[keep] / dt[keep]
    # second differences cancel the turn; their spread is sqrt(6) sample noises
    dd = np.diff(rate * dt[keep])
    noise = 1.4826 * float(np.median(np.abs(dd - np.median(dd)))) / math.sqrt(6.0)
    n = max(span_s / float(np.median(dt[keep])), 3.0)
    x0 = gap_s + span_s / 2
    return noise * math.sqrt(1.0 / n + x0 ** 2 / (n * span_s ** 2 / 12.0))


TICK_RATES_HZ = (2.0, 4.0, 5.0, 8.0, 10.0, 16.0, 20.0, 25.0, 40.0, 50.0, 100.0)  # slowest first
TICK_LOCK = 0.95  # mean resultant length of the switch times' phases on a controller's tick grid
TICK_GAP_S = 0.05  # a logger's transport delay after the tick, at most
# The pre-switch trend is a straight line through a heading still settling from the last
# switch: a systematic part of its error that no scatter shows. Over random trials
# (sim.trials, seeds 100-199) the tick intervals' sd alone covered the axis within 2 sd in
# 79 % of them; with 0.15° beside it, 95 %.
TREND_MODEL_SD = math.radians(0.15)


def controller_tick(times: np.ndarray) -> float | None:
    """The tick [s] of the discrete controller that made these switch instants: the longest
    candidate interval on whose grid they all fall (their phases modulo it agree to a few
    per cent), or None (a continuous law, or jittered times). A logger stamps a controller's
    commands at its ticks (plus a constant transport delay), so the grid shows in them."""
    times = np.asarray(times, float)
    times = times[np.isfinite(times)]
    if times.size < 8:
        return None
    for hz in TICK_RATES_HZ:
        z = np.exp(2j * np.pi * (times - times[0]) * hz)
        if abs(z.mean()) > TICK_LOCK:
            return 1.0 / hz
    return None


AXIS_BLOCK = 256  # switches a block in axis_from_ticks (8 MiB of float64 for its 4,001 points)
AXIS_GRID = 4001  # points of sigma's likelihood, over the switches' whole span
AXIS_COARSE = 10  # every tenth of them first, to find where the posterior lives
AXIS_CUT = 50.0  # log-likelihood below the maximum whose points weigh nothing (exp(-50) = 2e-22)


def _axis_loglik(lo: np.ndarray, hi: np.ndarray, grid: np.ndarray, s: float) -> np.ndarray:
    """The sum over switches of log P(sigma in [lo, hi], blurred by s) at each grid point, a
    block of switches at a time (a 16 h trial's 8,000 switches held 1 GB at once); each
    block's rows are added to the sum so far in their order, the order numpy's sum over all
    rows at once takes, so a point's figure is the same to the bit whatever the blocks."""
    from .smoothing import normal_cdf

    loglik = np.zeros(grid.size)
    for a in range(0, lo.size, AXIS_BLOCK):
        p = (normal_cdf((hi[a:a + AXIS_BLOCK, None] - grid[None, :]) / s)
             - normal_cdf((lo[a:a + AXIS_BLOCK, None] - grid[None, :]) / s))
        loglik = np.sum(np.vstack([loglik[None, :], np.log(np.maximum(p, 1e-300))]), axis=0)
    return loglik


def axis_from_ticks(psi_up: np.ndarray, rate_up: np.ndarray, psi_dn: np.ndarray, rate_dn: np.ndarray, tick: float,
                    noise: float) -> tuple[float, float]:
    """sigma and its standard error from a discrete controller's switches: it switches on its
    first tick after the heading crossed the axis (sigma, or sigma + pi going down), so at a
    switch logged at heading h after turning at rate r, sigma lies in [h - r tick, h] (the
    tick's phase against the crossing unknown, uniform). The product of these intervals,
    each blurred by the heading's own error `noise` [rad], is sigma's likelihood; its mean
    and sd are the estimate. When the orbit samples the tick's phases, the intervals narrow
    sigma far below r tick; when it locks onto one phase, sigma keeps the width r tick /
    sqrt(12) it honestly has. The two-equation solve for one mean delay (`solve_switch_delay`)
    is ill-conditioned when the two turn rates are close (small da): 9° off at 5 Hz, da 10."""
    h = np.r_[psi_up, wrap(psi_dn - math.pi)]
    r = np.r_[rate_up, rate_dn]
    ok = np.isfinite(h) & np.isfinite(r)
    h, r = h[ok], r[ok]
    ref, _ = circular_mean(h)
    h = ref + wrap(h - ref)
    w = r * tick
    lo, hi = h - np.maximum(w, 0.0), h - np.minimum(w, 0.0)
    mid = float(np.median(0.5 * (lo + hi)))
    span = float(np.max(np.abs(w))) + 6.0 * noise + 6.0 * float(np.std(0.5 * (lo + hi)))
    grid = np.linspace(mid - span, mid + span, AXIS_GRID)
    s = max(noise, 1e-4)
    # the likelihood is log-concave (each switch's is a uniform blurred by a normal), so the
    # coarse grid's points above its maximum less AXIS_CUT, one coarse step wider on each
    # side, hold every fine point the posterior can weigh by more than exp(-AXIS_CUT); the
    # fine grid is evaluated there only (a 16 h trial's 8,000 switches x 4,001 points took 0.9 s)
    coarse = _axis_loglik(lo, hi, grid[::AXIS_COARSE], s)
    near = np.flatnonzero(coarse > coarse.max() - AXIS_CUT)
    a = max(int(near[0]) - 1, 0) * AXIS_COARSE
    b = min((int(near[-1]) + 1) * AXIS_COARSE, grid.size - 1)
    grid = grid[a:b + 1]
    loglik = _axis_loglik(lo, hi, grid, s)
    post = np.exp(loglik - loglik.max())
    post /= post.sum()
    mean = float(np.sum(post * grid))
    sd = float(math.sqrt(max(np.sum(post * (grid - mean) ** 2), 0.0)))
    return float(wrap(mean)), sd


def solve_switch_delay(a_up: float, se_up: float, a_dn: float, se_dn: float, r_lo: float,
                       r_hi: float) -> tuple[float, float, float]:
    """The angle A and the delay d from a_up = A + r_lo d and a_dn = A + r_hi d (the mean
    angles at up- and down-switches, down already shifted by pi, with the turn rates before
    them); returns (A, its standard error, d). A delay outside (-0.3, 1) s is not believed."""
    if not math.isfinite(a_dn):
        return a_up, se_up, 0.0
    if not math.isfinite(a_up):
        return a_dn, se_dn, 0.0
    diff = r_hi - r_lo
    usable = math.isfinite(diff) and abs(diff) > 1e-3
    delay = float(wrap(a_dn - a_up)) / diff if usable else 0.0
    if not -0.3 < delay < 1.0:
        delay = 0.0
    angle = float(wrap(a_up - r_lo * delay)) if math.isfinite(r_lo) else a_up
    k = r_lo / diff if usable else 0.0  # both means enter through the two-equation solve
    return angle, math.sqrt(((1 + k) * se_up) ** 2 + (k * se_dn) ** 2), float(delay)
