"""Calibration on a suite of random vehicles, controllers and sensors (sim.trials): the error
spread of Δψ and V_f against the truth of long noiseless runs, and how often the 95 %
intervals cover it. Prints the table the trust issue asks for.

    .venv/bin/python benchmarks/bench_calibration_suite.py [--n 60] [--first 0]
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from estimators.calibrate import calibrate  # noqa: E402
from estimators.errors import TooLittleData  # noqa: E402
from sim.trials import random_trial  # noqa: E402


def run(seeds):
    rows = []
    for seed in seeds:
        tr = random_trial(seed)
        t0 = time.perf_counter()
        try:
            cal = calibrate(tr.table)
        except TooLittleData as exc:
            rows.append({"seed": seed, "refused": str(exc), "trial": tr})
            continue
        err = math.degrees(math.remainder(cal.delta_psi - tr.truth_dpsi, 2 * math.pi))
        lo, hi = (math.degrees(math.remainder(v - tr.truth_dpsi, 2 * math.pi)) for v in cal.delta_psi_ci)
        rows.append({"seed": seed, "trial": tr, "cal": cal, "err": err, "covered": lo <= 0 <= hi,
                     "vf_err": (cal.v_f - tr.truth_vf) / tr.truth_vf, "vf_cov": cal.v_f_ci[0] <= tr.truth_vf <= cal.v_f_ci[1],
                     "axis_err": math.degrees(math.remainder(cal.axis - tr.axis, 2 * math.pi)),
                     "cur_cov": None if cal.current is None or tr.circle_s == 0 else all(
                         lo_ <= c <= hi_ for (lo_, hi_), c in zip(cal.current.ci(), tr.current)),
                     "s": time.perf_counter() - t0})
    return rows


def report(rows):
    ok = [r for r in rows if "err" in r and r["trial"].current_measurable]
    unm = [r for r in rows if "err" in r and not r["trial"].current_measurable]
    err = np.abs([r["err"] for r in ok])
    vf = np.abs([r["vf_err"] for r in ok])
    cur = [r["cur_cov"] for r in ok if r["cur_cov"] is not None]
    print(f"{len(rows)} trials: {len(ok)} with the current zero or measured, {len(unm)} unmeasurable, "
          f"{sum('refused' in r for r in rows)} refused")
    print(f"Δψ error   median {np.median(err):.2f}°   90th pct {np.percentile(err, 90):.2f}°   worst {max(ok, key=lambda r: abs(r['err']))['err']:+.2f}°")
    print(f"Δψ 95 % interval covers the truth: {100 * np.mean([r['covered'] for r in ok]):.0f} %")
    print(f"V_f error  median {100 * np.median(vf):.2f} %  90th pct {100 * np.percentile(vf, 90):.2f} %   "
          f"interval covers {100 * np.mean([r['vf_cov'] for r in ok]):.0f} %")
    if cur:
        print(f"current interval covers the truth (N and E): {100 * np.mean(cur):.0f} % of {len(cur)}")
    # the error against what the output claims: by the half-width of the printed interval
    print("by the printed Δψ interval's half-width:")
    for lo, hi in ((0.0, 1.5), (1.5, 3.0), (3.0, 180.0)):
        sel = [r for r in ok if lo < math.degrees(r["cal"].delta_psi_ci[1] - r["cal"].delta_psi) <= hi]
        if sel:
            e = np.abs([r["err"] for r in sel])
            print(f"  ±{lo:g} … {hi:g}°: {len(sel)} trials, error median {np.median(e):.2f}°, 90th pct "
                  f"{np.percentile(e, 90):.2f}°, worst {e.max():.2f}°, covered {100 * np.mean([r['covered'] for r in sel]):.0f} %, "
                  f"steady periods median {np.median([r['cal'].cycles for r in sel]):.0f}")
    print("worst five:")
    for r in sorted(ok, key=lambda r: -abs(r["err"]))[:5]:
        t = r["trial"]
        print(f"  seed {r['seed']:3d}: err {r['err']:+6.2f}° (CI ±{math.degrees(r['cal'].delta_psi_ci[1] - r['cal'].delta_psi) :.2f})"
              f" axis err {r['axis_err']:+.2f}°  {t.rate:g} Hz  a0 {t.a0:g} Δa {t.da:g}  T {t.period:.1f} s  lag {t.thrust_lag:.2f} s  "
              f"bias {math.degrees(t.compass_bias):+.1f}°  GPS {t.gps_rate:g} Hz {t.gps_noise:.1f} m  "
              f"current {100 * math.hypot(*t.current):.1f} cm/s{' (circles)' if t.circle_s else ''}")
    # what the output claims without a measured current: the truth lies in the interval widened
    # on each side by the printed degrees per cm/s times the current's speed
    inside = 0
    for r in unm:
        t, c = r["trial"], r["cal"]
        bound = c.to_json()["unmeasured_current_deg_per_cm_s"] * 100 * math.hypot(*t.current)
        lo, hi = (math.degrees(math.remainder(v - t.truth_dpsi, 2 * math.pi)) for v in c.delta_psi_ci)
        ok = lo - bound <= 0 <= hi + bound
        inside += ok
        print(f"  unmeasured current {100 * math.hypot(*t.current):.1f} cm/s: err {r['err']:+.1f}°, interval "
              f"{lo:+.1f} … {hi:+.1f}° about the truth, the printed bound (per cm/s × speed) ±{bound:.1f}°: "
              f"{'inside' if ok else 'OUTSIDE'}")
    if unm:
        print(f"unmeasured currents: the truth inside the interval widened by the bound in {inside} of {len(unm)}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=60)
    ap.add_argument("--first", type=int, default=0)
    a = ap.parse_args()
    t0 = time.perf_counter()
    rows = run(range(a.first, a.first + a.n))
    report(rows)
    print(f"({time.perf_counter() - t0:.0f} s)")
