"""Calibration and model fit on synthetic logs from our own simulator and sensor models;
the truth is the noiseless model's limit cycle (the paper's averaging on the model)."""
import math

import numpy as np
import pandas as pd
import pytest

from estimators.calibrate import calibrate
from estimators.errors import EstimationError, TooLittleData
from estimators.fit import fit
from sim import MEDUSA, PARAM_NAMES, ConstantLaw, DirectionLaw, HomingLaw, Mission, limit_cycle, simulate
from sim.sensors import SensorConfig, sense


def as_logged(truth, cfg=SensorConfig(), seed=0, switch_rows=True):
    """The canonical table ingest makes of a sensor log: compass timeline plus the instants
    the command switches between its levels (here every change is one), GPS and compass
    interpolated, commands held (as tests/test_logs_* check the real ingest does).
    switch_rows=False: one row per compass sample, commands included, as a field CSV
    logger writes them."""
    s = sense(truth, cfg, seed=seed)
    c, g, k = s["compass"], s["gps"], s["commands"]
    kt, ap = k.t.to_numpy(), k.a_p.to_numpy()
    t = np.union1d(c.t.to_numpy(), kt[1:][np.diff(ap) != 0]) if switch_rows else c.t.to_numpy()
    t = t[(t >= c.t.iloc[0]) & (t <= c.t.iloc[-1])]
    i = np.clip(np.searchsorted(kt, t, side="right") - 1, 0, None)
    return pd.DataFrame({"t": t, "x": np.interp(t, g.t, g.x), "y": np.interp(t, g.t, g.y), "psi": np.interp(t, c.t, c.psi),
                         "a_p": ap[i], "a_s": k.a_s.to_numpy()[i]})


@pytest.fixture(scope="module")
def truth_10hz():
    return limit_cycle(MEDUSA, 45, 15, controller_rate=10.0)


def test_calibration_meets_the_accuracy_target(truth_10hz):
    run = simulate(MEDUSA, DirectionLaw(45, 15), duration=600.0, output_rate=20.0)
    cal = calibrate(as_logged(run, seed=11))
    assert math.degrees(cal.delta_psi - truth_10hz.delta_psi) == pytest.approx(0.0, abs=1.5)
    assert cal.v_f == pytest.approx(truth_10hz.v_f, rel=0.03)
    assert cal.a0 == 45 and cal.da == 15
    assert cal.period == pytest.approx(truth_10hz.period, rel=0.01)
    assert abs(math.degrees(cal.axis)) < 1.5  # law (11): sigma = 0
    assert 0 < cal.transient_end < 60  # the speeds settle within about 10 s (paper, Figure 6)


def test_confidence_intervals_cover_the_truth_in_at_least_90_percent(truth_10hz):
    covered_dpsi = covered_vf = 0
    n = 50
    for seed in range(n):
        run = simulate(MEDUSA, DirectionLaw(45, 15), start=(0, 0, 0.37 * seed), duration=600.0, output_rate=20.0)
        cal = calibrate(as_logged(run, seed=seed))
        covered_dpsi += cal.delta_psi_ci[0] <= truth_10hz.delta_psi <= cal.delta_psi_ci[1]
        covered_vf += cal.v_f_ci[0] <= truth_10hz.v_f <= cal.v_f_ci[1]
    assert covered_dpsi / n >= 0.9 and covered_vf / n >= 0.9


def test_any_switching_axis_gives_the_same_offset(truth_10hz):
    axis = math.radians(70)
    run = simulate(MEDUSA, DirectionLaw(45, 15, axis), duration=600.0, output_rate=20.0)
    cal = calibrate(as_logged(run, seed=2))
    assert math.degrees(cal.axis - axis) == pytest.approx(0.0, abs=1.5)
    assert math.degrees(cal.delta_psi - truth_10hz.delta_psi) == pytest.approx(0.0, abs=1.5)
    given = calibrate(as_logged(run, seed=2), axis=axis)
    assert given.axis == axis and math.degrees(given.delta_psi - truth_10hz.delta_psi) == pytest.approx(0.0, abs=0.5)


def test_without_commands_the_switches_come_from_the_heading(truth_10hz):
    run = simulate(MEDUSA, DirectionLaw(45, 15), duration=600.0, output_rate=20.0)
    cal = calibrate(as_logged(run, seed=4).drop(columns=["a_p", "a_s"]))
    assert cal.switch_source == "heading" and cal.a0 is None
    # less exact than with commands (the rate's response lags the switch), and it says so
    assert cal.delta_psi_ci[0] <= truth_10hz.delta_psi <= cal.delta_psi_ci[1]
    assert math.degrees(cal.delta_psi_ci[1] - cal.delta_psi_ci[0]) < 12.0  # still well inside the 30 deg the law tolerates (Example 3)
    assert cal.v_f == pytest.approx(truth_10hz.v_f, rel=0.03)


def test_a_current_is_measured_from_a_constant_phase_and_taken_out(truth_10hz):
    current = (0.012, -0.008)
    law = Mission(ConstantLaw(45.0), 200.0, DirectionLaw(45, 15))  # 200 s of circling first
    run = simulate(MEDUSA, law, duration=800.0, current=current, output_rate=20.0)
    log = as_logged(run, seed=5)
    log["a_s"] = 0.0
    cal = calibrate(log)
    assert cal.current is not None
    assert cal.current.n == pytest.approx(current[0], abs=0.003) and cal.current.e == pytest.approx(current[1], abs=0.003)
    assert cal.v_f == pytest.approx(truth_10hz.v_f, rel=0.05)
    raw = calibrate(log, t_from=200.0)  # the spiral alone: the current is in the drift
    assert raw.current is None and any("cannot separate" in w for w in raw.warnings)
    assert abs(raw.v_f - truth_10hz.v_f) > 0.005


def test_too_few_periods_is_too_little_data():
    run = simulate(MEDUSA, DirectionLaw(45, 15), duration=600.0, output_rate=20.0)
    with pytest.raises(TooLittleData, match="whole switching period"):
        calibrate(as_logged(run), t_from=0, t_to=60)


def test_a_log_without_a_spiral_still_reports_the_current():
    run = simulate(MEDUSA, ConstantLaw(45.0), duration=400.0, current=(0.0, 0.01), output_rate=20.0)
    with pytest.raises(TooLittleData, match="no spiral") as exc:
        calibrate(as_logged(run, seed=1))
    assert exc.value.partial["current"]["e"] == pytest.approx(0.01, abs=0.003)


def test_missing_heading_names_the_role():
    from estimators.errors import TooLittleData

    # a positions-only log (a GPS track) is no trial: valid input holding too little, exit 3
    with pytest.raises(TooLittleData, match="heading"):
        calibrate(pd.DataFrame({"t": [0.0, 1.0], "x": [0.0, 1.0], "y": [0.0, 1.0]}))


# Vehicles 1, 3 and 4 are the ones an earlier fit (segments restarted from velocities
# derived from noisy positions) missed by 5 % in V_f or 5 deg in delta psi; the sensor seeds
# differ so the command log's clock phase differs too.
@pytest.mark.slow
@pytest.mark.parametrize("vehicle, sensors", [(1, 3), (3, 11), (4, 7), (5, 3)])
def test_fit_recovers_a_vehicle_that_is_not_medusa(vehicle, sensors):
    # Each parameter scaled by its own factor in [0.5, 2] (K fixes the scale and stays).
    rng = np.random.default_rng(vehicle)
    true = MEDUSA.scaled(**{n: float(rng.uniform(0.5, 2.0)) for n in PARAM_NAMES if n != "K"})
    lc_true = limit_cycle(true, 66, 33)
    current = (0.0, 0.3 * lc_true.v_f)
    run = simulate(true, HomingLaw(66, 33, math.radians(-90), (0.0, 0.0)), start=(-20.0, 20.0, 0.0), duration=1800.0,
                   current=current, output_rate=20.0)
    f = fit(as_logged(run, seed=sensors))
    assert f.limit_cycle["delta_psi_deg"] == pytest.approx(math.degrees(lc_true.delta_psi), abs=2.0)
    assert f.limit_cycle["v_f"] == pytest.approx(lc_true.v_f, rel=0.04)
    assert f.current[0] == pytest.approx(current[0], abs=0.005) and f.current[1] == pytest.approx(current[1], abs=0.005)
    assert f.scale_fixed_by == {"K": MEDUSA.K} and f.params.K == MEDUSA.K
    assert set(f.nrmse) == {"x", "y", "psi"} and all(0 < v < 1 for v in f.nrmse.values())


def test_fixing_another_parameter_rescales_everything_but_l():
    run = simulate(MEDUSA, HomingLaw(66, 33, math.radians(-90), (0.0, 0.0)), start=(-20.0, 20.0, 0.0), duration=900.0,
                   output_rate=20.0)
    log = as_logged(run, seed=1)
    by_k = fit(log)
    by_mu = fit(log, fix={"m_u": 74.0})
    ratio = by_mu.params.K / by_k.params.K
    assert by_mu.params.m_u == pytest.approx(74.0)
    assert by_mu.params.N_r / by_k.params.N_r == pytest.approx(ratio, rel=1e-6)
    assert by_mu.params.L == pytest.approx(by_k.params.L, rel=1e-9)


def test_fit_needs_commands():
    with pytest.raises(EstimationError, match="thruster commands"):
        fit(pd.DataFrame({"t": np.arange(200.0), "x": np.zeros(200), "y": np.zeros(200), "psi": np.zeros(200)}))


def _short_homing_log():
    run = simulate(MEDUSA, HomingLaw(66, 33, math.radians(-90), (0.0, 0.0)), start=(-20.0, 20.0, 0.0), duration=300.0,
                   output_rate=20.0)
    return as_logged(run, seed=4)


def test_an_optimiser_out_of_evaluations_is_reported_not_hidden(monkeypatch):
    import estimators.fit as fit_module

    real = fit_module.least_squares

    last = {fit_module.FINAL_NFEV, fit_module.PROBE_NFEV, fit_module.FINAL_NFEV - fit_module.PROBE_NFEV}

    def starved(fun, x0, **kw):  # the real optimiser, each run of its last stage stopped after 2 evaluations
        return real(fun, x0, **{**kw, "max_nfev": 2 if kw.get("max_nfev") in last else kw.get("max_nfev")})

    monkeypatch.setattr(fit_module, "least_squares", starved)
    f = fit(_short_homing_log())
    assert not f.converged
    assert any("still creeping" in w for w in f.warnings)


def test_an_optimiser_failure_is_one_error_not_a_traceback(monkeypatch):
    import estimators.fit as fit_module

    def broken(fun, x0, **kw):
        raise np.linalg.LinAlgError("SVD did not converge")

    monkeypatch.setattr(fit_module, "least_squares", broken)
    with pytest.raises(ArithmeticError, match="output-error optimiser failed: SVD did not converge"):
        fit(_short_homing_log())


def test_a_logger_that_samples_commands_on_its_own_rows_still_calibrates(truth_10hz):
    # A field CSV logger writes one row per compass sample, commands included, so every
    # switch is up to 0.1 s late and the periods spread over 21.5-21.8 s; the transient
    # test must not take that spread for a transient (this run once ended it at 541 s).
    run = simulate(MEDUSA, DirectionLaw(45, 15), start=(0, 0, 0.37 * 35), duration=600.0, output_rate=20.0)
    cal = calibrate(as_logged(run, seed=35, switch_rows=False))
    assert cal.transient_end < 60 and cal.cycles >= 20
    assert math.degrees(cal.delta_psi - truth_10hz.delta_psi) == pytest.approx(0.0, abs=1.5)
    assert cal.v_f == pytest.approx(truth_10hz.v_f, rel=0.03)


@pytest.mark.parametrize("n,window,order,deriv", [(1000, 21, 3, 0), (1000, 21, 3, 1), (500, 11, 2, 1), (50, 49, 2, 0),
                                                  (31, 31, 3, 1), (200, 5, 2, 2)])
def test_our_savitzky_golay_is_scipys(n, window, order, deriv):
    """estimators.smoothing.savgol against scipy.signal.savgol_filter (mode interp), the
    reference it replaces to keep scipy.signal out of the start-up."""
    from scipy.signal import savgol_filter
    from scipy.stats import t

    from estimators.smoothing import savgol, t_quantile

    v = np.cumsum(np.random.default_rng(n + window).normal(size=n))
    ref = savgol_filter(v, window, order, deriv=deriv, delta=0.1)
    np.testing.assert_allclose(savgol(v, window, order, deriv, 0.1), ref, rtol=0, atol=1e-12 * np.max(np.abs(ref)))
    for p, df in ((0.975, 3), (0.975, 40.5), (0.5, 7), (0.995, 1)):
        assert t_quantile(p, df) == t.ppf(p, df)


def test_the_commands_start_without_scipy_stats_or_signal():
    import subprocess
    import sys

    code = ("import sys, replay.cli, estimators.calibrate, estimators.fit, replay.pipeline; "
            "print(sorted(m for m in ('scipy.stats', 'scipy.signal') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_the_axis_likelihood_over_many_switches_is_the_one_sum_in_bounded_memory():
    """axis_from_ticks adds the switches' log-likelihoods a block at a time, and on the fine
    grid only where a coarse pass finds the posterior: the figures of the whole matrix over
    the whole grid (the reference below) to 1e-12, and a 16 h trial's 8,000 switches no
    longer hold a gigabyte (8,000 x 4,001 points, several arrays of them)."""
    import math
    import tracemalloc

    from estimators.smoothing import normal_cdf
    from estimators.spiral import axis_from_ticks, circular_mean, wrap

    rng = np.random.default_rng(5)
    n, tick, noise = 700, 0.1, math.radians(0.8)
    rate = rng.choice([-1.0, 1.0], n) * rng.uniform(0.2, 0.4, n)
    h = 0.3 + rate * tick * rng.uniform(0, 1, n) + rng.normal(0, noise, n)
    up = n // 2
    sigma, sd = axis_from_ticks(h[:up], rate[:up], h[up:] + math.pi, rate[up:], tick, noise)
    # the reference: the same likelihood with every switch in one matrix
    hh, r = np.r_[h[:up], wrap(h[up:] + math.pi - math.pi)], rate
    ref, _ = circular_mean(hh)
    hh = ref + wrap(hh - ref)
    w = r * tick
    lo, hi = hh - np.maximum(w, 0.0), hh - np.minimum(w, 0.0)
    mid = float(np.median(0.5 * (lo + hi)))
    span = float(np.max(np.abs(w))) + 6.0 * noise + 6.0 * float(np.std(0.5 * (lo + hi)))
    grid = np.linspace(mid - span, mid + span, 4001)
    p = normal_cdf((hi[:, None] - grid[None, :]) / noise) - normal_cdf((lo[:, None] - grid[None, :]) / noise)
    loglik = np.sum(np.log(np.maximum(p, 1e-300)), axis=0)
    post = np.exp(loglik - loglik.max())
    post /= post.sum()
    mean = float(np.sum(post * grid))
    assert math.isclose(sigma, float(wrap(mean)), rel_tol=1e-12, abs_tol=1e-15)
    assert math.isclose(sd, math.sqrt(max(float(np.sum(post * (grid - mean) ** 2)), 0.0)), rel_tol=1e-9)
    assert post.max() < 0.5  # the posterior spans many grid points: the cut is tested, not one point
    assert abs(sigma - 0.3) < 5 * sd + 1e-3  # and it finds the axis the switches were drawn around
    big = 8000
    rate = rng.choice([-1.0, 1.0], big) * 0.3
    h = 0.3 + rate * tick * rng.uniform(0, 1, big)
    tracemalloc.start()
    axis_from_ticks(h[:4000], rate[:4000], h[4000:] + math.pi, rate[4000:], tick, noise)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 64 * 2**20, peak / 2**20  # before: about 1 GB


def test_the_running_median_is_each_windows_own_median():
    """The multipath filter's running median against nanmedian row by row, with gaps, NaNs
    and windows of every length."""
    import warnings

    from estimators.outliers import _running_median

    rng = np.random.default_rng(4)
    t = np.cumsum(rng.uniform(0.05, 0.15, 3000))
    v = rng.normal(size=t.size)
    v[rng.random(t.size) < 0.05] = np.nan
    v[1000:1100] = np.nan  # windows of no finite value
    got = _running_median(t, v, 1.5)
    ref = np.full(t.size, np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for i in range(t.size):
            ref[i] = np.nanmedian(v[(t >= t[i] - 1.5) & (t <= t[i] + 1.5)])
    assert np.array_equal(got, ref, equal_nan=True) and np.isnan(got).any()
    # a long track's two medians side by side on two threads: each as on its own
    from estimators import outliers

    long_t = np.arange(outliers.PARALLEL_ROWS + 10) * 0.1
    x, y = rng.normal(size=(2, long_t.size))
    mx, my = outliers._running_medians(long_t, x, y, 1.5)
    assert np.array_equal(mx, _running_median(long_t, x, 1.5)) and np.array_equal(my, _running_median(long_t, y, 1.5))
    assert not np.array_equal(mx, my)


def test_the_calibration_counts_the_jumped_fixes_and_the_gaps():
    """1 Hz GPS interpolated to the compass rows, five fixes that jumped 20 m (the triangle an
    interpolated jump makes) and a 12 s stretch without a position: the calibration says so
    (before, the jumps were in a note and the gaps nowhere)."""
    cfg = SensorConfig(gps_rate=1.0, gps_noise_m=0.3)
    run = simulate(MEDUSA, DirectionLaw(45, 15), duration=600.0, output_rate=20.0)
    df = as_logged(run, cfg, seed=3)
    t = df.t.to_numpy()
    x = df.x.to_numpy().copy()
    fixes = np.round(t[np.searchsorted(t, [100.0, 180.0, 260.0, 420.0, 500.0])])
    for tk in fixes:
        near = np.abs(t - tk) < 1.0
        x[near] += 20.0 * (1.0 - np.abs(t[near] - tk))
    gap = (t >= 330.0) & (t < 342.0)
    x[gap] = np.nan
    y = df.y.to_numpy().copy()
    y[gap] = np.nan
    cal = calibrate(df.assign(x=x, y=y))
    g = cal.positions()
    assert g["multipath_jumps"] == 5
    assert g["interval_s"] == pytest.approx(1.0, abs=0.05)
    assert g["gaps"] == 1 and g["gap_s"] == pytest.approx(12.0, abs=0.3)
    assert g["periods_dropped"] in (1, 2)  # a 12 s gap in a 21.7 s period leaves it under 80 % covered
    line = cal.positions_line()
    assert "5 jumped by metres" in line and "1 gap(s)" in line
    assert cal.detail["replaced_t"].size > 0


def test_a_wide_interval_says_how_many_periods_would_narrow_it():
    """A short trial (eight periods, 1 Hz GPS at 1.5 m) gets a wide Δψ interval and a note with
    the number of periods that would bring it near ±1.5°; a trial of that many periods, with
    other noise, does (the slope's standard error over n centroids falls as n^-1.5)."""
    import re

    cfg = SensorConfig(gps_rate=1.0, gps_noise_m=1.5)
    short = calibrate(as_logged(simulate(MEDUSA, DirectionLaw(45, 15), duration=200.0, output_rate=20.0), cfg, seed=0))
    half = math.degrees(short.delta_psi_ci[1] - short.delta_psi)
    (note,) = [w for w in short.warnings if "interval is" in w]
    assert half > 3.0 and f"±{half:.1f}°" in note
    n = int(re.search(r"about (\d+) periods", note).group(1))
    assert n > short.cycles
    run = simulate(MEDUSA, DirectionLaw(45, 15), duration=short.transient_end + (n + 1.5) * short.period,
                   output_rate=20.0)
    long = calibrate(as_logged(run, cfg, seed=10))
    assert long.cycles >= n
    assert math.degrees(long.delta_psi_ci[1] - long.delta_psi) <= 1.5 * 1.2


def test_the_fix_interval_of_an_interpolated_track_and_of_a_smooth_one():
    """Fixes every 1 s interpolated onto jittered 10 Hz rows (a fix between two rows bends
    the line at both): 1 s. A track that bends at every row (a navigation filter's): its row
    interval. Before, the first read 0.1 s (second differences of jittered rows are not zero)."""
    from estimators.outliers import fix_interval

    rng = np.random.default_rng(0)
    t = np.sort(np.arange(0.0, 300.0, 0.1) + rng.normal(0, 0.003, 3000))
    tf = np.arange(0.37, 300.0, 1.0)
    xf = 5.0 * np.sin(tf / 7.0) + rng.normal(0, 0.5, tf.size)
    assert fix_interval(t, np.interp(t, tf, xf)) == pytest.approx(1.0, abs=0.01)
    assert fix_interval(t, 5.0 * np.sin(t / 7.0)) == pytest.approx(0.1, abs=0.005)


def test_a_jumped_fix_is_replaced_by_the_track_between_its_neighbours():
    """A straight track (0.5 m/s North) fixed every 1 s, interpolated onto 10 Hz rows, one fix
    15 m off: the rows it pulled away are the line again, exactly (the fixes either side are
    on it). The running median, which stood in for them before, holds at 1 Hz two thirds of
    the jump's triangle in its 3 s window and left them metres off."""
    from estimators.outliers import reject_multipath

    t = np.arange(0.0, 120.0, 0.1)
    tf = np.arange(0.0, 121.0, 1.0)
    xf, yf = 0.5 * tf, np.zeros(tf.size)
    xf[60] += 15.0 * math.cos(1.0)
    yf[60] += 15.0 * math.sin(1.0)
    x, y, jumps = reject_multipath(t, np.interp(t, tf, xf), np.interp(t, tf, yf))
    assert jumps == 1
    assert np.max(np.abs(x - 0.5 * t)) < 1e-9 and np.max(np.abs(y)) < 1e-9


def test_the_current_of_circles_by_dead_reckoning_from_1_hz_fixes():
    """Circles in the water at a constant speed and sideslip, under a current, a compass with
    a 2° bias, 1 Hz fixes with 0.5 m of noise and one 12 m multipath jump, interpolated onto
    10 Hz rows: the current within three of its standard errors, and those near what 1 Hz
    fixes of 0.5 m can give over 300 s (sigma sqrt(12 / n) / T = 0.033 cm/s a component)."""
    from estimators.current import current_from_circles

    rng = np.random.default_rng(7)
    c, U, beta, omega, bias = (0.012, -0.018), 0.35, math.radians(-8.0), 2 * math.pi / 25.0, math.radians(2.0)
    t = np.arange(0.0, 315.0, 0.1)
    psi = 0.3 + omega * t
    # the water track of speed U along psi + beta, integrated exactly, plus the current's drift
    xw = U * (np.sin(psi + beta) - math.sin(0.3 + beta)) / omega
    yw = -U * (np.cos(psi + beta) - math.cos(0.3 + beta)) / omega
    tf = np.arange(0.4, 315.0, 1.0)
    xf = np.interp(tf, t, xw + c[0] * t) + rng.normal(0, 0.5, tf.size)
    yf = np.interp(tf, t, yw + c[1] * t) + rng.normal(0, 0.5, tf.size)
    xf[150] += 12.0
    x, y = np.interp(t, tf, xf), np.interp(t, tf, yf)
    compass = psi + bias + rng.normal(0, math.radians(1.0), t.size)
    cur = current_from_circles(t, x, y, compass, [(0, t.size)])
    # whole turns after the 15 s settling: psi from 4.07 to 79.45 rad passes 2 pi k for k = 1 ... 12
    assert cur is not None and cur.turns == 11
    for est, true, se in ((cur.n, c[0], cur.se_n), (cur.e, c[1], cur.se_e)):
        assert abs(est - true) <= 3 * se, (est, true, se)
        assert 0.0002 < se < 0.0008  # 0.33 mm/s from the fixes, with the 0.4 mm/s model term
    # a 63 s GPS gap: the heading turns on through it, and the water track with it (integrated
    # from the gap's two ends instead, the current was 13.6 standard errors off)
    gap = (t > 100.0) & (t < 163.0)
    cut = current_from_circles(t, np.where(gap, np.nan, x), np.where(gap, np.nan, y), compass, [(0, t.size)])
    for est, true, se in ((cut.n, c[0], cut.se_n), (cut.e, c[1], cut.se_e)):
        assert abs(est - true) <= 2 * se, (est, true, se)


def _circling(n: int, current: tuple[float, float], seed: int):
    """n rows at 10 Hz of circles in the water at 0.35 m/s, one turn every 25 s (no sideslip),
    under `current` [m/s], with 0.5 m of white noise on every row: (t, x, y, psi)."""
    omega = 2 * math.pi / 25.0
    t = np.arange(n) * 0.1
    psi = 0.3 + omega * t
    rng = np.random.default_rng(seed)
    x = 0.35 * np.sin(psi) / omega + current[0] * t + rng.normal(0, 0.5, n)
    y = -0.35 * np.cos(psi) / omega + current[1] * t + rng.normal(0, 0.5, n)
    return t, x, y, psi


def test_the_current_of_many_phases_takes_memory_of_the_rows_not_rows_times_phases():
    """60 constant-command phases over 200,000 rows (a long log that changes its command every
    5 minutes): each phase's own unknowns are projected out of its rows, so the fit holds a few
    columns of them. One design matrix over all phases' unknowns was 775 MB here (a 16 h log of
    96 such phases: 3.5 GB). The current is still what the track drifts at."""
    import tracemalloc

    from estimators.current import constant_phases, current_from_circles

    t, x, y, psi = _circling(200_000, (0.01, -0.02), seed=1)
    phases = constant_phases(t, 40 + 10 * ((t // 300) % 2), np.zeros(t.size))
    assert len(phases) > 60
    tracemalloc.start()
    try:
        cur = current_from_circles(t, x, y, psi, phases)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 100 * 2**20, peak / 2**20
    assert abs(cur.n - 0.01) < 3 * cur.se_n and abs(cur.e + 0.02) < 3 * cur.se_e


def test_the_current_fit_ends_on_the_rows_it_used_when_the_rejection_does_not_settle(monkeypatch):
    """Rows that keep moving in and out of the multipath rejection (forced here by a threshold
    of 0.7 sigma) for all its rounds: the last fit's rows are the ones its covariance uses.
    Before, the covariance took the next round's rows and raised a shape error."""
    import estimators.current as current

    monkeypatch.setattr(current, "OUTLIER_SIGMAS", 0.7)
    t, x, y, psi = _circling(3000, (0.01, 0.0), seed=0)
    cur = current.current_from_circles(t, x, y, psi, [(0, t.size)])
    assert cur is not None and math.isfinite(cur.n) and math.isfinite(cur.se_n) and abs(cur.n - 0.01) < 0.005


class _TwoBasins:
    """A least-squares problem in one parameter with minima near x = 1 and x = 4: residuals
    (x - 1)(x - 4) and a line through g(1) and g(4), so the two costs are about g(1)² and g(4)²."""

    def __init__(self, g1: float, g4: float):
        self.b = (g4 - g1) / 3.0
        self.a = g1 - self.b

    def fun(self, x):
        return np.array([(x[0] - 1.0) * (x[0] - 4.0), self.a + self.b * x[0]])

    def jac(self, x):
        return np.array([[2.0 * x[0] - 5.0], [self.b]])


def test_the_fit_keeps_the_lower_end_when_the_short_segments_rank_the_basins_otherwise():
    """The short fits rank the basin near 1 first (cost 0.5 against 0.6), the whole log's
    problem has its lower minimum near 4 (1 against 10): the last stage from the two best short
    fits ends near 4. From the best short fit alone (the fit before: vehicle 25 of
    bench_levels_coverage's 50000+ ended with chi-square 844,908 where 515,207 lay near the
    truth) it ends near 1."""
    from estimators import fit as F

    prob, short = _TwoBasins(math.sqrt(10.0), 1.0), _TwoBasins(math.sqrt(0.5), math.sqrt(0.6))
    starts = [np.array([1.3]), np.array([3.7])]
    sol, converged = F._optimise(prob, short, short, starts, [])
    assert converged and sol.x[0] > 3.0 and 2 * sol.cost < 1.0  # the basins part at 2.5
    old = F.FINAL_STARTS
    try:
        F.FINAL_STARTS = 1
        sol1, _ = F._optimise(prob, short, short, starts, [])
    finally:
        F.FINAL_STARTS = old
    assert sol1.x[0] < 2.0 and 2 * sol1.cost > 5.0
