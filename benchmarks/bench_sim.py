"""Simulator speed against scipy's solve_ivp, measured in the same run (issue 2).

    python benchmarks/bench_sim.py

Baseline: solve_ivp(DOP853, rtol=1e-8) with a terminal event at every switch, on Example 4's
a0 = 66 homing over 2000 s. Accuracy is matched on law (11)'s limit cycle (V_f, delta_psi).
Then the throughput of a 1,000-scenario batch with the 10 Hz discrete controller.
"""
from __future__ import annotations

import math
import time

import numpy as np
from scipy.integrate import solve_ivp

from sim import MEDUSA, HomingLaw, Scenario, limit_cycle, simulate, simulate_batch


def rhs(t, s, ap, p=MEDUSA):
    x, y, psi, u, v, r = s
    F = p.K * abs(ap) * ap
    d_u = -p.X_u - p.X_uu * abs(u)
    d_v = -p.Y_v - p.Y_vv * abs(v)
    d_r = -p.N_r - p.N_rr * abs(r)
    return [u * math.cos(psi) - v * math.sin(psi), u * math.sin(psi) + v * math.cos(psi), r,
            (F + p.m_v * v * r - d_u * u) / p.m_u, (-p.m_u * u * r - d_v * v) / p.m_v,
            (p.L * F + p.m_uv * u * v - d_r * r) / p.m_r]


def scipy_switching_run(switch_fn, a0, da, s0, duration):
    """Event-driven baseline: integrate until the switching function changes sign, switch, go on.
    Where switches pile up (sliding) it holds each level for 0.1 s, as our integrator does."""
    t, s = 0.0, np.asarray(s0, float)
    mode = 1.0 if switch_fn(s) >= 0 else -1.0
    events = []
    while t < duration:
        ev = lambda t_, s_, ap: switch_fn(s_)  # noqa: E731
        ev.terminal = True
        ev.direction = -mode  # leave the current side; a root at the start is not an event
        sol = solve_ivp(rhs, (t, duration), s, args=(a0 + da * mode,), method="DOP853", rtol=1e-8, atol=1e-10,
                        events=ev)
        if sol.status == 1 and sol.t_events[0].size:
            t_new = float(sol.t_events[0][0])
            s = sol.y_events[0][0]
            if t_new - t < 1e-6:  # sliding: hold the new level for one 0.1 s step
                sol = solve_ivp(rhs, (t_new, min(duration, t_new + 0.1)), s, args=(a0 - da * mode,), method="DOP853",
                                rtol=1e-8, atol=1e-10)
                t_new, s = float(sol.t[-1]), sol.y[:, -1]
            mode = -mode
            events.append((t_new, s[0], s[1], mode))
            t = t_new
        else:
            break
    return np.array(events)


def scipy_limit_cycle(a0, da, duration=1200.0):
    ev = scipy_switching_run(lambda s: math.sin(s[2]), a0, da, np.zeros(6), duration)
    up = ev[ev[:, 3] > 0]
    a, b = up[8], up[-1]
    vx, vy = (b[1] - a[1]) / (b[0] - a[0]), (b[2] - a[2]) / (b[0] - a[0])
    return math.hypot(vx, vy), math.atan2(vy, vx)


def main() -> None:
    law = HomingLaw(66, 33, math.radians(-90), (0.0, 0.0))
    simulate(MEDUSA, law, start=(-20, 20, 0), duration=10.0, controller_rate=None)  # compile
    simulate_batch([Scenario(MEDUSA, law)], 10.0)

    # Accuracy: the same limit cycle from both integrators.
    v_ref, dpsi_ref = scipy_limit_cycle(45, 15)
    lc = limit_cycle(MEDUSA, 45, 15, controller_rate=None)
    print(f"law (11) limit cycle: scipy V_f={v_ref * 100:.4f} cm/s dpsi={math.degrees(dpsi_ref):.3f} deg; "
          f"ours V_f={lc.v_f * 100:.4f} cm/s dpsi={math.degrees(lc.delta_psi):.3f} deg; "
          f"|dV_f|={abs(lc.v_f / v_ref - 1) * 100:.4f} % |ddpsi|={abs(math.degrees(lc.delta_psi - dpsi_ref)):.4f} deg")

    # Single run: Example 4, a0 = 66, 2000 s.
    hom = lambda s: math.sin(s[2] + law.dpsi - math.atan2(-s[1], -s[0]))  # noqa: E731
    t0 = time.perf_counter()
    ev = scipy_switching_run(hom, 66, 33, [-20, 20, 0, 0, 0, 0], 2000.0)
    t_scipy = time.perf_counter() - t0
    reps = 20
    t0 = time.perf_counter()
    for _ in range(reps):
        traj = simulate(MEDUSA, law, start=(-20, 20, 0), duration=2000.0, controller_rate=None)
    t_ours = (time.perf_counter() - t0) / reps
    print(f"Example 4 (a0=66, 2000 s, continuous): scipy {t_scipy:.3f} s ({len(ev)} switches), "
          f"ours {t_ours * 1000:.2f} ms ({traj.attrs['switches']} switches); speed-up {t_scipy / t_ours:.0f}x")

    # Batch throughput, 10 Hz discrete controller.
    rng = np.random.default_rng(1)
    n, duration = 1000, 2000.0
    scenarios = [Scenario(MEDUSA, HomingLaw(66, 33, math.radians(rng.uniform(-100, -40)), (0.0, 0.0)),
                          start=(rng.uniform(-50, 50), rng.uniform(-50, 50), rng.uniform(-3, 3))) for _ in range(n)]
    t0 = time.perf_counter()
    simulate_batch(scenarios, duration, controller_rate=10.0, output_rate=0.1, max_events=512)
    wall = time.perf_counter() - t0
    print(f"batch: {n} scenarios x {duration:.0f} s at 10 Hz in {wall:.2f} s = {n * duration / wall:,.0f} simulated s per s")


if __name__ == "__main__":
    main()
