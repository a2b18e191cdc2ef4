"""Calibration on 40 random trials (sim.trials): random vehicles, discrete controllers at 5-20
Hz, Δa from 10, compass noise and bias, GPS at 1-5 Hz with noise and multipath, currents
measured by a circle phase of 200-320 s or absent; the truth of each from a long noiseless
run of the same law from the same state (not from the estimator). The figures the trust
issue asks for are printed by benchmarks/bench_calibration_suite.py over more trials."""
import math

import numpy as np
import pytest

from estimators.calibrate import calibrate
from sim.trials import random_trial

SEEDS = range(40)


@pytest.fixture(scope="module")
def results():
    out = []
    for seed in SEEDS:
        tr = random_trial(seed)
        cal = calibrate(tr.table)
        out.append((tr, cal))
    return out


def _err(a, b):
    return math.degrees(math.remainder(a - b, 2 * math.pi))


def test_every_random_trial_is_calibrated(results):
    assert len(results) == len(SEEDS)


def test_the_switching_axis_of_a_discrete_controller_is_the_commanded_one(results):
    # a 5 Hz controller switches up to 0.2 s after the crossing; the axis must not carry it
    errs = [abs(_err(cal.axis, tr.axis)) for tr, cal in results]
    assert max(errs) < 1.0, max(errs)
    covered = [abs(_err(cal.axis, tr.axis)) <= 2.0 * math.degrees(cal.axis_se) + 0.05 for tr, cal in results]
    assert np.mean(covered) >= 0.9


def test_delta_psi_is_accurate_and_its_interval_honest(results):
    ok = [(tr, cal) for tr, cal in results if tr.current_measurable]
    assert len(ok) >= 30
    err = np.array([abs(_err(cal.delta_psi, tr.truth_dpsi)) for tr, cal in ok])
    assert np.median(err) <= 0.75, np.median(err)
    covered = [cal.delta_psi_ci[0] <= cal.delta_psi - math.radians(_err(cal.delta_psi, tr.truth_dpsi)) <= cal.delta_psi_ci[1]
               for tr, cal in ok]
    assert np.mean(covered) >= 0.9, np.mean(covered)
    # no error beyond twice its own interval's half-width: a wide error comes with a wide interval
    half = np.array([math.degrees(cal.delta_psi_ci[1] - cal.delta_psi) for _, cal in ok])
    assert np.all(err <= 2 * half + 0.2)


def test_v_f_and_the_current_intervals_cover_the_truth(results):
    ok = [(tr, cal) for tr, cal in results if tr.current_measurable]
    vf_cov = [cal.v_f_ci[0] <= tr.truth_vf <= cal.v_f_ci[1] for tr, cal in ok]
    assert np.mean(vf_cov) >= 0.9
    assert np.median([abs(cal.v_f / tr.truth_vf - 1) for tr, cal in ok]) < 0.015
    cur = [all(lo <= c <= hi for (lo, hi), c in zip(cal.current.ci(), tr.current))
           for tr, cal in ok if tr.circle_s > 0]
    assert len(cur) >= 10 and np.mean(cur) >= 0.9


def test_an_unmeasured_current_stays_within_the_printed_bound(results):
    unm = [(tr, cal) for tr, cal in results if not tr.current_measurable]
    assert unm
    for tr, cal in unm:
        per_cm = cal.to_json()["unmeasured_current_deg_per_cm_s"]
        bound = per_cm * 100 * math.hypot(*tr.current) + math.degrees(cal.delta_psi_ci[1] - cal.delta_psi)
        assert abs(_err(cal.delta_psi, tr.truth_dpsi)) <= bound


def test_the_tick_of_a_discrete_controller_is_found_from_its_switches():
    from estimators.spiral import controller_tick

    rng = np.random.default_rng(3)
    for hz in (5.0, 10.0, 20.0):
        ticks = np.sort(rng.choice(np.arange(2000), 40, replace=False)) / hz + 0.003
        assert controller_tick(ticks + rng.normal(0, 1e-4, ticks.size)) == pytest.approx(1 / hz)
    assert controller_tick(np.sort(rng.uniform(0, 200, 40))) is None  # a continuous law


def test_a_grazing_re_crossing_is_no_switching_period():
    from estimators.spiral import drop_blips

    # up at 0, down at 10, a 0.1 s blip back up at 10.4, down at 10.5, up at 20 ...
    when = np.array([0.0, 10.0, 10.4, 10.5, 20.0, 30.0, 40.0, 50.0])
    to = np.array([1, -1, 1, -1, 1, -1, 1, -1.0])
    w, lv = drop_blips(when, to)
    assert list(w) == [0.0, 10.0, 20.0, 30.0, 40.0, 50.0] and list(lv) == [1, -1, 1, -1, 1, -1]
    # a fast half-turn (high command) is short but no blip: kept
    w2, _ = drop_blips(np.array([0.0, 2.0, 12.0, 14.0, 24.0, 26.0, 36.0]), np.array([1, -1, 1, -1, 1, -1, 1.0]))
    assert w2.size == 7


def test_the_truth_is_measured_over_whole_units_of_the_settled_cycle():
    """A vehicle that settles late into a cycle of two unequal switching periods (seen in the
    suite: 60 s periods, then 25.8 s and 33.8 s in turn). Before, its truth ran from the 30 %
    mark to the end, across the change and over an odd number of periods."""
    from sim.trials import _settled_cycle

    pair = [25.8, 33.8] * 10
    assert _settled_cycle(np.array([59.6, 59.6, 59.6, *pair])) == (3, 2)
    assert _settled_cycle(np.array([14.9] * 20)) == (0, 1)
    assert _settled_cycle(np.array([10.0, 30.0, 17.0, 41.0, 5.0, 22.0, 13.0])) == (0, 1)  # nothing repeats


def test_a_quasi_periodic_orbit_is_measured_over_the_whole_settled_run():
    """Seed 28's 5 Hz controller with a 0.22 s thrust lag switches at four or five 9.2 s periods
    between 9.0 s ones, with no cycle of up to 6 periods: the repeating tail was its last 5
    periods, and the truth their drift (Δψ 38.6° where the run drifts at 39.8°). The truth is
    now the drift over the last 70 % of the long run, computed here again from the switches."""
    import sim.trials as trials
    from sim import simulate

    seen = {}
    real = trials._truth

    def spy(*args):
        seen["args"] = args
        return real(*args)

    trials._truth = spy
    try:
        tr = trials.random_trial(28)
    finally:
        trials._truth = real
    params, law, state, nu, t0, rate, duration, axis, _bias, lag = seen["args"]
    run = simulate(params, law, start=state, nu0=nu, duration=duration, t0=t0, controller_rate=rate,
                   output_rate=5.0, thrust_lag=lag)
    ev = run.attrs["switch_events"]
    t, x, y, mode = (np.asarray(ev[k], float) for k in ("t", "x", "y", "mode"))
    up = np.nonzero(mode > 0)[0]
    up = up[t[up] > t0 + 0.3 * (t[-1] - t0)]
    assert len(set(np.round(np.diff(t[up]), 1))) == 2 and up.size > 300  # 9.0 and 9.2 s, quasi-periodic
    i, j = up[0], up[-1]
    course = math.remainder(math.atan2(y[j] - y[i], x[j] - x[i]) - axis, 2 * math.pi)
    assert abs(math.degrees(math.remainder(tr.truth_dpsi - course, 2 * math.pi))) < 1e-9
    assert tr.period == pytest.approx((t[j] - t[i]) / (up.size - 1), rel=1e-12)
