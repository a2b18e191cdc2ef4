"""Estimator speed (issue 4): calibration of a 10-hour, 10 Hz log and the model fit of a
30-minute, 10 Hz log, on synthetic logs made in the same run.

    python benchmarks/bench_estimators.py
"""
from __future__ import annotations

import math
import tempfile
import time
from pathlib import Path

from estimators.calibrate import calibrate
from estimators.fit import fit
from sim import MEDUSA, DirectionLaw, HomingLaw, simulate
from sim.sensors import SensorConfig


def logged(truth, seed=0):
    """The canonical table of the mission MCAP our sensor models write (the real ingest)."""
    from replay.logs import read_log
    from replay.simulate_out import write_simulation

    with tempfile.TemporaryDirectory() as tmp:
        path = write_simulation(truth, Path(tmp) / "log.mcap", sensors=SensorConfig(), seed=seed)
        return read_log(path)


def main() -> None:
    long_log = logged(simulate(MEDUSA, DirectionLaw(45, 15), duration=36000.0, output_rate=20.0))
    calibrate(long_log.iloc[:6000])  # warm up
    t0 = time.perf_counter()
    cal = calibrate(long_log)
    t_cal = time.perf_counter() - t0
    print(f"calibration of {len(long_log):,} rows (10 h at 10 Hz): {t_cal:.2f} s "
          f"(Δψ {math.degrees(cal.delta_psi):.2f}°, {cal.cycles} periods); target < 1 s")
    homing = logged(simulate(MEDUSA, HomingLaw(66, 33, math.radians(-90), (0.0, 0.0)), start=(-20.0, 20.0, 0.0),
                             duration=1800.0, current=(0.0, 0.02), output_rate=20.0), seed=1)
    t0 = time.perf_counter()
    f = fit(homing)
    t_fit = time.perf_counter() - t0
    print(f"model fit of {len(homing):,} rows (30 min at 10 Hz): {t_fit:.2f} s "
          f"(limit cycle Δψ {f.limit_cycle['delta_psi_deg']:.2f}°); target < 10 s")


if __name__ == "__main__":
    main()
