"""The simulator reproduces the paper's examples (Section IV) and DESIGN.md's reference values.

Reference numbers come from an independent event-accurate simulation of the paper's model
(DESIGN.md section 3); the paper's own values were read off its plots.
"""
import math

import numpy as np
import pytest

from sim import MEDUSA, HomingLaw, effective_switches, equilibrium, limit_cycle, simulate

TABLE_3_STARTS = [  # X0 [m], v0 [m/s, m/s, rad/s], psi0 [rad]
    ((-20.0, -20.0), (0.0, 0.0, 0.0), 0.0),
    ((-10.0, 20.0), (0.0, 0.0, 0.0), math.pi / 2),
    ((20.0, 20.0), (1.0, 1.0, 1.0), 0.0),
    ((20.0, -10.0), (0.0, 0.0, 0.0), -math.pi / 2),
]


@pytest.fixture(scope="module")
def lc_continuous():
    return limit_cycle(MEDUSA, a0=45, da=15, controller_rate=None)


def orbit_bound(a0, da):
    """Once switching stops the vehicle circles at a constant command around the target,
    so its distance to the target is at most one turning-circle diameter."""
    return 2 * max(equilibrium(MEDUSA, a0 - da).radius, equilibrium(MEDUSA, a0 + da).radius)


def test_law_11_drifts_at_reference_speed_and_direction(lc_continuous):
    lc = lc_continuous
    assert math.degrees(lc.delta_psi) == pytest.approx(-65.21, abs=0.5)
    assert lc.v_f == pytest.approx(0.06527, rel=0.01)
    assert lc.v_xf == pytest.approx(0.02737, rel=0.01)
    assert lc.v_yf == pytest.approx(-0.05925, rel=0.01)
    assert lc.period == pytest.approx(21.711, rel=0.01)


def test_law_11_agrees_with_the_paper_plot_reading(lc_continuous):
    # Paper: -63 deg and 6.62 cm/s, read off Figure 7 by eye.
    assert math.degrees(lc_continuous.delta_psi) == pytest.approx(-63.0, abs=3.0)
    assert lc_continuous.v_f == pytest.approx(0.0662, rel=0.03)


def test_law_11_settles_within_the_paper_transient():
    # Figure 6: the speeds reach the limit cycle after about 10 s. A 10 Hz controller's
    # periods are settled (to one tick) from the first whole period on.
    lc = limit_cycle(MEDUSA, a0=45, da=15, controller_rate=10.0)
    assert lc.transient_end <= 2.5 * lc.period


def test_discrete_controller_shifts_delta_psi_by_about_a_degree(lc_continuous):
    lc = limit_cycle(MEDUSA, a0=45, da=15, controller_rate=10.0)
    assert math.degrees(lc.delta_psi) == pytest.approx(-64.43, abs=0.2)
    assert lc.v_f == pytest.approx(0.06532, rel=0.01)
    assert lc.period == pytest.approx(21.671, rel=0.01)
    shift = math.degrees(lc.delta_psi - lc_continuous.delta_psi)
    assert 0.3 < shift < 1.5


@pytest.mark.parametrize("a0, stop_s", [(66, 409.0), (50, 387.0)])
def test_example_4_switching_stops_near_reference_time(a0, stop_s):
    traj = simulate(MEDUSA, HomingLaw(a0, a0 / 2, math.radians(-90), (0.0, 0.0)), start=(-20.0, 20.0, 0.0),
                    duration=2000.0, controller_rate=None)
    # A grazing contact with the surface later on (a0=50 touches it near 436 s: six
    # switches within 10 ms that leave the command where it was) moves nothing and is
    # not counted; the sliding transitory before the end is.
    last_switch = effective_switches(traj)[-1]
    assert last_switch == pytest.approx(stop_s, rel=0.05)
    after = traj[traj.t > last_switch + 1]
    assert (after.a_p != after.a_p.iloc[0]).mean() < 1e-3  # the command no longer switches
    assert np.hypot(after.x, after.y).max() <= orbit_bound(a0, a0 / 2)


def test_example_4_a0_20_slides_then_stays_bounded():
    traj = simulate(MEDUSA, HomingLaw(20, 10, math.radians(-90), (0.0, 0.0)), start=(-20.0, 20.0, 0.0),
                    duration=2000.0, controller_rate=None)
    slides = traj.attrs["sliding_intervals"]
    assert slides, "the a0=20 case has a fast-switching phase that must be reported"
    assert slides[0][0] > 500  # only once close to the target (paper: 672 s)
    d = np.hypot(traj.x, traj.y)
    assert d[traj.t > 1000].max() < 0.5 * limit_cycle(MEDUSA, 20, 10).d_max


@pytest.mark.parametrize("start", TABLE_3_STARTS, ids=["blue", "red", "green", "yellow"])
def test_example_2_every_start_ends_circling_the_origin(start, lc_continuous):
    (n, e), nu0, psi0 = start
    traj = simulate(MEDUSA, HomingLaw(45, 15, lc_continuous.delta_psi, (0.0, 0.0)), start=(n, e, psi0), nu0=nu0,
                    duration=1500.0, controller_rate=None)
    d = np.hypot(traj.x, traj.y)
    late = d[traj.t > 1200]
    assert late.max() <= lc_continuous.d_max  # Theorem 2's bound
    assert late.max() <= orbit_bound(45, 15)  # and in fact a single turning circle about it


@pytest.mark.parametrize("start", TABLE_3_STARTS, ids=["blue", "red", "green", "yellow"])
def test_example_3_a_rough_delta_psi_still_reaches_the_target(start):
    (n, e), nu0, psi0 = start
    traj = simulate(MEDUSA, HomingLaw(45, 15, math.radians(-90), (0.0, 0.0)), start=(n, e, psi0), nu0=nu0,
                    duration=1500.0, controller_rate=None)
    d = np.hypot(traj.x, traj.y)
    assert d[traj.t > 1200].max() <= orbit_bound(45, 15)


@pytest.mark.parametrize("fraction", [0.1, 0.4, 0.7])
def test_example_5_moderate_currents_are_overcome(fraction, lc_continuous):
    traj = simulate(MEDUSA, HomingLaw(45, 15, lc_continuous.delta_psi, (0.0, 0.0)), start=(-20.0, 20.0, 0.0),
                    duration=3000.0, current=(0.0, fraction * lc_continuous.v_f), controller_rate=None)
    d = np.hypot(traj.x, traj.y)
    assert d[traj.t > 2000].max() <= 0.5 * lc_continuous.d_max


def test_example_5_a_current_equal_to_v_f_keeps_the_vehicle_away(lc_continuous):
    # Averaged motion: heading at V_f to the target while drifting East at V_f is the
    # classic pursuit curve |r| = C / cos^2(phi/2); from (-20, 20) it never gets closer
    # than C = |r0| cos^2(phi0/2) with phi0 = 45 deg, i.e. 24.14 m. The spiral adds at
    # most one turning diameter either way.
    traj = simulate(MEDUSA, HomingLaw(45, 15, lc_continuous.delta_psi, (0.0, 0.0)), start=(-20.0, 20.0, 0.0),
                    duration=3000.0, current=(0.0, lc_continuous.v_f), controller_rate=None)
    limit = math.hypot(20, 20) * math.cos(math.radians(22.5)) ** 2
    assert limit == pytest.approx(24.14, abs=0.01)
    assert np.hypot(traj.x, traj.y).min() >= limit - orbit_bound(45, 15)
