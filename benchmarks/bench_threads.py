"""The threading set-up (issue 12): the 30-minute model fit on 1 and 2 threads, with the
second core idle and busy (a spinning process), in fresh processes, in the same run.

    python benchmarks/bench_threads.py [--reps 2]

Prints each wall time and the ratio 2 threads / 1 thread; above 1 means the second thread
costs time. OMP_WAIT_POLICY is what sim sets (PASSIVE) unless --policy says otherwise.
"""
from __future__ import annotations

import argparse
import os
import pickle
import subprocess
import sys
import tempfile
from pathlib import Path

CHILD = r"""
import os, pickle, sys, time, numba
from estimators.fit import fit
tab = pickle.load(open(sys.argv[1], "rb"))
numba.set_num_threads(int(sys.argv[2]))
fit(tab.iloc[:3000])
t0 = time.perf_counter(); f = fit(tab); t = time.perf_counter() - t0
print(t, f.limit_cycle["delta_psi_deg"], numba.threading_layer())
"""


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--policy", default=None, help="OMP_WAIT_POLICY to compare against (e.g. ACTIVE)")
    args = ap.parse_args()
    sys.path.insert(0, str(Path(__file__).parent))
    import math

    from bench_estimators import logged
    from sim import MEDUSA, HomingLaw, simulate

    tab = logged(simulate(MEDUSA, HomingLaw(66, 33, math.radians(-90), (0.0, 0.0)), start=(-20.0, 20.0, 0.0),
                          duration=1800.0, current=(0.0, 0.02), output_rate=20.0), seed=1)
    with tempfile.TemporaryDirectory() as d:
        pk = Path(d) / "tab.pkl"
        pickle.dump(tab, open(pk, "wb"))
        env = dict(os.environ)
        if args.policy:
            env["OMP_WAIT_POLICY"] = args.policy
        for busy in (False, True):
            times = {1: [], 2: []}
            for _ in range(args.reps):
                for nt in (1, 2):
                    spin = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if busy else None
                    try:
                        out = subprocess.run([sys.executable, "-c", CHILD, str(pk), str(nt)], env=env,
                                             capture_output=True, text=True, check=True).stdout.split()
                    finally:
                        if spin:
                            spin.kill()
                            spin.wait()
                    times[nt].append(float(out[0]))
                    dpsi, layer = out[1], out[2]
            t1, t2 = min(times[1]), min(times[2])
            print(f"second core {'busy' if busy else 'idle'} ({layer}, OMP_WAIT_POLICY="
                  f"{env.get('OMP_WAIT_POLICY', 'PASSIVE (set by sim)')}): 1 thread {t1:.2f} s, 2 threads {t2:.2f} s: "
                  f"ratio {t2 / t1:.2f} (limit cycle Δψ {dpsi}° on both)")


if __name__ == "__main__":
    main()
