"""The `levels` table's 95 % intervals at pairs inside a trial's tested hull, over a suite of
random vehicles: for each vehicle, a multi-phase trial (three level pairs and a
constant-command phase under a current, 1 Hz GPS at 0.5 m, a 10 Hz controller) is written as a
mission MCAP, `fit` fits the model to it, and `levels --model` gives Δψ and V_f with their
intervals at the pairs of a grid; each pair inside the hull is checked against the true
vehicle's own limit cycle there (sim.limit_cycle, noiseless). Prints the coverage and the
error spread. Runs the CLI in this process, as a user's commands.

    .venv/bin/python benchmarks/bench_levels_coverage.py [--n 10] [--samples 100] [--seed-base 30000]
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from replay.cli import main as cli  # noqa: E402
from replay.logs.writer import write_mission_mcap  # noqa: E402
from sim import ConstantLaw, DirectionLaw, limit_cycle, simulate  # noqa: E402
from sim.sensors import SensorConfig, sense  # noqa: E402
from sim.trials import random_vehicle  # noqa: E402

PAIRS = [(45, 15), (60, 25), (75, 20)]
A0S, DAS = (45, 52, 60, 67, 75), (15, 20, 25)
RATE = 10.0


class Refused(Exception):
    pass


def run_cli(*args) -> str:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            cli([str(a) for a in args])
        except SystemExit as exc:
            if exc.code not in (0, None):
                raise Refused(f"{args[0]} exited {exc.code}: {err.getvalue().strip()[:200]}") from None
    return out.getvalue()


def trial(vehicle, rng):
    truths = [limit_cycle(vehicle, a0, da, controller_rate=RATE) for a0, da in PAIRS]
    vf = min(t.v_f for t in truths)
    ang = rng.uniform(0, 2 * math.pi)
    cur = (0.3 * vf * math.cos(ang), 0.3 * vf * math.sin(ang))
    segments = [(DirectionLaw(*PAIRS[0]), 600.0), (ConstantLaw(50), 300.0), (DirectionLaw(*PAIRS[1]), 600.0),
                (DirectionLaw(*PAIRS[2]), 600.0)]
    parts, state, nu, t0 = [], (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0
    for law, dur in segments:
        tr = simulate(vehicle, law, start=state, nu0=nu, duration=dur, current=cur, t0=t0, output_rate=20.0,
                      controller_rate=RATE)
        parts.append(tr.iloc[1:] if parts else tr)
        last = tr.iloc[-1]
        state, nu, t0 = (last.x, last.y, last.psi), (last.u, last.v, last.r), float(last.t)
    return pd.concat(parts, ignore_index=True), cur


def vehicles(n, base=30_000):
    seed = 0
    while n > 0:
        rng = np.random.default_rng(base + seed)
        seed += 1
        v = random_vehicle(rng)
        try:
            lcs = [limit_cycle(v, a0, da, controller_rate=RATE) for a0, da in PAIRS]
        except (ArithmeticError, ValueError):
            continue
        if all(7.0 <= lc.period <= 40.0 and lc.v_f > 0.02 for lc in lcs):
            n -= 1
            yield seed - 1, v, rng


def main() -> None:
    global RATE
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=10)
    ap.add_argument("--samples", type=int, default=100)
    ap.add_argument("--seed-base", type=int, default=30_000,
                    help="the vehicles' seeds start here (VF_MODEL_SD was set on 30000+; 40000+ checks it)")
    ap.add_argument("--controller-rate", type=float, default=RATE, help="the trial's controller [Hz] (and levels')")
    ap.add_argument("--gps-rate", type=float, default=1.0, help="the trial's GPS fixes [Hz]")
    ap.add_argument("--keep", metavar="DIR", help="keep each vehicle's log and fitted model here, and reuse them when "
                    "they are there (to compare changes of `levels` alone on the same fits)")
    ap.add_argument("--csv", help="write each pair's errors and intervals (relative to the truth) here")
    args = ap.parse_args()
    RATE = args.controller_rate
    rows, refused, undetermined, currents = [], [], [], []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(args.keep or tmp)
        d.mkdir(parents=True, exist_ok=True)
        for seed, v, rng in vehicles(args.n, args.seed_base):
            log, model = d / f"t{args.seed_base + seed}.mcap", d / f"m{args.seed_base + seed}.json"
            motion, cur = trial(v, rng)
            try:
                if not (args.keep and model.exists()):
                    write_mission_mcap(log, sense(motion, SensorConfig(gps_rate=args.gps_rate, gps_noise_m=0.5), seed=seed),
                                       1_780_308_000_000_000_000, "x", (38.7, -9.2), {"origin": [38.7, -9.2]}, 0.5)
                    run_cli("fit", log, "-o", model, "-q")
                ci = json.loads(model.read_text())["fit"]["current_ci"]
                currents.append({"seed": seed, "ok": all(lo <= c <= hi for (lo, hi), c in zip((ci["n"], ci["e"]), cur)),
                                 "z": [(2 * c - lo - hi) / (hi - lo) * 1.96 for (lo, hi), c in zip((ci["n"], ci["e"]), cur)],
                                 "err_mm_s": [1000 * ((lo + hi) / 2 - c) for (lo, hi), c in zip((ci["n"], ci["e"]), cur)]})
                table = json.loads(run_cli("levels", "--model", model, "--a0", ",".join(map(str, A0S)), "--da",
                                           ",".join(map(str, DAS)), "--samples", args.samples, "--controller-rate",
                                           RATE, "--json", "-q"))
            except Refused as exc:
                refused.append((seed, str(exc)))
                continue
            for r in table["rows"]:
                if not r["settled"] or r.get("extrapolated") is not False:
                    continue
                if r.get("determined") is False or not r.get("delta_psi_deg_ci"):  # no value to check
                    undetermined.append((seed, r["a0"], r["da"]))
                    continue
                lc = limit_cycle(v, r["a0"], r["da"], controller_rate=RATE)
                dpsi = math.degrees(lc.delta_psi)
                lo, hi = r["delta_psi_deg_ci"]
                vlo, vhi = r["v_f_ci"]
                rows.append({"seed": seed, "a0": r["a0"], "da": r["da"],
                             "err": math.remainder(r["delta_psi_deg"] - dpsi, 360.0),
                             "covered": lo - 1e-9 <= dpsi + round((lo - dpsi) / 360) * 360 <= hi + 1e-9,
                             "lo": math.remainder(lo - dpsi, 360.0), "hi": math.remainder(hi - dpsi, 360.0),
                             "vf_err": r["v_f"] / lc.v_f - 1, "vf_covered": vlo <= lc.v_f <= vhi,
                             "vf_lo": vlo / lc.v_f - 1, "vf_hi": vhi / lc.v_f - 1})
            print(f"vehicle {seed}: {sum(1 for x in rows if x['seed'] == seed)} pairs inside the hull "
                  f"({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    df = pd.DataFrame(rows)
    if args.csv:
        df.to_csv(args.csv, index=False)
    err = df.err.abs()
    print(f"{df.seed.nunique()} vehicles, {len(df)} pairs inside their trial's tested hull; "
          f"{len(refused)} vehicle(s) refused")
    for seed, why in refused:
        print(f"  vehicle {seed} refused: {why}")
    if undetermined:
        print(f"  {len(undetermined)} pair(s) inside the hull said UNDETERMINED (the fit's uncertainty leaves no "
              f"value), on vehicle(s) {sorted({s for s, _, _ in undetermined})}")
    print(f"Δψ error  median {err.median():.2f}°  90th pct {err.quantile(0.9):.2f}°  worst {df.err[err.idxmax()]:+.2f}°")
    print(f"Δψ 95 % interval covers the truth: {100 * df.covered.mean():.0f} %")
    print(f"V_f error median {100 * df.vf_err.abs().median():.1f} %  90th pct {100 * df.vf_err.abs().quantile(0.9):.1f} %")
    print(f"V_f 95 % interval covers the truth: {100 * df.vf_covered.mean():.0f} %")
    print(f"the fit's current: its 95 % interval covers the true current (N and E) in "
          f"{100 * np.mean([c['ok'] for c in currents]):.0f} % of {len(currents)} trials")
    for c in currents:
        if not c["ok"]:
            print(f"  vehicle {c['seed']}: current off by N {c['err_mm_s'][0]:+.2f}, E {c['err_mm_s'][1]:+.2f} mm/s, "
                  f"{c['z'][0]:+.1f} and {c['z'][1]:+.1f} of its standard errors")
    print("worst five:")
    for _, r in df.loc[err.sort_values(ascending=False).index[:5]].iterrows():
        print(f"  vehicle {r.seed:3d} at {r.a0:g}/{r.da:g}: Δψ {r.err:+.2f}° ({'in' if r.covered else 'OUT of'} its "
              f"interval), V_f {100 * r.vf_err:+.1f} % ({'in' if r.vf_covered else 'OUT'})")


if __name__ == "__main__":
    main()
