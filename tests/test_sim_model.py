"""Physics and numerics of the model, the laws and the integrator."""
import json
import math

import numpy as np
import pandas as pd
import pytest

from sim import (MEDUSA, PARAM_NAMES, CommandLaw, ConstantLaw, DirectionLaw, HomingLaw, Mission, NominalLaw,
                 Scenario, VehicleParams, equilibrium, limit_cycle, simulate, simulate_batch)


def circle_fit(x, y):
    """Algebraic (Kasa) least-squares circle: centre and radius."""
    A = np.column_stack([2 * x, 2 * y, np.ones_like(x)])
    sol, *_ = np.linalg.lstsq(A, x**2 + y**2, rcond=None)
    cx, cy, c = sol
    return cx, cy, math.sqrt(c + cx**2 + cy**2)


def test_equilibrium_solves_equations_7_to_9():
    p, a0 = MEDUSA, 45.0
    e = equilibrium(p, a0)
    F = p.K * a0 * a0
    d_u = -p.X_u - p.X_uu * abs(e.u)
    d_v = -p.Y_v - p.Y_vv * abs(e.v)
    d_r = -p.N_r - p.N_rr * abs(e.r)
    assert -p.m_v * e.v * e.r + d_u * e.u == pytest.approx(F, rel=1e-9)
    assert p.m_u * e.u * e.r + d_v * e.v == pytest.approx(0.0, abs=1e-9)
    assert -p.m_uv * e.u * e.v + d_r * e.r == pytest.approx(p.L * F, rel=1e-9)
    assert e.u > 0 and e.r > 0 and e.v < 0  # Lemma 3's signs


def test_turning_circle_of_a_long_constant_run_matches_the_equilibrium():
    e = equilibrium(MEDUSA, 45.0)
    traj = simulate(MEDUSA, ConstantLaw(45.0), duration=300.0, controller_rate=None, output_rate=10.0)
    late = traj[traj.t > 200]
    assert late.u.mean() == pytest.approx(e.u, rel=1e-4)
    assert late.v.mean() == pytest.approx(e.v, rel=1e-4)
    assert late.r.mean() == pytest.approx(e.r, rel=1e-4)
    _, _, radius = circle_fit(late.x.to_numpy(), late.y.to_numpy())
    assert radius == pytest.approx(e.radius, rel=1e-3)


def test_constant_command_has_zero_average_velocity():
    # Section III-A: a circle has no net drift.
    traj = simulate(MEDUSA, ConstantLaw(45.0), duration=400.0, controller_rate=None)
    period = 2 * math.pi / equilibrium(MEDUSA, 45.0).r
    late = traj[traj.t > 100]
    n_turns = math.floor((late.t.iloc[-1] - late.t.iloc[0]) / period)
    i1 = np.searchsorted(late.t.to_numpy(), late.t.iloc[0] + n_turns * period)
    drift = math.hypot(late.x.iloc[i1] - late.x.iloc[0], late.y.iloc[i1] - late.y.iloc[0]) / (n_turns * period)
    assert drift < 2e-4  # m/s, against V_e = 0.48 m/s


def test_twin_thrusters_with_equal_commands_go_straight():
    p = MEDUSA
    traj = simulate(p, ConstantLaw(50.0, 50.0), start=(0, 0, math.radians(30)), duration=200.0)
    assert np.allclose(traj.r, 0.0, atol=1e-12)
    assert np.allclose(traj.psi, math.radians(30), atol=1e-12)
    u = traj.u.iloc[-1]
    # Steady surge: D_u(u) u = F_p + F_s with both thrusters.
    assert (-p.X_u - p.X_uu * u) * u == pytest.approx(2 * p.K * 50.0**2, rel=1e-6)
    assert math.atan2(traj.y.iloc[-1], traj.x.iloc[-1]) == pytest.approx(math.radians(30), abs=1e-9)


def test_port_thruster_alone_turns_clockwise_and_starboard_alone_counterclockwise():
    assert simulate(MEDUSA, ConstantLaw(40.0, 0.0), duration=20).r.iloc[-1] > 0
    assert simulate(MEDUSA, ConstantLaw(0.0, 40.0), duration=20).r.iloc[-1] < 0


def test_commands_are_clipped_to_the_actuator_range():
    a = simulate(MEDUSA, ConstantLaw(150.0), duration=50.0)
    b = simulate(MEDUSA, ConstantLaw(100.0), duration=50.0)
    assert np.array_equal(a.to_numpy(), b.to_numpy())


def test_rotating_the_switching_axis_rotates_the_drift_theorem_1():
    lc = limit_cycle(MEDUSA, 45, 15, controller_rate=None)
    psi_r = math.radians(140.0)
    traj = simulate(MEDUSA, DirectionLaw.toward(45, 15, lc.delta_psi, psi_r), duration=1500.0, controller_rate=None)
    ev = traj.attrs["switch_events"]
    up = np.asarray(ev["mode"]) > 0
    t, x, y = (np.asarray(ev[k])[up] for k in ("t", "x", "y"))
    i0 = np.searchsorted(t, 200.0)
    course = math.atan2(y[-1] - y[i0], x[-1] - x[i0])
    assert math.degrees(math.remainder(course - psi_r, 2 * math.pi)) == pytest.approx(0.0, abs=0.05)
    speed = math.hypot(y[-1] - y[i0], x[-1] - x[i0]) / (t[-1] - t[i0])
    assert speed == pytest.approx(lc.v_f, rel=1e-3)


def test_a_constant_current_adds_to_the_average_velocity():
    # The dynamics (4)-(6) and law (11) do not depend on position, so the drift adds exactly.
    base = limit_cycle(MEDUSA, 45, 15, controller_rate=None)
    drifted = limit_cycle(MEDUSA, 45, 15, controller_rate=None, current=(0.01, -0.02))
    assert drifted.v_xf - base.v_xf == pytest.approx(0.01, abs=1e-6)
    assert drifted.v_yf - base.v_yf == pytest.approx(-0.02, abs=1e-6)
    assert drifted.period == pytest.approx(base.period, rel=1e-9)


def test_only_parameter_ratios_are_identifiable():
    factor = 3.7
    scaled = MEDUSA.scaled(**{n: factor for n in PARAM_NAMES if n != "L"})
    law = HomingLaw(66, 33, math.radians(-90), (0.0, 0.0))
    a = simulate(MEDUSA, law, start=(-20, 20, 0), duration=500.0)
    b = simulate(scaled, law, start=(-20, 20, 0), duration=500.0)
    assert np.allclose(a.to_numpy(), b.to_numpy(), atol=1e-8)


def test_rk4_at_controller_rate_matches_a_ten_times_finer_step():
    coarse = limit_cycle(MEDUSA, 45, 15, controller_rate=10.0, dt=0.1)
    fine = limit_cycle(MEDUSA, 45, 15, controller_rate=10.0, dt=0.01)
    assert coarse.v_f == pytest.approx(fine.v_f, rel=1e-4)
    assert math.degrees(coarse.delta_psi) == pytest.approx(math.degrees(fine.delta_psi), abs=0.02)


def test_continuous_law_switches_exactly_on_the_surface():
    traj = simulate(MEDUSA, DirectionLaw(45, 15), duration=300.0, controller_rate=None)
    psi = np.asarray(traj.attrs["switch_events"]["psi"])
    assert psi.size > 20
    assert np.max(np.abs(np.sin(psi))) < 1e-9
    # and the result does not depend on the step, unlike a discrete controller
    fine = simulate(MEDUSA, DirectionLaw(45, 15), duration=300.0, controller_rate=None, dt=0.02)
    assert np.allclose(fine.attrs["switch_events"]["t"], traj.attrs["switch_events"]["t"], atol=1e-5)


@pytest.mark.parametrize("rate", [10.0, 2.0])
def test_discrete_controller_holds_its_command_between_ticks(rate):
    traj = simulate(MEDUSA, DirectionLaw(45, 15), duration=200.0, controller_rate=rate, output_rate=20.0)
    change_t = traj.t[traj.a_p.diff().fillna(0) != 0].to_numpy()
    assert change_t.size > 10
    ticks = change_t * rate
    assert np.allclose(ticks, np.round(ticks), atol=1e-6)


def test_replaying_the_logged_commands_reproduces_the_closed_loop_run():
    law = HomingLaw(66, 33, math.radians(-90), (0.0, 0.0))
    closed = simulate(MEDUSA, law, start=(-20, 20, 0), duration=600.0, controller_rate=10.0, output_rate=10.0)
    replayed = simulate(MEDUSA, CommandLaw(closed.t, closed.a_p, closed.a_s), start=(-20, 20, 0), duration=600.0,
                        controller_rate=None, output_rate=10.0)
    assert np.allclose(closed[["x", "y", "psi", "u", "v", "r"]], replayed[["x", "y", "psi", "u", "v", "r"]], atol=1e-9)


def test_command_replay_holds_values_between_irregular_samples():
    t = np.array([0.0, 1.234, 5.5])
    traj = simulate(MEDUSA, CommandLaw(t, [10.0, 60.0, 30.0], [0.0, 0.0, 5.0]), duration=8.0, output_rate=100.0)
    at = lambda s: traj.iloc[int(round(s * 100))]  # noqa: E731
    assert at(1.23).a_p == 10 and at(1.24).a_p == 60 and at(5.49).a_p == 60 and at(5.5).a_p == 30
    assert at(7.0).a_s == 5


def test_mission_transits_on_two_thrusters_then_loses_starboard():
    heading = math.radians(45)
    law = Mission(NominalLaw(a_surge=50, heading=heading), 120.0, HomingLaw(66, 33, math.radians(-90), (0.0, 0.0)))
    traj = simulate(MEDUSA, law, start=(-50, -50, 0.0), duration=400.0)
    before = traj[(traj.t > 60) & (traj.t < 120)]
    after = traj[traj.t >= 120]
    assert np.all(before.a_s > 0)
    assert np.max(np.abs(np.degrees(before.psi - heading))) < 1.0
    assert np.all(after.a_s == 0)
    assert set(np.unique(after.a_p)) == {33.0, 99.0}


def test_batch_runs_equal_single_runs():
    scenarios = [
        Scenario(MEDUSA, HomingLaw(66, 33, math.radians(-90), (0.0, 0.0)), start=(-20, 20, 0)),
        Scenario(MEDUSA.scaled(K=0.7), DirectionLaw(45, 15, 0.3), current=(0.01, 0.0)),
        Scenario(MEDUSA, ConstantLaw(30, 10), start=(5, 5, 1.0)),
    ]
    res = simulate_batch(scenarios, 300.0, controller_rate=10.0, output_rate=10.0)
    for i, sc in enumerate(scenarios):
        single = simulate(sc.params, sc.law, start=sc.start, duration=300.0, current=sc.current, controller_rate=10.0)
        assert np.array_equal(res.out[i], single.to_numpy())


def test_params_round_trip_through_json(tmp_path):
    path = tmp_path / "model.json"
    MEDUSA.save(path)
    assert VehicleParams.load(path) == MEDUSA
    assert json.loads(path.read_text())["params"]["m_u"] == 37.0


@pytest.mark.parametrize("bad, message", [
    ({"L": 0.25}, "lacks"),
    ({**MEDUSA.to_dict(), "X_u": 0.3}, "must be <= 0"),
    ({**MEDUSA.to_dict(), "m_u": "heavy"}, "m_u"),
    ({**MEDUSA.to_dict(), "extra": 1.0}, "unknown"),
])
def test_malformed_models_are_rejected_with_the_parameter_named(bad, message):
    with pytest.raises(ValueError, match=message):
        VehicleParams.from_dict(bad)


@pytest.mark.parametrize("a0, da", [(30, 40), (45, -1), (70, 40)])
def test_switching_laws_reject_impossible_commands(a0, da):
    with pytest.raises(ValueError):
        DirectionLaw(a0, da)


def test_trajectory_has_the_documented_columns():
    traj = simulate(MEDUSA, DirectionLaw(45, 15), duration=10.0)
    assert list(traj.columns) == ["t", "x", "y", "psi", "u", "v", "r", "a_p", "a_s"]
    assert isinstance(traj, pd.DataFrame)
    assert traj.t.iloc[-1] == pytest.approx(10.0)


def test_effective_switches_drop_levels_held_for_milliseconds():
    from sim import effective_switches
    traj = pd.DataFrame({"t": [0.0]})
    # 10: up; 20.000-20.002: a graze; 30: down; 40.0-40.3: sliding at 0.1 s steps.
    traj.attrs["switch_events"] = {"t": [10.0, 20.0, 20.001, 20.002, 20.003, 30.0, 40.0, 40.1, 40.2, 40.3],
                                   "mode": [1, -1, 1, -1, 1, -1, 1, -1, 1, -1]}
    assert effective_switches(traj).tolist() == [10.0, 30.0, 40.0, 40.1, 40.2, 40.3]


def test_equilibrium_is_the_steady_state_reached_from_rest():
    # A fitted model with no quadratic sway drag: from the drag-law guess, (7)-(9) also have
    # a root turning against the torque (r < 0 at a0 = 99). The vehicle never gets there:
    # run from rest at a constant command, it settles where equilibrium() must say.
    vp = VehicleParams(L=0.0590561, m_u=33.9156043, m_v=50.4500822, m_r=2.2608649, K=0.0036, X_u=-4.475e-05,
                       X_uu=-29.0268829, Y_v=-59.1761371, Y_vv=0.0, N_r=-2.4793570, N_rr=-2.6823648)
    for a0 in (33.0, 66.0, 99.0):
        run = simulate(vp, ConstantLaw(a0), duration=300.0, output_rate=1.0, controller_rate=None)
        eq = equilibrium(vp, a0)
        assert eq.r > 0
        assert (eq.u, eq.v, eq.r) == pytest.approx((run.u.iloc[-1], run.v.iloc[-1], run.r.iloc[-1]), abs=1e-6)


def test_idle_openmp_threads_sleep_instead_of_spinning():
    """sim sets OMP_WAIT_POLICY=PASSIVE unless the user chose: spinning threads made the fit
    slower on 2 threads than on 1 when the other core was busy (benchmarks/bench_threads.py)."""
    import os
    import subprocess
    import sys

    code = ("import os, sim; from sim import MEDUSA, DirectionLaw, Scenario, simulate_batch; "
            "simulate_batch([Scenario(MEDUSA, DirectionLaw(45, 15))] * 4, 5.0); print(os.environ['OMP_WAIT_POLICY'])")
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    assert subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                          check=True).stdout.strip() == "PASSIVE"
    env["OMP_WAIT_POLICY"] = "ACTIVE"  # a user's own choice stands
    assert subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                          check=True).stdout.strip() == "ACTIVE"


def test_a_thrust_lag_is_a_dead_time_between_the_command_and_the_thrust():
    """From rest under a constant command, a lag of 0.3 s only shifts the motion by 0.3 s (the
    model is time-invariant); the output's commands are the ones given, on time."""
    a = simulate(MEDUSA, ConstantLaw(60), duration=20.0, output_rate=10.0, controller_rate=10.0)
    b = simulate(MEDUSA, ConstantLaw(60), duration=20.0, output_rate=10.0, controller_rate=10.0, thrust_lag=0.3)
    assert np.all(b.u.to_numpy()[:3] == 0.0) and b.u.iloc[4] > 0.0  # nothing moves before 0.3 s
    for col in ("x", "y", "psi", "u", "v", "r"):
        assert np.allclose(b[col].to_numpy()[3:], a[col].to_numpy()[:-3], rtol=1e-9, atol=1e-12), col
    assert np.array_equal(a.a_p.to_numpy(), b.a_p.to_numpy())
    with pytest.raises(ValueError, match="discrete controller"):
        simulate(MEDUSA, ConstantLaw(60), duration=5.0, controller_rate=None, thrust_lag=0.3)


def test_a_model_too_stiff_for_the_step_ends_as_not_a_number_and_does_not_hang():
    """A fitted model's yaw time constant m_r / |N_r| of 0.05 s is under half the 0.1 s step,
    outside RK4's stability, and the state runs off to infinity and NaN. Under the continuous
    law a time of NaN never reached its next output sample and the kernel looped for ever
    (`levels` hung on such a model). Now the run ends there: NaN rows, `diverged`. In a child
    with a time limit, so that the old behaviour fails instead of hanging the suite."""
    import subprocess
    import sys

    code = (
        "import dataclasses, numpy as np\n"
        "from sim import MEDUSA, DirectionLaw\n"
        "from sim.simulate import Scenario, simulate_batch\n"
        "p = dataclasses.replace(MEDUSA, L=0.297, m_u=52.3, m_v=32.56, m_r=0.2798, X_u=-1e-13, X_uu=-16.41,\n"
        "                        Y_v=-23.04, Y_vv=-87.28, N_r=-5.642, N_rr=-1.235)\n"
        "r = simulate_batch([Scenario(p, DirectionLaw(60, 25, 0.0)), Scenario(MEDUSA, DirectionLaw(60, 25, 0.0))],\n"
        "                   30.0, controller_rate=None, output_rate=1.0, max_events=1000)\n"
        "print(bool(r.diverged[0]), bool(r.diverged[1]), int(np.isnan(r.out[0, :, 1]).sum()),\n"
        "      int(np.isfinite(r.out[1]).all()), float(r.out[0, -1, 0]))\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stderr[-2000:]
    stiff, medusa, nan_rows, medusa_finite, last_t = res.stdout.split()
    assert (stiff, medusa, medusa_finite) == ("True", "False", "1")
    assert int(nan_rows) >= 25 and float(last_t) == 30.0  # the rows after it are NaN, on their own times
